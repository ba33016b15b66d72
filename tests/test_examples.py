"""The README's pipeline example runs as written (it asserts its own chains)."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_own_pipeline_example_runs():
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "own_pipeline.py")],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "trained on 3000 transitions" in result.stdout


def test_readme_example_is_the_tested_script():
    readme = (ROOT / "README.md").read_text()
    script = (ROOT / "examples" / "own_pipeline.py").read_text()
    body = script.split('"""', 2)[2].strip()
    assert body in readme
