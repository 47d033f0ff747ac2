"""HFDepth with tiny random-weight Depth Anything and DPT models saved to a temp dir, offline."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from physlit_aug.estimators import get_depth_estimator
from physlit_aug.estimators.hf import HFDepth, ProcessorSpec

transformers = pytest.importorskip("transformers")

DEPTH_ANYTHING_PROCESSOR = {
    "image_processor_type": "DPTImageProcessor", "do_resize": True,
    "size": {"height": 56, "width": 56}, "keep_aspect_ratio": True, "ensure_multiple_of": 14,
    "resample": 3, "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True,
    "image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225], "do_pad": False,
}
DPT_PROCESSOR = {
    "image_processor_type": "DPTImageProcessor", "do_resize": True,
    "size": {"height": 64, "width": 64}, "keep_aspect_ratio": False, "ensure_multiple_of": 1,
    "resample": 2, "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True,
    "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
}


def _save(model: torch.nn.Module, processor: dict, directory: Path) -> Path:
    model.save_pretrained(directory)
    (directory / "preprocessor_config.json").write_text(json.dumps(processor))
    return directory


@pytest.fixture(scope="module")
def depth_anything_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    backbone = transformers.Dinov2Config(
        hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2,
        image_size=56, patch_size=14, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    config = transformers.DepthAnythingConfig(
        backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 16, 32],
        fusion_hidden_size=16, head_hidden_size=8, patch_size=14)
    model = transformers.DepthAnythingForDepthEstimation(config)
    with torch.no_grad():  # a positive bias so the ReLU head is not all zero
        model.head.conv3.bias.fill_(0.5)
    return _save(model, DEPTH_ANYTHING_PROCESSOR, tmp_path_factory.mktemp("depth_anything"))


@pytest.fixture(scope="module")
def dpt_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(1)
    config = transformers.DPTConfig(
        hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
        image_size=64, patch_size=16, backbone_out_indices=[0, 1, 2, 3],
        neck_hidden_sizes=[8, 16, 16, 32], fusion_hidden_size=16)
    model = transformers.DPTForDepthEstimation(config)
    return _save(model, DPT_PROCESSOR, tmp_path_factory.mktemp("dpt"))


@pytest.fixture()
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    """HF_HUB_OFFLINE and no sockets: any network access fails the test."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)


@pytest.mark.usefixtures("offline")
def test_depth_anything_relative(depth_anything_dir: Path) -> None:
    estimator = HFDepth(depth_anything_dir, near=0.5, far=8.0)
    assert estimator.output == "relative_inverse" and estimator.model_type == "depth_anything"
    image = torch.rand(2, 3, 30, 45, generator=torch.Generator().manual_seed(2))
    prediction = estimator(image)
    depth = prediction.depth
    assert depth.shape == (2, 1, 30, 45) and not prediction.is_metric
    assert bool(torch.isfinite(depth).all())
    assert float(depth.min()) >= 0.5 - 1e-5 and float(depth.max()) <= 8.0 + 1e-4
    assert estimator.identity.startswith("hf/depth_anything@v1:")
    inputs, padding = estimator.preprocess(image)
    # The scale closer to 1 (56 / 45) serves both sides, rounded to multiples of 14.
    assert inputs.shape == (2, 3, 42, 56) and padding == (0, 0, 0, 0)


@pytest.mark.usefixtures("offline")
def test_depth_anything_metric_is_used_as_depth(depth_anything_dir: Path,
                                                tmp_path: Path) -> None:
    config = json.loads((depth_anything_dir / "config.json").read_text())
    config.update(depth_estimation_type="metric", max_depth=20)
    metric_dir = tmp_path / "metric"
    metric_dir.mkdir()
    for name in ("model.safetensors", "preprocessor_config.json"):
        (metric_dir / name).write_bytes((depth_anything_dir / name).read_bytes())
    (metric_dir / "config.json").write_text(json.dumps(config))
    estimator = HFDepth(metric_dir)
    prediction = estimator(torch.rand(1, 3, 28, 28, generator=torch.Generator().manual_seed(3)))
    assert estimator.output == "metric" and prediction.is_metric
    assert float(prediction.depth.min()) > 0.0 and float(prediction.depth.max()) <= 20.0
    assert estimator.identity != HFDepth(depth_anything_dir).identity


@pytest.mark.usefixtures("offline")
def test_dpt(dpt_dir: Path) -> None:
    estimator = get_depth_estimator(f"hf:{dpt_dir}")
    assert isinstance(estimator, HFDepth)
    prediction = estimator(torch.rand(1, 3, 40, 52, generator=torch.Generator().manual_seed(4)))
    assert prediction.depth.shape == (1, 1, 40, 52)
    assert float(prediction.depth.min()) > 0.0 and bool(torch.isfinite(prediction.depth).all())


def test_processor_rules() -> None:
    spec = ProcessorSpec(DEPTH_ANYTHING_PROCESSOR)
    assert spec.input_size(480, 640) == (56, 70)  # closer-to-1 scale, multiples of 14
    assert ProcessorSpec(DPT_PROCESSOR).input_size(480, 640) == (64, 64)
    padded = ProcessorSpec({**DPT_PROCESSOR, "do_resize": False, "do_pad": True,
                            "size_divisor": 32})
    assert padded.input_size(40, 50) == (40, 50) and padded.pad_divisor == 32
    raw = ProcessorSpec({**DPT_PROCESSOR, "do_rescale": False})
    assert raw.value_scale == 255.0
    with pytest.raises(ValueError, match="unsupported size"):
        ProcessorSpec({"size": {"longest": 3}})


@pytest.mark.usefixtures("offline")
def test_padding_is_cropped_back(dpt_dir: Path, tmp_path: Path) -> None:
    padded_dir = tmp_path / "padded"
    padded_dir.mkdir()
    for name in ("model.safetensors", "config.json"):
        (padded_dir / name).write_bytes((dpt_dir / name).read_bytes())
    processor = {**DPT_PROCESSOR, "size": {"height": 48, "width": 48}, "do_pad": True,
                 "size_divisor": 64}
    (padded_dir / "preprocessor_config.json").write_text(json.dumps(processor))
    estimator = HFDepth(padded_dir)
    inputs, padding = estimator.preprocess(torch.rand(1, 3, 20, 20))
    assert inputs.shape[-2:] == (64, 64) and padding == (8, 8, 8, 8)
    assert estimator(torch.rand(1, 3, 20, 20)).depth.shape == (1, 1, 20, 20)


@pytest.mark.usefixtures("offline")
def test_missing_files_are_named(depth_anything_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="directory not found.*save_pretrained"):
        HFDepth(tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match="config.json is missing"):
        HFDepth(tmp_path)
    partial = tmp_path / "partial"
    partial.mkdir()
    for name in ("config.json", "preprocessor_config.json"):
        (partial / name).write_bytes((depth_anything_dir / name).read_bytes())
    with pytest.raises(FileNotFoundError, match="no weights in"):
        HFDepth(partial)
    (partial / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(RuntimeError, match="model.safetensors corrupt"):
        HFDepth(partial)
    (partial / "preprocessor_config.json").write_text("{not json")
    with pytest.raises(RuntimeError, match="preprocessor_config.json as JSON"):
        HFDepth(partial)


def test_a_missing_transformers_names_the_extra(monkeypatch: pytest.MonkeyPatch,
                                                depth_anything_dir: Path) -> None:
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(ImportError, match=r"physlit-aug\[hf\]"):
        HFDepth(depth_anything_dir)


def test_importing_the_estimators_does_not_import_transformers() -> None:
    code = ("import sys, physlit_aug.estimators; "
            "sys.exit(1 if 'transformers' in sys.modules else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stdout + result.stderr
