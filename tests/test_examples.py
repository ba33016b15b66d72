"""The examples run as written: the README's pipeline (it asserts its own chains) and the DQN recipe port."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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


def test_dqn_recipe_port_runs():
    # 10 collected batches of 100 frames, 12 updates (4 DQBS iterations of 3 steps) each
    args = [
        "--frames",
        "1000",
        "--frames-per-batch",
        "100",
        "--num-updates",
        "12",
        "--backward-steps",
        "3",
    ]
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "dqn_recipe_dqbs.py"), *args],
        check=False,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "1000 frames, 120 updates" in result.stdout
