"""Packaging contract: light import, the CLI entry points, the public names, one version, a
license the metadata names."""

import importlib.metadata
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import physlit_aug as pa

ROOT = Path(__file__).resolve().parents[1]


def test_import_does_not_pull_heavy_or_optional_modules() -> None:
    code = ("import sys, physlit_aug; "
            "bad = [m for m in ('albumentations', 'transformers', 'matplotlib', 'training') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def test_albumentations_update_check_is_off_unless_the_user_chose() -> None:
    code = ("import os, physlit_aug.adapters.albumentations; "
            "print(os.environ.get('NO_ALBUMENTATIONS_UPDATE'))")
    env = {k: v for k, v in os.environ.items() if k != "NO_ALBUMENTATIONS_UPDATE"}
    for preset, expected in ((None, "1"), ("0", "0")):
        if preset is not None:
            env["NO_ALBUMENTATIONS_UPDATE"] = preset
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                check=False, env=env)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == expected


def test_public_names() -> None:
    for name in ("SceneEstimate", "Lighting", "PointLights", "DirectionalLights", "render",
                 "relight", "fit_lighting"):
        assert hasattr(pa, name), name


def test_the_version_has_one_source() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert importlib.metadata.version("physlit-aug") == pa.__version__
    parts = pa.__version__.split(".")
    assert len(parts) == 3 and all(part.isdigit() for part in parts), pa.__version__


def test_the_license_is_an_spdx_expression_with_its_file() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "Apache-2.0"
    assert project["license-files"] == ["LICENSE"]
    assert "Apache License" in (ROOT / "LICENSE").read_text().splitlines()[0]


def test_python_dash_m_is_the_cli() -> None:
    result = subprocess.run([sys.executable, "-m", "physlit_aug", "--version"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 0 and f"physlit-aug {pa.__version__}" in result.stdout
    result = subprocess.run([sys.executable, "-m", "physlit_aug", "demo", "--rooms", "0"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 2 and "positive integer" in result.stderr
