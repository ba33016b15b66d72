"""Seed-runs per hour of a finished sweep, from its own files.

Complete jobs only. A job starts when Hydra writes its ``.hydra/config.yaml`` and ends with the last write of its
runs' ``eval.csv`` (a lanes job's runs are its ``seed=<s>/`` directories). Prints each job and
the sweep's seed-runs per hour over its jobs' summed wall time and over its whole span:

    python scripts/sweep_throughput.py /root/dqbs-sweeps/comparison_16_seeds/cartpole
"""

import sys
from pathlib import Path

from omegaconf import OmegaConf

from torchrl_dqbs.train.loop import finished


def complete(eval_csv: Path) -> bool:
    """Whether the run is done, by the trainer's own rule, at its last eval row."""
    config = OmegaConf.load(eval_csv.parent / ".hydra" / "config.yaml")
    config.setdefault("frames", None)  # runs made before the frame budget existed
    episode, frames = eval_csv.read_text().strip().splitlines()[-1].split(",")[:2]
    return episode.isdigit() and frames.isdigit() and finished(config, int(episode), int(frames))


def main(sweep: Path) -> None:
    total_runs, total_wall, starts, ends = 0, 0.0, [], []
    for job in sorted(p.parent.parent for p in sweep.glob("*/.hydra/config.yaml")):
        lanes = sorted(job.glob("seed=*/eval.csv"))
        runs = lanes or [job / "eval.csv"]
        if not all(r.exists() and complete(r) for r in runs):
            print(f"{'':8}    not complete   {job.name[:90]}")
            continue
        start = (job / ".hydra" / "config.yaml").stat().st_mtime
        end = max(r.stat().st_mtime for r in runs)
        print(f"{end - start:8.0f} s  {len(runs):3d} seed-runs  {job.name[:90]}")
        total_runs += len(runs)
        total_wall += end - start
        starts.append(start)
        ends.append(end)
    if not total_runs:
        print("no complete job yet")
        return
    span = max(ends) - min(starts)
    print(
        f"{total_runs} seed-runs: {3600 * total_runs / total_wall:.0f} per hour of job time "
        f"({total_wall / 60:.0f} min), {3600 * total_runs / span:.0f} per hour over the sweep's "
        f"span ({span / 60:.0f} min)"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
