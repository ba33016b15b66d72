"""Whole runs of two code trees, interleaved: this tree (eager and compiled) against another.

Contenders (``--contenders``), each a ``python train.py`` process (so two code trees can be
compared: the package is imported from ``PYTHONPATH=<tree>``):

- ``before``: ``--before TREE`` (e.g. a worktree of an earlier commit) with its defaults;
- ``default``: this tree with its defaults;
- ``eager``: this tree, ``compile=false``;
- ``compiled``: this tree, ``compile=true`` (inductor's cache is warm after the first round:
  the first round's times include the cold compile).

Jobs: single runs (seed 227) of every ``--envs`` x ``--buffers`` x ``--algos`` cell, and
``algo=dqbs`` lanes jobs of the first n seeds for each ``--lanes`` n in every env x buffer
cell, the paper's protocol (evaluation every 5 episodes) for ``--episodes`` episodes
(``ENV=N`` per env; a bare N for every env), ``progress=false``, with every ``--override``
(last: it wins over a cell's own ``env``/``buffer``).
Rounds interleave the contenders job by job (the order rotates per round) so that the host's
drift hits all of them alike. Reported per job and contender: the median over rounds of the
process's wall time (imports and setup included) and of the training loop's time (the largest
``wall_s`` of its ``eval.csv`` files); each contender's frames/s against the first
contender's (the first's loop time over its own: the runs have the same frames where their
``eval.csv`` agree); and whether every ``eval.csv`` equals the first contender's in every
column but ``wall_s``.

    OMP_NUM_THREADS=1 python benchmarks/bench_paths.py [--before /path/to/tree]
        [--contenders before default eager compiled] [--envs cartpole acrobot]
        [--buffers random prioritized] [--algos dqn dqbs] [--episodes cartpole=60 acrobot=10]
        [--rounds 2] [--lanes 4 16] [--rotate 0] [--override KEY=VALUE ...]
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


CONTENDERS = {  # name: (tree, overrides); "before": the --before tree
    "before": ("before", []),
    "default": ("this", []),
    "eager": ("this", ["compile=false"]),
    "compiled": ("this", ["compile=true"]),
}


def episodes_per_env(values: list[str], envs: list[str]) -> dict[str, int]:
    """``["60"]`` or ``["cartpole=60", "acrobot=10"]`` -> episodes per env of ``envs``."""
    given = dict(v.split("=", 1) if "=" in v else ("*", v) for v in values)
    missing = [e for e in envs if e not in given and "*" not in given]
    if missing:
        raise SystemExit(f"--episodes names no count for {', '.join(missing)}")
    return {e: int(given.get(e, given.get("*"))) for e in envs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", type=Path, help="another code tree, run with its defaults")
    parser.add_argument(
        "--contenders",
        nargs="*",
        choices=list(CONTENDERS),
        help="in this order; the first is the reference (default: before, eager, compiled with "
        "--before; else eager, compiled)",
    )
    parser.add_argument("--envs", nargs="*", default=["cartpole"], help="conf/env options")
    parser.add_argument("--buffers", nargs="*", default=["random"], help="conf/buffer options")
    parser.add_argument("--algos", nargs="*", default=["dqn", "dqbs"], help="single runs")
    parser.add_argument("--episodes", nargs="*", default=["50"], metavar="[ENV=]N")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--lanes", type=int, nargs="*", default=[4, 16])
    parser.add_argument("--rotate", type=int, default=0, help="start the contenders' rotation here")
    parser.add_argument(
        "--override", nargs="*", default=[], metavar="KEY=VALUE", help="for every job"
    )
    args = parser.parse_args()
    before = args.before.resolve() if args.before else None
    names = args.contenders or (
        ["before", "eager", "compiled"] if before else ["eager", "compiled"]
    )
    if any(CONTENDERS[n][0] == "before" for n in names) and before is None:
        raise SystemExit("the before contenders need --before TREE")
    contenders = [
        (n, before if CONTENDERS[n][0] == "before" else ROOT, CONTENDERS[n][1]) for n in names
    ]
    episodes = episodes_per_env(args.episodes, args.envs)
    jobs = []
    for env in args.envs:
        for buffer in args.buffers:
            common = [f"env={env}", f"buffer={buffer}", f"episodes={episodes[env]}", *args.override]
            cell = f"{env} {buffer}"
            jobs += [
                (f"{cell} {algo}", [*common, f"algo={algo}", "seed=227"]) for algo in args.algos
            ]
            jobs += [
                (
                    f"{cell} dqbs lanes x{n}",
                    [*common, "algo=dqbs", "seed=[" + ",".join(map(str, SEEDS[:n])) + "]"],
                )
                for n in args.lanes
            ]
    trees = ", ".join(f"{name}: {tree} @ {commit(tree)}" for name, tree, _ in contenders)
    print(
        f"# whole runs ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
        f"python {platform.python_version()} | {trees}"
    )
    print(
        f"episodes {', '.join(f'{e}={n}' for e, n in episodes.items())}, "
        f"{' '.join(args.override) or 'no overrides'}, {args.rounds} interleaved rounds; "
        "median seconds (process wall / training loop)\n"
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
    reference, others = names[0], names[1:]
    print(
        "\n| job | "
        + " | ".join(f"{c}, s" for c in names)
        + " | "
        + " | ".join(f"{c} vs {reference}, frames/s (process)" for c in others)
        + " | eval.csv identical |"
    )
    print("|---|" + "---:|" * (len(names) + len(others)) + "---|")
    for job, _ in jobs:
        med = {
            c: (statistics.median(walls[job, c]), statistics.median(loops[job, c])) for c in names
        }
        cells = [f"{w:.1f} / {lp:.1f}" for w, lp in med.values()]
        ratios = [
            f"{med[reference][1] / med[c][1]:.2f}x ({med[reference][0] / med[c][0]:.2f}x)"
            for c in others
        ]
        print(
            f"| {job} | "
            + " | ".join(cells)
            + " | "
            + " | ".join(ratios)
            + f" | {'yes' if same[job] else 'NO'} |"
        )
    print(
        f"\nratios: the time of {reference} / the contender's (above 1: the contender is faster); "
        "the training loop's (frames/s), in brackets the process's"
    )


if __name__ == "__main__":
    main()
