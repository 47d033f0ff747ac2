"""Evaluating classifiers on relit benchmarks: known accuracies, the report, models, errors."""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision
from PIL import Image
from torch import Tensor, nn

from physlit_aug.bench import BenchReport, Preprocess, SetResult, evaluate, load_model
from physlit_aug.bench.cli import add_bench_parser
from physlit_aug.bench.evaluate import load_weights, plot_report

# (folder, class, appearance) -> how many images; appearance "bright" or "dark". The brightness
# model below is right exactly when appearance == class, so accuracies are known:
# clean 3/4, severity 1: 2/4, severity 2: 1/4.
LAYOUT = {
    "clean": {"bright": ["bright", "bright"], "dark": ["dark", "bright"]},
    "severity_1": {"bright": ["bright", "dark"], "dark": ["dark", "bright"]},
    "severity_2": {"bright": ["dark", "dark"], "dark": ["dark", "bright"]},
}
IDENTITY = {"mean": (0.0, 0.0, 0.0), "std": (1.0, 1.0, 1.0)}


class BrightnessModel(nn.Module):
    """Class 0 ('bright', first in sorted order) when the mean pixel is above 0.5."""

    def __init__(self, num_classes: int = 2) -> None:
        super().__init__()
        assert num_classes == 2
        self.offset = nn.Parameter(torch.tensor(0.5))

    def forward(self, x: Tensor) -> Tensor:
        mean = x.mean(dim=(1, 2, 3))
        return torch.stack([mean - self.offset, self.offset - mean], dim=1)


def brightness_model(num_classes: int) -> nn.Module:
    """A ``python:`` factory for the CLI test."""
    return BrightnessModel(num_classes)


@pytest.fixture
def bench(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    for folder, classes in LAYOUT.items():
        for name, looks in classes.items():
            for i, look in enumerate(looks):
                level = 200 if look == "bright" else 50
                pixels = np.clip(level + rng.integers(-20, 20, (12, 16, 3)), 0, 255)
                path = tmp_path / "bench" / folder / name / f"{i}.png"
                path.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(pixels.astype(np.uint8)).save(path)
    (tmp_path / "bench" / "manifest.jsonl").write_text("")
    return tmp_path / "bench"


def test_known_accuracies_and_relative_error_increase(bench: Path) -> None:
    report = evaluate(BrightnessModel(), bench, clean=bench / "clean", batch_size=3,
                      preprocess=Preprocess(size=8, **IDENTITY), progress=False)
    assert report.classes == ["bright", "dark"]
    assert report.clean == SetResult(correct=3, total=4)
    assert report.severities == {1: SetResult(2, 4), 2: SetResult(1, 4)}
    # errors 0.25 -> 0.5 and 0.75: relative increases (0.5-0.25)/0.25 = 1 and 2
    assert report.relative_error_increase(1) == pytest.approx(1.0)
    assert report.relative_error_increase(2) == pytest.approx(2.0)
    assert report.mean_relative_error_increase == pytest.approx(1.5)
    data = report.as_dict()
    assert data["severities"]["2"]["accuracy_drop"] == pytest.approx(0.5)
    assert json.loads(json.dumps(data)) == data
    only = evaluate(BrightnessModel(), bench, severities=[2], progress=False,
                    preprocess=Preprocess(size=8, **IDENTITY))
    assert list(only.severities) == [2] and only.clean is None
    assert only.mean_relative_error_increase is None


def test_report_without_clean_error_and_plot(bench: Path, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    perfect = BenchReport(classes=["a"], severities={1: SetResult(3, 4)}, clean=SetResult(4, 4))
    assert perfect.relative_error_increase(1) is None  # err_clean = 0: undefined, not inf
    path = plot_report(perfect, tmp_path / "plots" / "p.png")
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size[0] > 100
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match="pip install matplotlib"):
        plot_report(perfect, tmp_path / "q.png")


def test_model_output_must_match_the_classes(bench: Path) -> None:
    three = nn.Sequential(nn.Flatten(), nn.LazyLinear(3))
    with pytest.raises(ValueError, match=r"expected \(batch, 2\)"):
        evaluate(three, bench, preprocess=Preprocess(size=8), progress=False)
    with pytest.raises(FileNotFoundError, match="severities \\[4\\]"):
        evaluate(BrightnessModel(), bench, severities=[4], progress=False)
    with pytest.raises(FileNotFoundError, match="no severity_"):
        evaluate(BrightnessModel(), bench / "clean", progress=False)


def test_model_loading_and_clear_errors(tmp_path: Path) -> None:
    torch.manual_seed(0)
    reference = torchvision.models.get_model("resnet18", weights=None, num_classes=2)
    weights = tmp_path / "resnet18.pt"
    torch.save(reference.state_dict(), weights)
    model = load_model("torchvision:resnet18", weights, num_classes=2)
    for name, tensor in reference.state_dict().items():
        assert torch.equal(model.state_dict()[name], tensor), name
    # a DDP-style checkpoint nested under "state_dict" loads as well
    wrapped = tmp_path / "ddp.pt"
    torch.save({"state_dict": {f"module.{k}": v for k, v in reference.state_dict().items()},
                "epoch": 3}, wrapped)
    other = load_weights(torchvision.models.get_model("resnet18", num_classes=2), wrapped)
    assert torch.equal(other.fc.weight, reference.fc.weight)

    with pytest.raises(ValueError, match="unknown torchvision model 'resnet181'.*resnet18"):
        load_model("torchvision:resnet181", weights, num_classes=2)
    with pytest.raises(FileNotFoundError, match="missing.pt does not exist"):
        load_model("torchvision:resnet18", tmp_path / "missing.pt", num_classes=2)
    with pytest.raises(ValueError, match="need --weights"):
        load_model("torchvision:resnet18", None, num_classes=2)
    with pytest.raises(ValueError, match="do not fit"):
        load_model("torchvision:resnet18", weights, num_classes=5)
    with pytest.raises(ValueError, match="must be .torchvision:NAME. or .python:module:function."):
        load_model("resnet18", weights, num_classes=2)
    with pytest.raises(ValueError, match="cannot import module"):
        load_model("python:no_such_module_xyz:make", None, num_classes=2)
    not_a_state_dict = tmp_path / "list.pt"
    torch.save([1, 2], not_a_state_dict)
    with pytest.raises(ValueError, match="state dict"):
        load_model("torchvision:resnet18", not_a_state_dict, num_classes=2)


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="physlit-aug")
    add_bench_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.run(args))


def test_cli_eval_torchvision_model_writes_json_and_plot(bench: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    weights = tmp_path / "weights.pt"
    torch.save(torchvision.models.get_model("resnet18", num_classes=2).state_dict(), weights)
    out = tmp_path / "reports" / "resnet.json"
    code = _run_cli(["bench", "eval", "--model", "torchvision:resnet18", "--weights",
                     str(weights), "--data", str(bench), "--clean", str(bench / "clean"),
                     "--out", str(out), "--size", "32", "--batch-size", "4", "--quiet"])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["model"] == "torchvision:resnet18" and len(report["weights_sha256"]) == 64
    assert set(report["severities"]) == {"1", "2"}
    for entry in [report["clean"], *report["severities"].values()]:
        assert 0.0 <= entry["accuracy"] <= 1.0 and entry["n"] == 4
    assert report["preprocess"] == {"size": 32, "resize": 37, "mean": [0.485, 0.456, 0.406],
                                    "std": [0.229, 0.224, 0.225]}
    with Image.open(out.with_suffix(".png")) as image:
        assert image.format == "PNG"


def test_cli_eval_python_factory_and_errors(bench: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    code = _run_cli(["bench", "eval", "--model",
                     f"python:{__name__}:brightness_model", "--data", str(bench),
                     "--clean", str(bench / "clean"), "--out", str(out), "--size", "8",
                     "--mean", "0", "0", "0", "--std", "1", "1", "1", "--no-plot", "--quiet"])
    assert code == 0 and not out.with_suffix(".png").exists()
    report = json.loads(out.read_text())
    assert report["clean"]["accuracy"] == 0.75
    assert [report["severities"][s]["accuracy"] for s in ("1", "2")] == [0.5, 0.25]
    assert report["mean_relative_error_increase"] == pytest.approx(1.5)
    assert "severity 2: accuracy 0.2500" in capsys.readouterr().out

    code = _run_cli(["bench", "eval", "--model", "torchvision:not_a_model", "--weights",
                     str(out), "--data", str(bench), "--quiet"])
    assert code == 2 and "unknown torchvision model" in capsys.readouterr().err
    code = _run_cli(["bench", "eval", "--model", "torchvision:resnet18", "--weights",
                     str(tmp_path / "nope.pt"), "--data", str(bench), "--quiet"])
    assert code == 2 and "nope.pt does not exist" in capsys.readouterr().err
