"""What ``compile=true`` buys the trainer on CPU (the speed issue's target 4), and target 1 with it.

In ONE run of this script, on the trainer's own parts, CartPole-v0, MLP 64-64:

1. One gradient step of 21 rows per loss (Bellman, SARSA): the eager ``FusedSteps`` (the
   default: written-out backward, fused Adam's kernel called directly) against
   ``FusedSteps(compile=True)`` (the same written-out step and ``torch.optim.adam.adam``'s
   update as one ``torch.compile``d graph). Interleaved calls, median; plus each graph's
   compilation time with an empty inductor cache.
2. Where a steady-state frame's time goes with ``compile=true`` (bench_train's breakdown).
3. Whole runs, ``--rounds`` interleaved rounds: ``python train.py env=cartpole algo={dqn,dqbs}``
   eager, with ``compile=true`` on an empty inductor cache (a fresh machine: the compilation is
   inside ``wall_s``) and on the cache that run left (a sweep's later jobs), and the minimal
   eager DQN loop (``benchmarks/minimal_dqn.py``, the speed issue's yardstick). Each trainer run
   is its own process (``train.py``, ``progress=false``, one greedy evaluation episode at the
   end as in bench_train, so that frames/s are comparable with the minimal loop, which does
   not evaluate); frames/s = frames / ``wall_s`` of the last ``eval.csv`` row.

    OMP_NUM_THREADS=1 python benchmarks/bench_compile.py [--episodes 200] [--rounds 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
# a cold compile: inductor's on-disk cache would hide the warm-up of a fresh machine
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", __import__("tempfile").mkdtemp(prefix="inductor-"))

import argparse  # noqa: E402
import csv  # noqa: E402
import datetime  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torchrl  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import minimal_dqn  # noqa: E402
from bench_train import ROOT, TARGETS, cartpole_like, commit, frame_breakdown, mark, trainer_parts  # noqa: E402

from torchrl_dqbs.train.build import stored_keys  # noqa: E402
from torchrl_dqbs.train.fused import FusedSteps  # noqa: E402


def bench_steps(seed: int, repeats: int) -> dict:
    """Median us per gradient step, eager and compiled, and the compilation (first call) times."""
    data = cartpole_like(20_000, torch.Generator().manual_seed(seed))
    _, _, _, rb, bellman, sarsa, eager = trainer_parts("dqbs", seed)
    rb.extend(data.select(*stored_keys(bellman, sarsa)))
    _, _, _, _, bellman_c, sarsa_c, step = trainer_parts("dqbs", seed)
    compiled = FusedSteps(bellman_c, sarsa_c, step.net, step.optimizer, compile=True)
    chain = rb.sample(63)
    batches = {"bellman": chain[:21], "sarsa": chain[21:42]}
    losses = {"bellman": (bellman, bellman_c), "sarsa": (sarsa, sarsa_c)}
    compiled(bellman_c, batches["bellman"].clone())  # eager: it makes the optimizer's state
    out = {}
    for name, (_, loss) in losses.items():
        start = time.perf_counter()
        compiled(loss, batches[name].clone())
        out[f"compile {name} s"] = time.perf_counter() - start
    times = {(name, kind): [] for name in losses for kind in ("eager", "compiled")}
    for _ in range(repeats):
        for name, (loss_e, loss_c) in losses.items():
            for kind, fn, loss in (("eager", eager, loss_e), ("compiled", compiled, loss_c)):
                start = time.perf_counter()
                fn(loss, batches[name])
                times[name, kind].append(time.perf_counter() - start)
    out.update({key: 1e6 * statistics.median(t) for key, t in times.items()})
    return out


def run_train(algo: str, episodes: int, seed: int, workdir: Path, extra=(), env=None) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix=f"{algo}-", dir=workdir))
    command = [
        sys.executable,
        str(ROOT / "train.py"),
        "env=cartpole",
        f"algo={algo}",
        f"episodes={episodes}",
        f"seed={seed}",
        "progress=false",
        f"eval.interval={episodes}",
        "eval.episodes=1",
        *extra,
        f"hydra.run.dir={run_dir}",
    ]
    subprocess.run(command, check=True, capture_output=True, env={**os.environ, **(env or {})})
    with open(run_dir / "eval.csv", newline="") as file:
        last = list(csv.DictReader(file))[-1]
    frames, seconds = int(last["frames"]), float(last["wall_s"])
    return {"frames": frames, "seconds": seconds, "fps": frames / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=227)
    parser.add_argument("--repeats", type=int, default=500, help="timed calls per step contender")
    parser.add_argument("--breakdown-frames", type=int, default=1_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    print(f"# compile=true benchmark  ({datetime.datetime.now().isoformat(timespec='seconds')})")
    print(
        f"machine: {platform.platform()} | os.cpu_count()={os.cpu_count()} | torch threads="
        f"{torch.get_num_threads()} | python {platform.python_version()} | torch "
        f"{torch.__version__} | torchrl {torchrl.__version__} | commit {commit()}\n"
    )

    print("  timing gradient steps ...", file=sys.stderr, flush=True)
    steps = bench_steps(args.seed, args.repeats)
    print(
        f"one gradient step of 21 rows (CartPole-like buffer), median of {args.repeats} "
        "interleaved calls each; compilation = the graph's first call, empty inductor cache\n"
    )
    print(
        "| loss | eager FusedSteps (us) | compile=true (us) | eager / compiled | compilation (s) |"
    )
    print("|---|---:|---:|---:|---:|")
    for name in ("bellman", "sarsa"):
        e, c = steps[name, "eager"], steps[name, "compiled"]
        print(f"| {name} | {e:,.0f} | {c:,.0f} | {e / c:.2f}x | {steps[f'compile {name} s']:.1f} |")

    print("  timing the phases of a frame ...", file=sys.stderr, flush=True)
    print(
        f"\n| where a frame's time goes, us (median of {args.breakdown_frames} steady-state "
        "frames) | collector | rb.extend | dqbs_iteration | sum |"
    )
    print("|---|---:|---:|---:|---:|")
    for algo in ("dqn", "dqbs"):
        for extra in ((), ("compile=true",)):
            b = frame_breakdown(algo, args.seed, args.breakdown_frames, extra=extra)
            label = f"algo={algo}" + (" compile=true" if extra else "")
            print(
                f"| {label} | {b['collector']:,.0f} | {b['extend']:,.0f} | "
                f"{b['iteration']:,.0f} | {sum(b.values()):,.0f} |",
                flush=True,
            )

    caches = []
    contenders = {"minimal": lambda wd: minimal_dqn.run(args.episodes, args.seed)}
    for algo in ("dqn", "dqbs"):
        contenders[algo] = lambda wd, algo=algo: run_train(algo, args.episodes, args.seed, wd)

        def cold(wd, algo=algo):
            caches.append(tempfile.mkdtemp(prefix="inductor-", dir=wd))
            return run_train(
                algo,
                args.episodes,
                args.seed,
                wd,
                ["compile=true"],
                {"TORCHINDUCTOR_CACHE_DIR": caches[-1]},
            )

        contenders[f"{algo} compile cold"] = cold
        contenders[f"{algo} compile warm"] = lambda wd, algo=algo: run_train(
            algo,
            args.episodes,
            args.seed,
            wd,
            ["compile=true"],
            {"TORCHINDUCTOR_CACHE_DIR": caches[-1]},
        )
    results = {name: [] for name in contenders}
    with tempfile.TemporaryDirectory(prefix="bench_compile-") as workdir:
        for r in range(args.rounds):
            for name, fn in contenders.items():
                out = fn(Path(workdir))
                results[name].append(out)
                print(
                    f"  round {r + 1} {name:<18} {out['frames']:>6} frames {out['seconds']:7.2f}s "
                    f"{out['fps']:7.0f} frames/s",
                    file=sys.stderr,
                    flush=True,
                )
    fps = {name: statistics.median(o["fps"] for o in outs) for name, outs in results.items()}
    print(
        f"\nwhole runs: CartPole-v0, {args.episodes} episodes, seed {args.seed}, {args.rounds} "
        "interleaved rounds, medians; trainer runs one process each, one greedy evaluation "
        "episode at the end (inside wall_s, as is the compilation)\n"
    )
    print("| contender | frames | wall (s) | frames/s | vs minimal loop | vs eager | target 1 | |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for name, outs in results.items():
        algo = name.split()[0]
        ratio = fps[name] / fps["minimal"]
        versus = f"{fps[name] / fps[algo]:.2f}x" if algo in TARGETS else ""
        target = f">= {TARGETS[algo]:.2f}x" if algo in TARGETS else ""
        result = mark(ratio >= TARGETS[algo]) if algo in TARGETS else ""
        print(
            f"| {name} | {statistics.median(o['frames'] for o in outs):,.0f} | "
            f"{statistics.median(o['seconds'] for o in outs):.1f} | {fps[name]:,.0f} | "
            f"{ratio:.2f}x | {versus} | {target} | {result} |"
        )


if __name__ == "__main__":
    main()
