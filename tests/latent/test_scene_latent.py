"""The latent -> scene map and the embedded generator that renders it."""

from __future__ import annotations

import inspect
import json
import math
import zlib
from dataclasses import fields

import pytest
import torch

from physlit_aug.latent import scene_latent as sl
from physlit_aug.latent.inversion import ssim_map
from physlit_aug.latent.loaders import DEFAULT_GENERATOR_PATH, load_generator
from physlit_aug.latent.stylegan2 import to_unit_range
from physlit_aug.scenes import layout, lighting
from physlit_aug.scenes.lighting import SCENARIO_WEIGHTS
from physlit_aug.scenes.render import render_room

MANIFEST = DEFAULT_GENERATOR_PATH.parent / "generator_manifest.json"


def _z(count: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(count, sl.Z_DIM, generator=torch.Generator().manual_seed(seed))


def _tensors(obj: object) -> dict[str, torch.Tensor]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)  # type: ignore[arg-type]
            if isinstance(getattr(obj, f.name), torch.Tensor)}


def _block_along(direction: torch.Tensor, value: float, seed: int = 0) -> torch.Tensor:
    """A block of unit second moment (so normalisation keeps it) with ``direction . x = value``."""
    dims = direction.numel()
    other = torch.randn(dims, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    other = other - (other @ direction) * direction
    other = other / other.norm()
    cos = value / math.sqrt(dims)
    assert abs(cos) < 1
    return math.sqrt(dims) * (cos * direction + math.sqrt(1 - cos * cos) * other)


def _phi(x: float) -> float:
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


def _line_offset(function: object, text: str) -> int:
    lines, _ = inspect.getsourcelines(function)  # type: ignore[arg-type]
    return next(i for i, line in enumerate(lines) if text in line)


def test_same_z_same_scene_whatever_the_batch() -> None:
    z = _z(3)
    rooms_a, light_a = sl.scene_from_latent(z)
    rooms_b, light_b = sl.scene_from_latent(z[1:2])
    for name, value in _tensors(rooms_a).items():
        assert torch.equal(value[1:2], getattr(rooms_b, name)), name
    assert torch.equal(light_a.sh[1:2], light_b.sh)
    again = sl.render_latent(z[:2], size=24)
    assert torch.equal(again.image_srgb, sl.render_latent(z[:2], size=24).image_srgb)
    assert rooms_a.seeds == (-1, -1, -1)


def _template(part: tuple[str, int], occurrence: int, u: float) -> float:
    centre = (zlib.crc32(repr((part, occurrence)).encode()) & sl.SEED_MASK) / (sl.SEED_MASK + 1)
    return min(max(centre + sl.GEOMETRY_SPREAD * (u - 0.5), sl.UNIFORM_EPS), 1 - sl.UNIFORM_EPS)


def test_materials_vary_fully_and_geometry_stays_near_the_template() -> None:
    rooms, _ = sl.scene_from_latent(_z(32, seed=9).double(), dtype=torch.float64)
    size_spread = rooms.room_size.std(0) / torch.tensor([2.3, 0.6, 2.4], dtype=torch.float64)
    # A U(0,1) uniform has std 0.29; the template's geometry moves by GEOMETRY_SPREAD of that.
    assert float(size_spread.max()) < 0.5 * 0.29
    assert float(size_spread.min()) > 0.2 * sl.GEOMETRY_SPREAD * 0.29
    colour_spread = rooms.material_color_a.std(0).max()  # palette colours: fully latent
    assert float(colour_spread) > 0.1
    assert bool((rooms.box_active == rooms.box_active[:1]).all())  # one furniture template


def test_room_size_is_the_closed_form_of_its_uniforms() -> None:
    # The first draws of the layout sampler: width, height, depth = U(3.2,5.5), U(2.4,3), U(3.6,6),
    # each from u_k = Phi(a_k . x) with x the normalised layout block, around the template.
    table, _ = sl.coordinate_tables()
    directions, _ = sl.projection_directions()
    offset = _line_offset(layout._sample_room, "width, height, depth = d.uniform(")
    slots = [table[(("_sample_room", offset), k)] for k in range(3)]
    z = _z(3, seed=8).double()
    rooms, _ = sl.scene_from_latent(z, dtype=torch.float64)
    for b in range(3):
        x = z[b, sl.LAYOUT_SLICE] / z[b, sl.LAYOUT_SLICE].square().mean().sqrt()
        # Geometry: the template's value (a constant of the call path) moved by the latent.
        u = [_template(("_sample_room", offset), k, _phi(float(directions[slot] @ x)))
             for k, slot in enumerate(slots)]
        expected = [3.2 + 2.3 * u[0], 2.4 + 0.6 * u[1], 3.6 + 2.4 * u[2]]
        torch.testing.assert_close(rooms.room_size[b], torch.tensor(expected, dtype=torch.float64),
                                   rtol=0, atol=1e-7)


def test_lighting_scenario_is_a_threshold_on_its_uniform() -> None:
    # The first lighting draw picks the scenario: night (the last 25%) has no sun and at least
    # one lamp on; day (the first 35%) has the sun in 85% of the rooms.
    _, table = sl.coordinate_tables()
    _, directions = sl.projection_directions()
    offset = _line_offset(lighting.sample_lighting_params, "pick = float(u(0.0, 1.0))")
    direction = directions[table[(("sample_lighting_params", offset), 0)]]
    night_from = sum(SCENARIO_WEIGHTS[:-1])
    suns: dict[float, list[float]] = {}
    for u in (0.05, night_from + 0.01, 0.95):
        value = math.sqrt(2) * float(torch.erfinv(torch.tensor(2 * u - 1, dtype=torch.float64)))
        suns[u] = []
        for seed in range(6):
            block = _block_along(direction, value, seed=seed)
            z = torch.cat([_z(1, seed=3)[0, sl.LAYOUT_SLICE].double(), block])[None]
            _, light = sl.scene_from_latent(z, dtype=torch.float64)
            assert light.directional_lights is not None and light.point_lights is not None
            suns[u].append(float(light.directional_lights.irradiance.sum()))
            if u > night_from:
                assert float(light.point_lights.intensity.sum()) > 0
    assert suns[night_from + 0.01] == [0.0] * 6 and suns[0.95] == [0.0] * 6
    assert max(suns[0.05]) > 0


def test_small_change_of_z_changes_continuous_parameters_continuously() -> None:
    z = _z(4, seed=1).double()
    direction = _z(4, seed=2).double()
    base, _ = sl.scene_from_latent(z, dtype=torch.float64)
    steps = {}
    for eps in (1e-4, 5e-5):
        moved, _ = sl.scene_from_latent(z + eps * direction, dtype=torch.float64)
        for name in ("box_active", "material_kind", "window_wall"):  # discrete: unchanged
            assert torch.equal(getattr(moved, name), getattr(base, name)), name
        delta = max(float((getattr(moved, n) - getattr(base, n)).abs().max())
                    for n in ("room_size", "box_center", "camera_position", "fov_deg",
                              "material_color_a"))
        steps[eps] = delta
    # Smooth: the change is small, not zero, and halves with the step (first order).
    assert 0 < steps[1e-4] < 1e-2
    assert steps[1e-4] / steps[5e-5] == pytest.approx(2.0, rel=0.05)


def test_scale_invariance_and_block_independence() -> None:
    z = _z(2, seed=4).double()
    rooms, light = sl.scene_from_latent(z, dtype=torch.float64)
    scaled = z.clone()
    scaled[:, sl.LAYOUT_SLICE] *= 3.0
    scaled[:, sl.LIGHTING_SLICE] *= 0.5
    rooms_s, light_s = sl.scene_from_latent(scaled, dtype=torch.float64)
    torch.testing.assert_close(rooms_s.room_size, rooms.room_size)
    torch.testing.assert_close(light_s.sh, light.sh)
    relit = z.clone()
    relit[:, sl.LIGHTING_SLICE] = _z(2, seed=5)[:, sl.LIGHTING_SLICE].double()
    rooms_r, light_r = sl.scene_from_latent(relit, dtype=torch.float64)
    for name, value in _tensors(rooms).items():
        assert torch.equal(value, getattr(rooms_r, name)), name
    assert not torch.allclose(light_r.sh, light.sh)


def test_latent_scenes_are_valid_rooms() -> None:
    z = _z(12, seed=6)
    rooms, light = sl.scene_from_latent(z, size=32)
    size = rooms.room_size
    assert ((size[:, 0] > 3.1) & (size[:, 0] < 5.6) & (size[:, 1] > 2.3)
            & (size[:, 2] < 6.1)).all()
    cam = rooms.camera_position
    assert ((cam > 0) & (cam < size)).all()
    active = rooms.box_active
    centre = rooms.box_center
    assert ((centre >= 0) & (centre <= size[:, None])).all(dim=-1)[active].all()
    assert active[:, layout.SLOT["bed_base"]].all()
    assert light.point_lights is not None and (light.point_lights.intensity >= 0).all()
    out = render_room(rooms, light)
    assert out.mask.all() and torch.isfinite(out.radiance).all()
    assert out.image_srgb.min() >= 0 and out.image_srgb.max() <= 1
    assert ((out.normals.norm(dim=1) - 1).abs() < 1e-4).all()
    assert (out.image_srgb.std(dim=(1, 2, 3)) > 0.02).all()  # not blank


def test_coordinate_tables_fit_their_slots() -> None:
    layout_table, lighting_table = sl.coordinate_tables()
    assert sorted(layout_table.values()) == list(range(len(layout_table)))
    assert len(layout_table) <= sl.LAYOUT_SLOTS and len(lighting_table) <= sl.LIGHTING_SLOTS


def test_uniforms_come_from_unit_variance_projections() -> None:
    # t = a . x for a unit vector a and x uniform on the sphere of radius sqrt(d): E t = 0,
    # E t^2 = |x|^2 / d = 1 and |t| <= sqrt(d); so u = Phi(t) has mean 1/2.
    u_layout, u_lighting = sl.latent_uniforms(_z(4000, seed=9))
    for u, dims in ((u_layout[:, :6], sl.LAYOUT_DIMS), (u_lighting[:, :6], sl.LIGHTING_DIMS)):
        t = torch.special.ndtri(u)
        assert (u.mean(0) - 0.5).abs().max() < 0.02
        assert (t.square().mean(0) - 1).abs().max() < 0.06
        assert t.abs().max() <= math.sqrt(dims) + 1e-6


def test_bad_latent_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="z"):
        sl.scene_from_latent(torch.zeros(2, sl.Z_DIM - 1))


bundled = pytest.mark.skipif(not DEFAULT_GENERATOR_PATH.exists() or not MANIFEST.exists(),
                             reason="embedded generator not trained yet")


@bundled
def test_bundled_generator_matches_its_scene_recipe() -> None:
    manifest = json.loads(MANIFEST.read_text())
    info = manifest["scene_latent"]
    assert info["z_dim"] == sl.Z_DIM and load_generator().z_dim == sl.Z_DIM
    start, stop = info["fingerprint_seeds"]
    assert sl.scene_fingerprint(sl.latent_seed_z(range(start, stop))) == info["fingerprint"], (
        "the scene recipe changed since the embedded generator was trained: retrain it with "
        "`python training/train_generator.py --config training/configs/generator.yaml`")


@bundled
def test_bundled_generator_renders_held_out_scenes() -> None:
    manifest = json.loads(MANIFEST.read_text())
    G = load_generator()
    z = sl.latent_seed_z(range(12_345_000, 12_345_008))  # never trained on
    target = sl.latent_image(z, size=G.img_resolution,
                             supersample=manifest["data"]["supersample"])
    with torch.no_grad():
        generated = to_unit_range(G(z))

    def psnr(x: torch.Tensor) -> float:
        return float((10 * torch.log10(1 / (x - target).square().flatten(1).mean(1))).mean())

    # The mean of these very renders is the trivial baseline (a generator that learnt only the
    # mean image, as a first design did, scores +0.1 dB). The bundled one scores 20.0 dB here,
    # +4.8 dB over it (SSIM 0.67 vs 0.56); see generator_manifest.json.
    mean_image = target.mean(0, keepdim=True).expand_as(target)
    assert psnr(generated) > psnr(mean_image) + 3.0
    assert float(ssim_map(generated, target).mean()) > float(ssim_map(mean_image, target).mean())
