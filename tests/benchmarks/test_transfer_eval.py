"""benchmarks/transfer_eval.py on a tiny synthetic shard whose exact targets are closed forms
(no renderer needed): a fronto-parallel diffuse plane under a uniform environment, plus a point
lamp (inverse-square and cosine law) or a sun (cosine law)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from benchmarks import transfer_eval as te
from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes.mitsuba import KINDS, MAPS_VERSION

SIZE = (24, 32)
DISTANCE = 2.0


def plane_shard(folder: Path, lamps: int = 2, suns: int = 1) -> dict[str, torch.Tensor]:
    """``lamps`` indoor scenes with a point lamp and ``suns`` outdoor ones with a sun, written as
    one shard with its manifest (maps version of the renderer)."""
    from safetensors.torch import save_file

    height, width = SIZE
    K = intrinsics_from_fov(60.0, height, width, dtype=torch.float64)[0]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])
    points = rays * DISTANCE
    rows: dict[str, list[torch.Tensor]] = {}
    for index in range(lamps + suns):
        albedo = torch.tensor([0.6, 0.5, 0.4], dtype=torch.float64)[:, None, None] * (
            0.7 + 0.3 * torch.cos(u / 3.0 + index)[None])  # a striped paint
        ambient = 0.4  # environment radiance: shading = ambient on a plane facing the camera
        image = albedo * ambient
        lamp_on = index < lamps
        position = torch.zeros(3, dtype=torch.float64)
        intensity = torch.zeros(3, dtype=torch.float64)
        direction = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
        irradiance = torch.zeros(3, dtype=torch.float64)
        if lamp_on:  # on the ray through pixel (8, 20 + index) at 40% of the depth
            position = rays[:, 8, 20 + index] * DISTANCE * 0.4
            intensity = torch.tensor([1.2, 1.0, 0.8], dtype=torch.float64)
            to_lamp = position[:, None, None] - points
            r = to_lamp.norm(dim=0)
            cosine = (-to_lamp[2] / r).clamp_min(0.0)
            added = albedo * intensity[:, None, None] * cosine / r**2 / math.pi
        else:
            direction = torch.tensor([0.3, -0.5, -0.8], dtype=torch.float64)
            direction = direction / direction.norm()
            irradiance = torch.tensor([1.0, 0.9, 0.8], dtype=torch.float64)
            added = albedo * irradiance[:, None, None] * float(-direction[2]) / math.pi
        row = {"image": image, "target_image": image + added, "albedo": albedo,
               "normals": torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, height, width),
               "depth": torch.full((1, height, width), DISTANCE),
               "mask": torch.ones(1, height, width, dtype=torch.bool),
               "fov_deg": torch.tensor(60.0), "seed": torch.tensor(10_000_000 + index),
               "exposure": torch.tensor(1.0),
               "kind": torch.tensor(KINDS.index("room" if lamp_on else "outdoor")),
               "target_lamp_on": torch.tensor(lamp_on), "target_sun_on": torch.tensor(not lamp_on),
               "target_lamp_position": position, "target_lamp_intensity": intensity,
               "target_sun_direction": direction, "target_sun_irradiance": irradiance}
        for key, value in row.items():
            rows.setdefault(key, []).append(value)
    halves = ("image", "albedo", "normals", "depth", "target_image")
    tensors = {key: torch.stack(values).to(torch.float16 if key in halves else
                                           (values[0].dtype if not values[0].is_floating_point()
                                            else torch.float32)).contiguous()
               for key, values in rows.items()}
    folder.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(folder / "shard_00000.safetensors"))
    (folder / "manifest.json").write_text(json.dumps({
        "split": "eval", "size": list(SIZE), "spp": 1, "maps_version": MAPS_VERSION}))
    return tensors


def test_lamp_follows_the_scene_depth_scale(tmp_path: Path) -> None:
    """In a scene whose depth is twice the truth the lamp sits twice as far along the same ray
    with four times the intensity (the same irradiance at its anchor); in the true scene it is
    where the renderer put it."""
    plane_shard(tmp_path)
    data = te.load_scenes(tmp_path)
    truth = te.true_scene(data)
    params = te.relight_params(data, truth)
    assert torch.allclose(params.lamp_position[:2], data["target_lamp_position"][:2], atol=1e-4)
    doubled = dataclasses.replace(truth, depth=truth.depth * 2)
    scaled = te.relight_params(data, doubled)
    assert torch.allclose(scaled.lamp_position[:2], 2 * params.lamp_position[:2], atol=1e-4)
    assert torch.allclose(scaled.lamp_intensity[:2], 4 * params.lamp_intensity[:2], rtol=1e-4)
    assert scaled.sun_on.tolist() == [False, False, True]
    assert torch.allclose(scaled.sun_irradiance, data["target_sun_irradiance"])


def test_high_pass_energy_sees_structure_not_smooth_changes() -> None:
    smooth = torch.linspace(0, 1, 32).view(1, 1, 1, 32).expand(1, 3, 24, 32)
    stripes = (torch.arange(32) % 2).float().view(1, 1, 1, 32).expand(1, 3, 24, 32)
    everywhere = torch.ones(1, 1, 24, 32, dtype=torch.bool)
    zero, _ = te.hf_error(smooth + 0.2, smooth, everywhere)
    assert float(zero) < 1e-10
    gradient, _ = te.hf_error(smooth * 0.5, smooth * 0.0, everywhere)
    blotch, inside = te.hf_error(stripes * 0.5, stripes * 0.0, everywhere)
    assert float(gradient) < 0.05 * float(blotch)
    assert float(inside) == pytest.approx(float(blotch))


def test_benchmark_on_a_synthetic_shard(tmp_path: Path) -> None:
    """The true scene of a plane relit to the closed-form target beats every oracle and the
    unchanged image; the report holds every method, the recovered share as defined, and the
    command."""
    torch.set_num_threads(1)
    plane_shard(tmp_path / "data")
    report = te.main(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                      "--threads", "1"])
    methods = report["summary"]["methods"]
    assert set(methods) == set(te.METHODS)
    psnr = {m: methods[m]["all"]["psnr"]["mean"] for m in te.METHODS}
    # The lamp's light from the true scene is the closed form (units, placement, falloff) up
    # to float16 storage; a global gain cannot draw the falloff.
    indoor = {m: methods[m]["indoor (lamp)"]["psnr"]["mean"] for m in te.METHODS}
    assert indoor[te.TRUE] > 50.0 and indoor[te.TRUE] > indoor[te.GAIN] + 10.0
    assert psnr[te.TRUE] > psnr[te.GAIN] and psnr[te.GAIN] > psnr["unchanged"]
    assert methods[te.TRUE]["all"]["hf_all"]["mean"] < 1e-6
    a, b, c = psnr[te.ESTIMATED], psnr[te.TRUE], psnr[te.GAIN]
    assert report["summary"]["recovered"]["all"] == pytest.approx((a - c) / (b - c))
    assert methods[te.TRUE]["indoor (lamp)"]["psnr"]["n"] == 2
    assert methods[te.TRUE]["outdoor (sun)"]["psnr"]["n"] == 1
    estimators = report["raw"]["estimators"]
    assert 0.0 <= estimators["normals_median_deg"] <= 180.0
    text = (tmp_path / "out" / "transfer_eval.md").read_text()
    assert "Recovered share" in text and "python benchmarks/transfer_eval.py --data" in text
    saved = json.loads((tmp_path / "out" / "transfer_eval.json").read_text())
    assert saved["setup"]["scenes"] == 3


def test_needs_relight_targets(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    tmp_path.mkdir(exist_ok=True)
    save_file({"image": torch.zeros(1, 3, 4, 4)}, str(tmp_path / "shard_00000.safetensors"))
    (tmp_path / "manifest.json").write_text("{}")
    with pytest.raises(ValueError, match="--relight"):
        te.load_scenes(tmp_path)


def test_confidence_ranking_reads_a_confidence_that_tracks_the_error() -> None:
    angles = torch.linspace(0.0, 40.0, 400)
    ranked = te.confidence_ranking(angles, 1.0 - angles / 40.0)  # perfectly informative
    assert ranked["spearman_error_vs_distrust"] == pytest.approx(1.0)
    assert ranked["normals_median_least_confident_quarter"] > 30.0 > 20.0 > ranked[
        "normals_median_rest"]
    shuffled = te.confidence_ranking(angles, torch.rand(400, generator=torch.Generator()
                                                        .manual_seed(0)))
    assert abs(shuffled["spearman_error_vs_distrust"]) < 0.2
    assert te.confidence_ranking(angles, torch.full((400,), float("nan"))) == {}
