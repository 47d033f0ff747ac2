"""The estimators' training data beyond the room pool (path-traced shards, camera jitter, photo
textures, vignetting) and the losses that transfer (scale-and-shift invariance, depth-normal
consistency, masks)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug.estimators.nets import UNet, depth_net_config, intrinsic_net_config
from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes import sample_rooms
from training import estimators_data as ed
from training import estimators_losses as el
from training import train_estimators as te
from training.estimators_mitsuba import MitsubaSource

H, W = 32, 48


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _write_shard(path: Path, count: int, seed: int, drop: str | None = None) -> dict:
    """A fake path-traced shard: a fronto-parallel wall at 2 m, the top rows without surface."""
    from safetensors.torch import save_file

    g = _gen(seed)
    albedo = 0.1 + 0.8 * torch.rand(count, 3, H, W, generator=g)
    shading = 0.5 + torch.rand(count, 1, H, W, generator=g)
    mask = torch.ones(count, 1, H, W)
    mask[:, :, :4] = 0.0
    normals = torch.zeros(count, 3, H, W)
    normals[:, 2] = -1.0
    tensors = {"image": (albedo * shading * mask).half(), "albedo": albedo.half(),
               "normals": normals.half(), "depth": torch.full((count, 1, H, W), 2.0).half(),
               "mask": mask.half(), "fov_deg": torch.full((count,), 70.0),
               "seed": torch.arange(count, dtype=torch.int64) + seed}
    if drop is not None:
        tensors.pop(drop)
    save_file(tensors, str(path))
    return tensors


def test_mitsuba_source_reads_shards_skips_bad_ones_and_grows(tmp_path: Path) -> None:
    folder = tmp_path / "train"
    messages: list[str] = []
    source = MitsubaSource(folder, messages.append, (H, W))  # the folder does not exist yet
    assert source.pool is None and source.scenes == 0
    folder.mkdir()
    shard = _write_shard(folder / "shard_00000.safetensors", 3, 0)
    _write_shard(folder / "shard_00001.safetensors", 2, 1, drop="albedo")
    (folder / "shard_00002.safetensors").write_bytes(b"not a safetensors file")
    assert source.refresh()
    assert source.scenes == 3
    assert sum("skipped shard_00001" in m and "albedo" in m for m in messages) == 1
    assert sum("skipped shard_00002" in m for m in messages) == 1
    pool = source.pool
    assert pool is not None and not pool.recolorable and pool.lightings == 1
    assert pool.mask is not None and not bool(pool.mask[:, :, :4].any())
    assert bool(pool.mask[:, :, 4:].all())
    assert torch.allclose(pool.K[0], intrinsics_from_fov(70.0, H, W)[0])
    # The shading is image / albedo: the pool re-composes the shard's image.
    recomposed = pool.albedo.float() * pool.shading[:, 0].float()
    assert torch.allclose(recomposed, shard["image"].float(), atol=2e-2)
    assert not source.refresh()  # nothing new
    _write_shard(folder / "shard_00003.safetensors", 2, 3)
    assert source.refresh() and source.scenes == 5


def _config(**data: object) -> te.Config:
    return te.Config(data=te.DataConfig(shapes_fraction=0.25, **data),  # type: ignore[arg-type]
                     model=te.ModelConfig(depth_channels=(4, 8, 8), intrinsic_channels=(4, 8, 8)),
                     train=te.TrainConfig(batch_size=8, crop_size=32),
                     loss=te.LossConfig(depth_ssi_weight=1.0, depth_ssi_gradient_weight=0.5,
                                        depth_normal_weight=0.5, albedo_gradient_weight=0.5),
                     augment=te.AugmentConfig(vignetting_prob=1.0, photo_texture_prob=0.5))


def test_batches_mix_path_traced_crops_and_respect_their_masks(tmp_path: Path) -> None:
    folder = tmp_path / "train"
    folder.mkdir()
    _write_shard(folder / "shard_00000.safetensors", 4, 0)
    config = _config(mitsuba_dir=str(folder), mitsuba_fraction=0.5, photo_textures=4)
    te.validate_config(config)
    assert ed.batch_counts(config, True) == (2, 2, 4)
    assert ed.batch_counts(config, False) == (6, 2, 0)  # no shards yet: rooms take the share
    rooms = te.Pool(**{k: v for k, v in te.render_chunk([0, 1], 1, (H, W), 0,
                                                        torch.device("cpu")).items()})
    shapes = te.build_shapes_pool(2, 32, 0, 2, tmp_path, lambda _: None)
    mitsuba = MitsubaSource(folder, lambda _: None, (H, W)).pool
    textures = ed.build_texture_bank(4, 0)
    assert textures is not None and textures.shape == (4, 3, ed.TEXTURE_SIZE, ed.TEXTURE_SIZE)
    batch = te.sample_batch(rooms, shapes, config, _gen(1), mitsuba, textures)
    assert batch["image"].shape == (8, 3, 32, 32)
    # Room and shape crops are valid everywhere; path-traced ones not where there is no surface.
    assert bool((batch["valid"][:4] == 1).all())
    assert float(batch["valid"][4:].mean()) < 1.0
    assert not bool(batch["unclipped"][batch["valid"] < 0.5].any())
    torch.manual_seed(0)
    nets = te.Nets(UNet(depth_net_config(config.model.depth_channels)),
                   UNet(intrinsic_net_config(config.model.intrinsic_channels)))
    losses = te.compute_losses(nets, batch, config, _gen(2))
    for key in ("ssi", "ssi_gradient", "depth_normals", "albedo_gradient"):
        assert float(losses[key].detach()) > 0.0, key
    losses["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in nets.parameters() if p.grad is not None)
    # A batch's masked-out pixels do not change any loss term.
    scrambled = dict(batch)
    invalid = batch["valid"] < 0.5
    scrambled["log_depth"] = torch.where(invalid, torch.full_like(batch["log_depth"], 3.0),
                                         batch["log_depth"])
    scrambled["albedo"] = torch.where(invalid.expand_as(batch["albedo"]),
                                      torch.zeros_like(batch["albedo"]), batch["albedo"])
    again = te.compute_losses(nets, scrambled, config, _gen(2))
    for key in ("depth", "gradient", "ssi", "ssi_gradient", "albedo"):
        assert float(again[key].detach()) == pytest.approx(float(losses[key].detach()),
                                                           rel=1e-4, abs=1e-7), key


def test_scale_shift_invariant_and_depth_normal_losses_know_their_answers() -> None:
    g = _gen(3)
    log_depth = torch.rand(2, 1, 16, 16, generator=g) + 0.5
    mask = torch.ones_like(log_depth)
    # Target disparity = 2.5 * predicted disparity + 0.1: nothing to correct.
    target = -torch.log(2.5 * torch.exp(-log_depth) + 0.1)
    l1, gradient = el.ssi_disparity_loss(log_depth, target, mask)
    assert float(l1) < 1e-5 and float(gradient) < 1e-5
    l1, gradient = el.ssi_disparity_loss(log_depth, torch.rand(2, 1, 16, 16, generator=g), mask)
    assert float(l1) > 1e-2 and float(gradient) > 1e-2
    # A tilted plane: its depth's normals are its normal, at any depth scale.
    K = intrinsics_from_fov(60.0, 16, 16)
    rays = ed.ray_channels(K, 16, 16)
    normal = torch.tensor([0.3, -0.2, -1.0])
    normal = normal / normal.norm()
    # Plane n . p = -1 with p = depth * (x, y, 1): depth = -1 / (n . (x, y, 1)).
    ray3 = torch.cat([rays, torch.ones(1, 1, 16, 16)], 1)
    depth = -1.0 / (normal.view(1, 3, 1, 1) * ray3).sum(1, keepdim=True)
    n_map = normal.view(1, 3, 1, 1).expand(1, 3, 16, 16)
    assert torch.allclose(el.normals_from_depth(depth.log(), rays), n_map, atol=1e-4)
    assert float(el.depth_normal_loss(depth.log() + 0.7, depth.log(), n_map, rays,
                                      torch.ones_like(depth))) < 1e-6
    flat = torch.zeros_like(depth)  # a fronto-parallel prediction is 1 - cos(tilt) off
    tilt = 1.0 - float(-normal[2])
    assert float(el.depth_normal_loss(flat, depth.log(), n_map, rays, torch.ones_like(depth))
                 ) == pytest.approx(tilt, rel=0.05)


def test_camera_jitter_is_deterministic_and_rotates_the_view() -> None:
    rooms = sample_rooms([5, 6], size=(H, W))
    data = te.DataConfig(camera_pitch_deg=15.0, camera_roll_deg=20.0, fov_range=(40.0, 90.0))
    a, b = ed.jitter_cameras(rooms, data, 0), ed.jitter_cameras(rooms, data, 0)
    assert torch.equal(a.camera_rotation, b.camera_rotation)
    assert not torch.allclose(a.camera_rotation, rooms.camera_rotation)
    assert torch.allclose(a.camera_rotation @ a.camera_rotation.transpose(1, 2),
                          torch.eye(3).expand(2, 3, 3), atol=1e-5)
    assert bool(((a.fov_deg >= 40.0) & (a.fov_deg <= 90.0)).all())
    # The same room in another batch gets the same camera; no jitter leaves rooms alone.
    single = ed.jitter_cameras(sample_rooms([6], size=(H, W)), data, 0)
    assert torch.allclose(single.camera_rotation[0], a.camera_rotation[1])
    assert ed.jitter_cameras(rooms, te.DataConfig(), 0) is rooms
    # Rolled cameras see a rolled room: the rendered floor normal is no longer straight down.
    chunk = te.render_chunk([5], 1, (H, W), 0, torch.device("cpu"),
                            te.DataConfig(camera_roll_deg=30.0))
    plain = te.render_chunk([5], 1, (H, W), 0, torch.device("cpu"))
    assert not torch.allclose(chunk["normals"].float(), plain["normals"].float(), atol=1e-2)


def test_photo_textures_replace_chosen_objects_and_vignetting_darkens_corners() -> None:
    count, size = 2, 16
    albedo = torch.full((count, 3, size, size), 0.5)
    normals = torch.zeros(count, 3, size, size)
    normals[:, 2] = -1.0
    rays = ed.ray_channels(intrinsics_from_fov(60.0, size, size), size, size)
    points = torch.cat([rays.expand(count, -1, -1, -1), torch.ones(count, 1, size, size)], 1)
    object_id = torch.zeros(count, 1, size, size, dtype=torch.long)
    object_id[:, :, :, size // 2:] = 1
    bank = torch.rand(3, 3, ed.TEXTURE_SIZE, ed.TEXTURE_SIZE, generator=_gen(0))
    out = ed.apply_photo_textures(albedo, normals, points, object_id, bank, 1.0, _gen(1))
    assert not torch.allclose(out, albedo)
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert float(out.std()) > 0.01  # a texture, not a constant
    assert torch.equal(ed.apply_photo_textures(albedo, normals, points, object_id, bank, 0.0,
                                               _gen(1)), albedo)
    falloff = ed.vignetting(1, 9, 9, torch.tensor([0.5]))
    assert float(falloff[0, 0, 4, 4]) == pytest.approx(1.0)
    assert float(falloff[0, 0, 0, 0]) == pytest.approx(0.5)
    assert float(falloff[0, 0, 0, 4]) > float(falloff[0, 0, 0, 0])


def test_new_config_keys_are_checked(tmp_path: Path) -> None:
    base = te.Config()
    bad = [dataclasses.replace(base, data=te.DataConfig(mitsuba_fraction=0.5)),
           dataclasses.replace(base, data=te.DataConfig(mitsuba_dir="x", mitsuba_fraction=0.8)),
           dataclasses.replace(base, data=te.DataConfig(fov_range=(90.0, 40.0))),
           dataclasses.replace(base, augment=te.AugmentConfig(photo_texture_prob=0.3)),
           dataclasses.replace(base, loss=te.LossConfig(depth_ssi_weight=-1.0))]
    for config in bad:
        with pytest.raises(te.ConfigError):
            te.validate_config(config)
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"data": {"mitsuba_fraction": "lots"}}))
    with pytest.raises(te.ConfigError, match="mitsuba_fraction"):
        te.load_config(path)
    assert math.isclose(te.load_config("training/configs/estimators_v2.yaml").data
                        .mitsuba_fraction, 0.4)


def test_the_sky_head_learns_the_shards_void_and_only_it_trains(tmp_path: Path) -> None:
    folder = tmp_path / "train"
    folder.mkdir()
    _write_shard(folder / "shard_00000.safetensors", 4, 0)
    mitsuba = MitsubaSource(folder, lambda _: None, (H, W)).pool
    assert mitsuba is not None and mitsuba.sky is not None
    assert bool(mitsuba.sky[:, :, :4].all()) and not bool(mitsuba.sky[:, :, 4:].any())
    config = dataclasses.replace(
        _config(mitsuba_dir=str(folder), mitsuba_fraction=0.5, photo_textures=4),
        model=te.ModelConfig(depth_channels=(4, 8, 8), intrinsic_channels=(4, 8, 8),
                             sky_head=True),
        loss=te.LossConfig(sky_weight=1.0), train=te.TrainConfig(batch_size=8, crop_size=32,
                                                                 nets="sky"))
    te.validate_config(config)
    with pytest.raises(te.ConfigError, match="sky_head"):
        te.validate_config(dataclasses.replace(config, model=te.ModelConfig(
            depth_channels=(4, 8, 8), intrinsic_channels=(4, 8, 8))))
    rooms = te.Pool(**{k: v for k, v in te.render_chunk([0, 1], 1, (H, W), 0,
                                                        torch.device("cpu")).items()})
    shapes = te.build_shapes_pool(2, 32, 0, 2, tmp_path, lambda _: None)
    batch = te.sample_batch(rooms, shapes, config, _gen(1), mitsuba)
    # Sky only where a path-traced crop had no surface; rooms and shapes are all surface.
    assert not bool(batch["sky"][:4].any()) and bool(batch["sky"][4:].any())
    assert bool(((batch["sky"] > 0.5) <= (batch["valid"] < 0.5)).all())
    torch.manual_seed(0)
    nets = te.Nets(UNet(depth_net_config(config.model.depth_channels, sky=True)),
                   UNet(intrinsic_net_config(config.model.intrinsic_channels)),
                   te.TRAINABLE["sky"])
    before = {k: v.clone() for k, v in nets.depth.state_dict().items()}
    optimizer = torch.optim.AdamW(nets.parameters(), lr=1e-2)
    first = None
    nets.train(True)
    for _ in range(30):
        losses = te.compute_losses(nets, batch, config, _gen(2))
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        first = float(losses["sky"].detach()) if first is None else first
    assert float(losses["sky"].detach()) < 0.5 * first  # it learns the void
    for key, value in nets.depth.state_dict().items():
        if ".sky." not in f".{key}":
            assert torch.equal(value, before[key]), key  # the rest of the depth net is frozen
    assert not all(torch.equal(v, before[k]) for k, v in nets.depth.state_dict().items())
