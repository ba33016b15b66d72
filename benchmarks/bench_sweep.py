"""Sweep throughput (issue 5, target 3): seed-runs per hour, lanes against single runs.

For each algorithm, in ONE process on one core, the same seeds three ways:

(a) ``benchmarks/minimal_dqn.py`` per seed: the yardstick. The paper's code ran at 0.50x (DQN)
    and 0.28x (DQBS) of this loop's frames/s on this kind of machine (issue 5), so its time
    for a run of F frames is taken as F / (ratio x the minimal loop's frames/s here);
(b) the trainer's single runs, ``python train.py seed=<s>`` one after another;
(c) lanes jobs, ``python train.py 'seed=[s1,...,sn]'``, of the first n seeds for each ``--lanes`` n.

(b) and (c) run the sweep's settings (CartPole-v0, the paper's protocol with its evaluation
every 5 episodes, ``progress=false``), in process on a ``hydra.compose``d config, timed from
before the job builds anything to its return; (c) is checked to write every seed's
``eval.csv`` exactly as (b) does. seed-runs per hour = seeds / hours. On n cores a sweep
runs n such jobs side by side, so the ratios hold for the same cores.

    OMP_NUM_THREADS=1 python benchmarks/bench_sweep.py [--episodes 200] [--algos dqn dqbs]
        [--seeds 227 222 1003 1123 1 2 3 4] [--lanes 4 8]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torchrl  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # measure the tree this file sits in
sys.path.insert(0, str(Path(__file__).resolve().parent))

import minimal_dqn  # noqa: E402
from bench_train import commit  # noqa: E402

from torchrl_dqbs.train.loop import train, train_lanes  # noqa: E402

PAPER_CODE = {
    "dqn": 0.50,
    "dqbs": 0.28,
}  # the paper's code's frames/s / the minimal loop's (issue 5)
TARGET = 5.0


def config(algo: str, episodes: int, seed, buffer: str):
    overrides = [
        "env=cartpole",
        f"algo={algo}",
        f"buffer={buffer}",
        f"episodes={episodes}",
        f"seed={seed}".replace(" ", ""),
        "progress=false",
    ]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def rows(path: Path) -> list[tuple]:
    with open(path, newline="") as file:
        return [
            (r["episode"], r["frames"], r["return"], r["return_smoothed"])
            for r in csv.DictReader(file)
        ]


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--algos", nargs="+", default=["dqn", "dqbs"], choices=sorted(PAPER_CODE))
    parser.add_argument("--buffer", default="random", choices=["random", "prioritized"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[227, 222, 1003, 1123, 1, 2, 3, 4])
    parser.add_argument(
        "--lanes",
        type=int,
        nargs="+",
        default=[4, 8],
        help="lanes jobs of the first n seeds (4: the paper's seeds)",
    )
    args = parser.parse_args()
    if any(not 1 <= n <= len(args.seeds) for n in args.lanes):
        parser.error(f"--lanes must be between 1 and the number of --seeds ({len(args.seeds)})")
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    print(
        f"# sweep throughput ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
        f"torch {torch.__version__} | torchrl {torchrl.__version__} | commit {commit()} | 1 thread"
    )
    print(
        f"CartPole-v0, {args.episodes} episodes, buffer={args.buffer}, seeds {args.seeds}; "
        "single runs and the lanes job timed whole (setup, training, evaluation).\n"
    )
    print(
        "| algo | lanes | minimal loop, fps | paper's code (estimated), s | single runs, s | "
        "lanes job, s | lanes vs single runs | lanes vs paper's code | eval.csv identical |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    minimal = [
        minimal_dqn.run(args.episodes, s) for s in args.seeds
    ]  # the same loop for every algo
    minimal_fps = sum(m["frames"] for m in minimal) / sum(m["seconds"] for m in minimal)
    for algo in args.algos:
        with tempfile.TemporaryDirectory(prefix="bench_sweep-") as tmp:
            tmp = Path(tmp)
            # timed() calls each lambda at once, so the loop variables are the current ones
            single = {
                s: timed(
                    lambda s=s: train(
                        config(algo, args.episodes, s, args.buffer), tmp / f"single-{s}"
                    )
                )
                for s in args.seeds
            }
            frames = {s: int(rows(tmp / f"single-{s}" / "eval.csv")[-1][1]) for s in args.seeds}
            for width in args.lanes:
                seeds = args.seeds[:width]
                job = tmp / f"lanes-{width}"
                lanes = timed(
                    lambda: train_lanes(config(algo, args.episodes, seeds, args.buffer), job)
                )
                identical = all(
                    rows(tmp / f"single-{s}" / "eval.csv") == rows(job / f"seed={s}" / "eval.csv")
                    for s in seeds
                )
                singles = sum(single[s] for s in seeds)
                paper = sum(frames[s] for s in seeds) / (PAPER_CODE[algo] * minimal_fps)
                vs_paper = paper / lanes
                print(
                    f"| {algo} | {width} | {minimal_fps:,.0f} | {paper:,.1f} | {singles:,.1f} | "
                    f"{lanes:,.1f} | {singles / lanes:.2f}x | {vs_paper:.2f}x "
                    f"({'PASS' if vs_paper >= TARGET else 'MISS'} >= {TARGET:.0f}x) | "
                    f"{'yes' if identical else 'NO'} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
