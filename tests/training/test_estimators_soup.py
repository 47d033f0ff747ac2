"""training.estimators_soup: weight-space interpolation of two estimator weight sets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug.estimators.bundled import (
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
    BundledDepth,
    load_net,
)
from physlit_aug.estimators.nets import UNet, depth_net_config, intrinsic_net_config
from training import estimators_soup as soup
from training.estimators_losses import Nets
from training.train_estimators import write_assets

DEPTH = [4, 8, 8, 8, 8]
INTRINSICS = [4, 8, 8]


def _nets(seed: int) -> Nets:
    torch.manual_seed(seed)
    nets = Nets(UNet(depth_net_config(DEPTH)), UNet(intrinsic_net_config(INTRINSICS)))
    for net in (nets.depth, nets.intrinsics):  # BatchNorm statistics that differ by seed
        for name, buffer in net.named_buffers():
            if name.endswith("running_mean"):
                buffer.normal_()
    return nets


def test_interpolation_is_exact_at_the_ends_and_linear_between() -> None:
    base, tuned = _nets(0).depth, _nets(1).depth
    for alpha, expected in ((0.0, base), (1.0, tuned)):
        mixed = soup.interpolate(base, tuned, alpha).state_dict()
        for key, value in expected.state_dict().items():
            assert torch.allclose(mixed[key].float(), value.float(), atol=1e-6), key
    half = soup.interpolate(base, tuned, 0.5).state_dict()
    key = next(k for k in half if k.endswith("running_mean"))
    assert torch.allclose(half[key], 0.5 * (base.state_dict()[key] + tuned.state_dict()[key]))
    with pytest.raises(ValueError, match="alpha"):
        soup.interpolate(base, tuned, 1.5)
    with pytest.raises(ValueError, match="architecture"):
        soup.interpolate(base, UNet(depth_net_config([4, 8, 8, 8, 16])), 0.5)
    assert soup.choose_alpha({0.0: {"normals_median_deg": 5.0},
                              1.0: {"normals_median_deg": 9.0}}, 1.0) == 0.0


def test_main_picks_alpha_on_validation_rooms_and_writes_loadable_assets(tmp_path: Path) -> None:
    for name, seed in (("base", 0), ("tuned", 1)):
        write_assets(_nets(seed), tmp_path / name, {"steps": seed + 1, "metrics": {}})
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump({
        "data": {"train_seeds": [0, 2], "render_size": [32, 48], "render_batch": 2,
                 "val_seeds": [500000, 500002], "shapes_pool": 4},
        "model": {"depth_channels": DEPTH, "intrinsic_channels": INTRINSICS}}))
    common = ["--base", str(tmp_path / "base"), "--tuned", str(tmp_path / "tuned"),
              "--config", str(config), "--pool-dir", str(tmp_path / "pool"),
              "--alphas", "0.5", "1.0"]
    manifest = soup.main([*common, "--max-normals-increase-deg", "1000",
                          "--out", str(tmp_path / "any")])
    assert manifest["soup"]["alpha"] == 1.0 and manifest["steps"] == 2
    assert set(manifest["soup"]["validation"]) == {"0.00", "0.50", "1.00"}
    tuned = load_net(tmp_path / "tuned" / DEPTH_WEIGHTS_FILE).state_dict()
    written = load_net(tmp_path / "any" / DEPTH_WEIGHTS_FILE).state_dict()
    assert all(torch.allclose(written[k].float(), v.float(), atol=1e-3) for k, v in tuned.items())
    # No alpha within a negative allowance: the base comes back.
    manifest = soup.main([*common, "--max-normals-increase-deg", "-1000",
                          "--out", str(tmp_path / "none")])
    assert manifest["soup"]["alpha"] == 0.0
    saved = json.loads((tmp_path / "none" / MANIFEST_FILE).read_text())
    assert saved["metrics"]["validation_rooms"] == manifest["soup"]["validation"]["0.00"]
    assert (tmp_path / "none" / INTRINSICS_WEIGHTS_FILE).is_file()
    assert BundledDepth(tmp_path / "none")(torch.rand(1, 3, 16, 24)).normals is not None


def test_a_head_only_the_tuned_net_has_comes_from_it() -> None:
    torch.manual_seed(0)
    base = UNet(depth_net_config(DEPTH))
    tuned = UNet(depth_net_config(DEPTH, sky=True))
    mixed = soup.interpolate(base, tuned, 0.5).state_dict()
    for key, value in tuned.state_dict().items():
        if ".sky." in f".{key}":
            assert torch.equal(mixed[key], value), key
        elif value.is_floating_point():
            assert torch.allclose(mixed[key], torch.lerp(base.state_dict()[key], value, 0.5)), key
    with pytest.raises(ValueError, match="architecture"):
        soup.interpolate(tuned, base, 0.5)  # the base may not have a head the tuned one lacks
