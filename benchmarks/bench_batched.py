"""Sweep throughput of whole lanes jobs (issue 25, deliverable 3): batched against exact lanes.

For each cell (env x algo x buffer x lanes), in ONE process on one core, one lanes job of the
seeds ``1..lanes`` with ``lanes=batched`` and one with ``lanes=exact``, back to back (which runs
first alternates from cell to cell), each timed from before ``train_lanes`` builds anything to
its return: setup, training and every evaluation (the protocol's, every 5 episodes).
seed-runs per core-hour = lanes / hours (the job uses one core: ``OMP_NUM_THREADS=1``,
``torch.set_num_threads(1)``).

The paper code is estimated, as in ``benchmarks/bench_sweep.py``: it runs at about 0.50x (DQN)
and 0.28x (DQBS) of ``benchmarks/minimal_dqn.py``'s frames/s (issue 25), measured here in the
same run on each env (``--minimal-episodes`` episodes), so a seed-run of F frames takes it
F / (ratio x the minimal loop's frames/s), F the mean frames of the cell's lanes (both modes).

``--parts``: where each batched job's time went, as shares of the whole job, by wrapping the
trainer's parts with timers (a few microseconds a call): the collector's rollout (the policy's
forward and the envs' steps), storing each step, the replay draws, the gradient steps, the
priority updates, the evaluations, and the rest (setup, checkpoints, the loop's bookkeeping).

    OMP_NUM_THREADS=1 python benchmarks/bench_batched.py [--lanes 16 64] [--envs cartpole acrobot]
        [--algos dqn dqbs] [--buffers random prioritized] [--episodes cartpole=20 acrobot=3]
        [--minimal-episodes 30] [--parts]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # measure the tree this file sits in
sys.path.insert(0, str(Path(__file__).resolve().parent))

import minimal_dqn  # noqa: E402
from bench_train import commit  # noqa: E402

from torchrl_dqbs import schedule  # noqa: E402
from torchrl_dqbs.train.batched import QueuedEvaluations  # noqa: E402
from torchrl_dqbs.train.build import Parts  # noqa: E402
from torchrl_dqbs.train.fused import FusedSteps  # noqa: E402
from torchrl_dqbs.train.loop import train_lanes  # noqa: E402

# (label, owner, attribute): the parts --parts times, none calling another
PARTS = [
    ("collector (policy, envs)", Collector, "rollout"),
    ("store", Parts, "store"),
    ("replay draws", schedule, "_draw"),
    ("gradient steps", FusedSteps, "__call__"),
    ("priority updates", schedule, "update_priorities"),
    ("evaluations", QueuedEvaluations, "run"),
]


class PartTimers:
    """Wraps each of :data:`PARTS` with a timer for the ``with`` block; ``seconds`` per label."""

    def __init__(self):
        self.seconds = dict.fromkeys([label for label, *_ in PARTS], 0.0)

    def __enter__(self):
        self.saved = []
        for label, owner, name in PARTS:
            original = getattr(owner, name)
            self.saved.append((owner, name, original))
            setattr(owner, name, self._timed(label, original))
        return self

    def _timed(self, label, function):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start

        return timed

    def __exit__(self, *exc):
        for owner, name, original in self.saved:
            setattr(owner, name, original)


PAPER_CODE = {"dqn": 0.50, "dqbs": 0.28}  # its frames/s over the minimal loop's (issue 25)
ENV_IDS = {"cartpole": "CartPole-v0", "acrobot": "Acrobot-v1"}


def config(env: str, algo: str, buffer: str, episodes: int, lanes: int, mode: str):
    overrides = [
        f"env={env}",
        f"algo={algo}",
        f"buffer={buffer}",
        f"episodes={episodes}",
        f"seed={list(range(1, lanes + 1))}".replace(" ", ""),
        f"lanes={mode}",
        "progress=false",
    ]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def job(cfg, timers: PartTimers | None = None) -> tuple[float, float]:
    """One whole lanes job: (seconds, mean frames of its lanes), its parts timed by ``timers``."""
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        if timers is None:
            progress = train_lanes(cfg, run_dir)
        else:
            with timers:
                progress = train_lanes(cfg, run_dir)
        seconds = time.perf_counter() - start
    return seconds, statistics.mean(p.frames for p in progress)


def shares(timers: PartTimers, seconds: float) -> str:
    parts = [f"{label} {100 * t / seconds:.0f}%" for label, t in timers.seconds.items()]
    rest = seconds - sum(timers.seconds.values())
    return ", ".join([*parts, f"rest {100 * rest / seconds:.0f}%"])


def minimal_fps(env: str, episodes: int) -> float:
    """The minimal eager DQN loop's frames/s on ``env``."""
    minimal_dqn.ENV_ID = ENV_IDS[env]
    return minimal_dqn.run(episodes, seed=227)["fps"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--envs", nargs="+", default=["cartpole", "acrobot"], choices=ENV_IDS)
    parser.add_argument("--algos", nargs="+", default=["dqn", "dqbs"], choices=PAPER_CODE)
    parser.add_argument("--buffers", nargs="+", default=["random", "prioritized"])
    parser.add_argument(
        "--episodes", nargs="+", default=["cartpole=20", "acrobot=3"], help="env=episodes"
    )
    parser.add_argument("--minimal-episodes", type=int, default=30)
    parser.add_argument("--parts", action="store_true", help="time each batched job's parts")
    args = parser.parse_args()
    episodes = dict((e.split("=")[0], int(e.split("=")[1])) for e in args.episodes)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit()}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
        f"{torch.__version__}; one process, one thread"
    )
    print("# " + " ".join(sys.argv))
    header = (
        "| env | algo | buffer | lanes | episodes | batched s | exact s | batched seed-runs/core-h "
        "| exact seed-runs/core-h | batched/exact | paper code seed-runs/core-h (est.) "
        "| batched/paper | exact/paper |"
    )
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    cell = 0
    for env in args.envs:
        fps = minimal_fps(env, args.minimal_episodes)
        print(f"# minimal eager DQN loop on {ENV_IDS[env]}: {fps:.0f} frames/s", flush=True)
        for algo in args.algos:
            for buffer in args.buffers:
                for lanes in args.lanes:
                    modes = ("batched", "exact") if cell % 2 == 0 else ("exact", "batched")
                    cell += 1
                    seconds, frames = {}, []
                    timers = PartTimers() if args.parts else None
                    for mode in modes:
                        cfg = config(env, algo, buffer, episodes[env], lanes, mode)
                        seconds[mode], lane_frames = job(cfg, timers if mode == "batched" else None)
                        frames.append(lane_frames)
                    rate = {m: lanes * 3600 / s for m, s in seconds.items()}
                    paper = 3600 / (statistics.mean(frames) / (PAPER_CODE[algo] * fps))
                    print(
                        f"| {ENV_IDS[env]} | {algo} | {buffer} | {lanes} | {episodes[env]} "
                        f"| {seconds['batched']:.1f} | {seconds['exact']:.1f} "
                        f"| {rate['batched']:.0f} | {rate['exact']:.0f} "
                        f"| {rate['batched'] / rate['exact']:.2f}x | {paper:.0f} "
                        f"| {rate['batched'] / paper:.1f}x | {rate['exact'] / paper:.1f}x |",
                        flush=True,
                    )
                    if timers is not None:
                        print(f"#   batched job's time: {shares(timers, seconds['batched'])}")


if __name__ == "__main__":
    main()
