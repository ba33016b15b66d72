#!/usr/bin/env bash
# Copies a sweep's run files (composed config, overrides, eval.csv, FAILED) into results/
# and builds the report from the copies, so that every figure and table here can be rebuilt
# from committed files:  PYTHON=.venv/bin/python bash results/collect.sh multirun/comparison results/comparison/cartpole
set -euo pipefail
sweep=${1:?usage: collect.sh SWEEP_DIR OUT_DIR}
out=${2:?usage: collect.sh SWEEP_DIR OUT_DIR}
for job in "$sweep"/*/; do
  [ -f "$job/.hydra/config.yaml" ] || continue
  name=$(basename "$job")
  mkdir -p "$out/runs/$name/.hydra"
  cp "$job/.hydra/config.yaml" "$job/.hydra/overrides.yaml" "$out/runs/$name/.hydra/"
  for file in eval.csv FAILED; do
    if [ -f "$job/$file" ]; then cp "$job/$file" "$out/runs/$name/"; fi
  done
done
"${PYTHON:-python}" -m torchrl_dqbs.report "$out/runs" --out "$out"
