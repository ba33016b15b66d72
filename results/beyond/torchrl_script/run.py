"""TorchRL's own DQN CartPole recipe, as shipped and with the two-line DQBS port.

Runs ``sota-implementations/dqn/dqn_cartpole.py`` of a pytorch/rl repository (by default the
local mirror at TorchRL commit ae9719f) for one variant and seed, and writes the run under
``runs/<variant>/seed=<s>/`` next to this file. TorchRL's code is exported to a scratch folder
outside the project and never committed.

    python run.py run --variant stock --seed 0
    python run.py queue --variants stock,port --seeds 0-4          # one run at a time
    python run.py summary                                          # summary.md, summary.csv

Variants:
  stock          the script as shipped;
  port           docs/port.md's port: the sampler and the loss lines (plus their import),
                 ``loss.num_updates=99`` (a multiple of k = 3);
  port_k_chains  the port with ``loss.num_updates=300``: 100 chains (Bellman updates) per
                 1000 frames, as many as DQN's 100 updates.
  stock_updates300  DQN with ``loss.num_updates=300``: as many gradient steps as
                 port_k_chains (an extra, beyond the brief).
  port_k_chains_target51  port_k_chains with ``loss.hard_update_freq=152``: a target copy every 51
                 chains, as DQN copies every 51 updates (an extra, beyond the brief).

The driver changes nothing else in the algorithm. From outside the script it seeds torch, numpy,
``random`` and every env the script builds, and records diagnostics with a global forward hook
on the loss module and a wrapper around ``TensorDictReplayBuffer.extend`` (to know the frames).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported

import argparse
import csv
import datetime
import json
import math
import random
import runpy
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE / "runs"
MIRROR = "/work/.mirror/pytorch+rl/repo"
COMMIT = "ae9719f"
SCRIPT_DIR = "sota-implementations/dqn"
FILES = ("dqn_cartpole.py", "utils_cartpole.py", "config_cartpole.yaml")

# The shipped config_cartpole.yaml, except the frame budget (5x shorter, annealing over the
# first half as shipped), a test every 10k frames for a learning curve, and a CSV logger.
COMMON = [
    "collector.total_frames=100000",
    "collector.annealing_frames=50000",
    "logger.test_interval=10000",
    "logger.backend=csv",
    "checkpoint.path=null",
]
VARIANTS = {
    "stock": {"port": False, "overrides": []},
    "port": {"port": True, "overrides": ["loss.num_updates=99"]},
    "port_k_chains": {"port": True, "overrides": ["loss.num_updates=300"]},
    # Extras, beyond the brief. DQN with as many gradient steps as port_k_chains:
    "stock_updates300": {"port": False, "overrides": ["loss.num_updates=300"]},
    # port_k_chains with DQN's 51 Bellman updates per target copy (port.md: M * k - 1, M = 51):
    "port_k_chains_target51": {
        "port": True,
        "overrides": ["loss.num_updates=300", "loss.hard_update_freq=152"],
    },
}
K = 3
# docs/port.md, "The change": the sampler and the loss (and their import). Each old line must
# occur exactly once in TorchRL's script.
PORT = [
    (
        "from torchrl.objectives import DQNLoss, HardUpdate\n",
        "from torchrl.objectives import DQNLoss, HardUpdate\n"
        "from torchrl_dqbs import BackwardSampler, DQBSLoss\n",
    ),
    (
        "        storage=LazyTensorStorage(max_size=cfg.buffer.buffer_size, device=device),\n",
        "        storage=LazyTensorStorage(max_size=cfg.buffer.buffer_size, device=device),\n"
        f"        sampler=BackwardSampler(backward_steps={K}, stepwise=True),\n",
    ),
    ("    loss_module = DQNLoss(\n", "    loss_module = DQBSLoss(\n"),
]


def export(repo: str, commit: str, dest: Path, port: bool) -> str:
    """Writes TorchRL's script files at ``commit`` to ``dest``, ported if asked; the full hash."""
    full = subprocess.run(
        ["git", "-C", repo, "rev-parse", f"{commit}^{{commit}}"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    dest.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        text = subprocess.run(
            ["git", "-C", repo, "show", f"{full}:{SCRIPT_DIR}/{name}"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        if port and name == "dqn_cartpole.py":
            for old, new in PORT:
                count = text.count(old)
                if count != 1:
                    raise SystemExit(f"port: {old!r} found {count} times in {name}, not once")
                text = text.replace(old, new)
        (dest / name).write_text(text)
    return full


class Diagnostics:
    """Per collected batch: gradient steps, Bellman steps, |TD error|, chain restarts."""

    FIELDS = [
        "frames",
        "grad_steps",
        "bellman_steps",
        "rows",
        "abs_td_sum",
        "bellman_rows",
        "bellman_abs_td_sum",
        "backward_rows",
        "restart_rows",
    ]

    def __init__(self) -> None:
        self.frames = 0
        self.rows: list[dict] = []
        self._reset()

    def _reset(self) -> None:
        self.acc = dict.fromkeys(self.FIELDS[1:], 0.0)

    def flush(self) -> None:
        if self.acc["grad_steps"]:
            self.rows.append({"frames": self.frames, **self.acc})
        self._reset()

    def on_extend(self, n: int) -> None:
        self.flush()  # the updates since the last extend belong to the frames collected so far
        self.frames += n

    def on_loss(self, batch) -> None:
        import torch

        abs_td = batch.get("td_error").detach().reshape(-1).sqrt()  # both write delta^2
        step = batch.get("backward_step", None)
        bellman = (
            torch.ones_like(abs_td, dtype=torch.bool) if step is None else step.reshape(-1) == 0
        )
        a = self.acc
        a["grad_steps"] += 1
        a["bellman_steps"] += int(bool(bellman.all()))
        a["rows"] += abs_td.numel()
        a["abs_td_sum"] += abs_td.sum().item()
        a["bellman_rows"] += int(bellman.sum())
        a["bellman_abs_td_sum"] += abs_td[bellman].sum().item()
        if step is not None:
            restart = batch.get("chain_restart").reshape(-1)
            a["backward_rows"] += int((~bellman).sum())
            a["restart_rows"] += int(restart[~bellman].sum())

    def write(self, path: Path) -> None:
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, self.FIELDS)
            writer.writeheader()
            writer.writerows(self.rows)


def run(variant: str, seed: int, repo: str, commit: str, out=None, extra=()) -> None:
    spec = VARIANTS[variant]
    out = Path(out).resolve() if out else RUNS / variant / f"seed={seed}"
    if (out / "run.json").exists():
        raise SystemExit(f"{out} already has a run.json")
    scratch = Path("/tmp/torchrl_script") / variant
    full = export(repo, commit, scratch, spec["port"])

    import numpy as np
    import torch
    import torchrl
    from torchrl.data import TensorDictReplayBuffer
    from torchrl.objectives import DQNLoss

    torch.set_num_threads(1)
    sys.path.insert(0, str(scratch))
    import utils_cartpole

    # Seeds: the shipped script sets none. Every env built through utils_cartpole.make_env is
    # seeded at creation with seed + 1000 * i, i its build order (0: make_dqn_model's proof
    # env, only read for specs; 1: the test env; 2: the collector's env).
    built = []
    make_env = utils_cartpole.make_env

    def seeded_make_env(*args, **kwargs):
        env = make_env(*args, **kwargs)
        env.set_seed(seed + 1000 * len(built))
        built.append(seed + 1000 * len(built))
        return env

    utils_cartpole.make_env = seeded_make_env  # the script imports it from utils_cartpole

    diag = Diagnostics()
    extend = TensorDictReplayBuffer.extend

    def counting_extend(self, data, *args, **kwargs):
        diag.on_extend(data.numel())
        return extend(self, data, *args, **kwargs)

    TensorDictReplayBuffer.extend = counting_extend

    def hook(module, args, output):
        if isinstance(module, DQNLoss):  # DQBSLoss is a DQNLoss
            diag.on_loss(args[0])

    handle = torch.nn.modules.module.register_module_forward_hook(hook)

    overrides = COMMON + spec["overrides"] + list(extra) + [f"hydra.run.dir='{out}'"]
    sys.argv = [str(scratch / "dqn_cartpole.py"), *overrides]
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    started = time.time()
    runpy.run_path(str(scratch / "dqn_cartpole.py"), run_name="__main__")  # as `python` does
    wall = time.time() - started
    handle.remove()
    diag.flush()
    diag.write(out / "diagnostics.csv")
    info = {
        "variant": variant,
        "seed": seed,
        "torchrl_commit": full,
        "torchrl_version": torchrl.__version__,
        "torch_version": torch.__version__,
        "overrides": overrides[:-1],
        "ported_lines": [new for _, new in PORT] if spec["port"] else [],
        "env_seeds": built,
        "wall_s": round(wall, 1),
        "finished_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
    }
    (out / "run.json").write_text(json.dumps(info, indent=1) + "\n")
    print(f"{variant} seed={seed}: {wall:.0f} s", flush=True)


def seeds_of(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def queue(variants: list[str], seeds: list[int], stop_after: str | None, args) -> None:
    """Runs seed by seed, the variants interleaved, one process at a time; skips done runs."""
    for seed in seeds:
        for variant in variants:
            out = RUNS / variant / f"seed={seed}"
            if (out / "run.json").exists():
                continue
            now = datetime.datetime.now(datetime.timezone.utc).strftime("%H:%M")
            if stop_after and now >= stop_after:
                print(f"{now} UTC: past {stop_after}, not starting {variant} seed={seed}")
                return
            cmd = [
                sys.executable,
                __file__,
                "run",
                "--variant",
                variant,
                "--seed",
                str(seed),
            ]
            cmd += ["--repo", args.repo, "--commit", args.commit]
            subprocess.run(cmd, check=True)


# ---------------------------------------------------------------- summary


def read_scalar(run_dir: Path, name: str) -> dict[int, float]:
    """One scalar of TorchRL's CSV logger: {frames: value}."""
    (path,) = run_dir.glob(f"dqn/*/scalars/{name}.csv")
    values = {}
    with open(path) as f:
        for row in csv.reader(f):
            values[int(float(row[0]))] = float(row[1])
    return values


def ci(values: list[float]) -> tuple[float, float]:
    from scipy.stats import bootstrap

    if len(values) < 2:
        return math.nan, math.nan
    if len(set(values)) == 1:  # every resample has the same mean
        return values[0], values[0]
    res = bootstrap(
        (values,),
        lambda x, axis: x.mean(axis=axis),
        method="percentile",
        random_state=0,
    )
    return res.confidence_interval.low, res.confidence_interval.high


def summary() -> None:
    per_point, per_variant, per_batch = [], [], []
    for variant in VARIANTS:
        runs = sorted(
            (p for p in (RUNS / variant).glob("seed=*") if (p / "run.json").exists()),
            key=lambda p: int(p.name.split("=")[1]),
        )
        if not runs:
            continue
        seeds = [int(p.name.split("=")[1]) for p in runs]
        evals = [read_scalar(p, "eval/reward") for p in runs]
        qs = [read_scalar(p, "train/q_values") for p in runs]
        train_returns = [read_scalar(p, "train/episode_reward") for p in runs]
        diags = []
        for p in runs:
            with open(p / "diagnostics.csv") as f:
                diags.append([{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)])
        points = sorted(set.intersection(*(set(e) for e in evals)))
        for frames in points:
            vals = [e[frames] for e in evals]
            lo, hi = ci(vals)
            per_point.append(
                {
                    "variant": variant,
                    "frames": frames,
                    "n_seeds": len(vals),
                    "eval_mean": sum(vals) / len(vals),
                    "ci_low": lo,
                    "ci_high": hi,
                    "per_seed": " ".join(f"{v:.1f}" for v in vals),
                }
            )
        for frames in sorted(set.intersection(*(set(q) for q in qs))):
            rows = [next(r for r in d if r["frames"] == frames) for d in diags]
            backward = sum(r["backward_rows"] for r in rows)
            returns = [t[frames] for t in train_returns if frames in t]
            per_batch.append(
                {
                    "variant": variant,
                    "frames": frames,
                    "q": sum(q[frames] for q in qs) / len(qs),
                    "train_return": sum(returns) / len(returns) if returns else math.nan,
                    "bellman_abs_td": sum(r["bellman_abs_td_sum"] for r in rows)
                    / sum(r["bellman_rows"] for r in rows),
                    "sarsa_abs_td": sum(r["abs_td_sum"] - r["bellman_abs_td_sum"] for r in rows)
                    / backward
                    if backward
                    else math.nan,
                    "restart_share": sum(r["restart_rows"] for r in rows) / backward
                    if backward
                    else math.nan,
                }
            )
        final = [e[points[-1]] for e in evals]
        lo, hi = ci(final)
        total_frames = [d[-1]["frames"] for d in diags]

        def tot(key, diags=diags):
            return sum(sum(r[key] for r in d) for d in diags)

        def mean_td(lo_f, hi_f, rows="rows", td="abs_td_sum", diags=diags):
            sel = [r for d in diags for r in d if lo_f <= r["frames"] <= hi_f]
            return sum(r[td] for r in sel) / max(sum(r[rows] for r in sel), 1)

        def mean_of(lo_f, hi_f, series):
            sel = [v for q in series for f, v in q.items() if lo_f <= f <= hi_f]
            return sum(sel) / len(sel)

        backward_rows = tot("backward_rows")
        per_variant.append(
            {
                "variant": variant,
                "n_seeds": len(runs),
                "seeds": " ".join(map(str, seeds)),
                "final_frames": points[-1],
                "final_mean": sum(final) / len(final),
                "final_ci_low": lo,
                "final_ci_high": hi,
                "final_per_seed": " ".join(f"{v:.1f}" for v in final),
                "bellman_per_frame": tot("bellman_steps") / sum(total_frames),
                "grad_steps_per_frame": tot("grad_steps") / sum(total_frames),
                "bellman_steps_per_seed": tot("bellman_steps") / len(runs),
                "grad_steps_per_seed": tot("grad_steps") / len(runs),
                "q_early": mean_of(10_000, 30_000, qs),
                "q_late": mean_of(80_000, 100_000, qs),
                "train_return_early": mean_of(10_000, 30_000, train_returns),
                "train_return_late": mean_of(80_000, 100_000, train_returns),
                "abs_td_early": mean_td(10_000, 30_000),
                "abs_td_late": mean_td(80_000, 100_000),
                "bellman_abs_td_early": mean_td(
                    10_000, 30_000, "bellman_rows", "bellman_abs_td_sum"
                ),
                "bellman_abs_td_late": mean_td(
                    80_000, 100_000, "bellman_rows", "bellman_abs_td_sum"
                ),
                "restart_share": tot("restart_rows") / backward_rows if backward_rows else math.nan,
                "wall_s_mean": sum(json.loads((p / "run.json").read_text())["wall_s"] for p in runs)
                / len(runs),
            }
        )
    with open(HERE / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(per_variant[0]))
        writer.writeheader()
        writer.writerows(per_variant)
    with open(HERE / "summary_batches.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(per_batch[0]))
        writer.writeheader()
        writer.writerows(per_batch)
    with open(HERE / "summary_curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(per_point[0]))
        writer.writeheader()
        writer.writerows(per_point)
    lines = [
        "# TorchRL's dqn_cartpole.py: stock against the DQBS port (written by `run.py summary`)",
        "",
        "Eval return: the script's eval/reward, the mean of 5 greedy test episodes. Mean over "
        "seeds with a 95% percentile bootstrap CI (scipy.stats.bootstrap, random_state=0). "
        "Per frame: counts over all frames of all seeds (100,000 a seed). Restart share: the "
        "share of backward-step rows (backward_step > 0) that BackwardSampler flags in "
        "chain_restart.",
        "",
        "| variant | seeds | final eval (at frames) | 95% CI | per seed | Bellman updates "
        "/ frame | gradient steps / frame | restart share |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in per_variant:
        lines.append(
            f"| {v['variant']} | {v['seeds']} | {v['final_mean']:.1f} ({v['final_frames']}) | "
            f"[{v['final_ci_low']:.1f}, {v['final_ci_high']:.1f}] | {v['final_per_seed']} | "
            f"{v['bellman_per_frame']:.4f} | {v['grad_steps_per_frame']:.4f} | "
            f"{v['restart_share']:.4f} |"
        )
    lines += [
        "",
        "Diagnostics, means over seeds and logged batches: early = frames 10k-30k, late = "
        "80k-100k. Q: the script's train/q_values (mean Q of the taken actions of the "
        "collected batch). Train return: the script's train/episode_reward (undiscounted, "
        "exploring policy). |TD|: mean absolute TD error of the update rows, all rows "
        "(Bellman rows only).",
        "",
        "| variant | Q early | Q late | train return early | train return late "
        "| abs TD early | abs TD late |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in per_variant:
        lines.append(
            f"| {v['variant']} | {v['q_early']:.2f} | {v['q_late']:.2f} | "
            f"{v['train_return_early']:.1f} | {v['train_return_late']:.1f} | "
            f"{v['abs_td_early']:.3f} ({v['bellman_abs_td_early']:.3f}) | "
            f"{v['abs_td_late']:.3f} ({v['bellman_abs_td_late']:.3f}) |"
        )
    lines += [
        "",
        "## Learning curve",
        "",
        "| frames | " + " | ".join(v["variant"] for v in per_variant) + " |",
    ]
    lines.append("|---" * (len(per_variant) + 1) + "|")
    for frames in sorted({p["frames"] for p in per_point}):
        cells = []
        for v in per_variant:
            (p,) = [
                p for p in per_point if p["variant"] == v["variant"] and p["frames"] == frames
            ] or [None]
            cells.append(
                "" if p is None else f"{p['eval_mean']:.1f} [{p['ci_low']:.1f}, {p['ci_high']:.1f}]"
            )
        lines.append(f"| {frames} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Along training (means over seeds of the logged batch at these frames; all "
        "batches in summary_batches.csv)",
        "",
        "| variant | frames | Q | train return | abs TD Bellman rows | abs TD SARSA rows |",
        "|---|---|---|---|---|---|",
    ]
    for b in per_batch:
        if b["frames"] in (13_000, 15_000, 17_000, 20_000, 25_000, 30_000, 50_000, 70_000, 90_000):
            lines.append(
                f"| {b['variant']} | {b['frames']} | {b['q']:.1f} | {b['train_return']:.1f} | "
                f"{b['bellman_abs_td']:.2f} | {b['sarsa_abs_td']:.2f} |"
            )
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("command", choices=["run", "queue", "summary"])
    parser.add_argument("--variant", choices=list(VARIANTS))
    parser.add_argument("--variants", default="stock,port")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--seeds", default="0-4")
    parser.add_argument("--stop-after", help="queue: start no run at or after HH:MM UTC")
    parser.add_argument("--repo", default=MIRROR, help="a pytorch/rl git repository")
    parser.add_argument("--commit", default=COMMIT)
    parser.add_argument("--out", help="run: another output folder (for smoke tests)")
    parser.add_argument("--extra", nargs="*", default=[], help="run: more Hydra overrides")
    args = parser.parse_args()
    if args.command == "run":
        run(args.variant, args.seed, args.repo, args.commit, args.out, args.extra)
    elif args.command == "queue":
        queue(args.variants.split(","), seeds_of(args.seeds), args.stop_after, args)
    else:
        summary()


if __name__ == "__main__":
    main()
