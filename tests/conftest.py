"""Fixtures the test modules share: composed trainer configs, run-directory readers, a
checkpoint interrupt, synthetic episodes for the samplers and synthetic run directories for the
report. Each returns a plain function (session scope: they hold no state), so a module-scoped
fixture can use them too."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from hypothesis import settings
from omegaconf import OmegaConf
from tensordict import TensorDict

# Tiny networks: one thread per process is faster, and tests may run beside other jobs.
os.environ.setdefault("OMP_NUM_THREADS", "1")

# The property tests draw the same examples on every run and keep no example database, so a
# run's outcome depends on the code alone (and pytest-xdist's workers share no files);
# --hypothesis-profile=explore draws new examples.
settings.register_profile("deterministic", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile("deterministic")

ROOT = Path(__file__).resolve().parents[1]
# a trainer run of a few seconds: 4 episodes, evaluated after episodes 2 and 4
FAST = [
    "episodes=4",
    "eval.interval=2",
    "eval.episodes=2",
    "batch_size=12",
    "progress=false",
]


# --- the trainer --------------------------------------------------------------


@pytest.fixture(scope="session")
def fast_overrides() -> list[str]:
    """The overrides that ``config`` composes first, for a ``train.py`` command line."""
    return list(FAST)


@pytest.fixture(scope="session")
def config():
    """``config(*overrides)``: conf/config.yaml composed with the fast overrides, then these."""

    def compose_config(*overrides):
        with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
            return compose("config", overrides=[*FAST, *overrides])

    return compose_config


@pytest.fixture(scope="session")
def eval_rows():
    """``eval_rows(run_dir)``: a run directory's eval.csv as dicts."""

    def read(run_dir: Path) -> list[dict]:
        with open(run_dir / "eval.csv", newline="") as file:
            return list(csv.DictReader(file))

    return read


@pytest.fixture(scope="session")
def returns(eval_rows):
    """``returns(run_dir)``: eval.csv without its wall-clock column."""

    def read(run_dir: Path) -> list[tuple]:
        return [
            (r["episode"], r["frames"], r["return"], r["return_smoothed"])
            for r in eval_rows(run_dir)
        ]

    return read


@pytest.fixture(scope="session")
def checkpoint_state():
    """``checkpoint_state(run_dir, component="learner")``: a component of the run directory's
    checkpoint, read as resuming reads it: ``learner`` and ``buffer`` with
    ``torch.load(weights_only=True)``, ``run`` as JSON."""

    def read(run_dir: Path, component: str = "learner"):
        (path,) = (run_dir / "checkpoint" / "components").glob(f"*-{component}/*")
        if path.suffix == ".json":
            return json.loads(path.read_text())
        return torch.load(path, weights_only=True)

    return read


@pytest.fixture(scope="session")
def elapsed_steps():
    """``elapsed_steps(env_record)``: the steps a checkpoint's env record replays (its
    episode's steps so far)."""
    return lambda env_record: len(env_record["actions"])


@pytest.fixture
def interrupt_after_checkpoint(monkeypatch):
    """``interrupt_after_checkpoint(module, n)``: ``module.save_checkpoint`` raises
    KeyboardInterrupt once it has written its ``n``-th checkpoint (and is itself again from
    then on); runs checkpoint at every evaluation (not at most every
    ``CHECKPOINT_INTERVAL_S``), so that the ``n``-th falls at the ``n``-th."""

    from torchrl_dqbs.train import loop

    def interrupt(module, n: int) -> None:
        monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 0.0)
        save, saves = module.save_checkpoint, []

        def save_then_interrupt(*args, **kwargs):
            save(*args, **kwargs)
            saves.append(1)
            if len(saves) == n:
                monkeypatch.setattr(module, "save_checkpoint", save)
                raise KeyboardInterrupt

        monkeypatch.setattr(module, "save_checkpoint", save_then_interrupt)

    return interrupt


@pytest.fixture(scope="session")
def checkpoint_files():
    """``checkpoint_files(run_dir)``: the files of the run directory's checkpoint, sorted."""
    return lambda run_dir: sorted(p for p in (run_dir / "checkpoint").rglob("*") if p.is_file())


@pytest.fixture(scope="session")
def reseal(checkpoint_files):
    """``reseal(run_dir)``: rewrites SHA256SUMS over the checkpoint's files as they are now, so
    that a crafted checkpoint's sums match."""

    from torchrl_dqbs.train import rundir

    def rewrite(run_dir: Path) -> None:
        checkpoint = run_dir / "checkpoint"
        lines = [
            f"{rundir._sha256(p)}  {p.relative_to(checkpoint).as_posix()}\n"
            for p in checkpoint_files(run_dir)
            if p.name != rundir.SUMS
        ]
        (checkpoint / rundir.SUMS).write_text("".join(lines))

    return rewrite


@pytest.fixture(scope="session")
def job_dirs():
    """``job_dirs(sweep_dir)``: a Hydra multirun's job directories, sorted."""
    return lambda sweep_dir: sorted(p.parent.parent for p in sweep_dir.glob("*/.hydra/config.yaml"))


# a sweep's job of about a second: 2 episodes, each evaluated
TINY = ["episodes=2", "eval.interval=1", "eval.episodes=1", "batch_size=12"]


@pytest.fixture(scope="session")
def sweep_command():
    """``sweep_command(sweep_dir, *overrides, launcher=("hydra.launcher.n_jobs=2",))``: the
    ``train.py -m`` command line of a tiny comparison sweep with random replay."""

    def command(sweep_dir: Path, *overrides: str, launcher=("hydra.launcher.n_jobs=2",)):
        return [
            sys.executable,
            str(ROOT / "train.py"),
            "-m",
            "+experiment=comparison",
            "buffer=random",
            *launcher,
            f"hydra.sweep.dir={sweep_dir}",
            *TINY,
            *overrides,
        ]

    return command


@pytest.fixture(scope="session")
def sweep(sweep_command):
    """``sweep(sweep_dir, *overrides, launcher=...)``: runs ``sweep_command`` to its end."""

    def run(sweep_dir: Path, *overrides: str, **kwargs) -> subprocess.CompletedProcess:
        command = sweep_command(sweep_dir, *overrides, **kwargs)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        return subprocess.run(command, capture_output=True, text=True, env=env)

    return run


# --- the samplers -------------------------------------------------------------


@pytest.fixture(scope="session")
def episodes():
    """``episodes(lengths, *, ends=("done",))``: transitions of episodes of the given lengths;
    observation = 100 * episode + step, action = step % 2."""

    def make(lengths, *, ends=("done",)):
        obs, nxt, action, end = [], [], [], []
        for e, length in enumerate(lengths):
            for s in range(length):
                obs.append(100 * e + s)
                nxt.append(100 * e + s + 1)
                action.append(s % 2)
                end.append(s == length - 1)
        n = len(obs)
        flag = torch.tensor(end).unsqueeze(-1)
        data = TensorDict(
            {
                "observation": torch.tensor(obs, dtype=torch.float32).unsqueeze(-1),
                "action": torch.tensor(action),
                ("next", "observation"): torch.tensor(nxt, dtype=torch.float32).unsqueeze(-1),
                ("next", "reward"): torch.ones(n, 1),
            },
            batch_size=[n],
        )
        for key in ends:  # e.g. ("terminated", "truncated") for data without "done"
            data["next", key] = flag.clone() if key != "truncated" else torch.zeros_like(flag)
        if "truncated" in ends:  # the last episode ends by truncation, the others terminate
            data["next", "truncated"][-1] = True
            data["next", "terminated"][-1] = False
        return data

    return make


@pytest.fixture(scope="session")
def assert_true_predecessors():
    """``assert_true_predecessors(chain, k)``: in a step-major chain of ``k`` steps over
    ``episodes()``, the row of step j is followed, in its episode, by the row of step j - 1
    (where it is no restart)."""

    def check(chain, k):
        steps = chain.reshape(k, -1)
        for j in range(1, k):
            restart = steps[j]["chain_restart"]
            assert (steps[j]["next", "observation"] == steps[j - 1]["observation"])[~restart].all()
            assert (steps[j]["next", "observation"] - steps[j]["observation"] == 1).all()

    return check


# --- the report ---------------------------------------------------------------


@pytest.fixture(scope="session")
def run_seeds() -> tuple[int, ...]:
    """The seeds of the synthetic runs: four, like a cell of the paper's comparison."""
    return (227, 222, 1003, 1123)


@pytest.fixture(scope="session")
def make_run():
    """``make_run(job, *, env, algo, buffer, seed, episodes, smoothed, ...)``: a run directory
    written the way the trainer's contract says (``.hydra/config.yaml``,
    ``.hydra/overrides.yaml``, ``eval.csv`` with one row per 5 episodes, maybe ``FAILED``);
    ``smoothed`` is the return_smoothed column (one value per 5 episodes)."""

    def make(
        job: Path,
        *,
        env="cartpole",
        algo="dqbs",
        buffer="random",
        seed=227,
        episodes=20,
        smoothed=None,
        backward_steps=3,
        lr=2e-3,
        size=100000,
        eval_csv=True,
        failed=None,
        overrides=(),
    ) -> Path:
        (job / ".hydra").mkdir(parents=True)
        cfg = {  # shaped like conf/config.yaml: episodes interpolated, alpha/beta PER only
            "env": {"name": env, "episodes": episodes},
            "algo": {"name": algo},
            "buffer": {"name": buffer, "size": size},
            "seed": seed,
            "episodes": "${env.episodes}",
            "backward_steps": backward_steps,
            "lr": lr,
            "gamma": 0.99,
        }
        if buffer == "prioritized":
            cfg["buffer"].update(alpha=0.5, beta=0.01)
        OmegaConf.save(OmegaConf.create(cfg), job / ".hydra" / "config.yaml")
        ov = [f"env={env}", f"algo={algo}", f"buffer={buffer}", f"seed={seed}", *overrides]
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(ov))
        if eval_csv:
            lines = ["episode,frames,return,return_smoothed,wall_s"]
            for i, v in enumerate(smoothed or []):
                ep = 5 * (i + 1)
                lines.append(f"{ep},{100 * ep},{v + 1.5},{v},{0.1 * ep:.1f}")
            (job / "eval.csv").write_text("\n".join(lines) + "\n")
        if failed is not None:
            (job / "FAILED").write_text(failed)
        return job

    return make


@pytest.fixture(scope="session")
def curve():
    """``curve(final, n=4)``: ``n`` evaluations (episodes 5, 10, ..., 5 n) rising linearly
    from 0 to ``final``."""
    return lambda final, n=4: [final * i / (n - 1) for i in range(n)]


@pytest.fixture(scope="session")
def ablation_runs(make_run, curve, run_seeds):
    """``ablation_runs(root)``: DQBS at backward_steps 1 and 3, 4 seeds each: finals 10-13 and
    30-33."""

    def make(root: Path) -> None:
        for k in (1, 3):
            for i, seed in enumerate(run_seeds):
                make_run(
                    root / f"k{k}s{i}", backward_steps=k, seed=seed, smoothed=curve(10 * k + i)
                )

    return make


@pytest.fixture(scope="session")
def is_png():
    """``is_png(path)``: the file is a PNG image of more than 1 kB."""
    return lambda path: path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
