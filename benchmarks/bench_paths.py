"""Whole runs on the default (public) path against the opt-in fused path and another code tree.

Contenders, each a ``python train.py`` process (so two code trees can be compared: the package
is imported from ``PYTHONPATH=<tree>``):

- ``before``: ``--before TREE`` (e.g. the main branch's checkout) with its defaults, and
  ``before fused``: that tree with ``fused=true``, if given;
- ``public``: this tree, ``fused=false`` (the default: loss modules, ``loss.backward()``,
  ``Adam(fused=True).step()``);
- ``fused``: this tree, ``fused=true`` (the opt-in written-out steps of ``train/fused.py``).

Jobs: CartPole-v0 single runs of ``--algos`` (seed 227) and ``algo=dqbs`` lanes jobs of the
first n seeds for each ``--lanes`` n, the paper's protocol (evaluation every 5 episodes),
``progress=false``, with every ``--override`` (e.g. ``buffer=prioritized``). Rounds interleave
the contenders job by job (the order rotates per round) so that the host's drift hits all of
them alike. Reported per job and contender: the median over
rounds of the process's wall time (imports and setup included) and of the training loop's
time (the largest ``wall_s`` of its ``eval.csv`` files), and whether every ``eval.csv`` equals
the first contender's in every column but ``wall_s``.

    OMP_NUM_THREADS=1 python benchmarks/bench_paths.py [--before /path/to/main] [--episodes 50]
        [--rounds 2] [--algos dqn dqbs] [--lanes 4 16] [--rotate 0] [--override KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [227, 222, 1003, 1123, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]


def commit(tree: Path) -> str:
    try:
        return subprocess.run(
            ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def rows(run_dir: Path) -> dict:
    out = {}
    for path in sorted(run_dir.rglob("eval.csv")):
        with open(path, newline="") as file:
            out[str(path.relative_to(run_dir))] = [
                (r["episode"], r["frames"], r["return"], r["return_smoothed"], float(r["wall_s"]))
                for r in csv.DictReader(file)
            ]
    return out


def run(tree: Path, overrides: list[str], run_dir: Path) -> tuple[float, float, dict]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tree)}
    command = [
        sys.executable,
        str(tree / "train.py"),
        *overrides,
        "progress=false",
        f"hydra.run.dir={run_dir}",
    ]
    start = time.perf_counter()
    result = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if result.returncode:
        raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-2000:]}")
    found = rows(run_dir)
    loop = max(r[-1][-1] for r in found.values())
    return wall, loop, {k: [row[:4] for row in v] for k, v in found.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--before", type=Path, help="another code tree: its defaults, and fused=true"
    )
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--algos", nargs="*", default=["dqn", "dqbs"], help="single runs")
    parser.add_argument("--lanes", type=int, nargs="*", default=[4, 16])
    parser.add_argument("--rotate", type=int, default=0, help="start the contenders' rotation here")
    parser.add_argument(
        "--override", nargs="*", default=[], metavar="KEY=VALUE", help="for every job"
    )
    args = parser.parse_args()
    before = args.before.resolve() if args.before else None
    contenders = (
        [("before", before, []), ("before fused", before, ["fused=true"])] if before else []
    ) + [
        ("public", ROOT, ["fused=false"]),
        ("fused", ROOT, ["fused=true"]),
    ]
    common = ["env=cartpole", f"episodes={args.episodes}", *args.override]
    jobs = [(f"{algo} single run", [*common, f"algo={algo}", "seed=227"]) for algo in args.algos]
    jobs += [
        (f"dqbs lanes x{n}", [*common, "algo=dqbs", "seed=[" + ",".join(map(str, SEEDS[:n])) + "]"])
        for n in args.lanes
    ]
    trees = ", ".join(f"{name}: {tree} @ {commit(tree)}" for name, tree, _ in contenders)
    print(
        f"# whole runs by path ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
        f"python {platform.python_version()} | {trees}"
    )
    print(
        f"CartPole-v0, {args.episodes} episodes, {' '.join(args.override) or 'the defaults'}, "
        f"{args.rounds} interleaved rounds; median seconds (process wall / training loop)\n"
    )
    walls = {(j, c): [] for j, _ in jobs for c, *_ in contenders}
    loops = {(j, c): [] for j, _ in jobs for c, *_ in contenders}
    same = {j: True for j, _ in jobs}
    with tempfile.TemporaryDirectory(prefix="bench_paths-") as tmp:
        for r in range(args.rounds):
            for job, overrides in jobs:
                k = (r + args.rotate) % len(contenders)
                order = contenders[k:] + contenders[:k]
                results = {}
                for name, tree, extra in order:
                    wall, loop, found = run(
                        tree,
                        [*overrides, *extra],
                        Path(tmp) / f"{r}-{job}-{name}".replace(" ", "_"),
                    )
                    walls[job, name].append(wall)
                    loops[job, name].append(loop)
                    results[name] = found
                    print(
                        f"  round {r + 1} {job} {name}: {wall:.1f} s process, {loop:.1f} s loop",
                        flush=True,
                    )
                first = results[contenders[0][0]]
                same[job] &= all(found == first for found in results.values())
    names = [c for c, *_ in contenders]
    print(
        "\n| job | "
        + " | ".join(f"{c}, s" for c in names)
        + " | "
        + ("public vs before | fused vs before fused | " if args.before else "")
        + "fused vs public | eval.csv identical |"
    )
    print("|---|" + "---:|" * (len(names) + 1 + 2 * bool(args.before)) + "---|")
    for job, _ in jobs:
        med = {
            c: (statistics.median(walls[job, c]), statistics.median(loops[job, c])) for c in names
        }
        cells = [f"{w:.1f} / {lp:.1f}" for w, lp in med.values()]
        pairs = [("before", "public"), ("before fused", "fused")] if args.before else []
        ratios = [
            f"{med[a][0] / med[b][0]:.2f}x / {med[a][1] / med[b][1]:.2f}x"
            for a, b in [*pairs, ("public", "fused")]
        ]
        print(
            f"| {job} | "
            + " | ".join(cells)
            + " | "
            + " | ".join(ratios)
            + f" | {'yes' if same[job] else 'NO'} |"
        )
    print("\nratios: time of the first / time of the second (above 1: the second is faster)")


if __name__ == "__main__":
    main()
