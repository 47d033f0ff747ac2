"""Bundled estimators: nets, post-processing, weights on disk, the shipped weights' quality."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from physlit_aug.estimators import base as estimator_base
from physlit_aug.estimators.bundled import (
    ASSETS_DIR,
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
    MIN_INPUT_SIZE,
    BundledDepth,
    BundledIntrinsics,
    BundledWeightsError,
    UNet,
    UNetConfig,
    bundled_manifest,
    camera_rays,
    decode_geometry,
    decode_intrinsics,
    depth_net_config,
    face_camera,
    intrinsic_net_config,
    load_net,
    refine_shading,
    save_net,
    working_size,
)
from physlit_aug.physics.color import luminance
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _image(batch: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    """A smooth random sRGB image (low-frequency noise upsampled)."""
    coarse = torch.rand(batch, 3, 5, 7, generator=_gen(seed))
    return torch.nn.functional.interpolate(coarse, size=(height, width), mode="bicubic",
                                           align_corners=False).clamp(0.0, 1.0)


def _rays(batch: int, height: int, width: int) -> torch.Tensor:
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, height, width, batch_size=batch)
    return camera_rays(K, height, width)


# --- nets and post-processing -------------------------------------------------------------------


def test_unet_output_sizes_and_head_strides() -> None:
    net = UNet(intrinsic_net_config((4, 8, 8, 8))).eval()
    out = net(torch.rand(2, 6, 32, 48, generator=_gen()))
    assert out["albedo"].shape == (2, 3, 16, 24)  # half resolution
    assert out["shading"].shape == (2, 4, 8, 12)  # quarter resolution
    geometry = UNet(depth_net_config((4, 8, 8, 8, 8))).eval()(torch.rand(1, 5, 32, 32))
    assert geometry["geometry"].shape == (1, 4, 16, 16)


def test_decoders_give_valid_ranges() -> None:
    raw = 10.0 * torch.randn(3, 4, 6, 6, generator=_gen(1))
    log_depth, normals = decode_geometry(raw)
    assert torch.isfinite(log_depth).all() and torch.isfinite(log_depth.exp()).all()
    assert torch.allclose(normals.norm(dim=1), torch.ones(3, 6, 6), atol=1e-5)
    albedo, log_shading, tint = decode_intrinsics(10.0 * torch.randn(3, 3, 6, 6, generator=_gen(2)),
                                                  raw)
    assert bool(((albedo >= 0) & (albedo <= 1)).all())
    assert torch.allclose(luminance(tint), torch.ones(3, 1, 6, 6), atol=1e-5)
    assert bool((tint > 0).all()) and torch.isfinite(log_shading).all()


def test_face_camera_fixes_only_back_facing_normals() -> None:
    rays = _rays(2, 8, 10)
    normals = torch.randn(2, 3, 8, 10, generator=_gen(3))
    normals = normals / normals.norm(dim=1, keepdim=True)
    fixed = face_camera(normals, rays)
    assert bool(((fixed * rays).sum(1) < 0).all())
    assert torch.allclose(fixed.norm(dim=1), torch.ones(2, 8, 10), atol=1e-5)
    already = (normals * rays).sum(1, keepdim=True) < -1e-2
    assert torch.allclose(torch.where(already, fixed, normals), normals, atol=1e-6)
    # A normal exactly along the viewing ray has no component left: it must face the camera.
    assert torch.allclose(face_camera(rays.clone(), rays), -rays, atol=1e-3)


def test_refinement_keeps_a_shading_step_at_a_crease_and_smooths_a_flat_one() -> None:
    # Left half faces the camera, right half is a wall at 90 degrees; shading differs by 4x.
    height, width = 6, 12
    normals = torch.zeros(1, 3, height, width)
    normals[:, 2, :, : width // 2] = -1.0
    normals[:, 0, :, width // 2:] = -1.0
    albedo = torch.full((1, 3, height, width), 0.5)
    shading = torch.ones(1, 1, height, width)
    shading[..., width // 2:] = 0.25
    image = albedo * shading
    tint = torch.ones(1, 3, height, width)
    start = torch.zeros(1, 1, height, width)
    refined = refine_shading(image, albedo, start, tint, normals, iterations=400,
                             smoothness=5.0).exp()
    # Across the 90-degree crease the neighbour weight is exp(-1/0.02) ~ 0: the step survives.
    assert torch.allclose(refined, shading, rtol=1e-3)
    # The same step on a flat surface is a texture-like jump: smoothing must blur it.
    flat = torch.zeros_like(normals)
    flat[:, 2] = -1.0
    blurred = refine_shading(image, albedo, start, tint, flat, iterations=400,
                             smoothness=5.0).exp()
    jump = blurred[..., width // 2 - 1] / blurred[..., width // 2]
    assert float(jump.max()) < 0.5 * 4.0


def test_working_size_is_bounded_and_aligned() -> None:
    for height, width in ((8, 8), (480, 640), (4000, 3000), (100, 5000), (256, 256)):
        h, w = working_size(height, width)
        assert h % 32 == 0 and w % 32 == 0
        assert min(h, w) == 128 and max(h, w) <= 256
        assert (h >= w) == (height >= width)


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    net = UNet(depth_net_config((4, 8, 8, 8, 8))).eval()
    with torch.no_grad():
        for parameter in net.parameters():
            parameter.add_(0.1 * torch.randn(parameter.shape, generator=_gen(4)))
    path = tmp_path / "net.safetensors"
    save_net(net, path)
    loaded = load_net(path)
    assert loaded.config == net.config
    # Stored in float16, loaded as float32: exactly the half-precision rounding of the weights.
    for key, value in net.state_dict().items():
        expected = value.half().float() if value.is_floating_point() else value
        assert torch.equal(loaded.state_dict()[key], expected), key
    x = torch.rand(1, 5, 32, 32, generator=_gen(5))
    with torch.no_grad():
        assert torch.allclose(loaded(x)["geometry"], net(x)["geometry"], atol=1e-2)


# --- bad weight files ---------------------------------------------------------------------------


def test_missing_weights_name_the_file_and_the_training_command(tmp_path: Path) -> None:
    missing = tmp_path / "absent.safetensors"
    with pytest.raises(BundledWeightsError) as info:
        BundledDepth(missing)
    message = str(info.value)
    assert str(missing) in message and "training.train_estimators" in message
    # A folder without the file names the default file inside it.
    with pytest.raises(BundledWeightsError, match=INTRINSICS_WEIGHTS_FILE):
        BundledIntrinsics(tmp_path)


def test_corrupt_weights_name_the_file(tmp_path: Path) -> None:
    corrupt = tmp_path / DEPTH_WEIGHTS_FILE
    corrupt.write_bytes(b"\x00\x01 definitely not safetensors" * 10)
    with pytest.raises(BundledWeightsError, match="corrupt") as info:
        BundledDepth(corrupt)
    assert str(corrupt) in str(info.value)
    # Valid safetensors without our metadata, and weights of the wrong architecture.
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(BundledWeightsError, match="metadata"):
        BundledIntrinsics(foreign)
    mismatched = tmp_path / "mismatched.safetensors"
    net = UNet(UNetConfig(3, (4, 8), {"geometry": (4, 0)}))
    state = {k: v.clone() for k, v in net.state_dict().items()}
    state["encoder.0.0.weight"] = torch.zeros(1, 1, 1, 1)
    save_file(state, str(mismatched), metadata={"format": "physlit_aug.bundled/1",
                                                "config": net.config.to_json()})
    with pytest.raises(BundledWeightsError, match="do not match"):
        BundledDepth(mismatched)


def test_small_images_are_refused_clearly() -> None:
    estimator = BundledDepth(net=UNet(depth_net_config((4, 8, 8, 8, 8))).eval())
    with pytest.raises(ValueError, match=f"at least {MIN_INPUT_SIZE} pixels"):
        estimator(torch.rand(1, 3, 4, 40))


def test_in_memory_net_identity_tracks_parameters() -> None:
    net = UNet(depth_net_config((4, 8, 8, 8, 8))).eval()
    first = BundledDepth(net=net).identity
    assert BundledDepth(net=net).identity == first
    assert BundledDepth(net=net, short_side=64).identity != first
    with torch.no_grad():
        next(net.parameters()).add_(1.0)
    assert BundledDepth(net=net).identity != first


def test_the_depth_comes_from_the_coarser_pass_and_the_normals_from_the_finer() -> None:
    """depth_short_side: the depth of a second pass at that side, the normals and the sky of
    the working resolution's pass, unchanged; the identity says which."""
    net = UNet(depth_net_config((4, 8, 8, 8, 8), sky=True)).eval()
    image = _image(2, 64, 80, seed=9)
    one = BundledDepth(net=net, depth_short_side=None)
    two = BundledDepth(net=net, short_side=64, depth_short_side=32)
    fine = BundledDepth(net=net, short_side=64, depth_short_side=None)
    coarse = BundledDepth(net=net, short_side=32, depth_short_side=None)
    both, alone, low = two(image), fine(image), coarse(image)
    torch.testing.assert_close(both.normals, alone.normals)
    assert both.mask is not None and torch.equal(both.mask, alone.mask)
    log_coarse, _ = coarse.predict_working(image)
    log_two, _ = two.predict_working(image)
    expected = torch.nn.functional.interpolate(log_coarse, size=log_two.shape[-2:],
                                               mode="bilinear", align_corners=False)
    torch.testing.assert_close(log_two, expected)
    assert not torch.allclose(both.depth, alone.depth)
    assert float((both.depth.log() - low.depth.log()).abs().mean()) < float(
        (both.depth.log() - alone.depth.log()).abs().mean())
    assert len({one.identity, two.identity, fine.identity}) == 3
    assert BundledDepth(net=net, short_side=64, depth_short_side=64).identity == fine.identity
    with pytest.raises(ValueError, match="depth_short_side"):
        BundledDepth(net=net, depth_short_side=8)


def test_a_known_camera_gives_what_that_assumed_field_of_view_gives() -> None:
    """BundledDepth(image, K=...) sees K's rays: with K of a 75-degree camera it predicts what
    BundledDepth(fov_deg=75) predicts, which differs from the default 60 degrees (one pass at a
    working size of the image's aspect, where both describe the same pixels)."""
    net = UNet(depth_net_config((4, 8, 8, 8, 8), sky=True)).eval()
    image = _image(2, 48, 72, seed=10)
    K = intrinsics_from_fov(75.0, 48, 72, batch_size=2)
    known = BundledDepth(net=net, depth_short_side=None)(image, K=K)
    assumed = BundledDepth(net=net, fov_deg=75.0, depth_short_side=None)(image)
    default = BundledDepth(net=net, depth_short_side=None)(image)
    torch.testing.assert_close(known.depth, assumed.depth)
    torch.testing.assert_close(known.normals, assumed.normals)
    assert not torch.allclose(known.normals, default.normals)
    single = BundledDepth(net=net, depth_short_side=None)(image[:1], K=K[0])
    torch.testing.assert_close(single.depth, known.depth[:1])


# --- the shipped weights ------------------------------------------------------------------------


def test_shipped_assets_exist_with_a_manifest() -> None:
    for name in (DEPTH_WEIGHTS_FILE, INTRINSICS_WEIGHTS_FILE, MANIFEST_FILE):
        path = ASSETS_DIR / name
        assert path.is_file(), f"{path} missing: run python -m training.train_estimators"
        assert path.stat().st_size < 15 * 2**20
    manifest = bundled_manifest()
    for key in ("data", "steps", "seed", "metrics", "config", "files"):
        assert key in manifest
    for name, entry in manifest["files"].items():
        assert estimator_base.sha256_file(ASSETS_DIR / name) == entry["sha256"]


def test_bundled_outputs_have_the_contract_ranges() -> None:
    depth = BundledDepth()
    decomposer = BundledIntrinsics()
    image = _image(2, 40, 56, seed=6).double()
    prediction = depth(image)
    assert prediction.depth.shape == (2, 1, 40, 56) and prediction.depth.dtype == torch.float64
    assert bool((prediction.depth > 0).all()) and torch.isfinite(prediction.depth).all()
    assert prediction.normals is not None and not prediction.is_metric
    normals = prediction.normals
    assert torch.allclose(normals.norm(dim=1), torch.ones(2, 40, 56, dtype=torch.float64),
                          atol=1e-4)
    assert bool(((normals * _rays(2, 40, 56).double()).sum(1) < 0).all())
    albedo, shading = decomposer(image, normals)
    assert albedo.shape == (2, 3, 40, 56) and shading.shape == (2, 3, 40, 56)
    assert albedo.dtype == torch.float64
    assert bool(((albedo >= 0) & (albedo <= 1)).all()) and bool((shading >= 0).all())
    gray, _ = BundledIntrinsics(tinted=False)(image.float(), None)
    assert gray.shape == (2, 3, 40, 56)
    assert BundledIntrinsics(tinted=False)(image.float(), None)[1].shape == (2, 1, 40, 56)


def test_registry_builds_bundled_by_name_and_path() -> None:
    assert isinstance(estimator_base.get_depth_estimator("bundled"), BundledDepth)
    assert isinstance(estimator_base.get_decomposer("bundled"), BundledIntrinsics)
    by_path = estimator_base.get_depth_estimator(f"bundled:{ASSETS_DIR}")
    assert by_path.identity == BundledDepth().identity


def test_large_images_run_at_the_bounded_working_resolution() -> None:
    depth = BundledDepth()
    image = _image(1, 300, 900, seed=7)
    log_depth, _ = depth.predict_working(image)
    assert log_depth.shape[-2:] == (64, 128)  # working 128 x 256, net output at half of it
    assert depth(image).depth.shape == (1, 1, 300, 900)


def test_estimate_accepts_the_bundled_pair() -> None:
    from physlit_aug.estimators import estimate

    scene = estimate(_image(1, 48, 64, seed=8), depth="bundled", intrinsics="bundled")
    assert scene.albedo.shape == (1, 3, 48, 64)
    assert scene.residual is not None and float(scene.residual.abs().mean()) < 0.1


def test_bundled_normals_on_held_out_rooms_meet_the_target() -> None:
    """Regression on the shipped weights: median angular error <= 12 degrees (issue 4's target)
    on held-out procedural rooms, and far below flat normals' error on the same pixels."""
    from physlit_aug.scenes import render_room, sample_room_lighting, sample_rooms

    seeds = [1_000_000 + k for k in range(0, 48, 8)]  # the evaluation range (training.eval_...)
    rooms = sample_rooms(seeds, size=(96, 128))
    render = render_room(rooms, sample_room_lighting(rooms, _gen(9)), shadows=False)
    prediction = BundledDepth()(render.image_srgb)
    assert prediction.normals is not None
    cosine = (prediction.normals * render.normals).sum(1).clamp(-1, 1)
    median_deg = math.degrees(float(torch.acos(cosine).median()))
    flat = torch.zeros_like(render.normals)
    flat[:, 2] = -1.0
    flat_deg = math.degrees(float(torch.acos((flat * render.normals).sum(1).clamp(-1, 1))
                                  .median()))
    assert median_deg <= 12.0, median_deg
    assert median_deg < 0.5 * flat_deg, (median_deg, flat_deg)
