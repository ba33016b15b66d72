#!/usr/bin/env bash
# Copies a sweep's run files (composed config, overrides, eval.csv, FAILED, provenance.json) into results/
# and builds the report from the copies (with the paper's material, results/paper_analysis.py), so
# that every figure and table here can be rebuilt
# from committed files:  PYTHON=.venv/bin/python bash results/collect.sh multirun/comparison results/comparison/cartpole
set -euo pipefail
sweep=${1:?usage: collect.sh SWEEP_DIR OUT_DIR}
out=${2:?usage: collect.sh SWEEP_DIR OUT_DIR}
# every run directory: a job's, and the seed=<s>/ lanes of a lanes job (seed=[...])
find "$sweep" -mindepth 3 -maxdepth 4 -path '*/.hydra/config.yaml' | sort | while read -r config; do
  job=$(dirname "$(dirname "$config")")
  name=${job#"$sweep"/}
  mkdir -p "$out/runs/$name/.hydra"
  cp "$job/.hydra/config.yaml" "$job/.hydra/overrides.yaml" "$out/runs/$name/.hydra/"
  for file in eval.csv FAILED provenance.json; do
    if [ -f "$job/$file" ]; then cp "$job/$file" "$out/runs/$name/"; fi
  done
done
"${PYTHON:-python}" results/paper_analysis.py report "$out" "$out/runs"
