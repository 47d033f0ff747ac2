"""Smoke test of the built wheel, run by .ci/run from outside the repository in a fresh venv.

It fails when the installed package is not the wheel (an editable install or the checkout on
``sys.path``), when the wheel lacks a module or package data the code reads (the bundled
estimators, the generator, the direction bank), when the console script is missing, or when an
installed dependency is below the floor the wheel declares.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.resources
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import torch
from packaging.requirements import Requirement

import physlit_aug as pa

installed = Path(sysconfig.get_paths()["purelib"]).resolve()
location = Path(pa.__file__).resolve()
assert location.is_relative_to(installed), f"physlit_aug imported from {location}, not the wheel"
assert importlib.metadata.version("physlit-aug") == pa.__version__

for requirement in importlib.metadata.requires("physlit-aug") or []:
    parsed = Requirement(requirement)
    if parsed.marker is not None:  # extras
        continue
    found = importlib.metadata.version(parsed.name)
    assert parsed.specifier.contains(found, prereleases=True), f"{parsed.name} {found}: {parsed}"

assets = importlib.resources.files("physlit_aug") / "assets"
for name in ("bundled_depth.safetensors", "bundled_intrinsics.safetensors",
             "bundled_estimators.json", "generator.safetensors", "directions.safetensors",
             "directions.json"):
    assert (assets / name).is_file(), f"the wheel lacks physlit_aug/assets/{name}"
assert (importlib.resources.files("physlit_aug") / "py.typed").is_file()

torch.manual_seed(0)
image = torch.rand(3, 48, 64)
out = pa.PhysicsRelight(severity=3, seed=0)(image)  # the bundled estimators, from the wheel
assert out.shape == image.shape and bool(torch.isfinite(out).all())

for adapter in ("torchvision", "albumentations"):  # importable from the wheel, with their peer
    module = importlib.import_module(f"physlit_aug.adapters.{adapter}")
    assert isinstance(module.PhysicsRelight, type), adapter

script = Path(sys.executable).parent / "physlit-aug"
version = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=True)
assert pa.__version__ in version.stdout, version.stdout
with tempfile.TemporaryDirectory() as folder:
    subprocess.run([str(script), "demo", "--out", folder, "--rooms", "1", "--lightings", "2",
                    "--size", "48", "--no-estimated"], check=True, capture_output=True)
    assert any(Path(folder).glob("*.png")), "the demo wrote no grid"
print(f"wheel smoke test passed: physlit_aug {pa.__version__} from {location.parent}")
