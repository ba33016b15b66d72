"""The wheel works without the checkout: built, installed non-editable into a fresh venv, it
trains (``dqbs-train``, a Hydra multirun) and reports (``dqbs-report``) from a directory
outside the checkout, its config read from the shipped ``torchrl_dqbs.conf``.

Nothing is downloaded: the build runs without isolation on the installed setuptools, and the
fresh venv sees this environment's packages (torch, hydra, ...) through a ``.pth`` file that
names their directory, whose own ``.pth`` files (this checkout's editable install among them)
Python does not read from there.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(command, **kwargs):
    result = subprocess.run(command, capture_output=True, text=True, check=False, **kwargs)
    assert result.returncode == 0, f"{command}:\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    return result


def test_wheel_trains_and_reports_outside_the_checkout(tmp_path):
    # What the build reads, copied: setuptools writes build/ and *.egg-info beside its sources.
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "conf", src / "conf", ignore=skip)
    shutil.copytree(ROOT / "torchrl_dqbs", src / "torchrl_dqbs", symlinks=True, ignore=skip)
    dist = tmp_path / "dist"
    _run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation"]
        + ["--no-index", "-w", str(dist), "-q"]
    )
    (wheel,) = dist.glob("torchrl_dqbs-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        entry_points = next(archive.read(n) for n in names if n.endswith("entry_points.txt"))
    for shipped in ("conf/config.yaml", "conf/algo/dqbs.yaml", "conf/env/cartpole.yaml"):
        assert f"torchrl_dqbs/{shipped}" in names
    assert "torchrl_dqbs/py.typed" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert b"dqbs-train = torchrl_dqbs.train.cli:cli" in entry_points
    assert b"dqbs-report = torchrl_dqbs.train.report.cli:main" in entry_points

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    site = Path(
        _run(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]
        ).stdout.strip()
    )
    ours = dict.fromkeys(sysconfig.get_path(key) for key in ("purelib", "platlib"))
    (site / "dependencies.pth").write_text("".join(f"{path}\n" for path in ours))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    _run([python, "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], env=env)

    work = tmp_path / "work"  # outside the checkout, as a user's directory
    work.mkdir()
    where = _run(
        [
            python,
            "-c",
            "import torchrl_dqbs.train.report.catalog as c; print(c.__file__, c.CONF_DIR)",
        ],
        cwd=work,
        env=env,
    ).stdout.split()
    assert all(Path(p).is_relative_to(site / "torchrl_dqbs") for p in where), where

    bin_ = venv / "bin"
    _run(
        [bin_ / "dqbs-train", "-m", "episodes=2", "seed=227,222", "progress=false"]
        + ["hydra.sweep.dir=sweep"],
        cwd=work,
        env=env,
    )
    for job in ("episodes=2,seed=227", "episodes=2,seed=222"):
        with open(work / "sweep" / job / "eval.csv", newline="") as file:
            (row,) = csv.DictReader(file)  # one evaluation: the run's last, at episode 2
        assert row["episode"] == "2"
        assert (work / "sweep" / job / "train.log").exists()

    _run([bin_ / "dqbs-report", "sweep", "--reps", "50"], cwd=work, env=env)
    summary = (work / "sweep" / "report" / "summary.md").read_text()
    # the env's label and the algorithm's come from the shipped conf/env and conf/algo files
    assert "| CartPole-v0 | random | DQBS | 2 |" in summary

    # a user's mistake: one line and exit code 2, as from python train.py
    bad = subprocess.run(
        [bin_ / "dqbs-train", "algo=nope"], cwd=work, env=env, capture_output=True, text=True
    )
    assert bad.returncode == 2, bad.stderr
    assert bad.stderr.startswith("error: ") and bad.stderr.count("\n") == 1, bad.stderr
    assert "nope" in bad.stderr
