"""Divergence (lr=1e20: with Adam, lr=1e3 stays finite, its steps are bounded by lr), corrupt or foreign checkpoints, unwritable directories: one clear line each."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_dqbs.train.loop import Diverged, train
from torchrl_dqbs.train.schema import ConfigError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_divergence_stops_with_a_clear_error_and_no_nan_row(buffer, tmp_path, config):
    with pytest.raises(
        Diverged, match=r"training diverged at iteration \d+ \(episode \d+, frame \d+\)"
    ):
        train(config("lr=1e20", "episodes=30", f"buffer={buffer}"), tmp_path)
    if (tmp_path / "eval.csv").exists():
        with open(tmp_path / "eval.csv", newline="") as file:
            for row in csv.DictReader(file):
                assert all(math.isfinite(float(row[k])) for k in ("return", "return_smoothed"))


@pytest.mark.slow
def test_divergence_cli_exit_code_and_one_line(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "lr=1e20",
            "episodes=30",
            "progress=false",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 3
    assert "error: training diverged" in result.stderr and "Traceback" not in result.stderr
    assert (tmp_path / "FAILED").read_text().startswith("Diverged: training diverged")


def test_corrupt_checkpoint(tmp_path, config):
    train(config("episodes=2"), tmp_path)
    (learner,) = (tmp_path / "checkpoint" / "components").glob("*-learner/state.pt")
    learner.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="is damaged or not this trainer's .*checksum"):
        train(config("episodes=2", "resume=true"), tmp_path)


def test_checkpoint_from_another_config(tmp_path, config):
    train(config("episodes=2"), tmp_path)
    with pytest.raises(ConfigError, match=r"different config \(lr differ\)"):
        train(config("episodes=2", "resume=true", "lr=1e-4"), tmp_path)
    # settings that do not change the computation may differ
    train(config("episodes=2", "resume=true", "progress=true", "logger=tensorboard"), tmp_path)


def test_a_checkpoint_of_an_earlier_trainer_resumes_where_it_lacks_only_null_keys(
    tmp_path, config, reseal
):
    """A key a later trainer adds (null: the earlier behaviour) is null in an earlier checkpoint's
    config; a key that the earlier one set otherwise is still a different config."""
    train(config("episodes=2"), tmp_path)
    manifest = tmp_path / "checkpoint" / "manifest.json"
    saved = json.loads(manifest.read_text())
    assert saved["metadata"]["config"]["algo"].pop("transform") is None  # as before the key
    manifest.write_text(json.dumps(saved))
    reseal(tmp_path)
    assert train(config("episodes=2", "resume=true"), tmp_path).episode == 2  # resumed: complete
    saved["metadata"]["config"]["algo"]["transform"] = {"_target_": "x.Y"}
    manifest.write_text(json.dumps(saved))
    reseal(tmp_path)
    with pytest.raises(ConfigError, match=r"different config \(algo.transform._target_ differ\)"):
        train(config("episodes=2", "resume=true"), tmp_path)


@pytest.mark.slow
def test_unwritable_run_directory(tmp_path, config):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="cannot write to the run directory"):
        train(config("episodes=2"), blocker / "run")
    # through train.py: Hydra writes there before the trainer's own check can run
    command = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={blocker / 'run'}"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 4 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        f"error: could not write {blocker / 'run'}: Not a directory."
    ]


@pytest.mark.slow
def test_an_existing_run_directory_hydra_cannot_log_in_is_one_line(tmp_path):
    """Hydra opens its log file before the trainer runs: a file it cannot open there (as in a
    read-only run directory; here a directory in its place, which root cannot write either)
    is one line and exit code 4, not logging's traceback."""
    (tmp_path / "train.log").mkdir()
    command = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 4 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stderr.strip().splitlines() == [
        f"error: could not write {tmp_path / 'train.log'}: Is a directory."
    ]
