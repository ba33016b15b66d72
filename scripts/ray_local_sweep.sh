#!/usr/bin/env bash
# The Ray path of the sweeps, against a local Ray instance on loopback (manual: Ray is a large
# install and its start-up is slow for CI). Installs the project with its cluster extra into a
# fresh virtualenv, runs a 2-job sweep through hydra/launcher=ray and checks both runs finished.
#   bash scripts/ray_local_sweep.sh [VENV_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${1:-.venv-ray}
python3 -m venv "$venv"
"$venv/bin/pip" install -q -e ".[cluster]"
out=$(mktemp -d)
OMP_NUM_THREADS=1 RAY_ADDRESS= "$venv/bin/python" train.py -m +experiment=comparison \
  hydra/launcher=ray +hydra.launcher.ray.init.num_cpus=2 +hydra.launcher.ray.init.include_dashboard=false \
  algo=dqn,dqbs buffer=random seed=1 episodes=2 eval.interval=1 eval.episodes=1 batch_size=12 \
  "hydra.sweep.dir=$out"
found=$(find "$out" -name eval.csv | wc -l)
echo "ray sweep: $found of 2 runs wrote eval.csv in $out"
test "$found" -eq 2
