"""Fixtures shared across test folders."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

# Test modules import albumentations before physlit_aug sometimes; no test may reach the network.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")


@pytest.fixture(scope="session")
def vgg16_features(tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[tuple[Path, torch.nn.Sequential]]:
    """torchvision's own VGG16 feature stack (configuration D), randomly initialised as
    torchvision initialises it, and its state dict saved in torchvision's layout (the file a
    user passes as local VGG16 weights; nothing is downloaded). The 59 MB file is removed when
    the session ends (pytest keeps its last temporary folders)."""
    from torchvision.models import vgg

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(11)
        features = vgg.make_layers(vgg.cfgs["D"]).eval()
    path = tmp_path_factory.mktemp("vgg16") / "vgg16.pth"
    torch.save({f"features.{k}": v for k, v in features.state_dict().items()}, path)
    yield path, features
    path.unlink(missing_ok=True)
