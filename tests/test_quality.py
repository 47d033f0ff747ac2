"""The tree is ruff-clean and the physics core passes mypy (STYLE.md: type hints everywhere)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, check=False)


def test_ruff_clean() -> None:
    result = _run("ruff", "check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_physics_passes_mypy() -> None:
    result = _run("mypy", "physlit_aug/physics", "physlit_aug/checks.py")
    assert result.returncode == 0, result.stdout + result.stderr
