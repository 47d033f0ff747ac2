"""Path-traced maps of :mod:`physlit_aug.scenes.mitsuba` against closed forms.

Tiny scenes rendered with Mitsuba's ``scalar_rgb`` variant (a few spp, a few hundred pixels), each
compared with an answer computed here without the renderer: the white furnace (a diffuse surface
of albedo rho under a constant environment L reflects rho L), inverse-square and cosine falloff,
the z-depth of a fronto-parallel plane, a sphere's points and normals from its centre, and where
a point of the camera frame lands in the image. Skipped when Mitsuba is not installed (the
``render`` extra).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")

from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes import mitsuba as pt
from physlit_aug.scenes.mitsuba_scene import rect_frame, sphere_frame

NO_TEXTURES = torch.zeros(0, 3, 2, 2)


@pytest.fixture(autouse=True)
def scalar_variant(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every render here on the CPU's scalar variant, one thread."""
    monkeypatch.setenv(pt.VARIANT_ENV, pt.SCALAR_VARIANT)
    pt.choose_variant.cache_clear()
    pt.mitsuba_module(threads=1)
    yield
    pt.choose_variant.cache_clear()


def scene_of(camera: pt.Camera, shapes: list[pt.Shape], materials: list[pt.Material],
             lights: list[pt.Light]) -> pt.MitsubaScene:
    return pt.MitsubaScene(0, "train", "room", camera, shapes, materials, lights, NO_TEXTURES)


def facing_plane(distance: float, albedo: tuple[float, float, float]) -> pt.MitsubaScene:
    """A camera at (0, 1, 0) looking along world +z at a 10 m square plane ``distance`` away."""
    camera = pt.Camera((0.0, 1.0, 0.0), (0.0, 1.0, 1.0), (0.0, 1.0, 0.0), 60.0)
    plane = pt.Shape("rectangle", rect_frame((0.0, 1.0, distance), (-5.0, 0.0, 0.0),
                                             (0.0, 5.0, 0.0)), 0)
    return scene_of(camera, [plane], [pt.Material("diffuse", albedo)], [])


def test_white_furnace_plane_depth_normals_albedo_and_K() -> None:
    """Under a constant environment L a diffuse plane of albedo rho reflects rho L (it sees a
    full hemisphere of L: irradiance pi L); its z-depth is the plane's distance at every pixel
    (the ray distance is not); its normals are -z in the camera frame; K is the pinhole's."""
    distance, albedo, radiance = 2.0, (0.5, 0.3, 0.2), 2.0
    scene = facing_plane(distance, albedo)
    scene.lights = [pt.Light("constant", (radiance,) * 3)]
    out = pt.render(scene, size=(24, 32), spp=16, max_depth=3)
    expected = torch.tensor(albedo)[:, None, None] * radiance
    assert torch.allclose(out["image"].mean(dim=(1, 2)), expected[:, 0, 0], rtol=0.01)
    assert (out["image"] - expected).abs().max() < 0.15 * expected.max()
    assert torch.allclose(out["albedo"], expected / radiance, atol=1e-5)
    assert bool(out["mask"].all())
    assert torch.allclose(out["depth"], torch.full_like(out["depth"], distance), rtol=1e-3)
    camera_normal = torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, 24, 32)
    assert torch.allclose(out["normals"], camera_normal, atol=1e-5)
    assert torch.allclose(out["K"], intrinsics_from_fov(60.0, 24, 32)[0], atol=1e-5)


def test_point_light_inverse_square_and_cosine() -> None:
    """A point light of intensity I at the camera: a pixel whose ray meets the plane at range r
    gets radiance rho I cos / r^2 / pi with cos = d / r (no environment, no other light)."""
    distance, albedo, intensity = 2.0, 0.5, 3.0
    scene = facing_plane(distance, (albedo,) * 3)
    scene.lights = [pt.Light("point", (intensity,) * 3, position=(0.0, 1.0, 0.0))]
    out = pt.render(scene, size=(24, 32), spp=4, max_depth=3)
    rays = pt.pixel_rays(out["K"].double(), 24, 32)
    r = rays.norm(dim=0) * distance
    expected = albedo * intensity * (distance / r) / r**2 / math.pi
    ratio = out["image"].double() / expected
    assert float((ratio - 1.0).abs().max()) < 0.01


def test_sun_direction_points_toward_the_sun() -> None:
    """A sun of irradiance E whose direction (toward the sun) is 60 degrees off the plane's
    normal gives radiance rho E cos(60) / pi; one from behind the plane lights the back face
    only (the camera sees the front: black)."""
    albedo, irradiance = 0.6, 4.0
    scene = facing_plane(2.0, (albedo,) * 3)
    toward = (math.sin(math.radians(60.0)), 0.0, -math.cos(math.radians(60.0)))  # to the camera
    scene.lights = [pt.Light("sun", (irradiance,) * 3, direction=toward)]
    lit = pt.render(scene, size=(8, 10), spp=4, max_depth=2)["image"]
    assert torch.allclose(lit, torch.full_like(lit, albedo * irradiance * 0.5 / math.pi),
                          rtol=1e-3)
    scene.lights = [pt.Light("sun", (irradiance,) * 3, direction=(0.0, 0.0, 1.0))]
    assert float(pt.render(scene, size=(8, 10), spp=4, max_depth=2)["image"].abs().max()) == 0.0


def test_camera_frame_sphere_projection_points_and_normals() -> None:
    """A sphere placed at a camera-frame point (x right, y down, z forward) of a tilted, rolled
    camera lands where K projects it; the points from depth and K lie on it and the normals are
    ``(p - c) / r`` in the camera frame, facing the camera."""
    camera = pt.Camera((0.5, 1.2, -0.3), (1.0, 0.9, 1.5), (0.3, 1.0, 0.1), 55.0)
    centre, radius = np.array([0.3, -0.2, 2.0]), 0.15
    scene = scene_of(camera, [pt.Shape("sphere", sphere_frame(camera.to_world(centre), radius),
                                       0)],
                     [pt.Material("diffuse", (0.5, 0.5, 0.5))], [pt.Light("constant", (1.0,) * 3)])
    height, width = 48, 64
    out = pt.render(scene, size=(height, width), spp=4)
    mask = out["mask"][0]
    rows, cols = torch.nonzero(mask, as_tuple=True)
    K = out["K"].double()
    u, v = (K @ torch.from_numpy(centre / centre[2]))[:2].tolist()
    assert float(cols.double().mean()) == pytest.approx(u, abs=0.3)
    assert float(rows.double().mean()) == pytest.approx(v, abs=0.3)
    assert 50 < len(rows) < 0.2 * height * width  # the sky is not geometry
    rays = pt.pixel_rays(K, height, width)
    offset = rays * out["depth"].double() - torch.from_numpy(centre)[:, None, None]
    distance = offset.norm(dim=0)[mask]
    assert float((distance / radius - 1.0).abs().max()) < 0.05  # pixel means vs the centre ray
    analytic = offset / offset.norm(dim=0, keepdim=True)
    angle = torch.rad2deg(torch.acos((analytic * out["normals"].double()).sum(0).clamp(-1, 1)))
    assert float(angle[mask].median()) < 1.0 and float(angle[mask].max()) < 3.0
    assert bool(((out["normals"].double() * rays).sum(0)[mask] < 0).all())
    assert bool((out["normals"][:, ~mask] == 0).all()) and bool((out["depth"][0, ~mask] == 0).all())


def test_random_scene_maps_are_consistent() -> None:
    """A domain-randomised scene: unit normals facing the camera on valid pixels, positive depth,
    albedo in [0, 1]; the example is auto-exposed to a mean luminance of 0.18."""
    scene = pt.random_scene(5, "train", kind="outdoor")
    example = pt.render_example(scene, size=(12, 16), spp=2, max_depth=3)
    mask = example["mask"][0]
    assert 0.1 < float(mask.float().mean()) < 1.0  # ground and buildings, and some sky
    normals = example["normals"][:, mask]
    assert torch.allclose(normals.norm(dim=0), torch.ones(normals.shape[1]), atol=1e-4)
    rays = pt.pixel_rays(intrinsics_from_fov(scene.camera.fov_deg, 12, 16)[0], 12, 16)
    assert bool(((example["normals"] * rays.float()).sum(0)[mask] < 0).all())
    assert bool((example["depth"][0, mask] > 0).all())
    assert 0.0 <= float(example["albedo"].min()) and float(example["albedo"].max()) <= 1.0
    luminance = (example["image"] * torch.tensor([0.2126, 0.7152, 0.0722])[:, None, None]).sum(0)
    assert float(luminance.mean()) == pytest.approx(0.18, rel=1e-4)


def test_relight_target_adds_exactly_the_known_lamp() -> None:
    """``render_example(relight=True)`` on a diffuse plane with no light of its own but a dim
    environment: the target minus the image is the added lamp's light alone, which matches the
    inverse-square law at the lamp's recorded camera-frame position and exposed intensity."""
    scene = facing_plane(2.0, (0.5, 0.5, 0.5))
    scene.lights = [pt.Light("constant", (0.2,) * 3)]
    example = pt.render_example(scene, size=(12, 16), spp=16, max_depth=2, relight=True)
    assert bool(example["target_lamp_on"]) and not bool(example["target_sun_on"])
    position = example["target_lamp_position"].double()
    intensity = example["target_lamp_intensity"].double()
    K = intrinsics_from_fov(60.0, 12, 16, dtype=torch.float64)[0]
    points = pt.pixel_rays(K, 12, 16) * 2.0
    to_lamp = position[:, None, None] - points
    r = to_lamp.norm(dim=0)
    cosine = -to_lamp[2] / r  # the plane's normal (toward the camera) is -z
    expected = 0.5 * intensity[:, None, None] * cosine.clamp_min(0) / r**2 / math.pi
    added = (example["target_image"] - example["image"]).double()
    assert 0.0 < float(position[2]) < 2.0  # in front of the plane
    assert float(((added - expected).abs() / expected.amax()).max()) < 0.02
