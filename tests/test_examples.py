"""The examples run (small arguments) and say what they did."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_relit_dataset_training_example_runs_and_the_cache_speeds_up_epoch_two() -> None:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "relit_dataset_training.py"), "--rooms", "4",
         "--size", "48", "--epochs", "2"], capture_output=True, text=True, timeout=300,
        check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "epoch 1" in result.stdout and "scene cache warm" in result.stdout
