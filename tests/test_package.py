"""Packaging contract: light import, the CLI entry points, the public names."""

import subprocess
import sys

import physlit_aug as pa


def test_import_does_not_pull_heavy_or_optional_modules() -> None:
    code = ("import sys, physlit_aug; "
            "bad = [m for m in ('albumentations', 'transformers', 'matplotlib', 'training') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def test_public_names() -> None:
    for name in ("SceneEstimate", "Lighting", "PointLights", "DirectionalLights", "render",
                 "relight", "fit_lighting"):
        assert hasattr(pa, name), name
    assert pa.__version__ == "0.1.0"


def test_python_dash_m_is_the_cli() -> None:
    result = subprocess.run([sys.executable, "-m", "physlit_aug", "--version"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 0 and "physlit-aug 0.1.0" in result.stdout
    result = subprocess.run([sys.executable, "-m", "physlit_aug", "demo", "--rooms", "0"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 2 and "positive integer" in result.stderr
