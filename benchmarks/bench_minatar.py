"""Frames per second of one MinAtar Breakout run with +experiment=minatar's settings, DQN and
DQBS, and what experiment=minatar costs at a frame budget, with the default CartPole run's first
40 episodes before and after them as the machine's load gauge.

Each run is the trainer's own (``loop.train``) in a temporary directory. A Breakout run is
``--frames`` frames long (its first 5,000 are the replay start, without iterations); its
training rate is read from its ``eval.csv``, frames over wall seconds from the first row after
the replay start to the last, evaluations included. A run at budget B costs its measured wall
time plus the remaining frames at that rate; the experiment is 2 games x 2 algorithms x 16
seeds, each game at Breakout's rate (an env step is a small part of a frame's cost). The two
CartPole runs' mean over their time on the idle machine (``--cartpole-quiet-s``) scales the
estimate to that machine.

    OMP_NUM_THREADS=1 python benchmarks/bench_minatar.py [--frames 7000] [--budget 250000]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from torchrl_dqbs.train.loop import train  # noqa: E402

BREAKOUT = ["+experiment=minatar", "env=minatar_breakout", "seed=227"]


def run(overrides: list[str]) -> tuple[int, float, float]:
    """(frames, wall seconds, frames/s after the replay start) of one run."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["progress=false", *overrides])
    start = cfg.replay_start_frames or cfg.batch_size
    with tempfile.TemporaryDirectory() as run_dir:
        progress = train(cfg, run_dir)
        with open(Path(run_dir) / "eval.csv", newline="") as file:
            rows = [(int(r["frames"]), float(r["wall_s"])) for r in csv.DictReader(file)]
    training = [row for row in rows if row[0] > start]
    (f0, w0), (f1, w1) = training[0], training[-1]
    return progress.frames, progress.wall_s, (f1 - f0) / (w1 - w0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=7000, help="each Breakout run's")
    parser.add_argument("--budget", type=int, default=250000)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument(
        "--cartpole-quiet-s",
        type=float,
        default=13.0,
        help="the default run's first 40 episodes' training-loop seconds on the idle machine "
        "(benchmarks/results/bench_paths.one_engine_cells.txt, at 3e269a2)",
    )
    args = parser.parse_args()
    cartpole = []

    def cartpole_run() -> None:
        frames, wall, _ = run(["episodes=40"])
        cartpole.append(wall)
        print(f"cartpole default, 40 episodes: {frames} frames in {wall:.1f} s", flush=True)

    cartpole_run()
    run_s = {}
    for algo in ("dqn", "dqbs"):
        frames, wall, rate = run([*BREAKOUT, f"algo={algo}", f"frames={args.frames}"])
        run_s[algo] = wall + (args.budget - frames) / rate
        print(
            f"breakout {algo}: {frames} frames in {wall:.1f} s, {rate:.1f} frames/s after the "
            f"replay start; a run of {args.budget} frames {run_s[algo] / 60:.1f} min, "
            f"{3600 / run_s[algo]:.2f} seed-runs per hour",
            flush=True,
        )
    cartpole_run()
    load = sum(cartpole) / len(cartpole) / args.cartpole_quiet_s
    total_s = 2 * args.seeds * sum(run_s.values())  # 2 games
    print(
        f"experiment=minatar at frames={args.budget} (2 games x 2 algos x {args.seeds} seeds): "
        f"{total_s / 3600:.1f} h in one process as measured; the CartPole run took "
        f"{load:.2f}x its idle-machine time, so about {total_s / load / 3600:.1f} h on the idle "
        "machine"
    )


if __name__ == "__main__":
    main()
