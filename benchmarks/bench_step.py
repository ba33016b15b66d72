"""One DQBS iteration's gradient steps in the trainer's own parts: eager against compile=true.

Builds the default run's parts twice (``compile=false`` and ``compile=true``, the same seed),
fills each buffer with the same 300 collected steps, compiles (timed: the first iterations of
the compiled parts), then times ``--iterations`` iterations (a chain draw and its three gradient
steps) of each, interleaved in blocks of 20, and prints the median microseconds per gradient
step and the ratio.

    OMP_NUM_THREADS=1 python benchmarks/bench_step.py [--iterations 600] [override ...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from torchrl_dqbs.schedule import dqbs_iteration  # noqa: E402
from torchrl_dqbs.train.build import build  # noqa: E402
from torchrl_dqbs.train.schema import check  # noqa: E402


def parts_of(overrides: list[str]):
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = check(compose("config", overrides=overrides))
    parts = build(cfg, [cfg.seed])
    for i, data in enumerate(parts.collector):
        parts.store(data)
        if i >= 300:
            break
    rows = cfg.batch_size // cfg.algo.steps
    return lambda: dqbs_iteration(
        parts.rb, parts.losses, rows, parts.gradient_step, chain=cfg.algo.chain
    ), cfg.algo.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=600)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    torch.set_num_threads(1)
    eager, steps = parts_of([*args.overrides, "compile=false"])
    compiled, _ = parts_of([*args.overrides, "compile=true"])
    start = time.perf_counter()
    for _ in range(3):
        compiled()
    print(f"compile (first 3 iterations): {time.perf_counter() - start:.1f} s")
    times = {"eager": [], "compiled": []}
    for _ in range(args.iterations // 20):
        for name, iterate in (("eager", eager), ("compiled", compiled)):
            start = time.perf_counter()
            for _ in range(20):
                iterate()
            times[name].append((time.perf_counter() - start) / (20 * steps) * 1e6)
    median = {name: statistics.median(t) for name, t in times.items()}
    print(f"us per gradient step (with its share of the draw): {median}")
    print(f"compiled / eager speed: {median['eager'] / median['compiled']:.2f}x")


if __name__ == "__main__":
    main()
