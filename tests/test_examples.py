"""The examples run as written: the README's pipeline (it asserts its own chains) and the
TorchRL-style DQBS recipe, examples/dqbs_cartpole.py."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_own_pipeline_example_runs():
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "own_pipeline.py")],
        check=False,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "trained on 3000 transitions" in result.stdout


def test_readme_example_is_the_tested_script():
    readme = (ROOT / "README.md").read_text()
    script = (ROOT / "examples" / "own_pipeline.py").read_text()
    body = script.split('"""', 2)[2].strip()
    assert body in readme


# Runs examples/dqbs_cartpole.py as `python` would, with DQBSLoss.forward recording what
# each update trains on; the record goes to a file of plain tensors.
RECIPE_DRIVER = """
import runpy, sys, torch
from torchrl_dqbs import DQBSLoss

record, forward = [], DQBSLoss.forward

def spy(self, batch):
    out = forward(self, batch)
    params = torch.cat([p.detach().flatten() for p in self.value_network_params.values(True, True)])
    record.append({
        "backward_step": batch["backward_step"].clone(),
        "observation": batch["observation"].clone(),
        "next_observation": batch["next", "observation"].clone(),
        "chain_restart": batch["chain_restart"].clone(),
        "loss": out["loss"].detach().clone(),
        "params": params.clone(),
    })
    return out

DQBSLoss.forward = spy
recipe, out, *overrides = sys.argv[1:]
sys.argv = [recipe, *overrides]
try:
    runpy.run_path(recipe, run_name="__main__")
finally:
    torch.save(record, out)
"""


@pytest.mark.slow
def test_dqbs_cartpole_recipe_trains_on_chains(tmp_path):
    k, rows, updates = 3, 16, 6  # 6 updates a batch: 2 DQBS iterations of 3 steps
    overrides = [
        "collector.total_frames=400",
        "collector.frames_per_batch=100",
        "collector.init_random_frames=200",  # the first batch only fills the buffer
        f"buffer.batch_size={rows}",
        f"buffer.backward_steps={k}",
        f"loss.num_updates={updates}",
        "logger.test_interval=200",
        "logger.num_test_episodes=1",
        "device=cpu",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]
    record = tmp_path / "record.pt"
    recipe = ROOT / "examples" / "dqbs_cartpole.py"
    result = subprocess.run(
        [sys.executable, "-c", RECIPE_DRIVER, str(recipe), str(record), *overrides],
        check=False,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    calls = torch.load(record, weights_only=True)
    assert len(calls) == 3 * updates  # batches 2-4 of 100 frames train, 6 updates each
    for i, call in enumerate(calls):
        assert call["observation"].shape[0] == rows
        assert (call["backward_step"] == i % k).all()  # Bellman, SARSA, SARSA, Bellman, ...
        assert torch.isfinite(call["loss"])
        if i % k:  # a backward step: each row precedes the previous update's row
            moved = ~call["chain_restart"].reshape(-1)
            assert moved.any()
            before = calls[i - 1]["observation"]
            assert torch.equal(call["next_observation"][moved], before[moved])
    assert not torch.equal(calls[0]["params"], calls[-1]["params"])  # the updates trained

    (q_loss,) = (tmp_path / "run").glob("dqbs/*/scalars/train/q_loss.csv")
    logged = [float(line.split(",")[1]) for line in q_loss.read_text().splitlines()]
    assert len(logged) == 3 and all(math.isfinite(v) for v in logged)
    assert list((tmp_path / "run").glob("dqbs/*/scalars/eval/reward.csv"))
