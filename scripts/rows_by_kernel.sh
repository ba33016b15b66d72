#!/usr/bin/env bash
# Which of this host's kernel choices (and which library versions) change a run's rows?
# Reruns a committed run (as reproduce_run.sh does) for its first EPISODES episodes under each
# setting below and prints, per setting, the first evaluation episode at which its rows part
# from the committed rows and from this host's own rows (its first setting), or "same".
#   ROOT=<a checkout of the commit that made the run> PYTHON=.venv/bin/python \
#     OVERLAYS="<dir> ..." bash scripts/rows_by_kernel.sh results/comparison/cartpole/runs/<run> [EPISODES]
# OVERLAYS (optional): directories of other package versions, each made with
# `pip install --no-deps --target DIR PACKAGE==VERSION`, put first on the import path in turn.
set -euo pipefail
run=${1:?usage: rows_by_kernel.sh COMMITTED_RUN_DIR [EPISODES]}
episodes=${2:-60}
python=${PYTHON:-python}
root=${ROOT:-$(cd "$(dirname "$0")/.." && pwd)}
out=$(mktemp -d)
mapfile -t overrides < <(sed -n 's/^- //p' "$run/.hydra/overrides.yaml" | grep -v '^+experiment=')
no_avx512=glibc.cpu.hwcaps=-AVX512F,-AVX512DQ,-AVX512BW,-AVX512VL,-AVX512CD
settings=(
  "this host as it is|"
  "torch threads 2|OMP_NUM_THREADS=2"
  "torch kernels AVX2|ATEN_CPU_CAPABILITY=avx2"
  "torch kernels unvectorized|ATEN_CPU_CAPABILITY=default"
  "MKL instructions AVX2|MKL_ENABLE_INSTRUCTIONS=AVX2"
  "MKL instructions SSE4.2|MKL_ENABLE_INSTRUCTIONS=SSE4_2"
  "MKL conditional reproducibility AVX2|MKL_CBWR=AVX2"
  "oneDNN AVX2|ONEDNN_MAX_CPU_ISA=AVX2"
  "glibc libm without FMA and AVX2|GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA"
  "an AVX2 host: torch, MKL, oneDNN and glibc at AVX2|ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 ONEDNN_MAX_CPU_ISA=AVX2 GLIBC_TUNABLES=$no_avx512"
)
for overlay in ${OVERLAYS:-}; do
  settings+=("packages of $(basename "$overlay")|PYTHONPATH=$root:$overlay")
done

# The first evaluation episode at which two eval.csv files differ (every column but wall_s).
parts() {
  paste -d' ' <(cut -d, -f1-4 "$1") <(cut -d, -f1-4 "$2") |
    awk 'NR > 1 && NF == 2 && $1 != $2 { split($1, a, ","); print a[1]; exit }'
}

at() { if [ -n "$1" ]; then echo "part at episode $1"; else echo "same"; fi; }

echo "run: $run (first $episodes episodes), tree: $root ($(git -C "$root" rev-parse --short HEAD))"
echo "host: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) cores"
own=
for entry in "${settings[@]}"; do
  name=${entry%%|*}
  read -r -a vars <<< "${entry#*|}"
  dir="$out/$(echo "$name" | tr -c 'a-zA-Z0-9' _)"
  if ! env OMP_NUM_THREADS=1 PYTHONPATH="$root" "${vars[@]}" "$python" "$root/train.py" \
    "${overrides[@]}" episodes="$episodes" progress=false "hydra.run.dir=$dir" > "$dir.log" 2>&1; then
    echo "$name: failed ($dir.log)"
    continue
  fi
  own=${own:-$dir/eval.csv}
  committed=$(parts "$run/eval.csv" "$dir/eval.csv")
  mine=$(parts "$own" "$dir/eval.csv")
  echo "$name: the committed rows $(at "$committed"); this host's rows $(at "$mine")"
done
