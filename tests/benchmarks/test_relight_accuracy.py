"""benchmarks/relight_accuracy.py: the oracles fit what they claim; the report runs end to end."""

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import torch

ROOT = Path(__file__).resolve().parents[2]


def _module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("relight_accuracy",
                                                  ROOT / "benchmarks" / "relight_accuracy.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_gain_field_oracles_recover_gains_of_their_family() -> None:
    ra = _module()
    gen = torch.Generator().manual_seed(0)
    source = 0.05 + 0.9 * torch.rand(2, 3, 12, 16, generator=gen)
    y, x = torch.meshgrid(torch.linspace(-1, 1, 12), torch.linspace(-1, 1, 16), indexing="ij")
    quadratic = 1.0 + 0.3 * x - 0.2 * y + 0.25 * x * y - 0.1 * y**2  # inside the family
    gains = torch.tensor([0.7, 1.1, 1.4])[None, :, None, None]
    torch.testing.assert_close(ra.fit_gain_field(source, gains * source, 0), gains * source)
    target = gains * quadratic * source
    torch.testing.assert_close(ra.fit_gain_field(source, target, 2), target, atol=1e-5, rtol=0)
    # a global gain cannot follow the gradient; the fit is then the least-squares gain
    global_fit = ra.fit_gain_field(source, target, 0)
    assert float((global_fit - target).abs().max()) > 0.05
    g = (source * target).sum((2, 3)) / (source * source).sum((2, 3))
    torch.testing.assert_close(global_fit, g[..., None, None] * source, atol=1e-5, rtol=1e-5)


def test_relight_accuracy_report(tmp_path: Path) -> None:
    ra = _module()
    report = ra.main(["--rooms", "4", "--size", "48", "--threads", "1", "--out", str(tmp_path)])
    assert json.loads((tmp_path / "relight_accuracy.json").read_text()) == report
    text = (tmp_path / "relight_accuracy.md").read_text()
    for method in ra.METHODS:
        assert f"| {method} |" in text or f"| *{method}* |" in text
    summary = report["summary"]
    assert summary["unchanged"]["all"]["psnr"]["n"] == 4 * len(ra.SEVERITIES)
    # From the true scene the relight is closer to the exact render than leaving it unchanged,
    # most of all at high severity (measured on 48 rooms: 21.2 against 10.1 dB at severity 5).
    truth, unchanged = summary["ours, true scene"], summary["unchanged"]
    assert truth["all"]["psnr"]["mean"] > unchanged["all"]["psnr"]["mean"] + 2.0
    assert truth["severity 5"]["psnr"]["mean"] > unchanged["severity 5"]["psnr"]["mean"] + 4.0
    # The floored fit of the rooms' own lighting: the prior brings it near the floored truth.
    fit = report["per_image"]["fit_error"]
    assert fit["default"] < 0.5 * fit["unsmoothed"] and "unsmoothed 0." in text
    # On photos the unsmoothed fit needs the ambient floor to invent much of the view's light.
    assert set(report["photos"]) == set(ra.PHOTOS) and "| chelsea |" in text
    shares = [row["unsmoothed_floor_share"] for row in report["photos"].values()]
    for row in report["photos"].values():
        assert row["default_floor_share"] <= row["unsmoothed_floor_share"]
    # measured 0.28 (chelsea, phase-8 estimators) to 0.73; 0.5 on average
    assert min(shares) > 0.2 and sum(shares) / len(shares) > 0.4
