#!/usr/bin/env bash
# Reruns a committed run from its .hydra/overrides.yaml and compares its eval.csv with the
# committed one, every column but wall_s:  bash scripts/reproduce_run.sh results/comparison/cartpole/runs/<run>
# Exit 0 when every row is the same.
set -euo pipefail
run=${1:?usage: reproduce_run.sh COMMITTED_RUN_DIR}
python=${PYTHON:-python}
root=${ROOT:-$(cd "$(dirname "$0")/.." && pwd)}
out=$(mktemp -d)
# the sweep's own overrides, without the sweep's experiment file (it only sets the launcher)
mapfile -t overrides < <(sed -n 's/^- //p' "$run/.hydra/overrides.yaml" | grep -v '^+experiment=')
"$python" "$root/train.py" "${overrides[@]}" progress=false "hydra.run.dir=$out/run" > "$out/log" 2>&1
if diff <(cut -d, -f1-4 "$run/eval.csv") <(cut -d, -f1-4 "$out/run/eval.csv") > "$out/diff"; then
  echo "same rows: $run"
else
  echo "DIFFERENT rows: $run (diff in $out/diff)"; exit 1
fi
