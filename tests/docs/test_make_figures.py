"""docs/make_figures.py: the ImageNet-C brightness we compare against, the statistics, the table."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from physlit_aug.lighting import SEVERITY_LEVELS
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "make_figures.py"


def load_script() -> ModuleType:
    name = "make_figures_under_test"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, SCRIPT)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


figures = load_script()


def pixel(r: float, g: float, b: float) -> torch.Tensor:
    return torch.tensor([r, g, b]).view(1, 3, 1, 1).expand(1, 3, 2, 2).contiguous()


def test_imagenet_c_brightness_adds_c_to_the_hsv_value_and_keeps_hue_and_saturation() -> None:
    for severity, c in zip(range(1, 6), figures.IMAGENET_C_BRIGHTNESS, strict=True):
        black = figures.imagenet_c_brightness(pixel(0.0, 0.0, 0.0), severity)
        assert torch.allclose(black, torch.full_like(black, c), atol=1e-6)  # blacks turn grey
    # V = 0.4 -> 0.5: every channel scales by 0.5 / 0.4 (same hue, same saturation)
    out = figures.imagenet_c_brightness(pixel(0.4, 0.2, 0.1), 1)
    assert torch.allclose(out[0, :, 0, 0], torch.tensor([0.5, 0.25, 0.125]), atol=1e-5)
    white = figures.imagenet_c_brightness(pixel(1.0, 1.0, 1.0), 5)
    assert torch.allclose(white, torch.ones_like(white))  # clipped at V = 1
    with pytest.raises(ValueError, match="severity"):
        figures.imagenet_c_brightness(pixel(0.5, 0.5, 0.5), 6)


def test_change_stats_know_a_gain_from_an_offset() -> None:
    image = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0)) * 0.6
    gain = figures.change_stats(image, linear_to_srgb(srgb_to_linear(image) * 1.4))
    assert gain.gain_r2 == pytest.approx(1.0, abs=1e-6)
    offset = figures.change_stats(image, linear_to_srgb(srgb_to_linear(image) + 0.1))
    assert offset.gain_r2 < 0.8  # a gain fits part of an offset on positive values, not all
    assert offset.dark_lift == pytest.approx(1.0, abs=1e-6)  # every pixel changed by 0.1
    assert offset.mean_abs_change == pytest.approx(0.1, abs=1e-5)
    assert gain.dark_lift < offset.dark_lift
    assert figures.change_stats(image, image).mean_abs_change == 0.0


def test_severity_table_has_one_row_per_level_with_its_bounds() -> None:
    rows = figures.severity_table().splitlines()[2:]
    assert len(rows) == len(SEVERITY_LEVELS)
    for row, (severity, level) in zip(rows, sorted(SEVERITY_LEVELS.items()), strict=True):
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[0] == str(severity)
        assert float(cells[1]) == level.rotation_deg and float(cells[4]) == level.mireds
        assert float(cells[3]) == pytest.approx(level.stops)


def test_added_light_adds_one_lamp_or_sun_and_changes_nothing_else() -> None:
    import physlit_aug as pa

    scene = pa.estimate(torch.rand(1, 3, 32, 40, generator=torch.Generator().manual_seed(0)),
                        depth=torch.full((1, 32, 40), 2.0), intrinsics="retinex")
    left, right = (figures.added_light(scene, lamp=u) for u in (0.12, 0.88))
    assert bool(left.lamp_on) and not bool(left.sun_on)
    assert float(left.lamp_position[0, 0]) < 0.0 < float(right.lamp_position[0, 0])
    sun = figures.added_light(scene, sun=0.25)
    assert bool(sun.sun_on) and not bool(sun.lamp_on)
    assert float(sun.sun_direction[0, 0]) < 0.0  # toward the left (x is right)
    for params in (left, sun):
        for name in ("azimuth_deg", "elevation_deg", "stops", "mired_shift", "ambient_stops"):
            assert float(getattr(params, name).abs().max()) == 0.0
    assert figures.normals_rgb(scene.normals[0]).shape == (3, 32, 40)
