"""Hydra multirun sweeps through the joblib and submitit launchers, resumed and reported."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from torchrl_dqbs.train import report

pytestmark = pytest.mark.slow  # each test runs a sweep of train.py subprocesses

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def test_joblib_sweep_then_report(tmp_path, job_dirs, sweep):
    result = sweep(tmp_path / "s", "algo=dqn,dqbs", "seed=1,2")
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = job_dirs(tmp_path / "s")
    assert len(jobs) == 4
    assert all((job / "eval.csv").exists() for job in jobs)
    before = {job: (job / "eval.csv").read_text() for job in jobs}

    # rerunning the same sweep skips the finished jobs (resume=auto): nothing is rewritten
    again = sweep(tmp_path / "s", "algo=dqn,dqbs", "seed=1,2")
    assert again.returncode == 0, again.stderr[-3000:]
    assert {job: (job / "eval.csv").read_text() for job in jobs} == before

    assert report.main([str(tmp_path / "s"), "--out", str(tmp_path / "report")]) == 0
    summary = (tmp_path / "report" / "summary.csv").read_text()
    assert "dqn" in summary and "dqbs" in summary
    assert (tmp_path / "report" / "comparison.png").stat().st_size > 0


def test_crashed_job_does_not_stop_the_others(tmp_path, job_dirs, sweep):
    result = sweep(tmp_path / "s", "algo=dqn", "seed=1", "lr=-1,1e-3")
    assert result.returncode != 0  # Hydra reports the failed job at the end
    jobs = {job.name: job for job in job_dirs(tmp_path / "s")}
    bad = next(job for name, job in jobs.items() if "lr=-1" in name)
    good = next(job for name, job in jobs.items() if "lr=0.001" in name)
    assert "lr=-1 is invalid" in (bad / "FAILED").read_text()
    assert (good / "eval.csv").exists() and not (good / "FAILED").exists()
    assert report.main([str(tmp_path / "s"), "--out", str(tmp_path / "report")]) == 0
    assert "lr=-1 is invalid" in (tmp_path / "report" / "summary.md").read_text()


def test_interrupted_sweep_continues_from_checkpoints(tmp_path, job_dirs, sweep, sweep_command):
    longer = ["algo=dqbs", "seed=1,2", "episodes=9", "eval.interval=3"]
    whole = sweep(tmp_path / "whole", *longer)
    assert whole.returncode == 0, whole.stderr[-3000:]

    process = subprocess.Popen(
        sweep_command(tmp_path / "cut", *longer),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        rows = [
            len((job / "eval.csv").read_text().splitlines())
            for job in job_dirs(tmp_path / "cut")
            if (job / "eval.csv").exists()
        ]
        if rows and max(rows) >= 2:  # a header and one row: mid-run
            break
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)  # the launcher and its workers
    process.wait()

    resumed = sweep(tmp_path / "cut", *longer)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for job in job_dirs(tmp_path / "whole"):
        expected = [line.rsplit(",", 1)[0] for line in (job / "eval.csv").read_text().splitlines()]
        got = tmp_path / "cut" / job.name / "eval.csv"
        assert [line.rsplit(",", 1)[0] for line in got.read_text().splitlines()] == expected


def test_submitit_local_launcher_runs_the_same_sweep(tmp_path, job_dirs, sweep):
    result = sweep(
        tmp_path / "s",
        "algo=dqn,dqbs",
        "seed=1",
        launcher=("hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = job_dirs(tmp_path / "s")
    assert len(jobs) == 2 and all((job / "eval.csv").exists() for job in jobs)
