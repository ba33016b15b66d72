"""Where a lane-frame's time goes: the trainer's single-run parts against its lanes' (issue 5, target 3).

CartPole-v0, ``algo=dqbs``, uniform replay, the paper's settings. Per frame of one run, and per
lane-frame of N lanes (``seed=[1..N]``, built by ``torchrl_dqbs.train.build.build``), median
microseconds over ``--steps`` steps once the buffer holds ``--fill`` steps:

- collector step: one ``Collector`` step (single: ``make_env`` / ``make_policy`` /
  ``make_collector``; lanes: a ``SyncVectorEnv`` of the lanes' envs with ``LaneEGreedyPolicy``);
- ``rb.extend`` of that step (single: the trainer's buffer; lanes: the ``[time, lanes]``
  storage with its ``LaneSampler``);
- a DQBS iteration: ``dqbs_iteration`` (a chain sample of 3 x 21 rows a lane, a Bellman and two
  SARSA steps, on one network or on the lane network; the trainer's default gradient steps,
  ``fused=auto``: the written-out ones, or ``--override fused=false`` for the public path).

Evaluation is not shared (each lane evaluates as its run does) and not counted here;
``benchmarks/bench_sweep.py`` times whole runs.

Then what the lanes' checkpoints cost: whole ``train_lanes`` jobs of ``--checkpoint-lanes``
lanes and ``--checkpoint-episodes`` episodes (evaluation every 5, the protocol's) as they run
(a checkpoint after an evaluation, at most every ``CHECKPOINT_INTERVAL_S``), with a checkpoint
at every evaluation, and with ``save_checkpoint`` a no-op; ``--rounds`` interleaved rounds.

    OMP_NUM_THREADS=1 python benchmarks/bench_lanes.py [--lanes 4 8 16] [--steps 1000] [--fill 2000]
        [--checkpoint-lanes 4] [--checkpoint-episodes 100] [--rounds 2] [--override fused=false]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # measure the tree this file sits in
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_train import commit  # noqa: E402

from torchrl_dqbs.schedule import dqbs_iteration  # noqa: E402
from torchrl_dqbs.train import loop, rundir  # noqa: E402
from torchrl_dqbs.train.build import (  # noqa: E402
    build,
    make_actor,
    make_buffer,
    make_collector,
    make_env,
    make_learner,
    make_policy,
    stored_keys,
)
from torchrl_dqbs.train.loop import train_lanes  # noqa: E402

PARTS = ("collector step", "rb.extend", "DQBS iteration")


def config(seed, *overrides):
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose(
            "config",
            # exact lanes: this script times their per-lane parts (bench_batched.py: batched lanes)
            overrides=[
                "env=cartpole",
                "algo=dqbs",
                "lanes=exact",
                f"seed={seed}".replace(" ", ""),
                *overrides,
            ],
        )


def median_us(fn, steps: int) -> float:
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e6 * statistics.median(times)


def measure(collector, step_data, rb, iteration, steps: int, fill: int) -> dict[str, float]:
    """The three parts' medians; ``step_data(batch)`` is what the trainer extends with."""
    batches = iter(collector)
    for _ in range(fill):
        rb.extend(step_data(next(batches)))
    data = step_data(next(batches))
    out = dict(
        zip(
            PARTS,
            (
                median_us(lambda: next(batches), steps),
                median_us(lambda: rb.extend(data), steps),
                median_us(iteration, steps),
            ),
        )
    )
    collector.shutdown()
    return out


def single_run(steps: int, fill: int, *overrides: str) -> dict[str, float]:
    cfg = config(227, *overrides)
    env, _ = make_env(cfg.env, cfg.seed, cfg.device)
    actor = make_actor(env, cfg.network.num_cells)
    bellman, sarsa, _, gradient_step = make_learner(cfg, actor, env.action_spec)
    keys = stored_keys(bellman, sarsa)
    rb = make_buffer(cfg, [cfg.seed])
    collector = make_collector(env, make_policy(actor, 0.1)[0])
    return measure(
        collector,
        lambda batch: batch.select(*keys),
        rb,
        lambda: dqbs_iteration(rb, "dqbs", 3, cfg.batch_size, bellman, sarsa, gradient_step),
        steps,
        fill,
    )


def lanes_run(lanes: int, steps: int, fill: int, *overrides: str) -> dict[str, float]:
    cfg = config(list(range(1, lanes + 1)), *overrides)
    parts = build(cfg, list(cfg.seed))
    parts.eps.fill_(0.1)
    out = measure(
        parts.collector,
        lambda batch: batch.select(*parts.keys).reshape(1, lanes),
        parts.rb,
        lambda: dqbs_iteration(
            parts.rb,
            "dqbs",
            3,
            cfg.batch_size,
            parts.bellman_loss,
            parts.sarsa_loss,
            parts.gradient_step,
        ),
        steps,
        fill,
    )
    return {part: t / lanes for part, t in out.items()}


def checkpoint_cost(lanes: int, episodes: int, rounds: int) -> None:
    cfg = config(list(range(1, lanes + 1)), f"episodes={episodes}", "progress=false")
    save, interval, saves = rundir.save_checkpoint, loop.CHECKPOINT_INTERVAL_S, []

    def counted(*args, **kwargs):
        saves.append(1)
        save(*args, **kwargs)

    variants = {  # name: (save_checkpoint, CHECKPOINT_INTERVAL_S)
        f"as trained (at most every {interval:g} s)": (counted, interval),
        "at every evaluation": (counted, 0.0),
        "`save_checkpoint` a no-op": (lambda *a, **k: None, 0.0),
    }
    times, counts = {v: [] for v in variants}, {}
    for _ in range(rounds):
        for variant, (saver, every) in variants.items():
            saves.clear()
            rundir.save_checkpoint, loop.CHECKPOINT_INTERVAL_S = saver, every
            with tempfile.TemporaryDirectory() as run_dir:
                start = time.perf_counter()
                train_lanes(cfg, run_dir)
                times[variant].append(time.perf_counter() - start)
            counts[variant] = len(saves)
    rundir.save_checkpoint, loop.CHECKPOINT_INTERVAL_S = save, interval
    base = statistics.median(times["`save_checkpoint` a no-op"])
    print(
        f"\n| a lanes job of {lanes} lanes, CartPole-v0 dqbs, {episodes} episodes (evaluation every 5; "
        f"{rounds} interleaved rounds, median) | checkpoints | wall (s) | vs no checkpoint |\n"
        "|---|---:|---:|---:|"
    )
    for variant in variants:
        wall = statistics.median(times[variant])
        print(f"| {variant} | {counts[variant]} | {wall:.1f} | {wall / base:.3f}x |")
    every = "at every evaluation"
    print(
        f"\none checkpoint of {lanes} lanes: "
        f"{1e3 * (statistics.median(times[every]) - base) / counts[every]:.0f} ms",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--steps", type=int, default=1000, help="timed steps per part")
    parser.add_argument("--fill", type=int, default=2000, help="steps stored before timing")
    parser.add_argument("--checkpoint-lanes", type=int, default=4)
    parser.add_argument("--checkpoint-episodes", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument(
        "--override",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="trainer config overrides for the per-part timings, e.g. fused=false (the public path)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    print(
        f"# lanes benchmark ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
        f"torch {torch.__version__} | commit {commit()} | 1 thread"
        + (f" | overrides: {' '.join(args.override)}" if args.override else "")
    )
    print(
        f"\n| lanes | per frame / lane-frame (us, median of {args.steps}): "
        + " | ".join(PARTS)
        + " | sum | vs one run |"
    )
    print("|---:|" + "---:|" * (len(PARTS) + 2))
    one = single_run(args.steps, args.fill, *args.override)
    total = sum(one.values())
    print(
        "| 1 (a single run) | "
        + " | ".join(f"{one[p]:,.0f}" for p in PARTS)
        + f" | {total:,.0f} | 1.00x |",
        flush=True,
    )
    for lanes in args.lanes:
        parts = lanes_run(lanes, args.steps, args.fill, *args.override)
        print(
            f"| {lanes} | "
            + " | ".join(f"{parts[p]:,.0f}" for p in PARTS)
            + f" | {sum(parts.values()):,.0f} | {total / sum(parts.values()):.2f}x |",
            flush=True,
        )
    checkpoint_cost(args.checkpoint_lanes, args.checkpoint_episodes, args.rounds)


if __name__ == "__main__":
    main()
