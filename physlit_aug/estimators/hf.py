"""``HFDepth``: Depth Anything (V1/V2), DPT and other ``transformers`` depth models, from a local
directory (the optional extra ``hf``: ``pip install 'physlit-aug[hf]'``).

Nothing is downloaded: the model is read with ``AutoModelForDepthEstimation.from_pretrained(
model_dir, local_files_only=True)``. Get a model directory once, on a machine with network::

    from transformers import AutoModelForDepthEstimation, AutoImageProcessor
    name = "depth-anything/Depth-Anything-V2-Small-hf"
    AutoModelForDepthEstimation.from_pretrained(name).save_pretrained("/models/da2-small")
    AutoImageProcessor.from_pretrained(name).save_pretrained("/models/da2-small")

Preprocessing is our own torch code driven by the directory's ``preprocessor_config.json``
(``size``, ``keep_aspect_ratio``, ``ensure_multiple_of``, ``resample``, ``do_rescale``/
``rescale_factor``, ``image_mean``/``image_std``, ``do_pad``/``size_divisor``), following the
DPT image processor's rules, so that no PIL conversion sits in the hot path and batches stay on
their device. Resampling uses torch's bilinear/bicubic (PIL's filters differ slightly).

Output conversion: Depth Anything (relative) and DPT predict affine-invariant inverse depth
(disparity, larger is closer) and are mapped to depth with
:func:`physlit_aug.physics.geometry.inverse_depth_to_depth` under the same assumptions as
:mod:`physlit_aug.estimators.midas` (scene spans ``[near, far]``, robust percentiles).
Metric models (Depth Anything with ``depth_estimation_type="metric"``, ZoeDepth, GLPN,
Depth Pro) predict depth in metres, which is used as is (``is_metric=True``).

Reference:
    L. Yang et al., "Depth Anything V2", NeurIPS 2024; R. Ranftl et al., "Vision Transformers
    for Dense Prediction", ICCV 2021.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug.estimators.base import (
    HASH_CHUNK_BYTES,
    IDENTITY_HASH_CHARS,
    DepthPrediction,
    settings_hash,
)
from physlit_aug.estimators.midas import as_depth_map, normalize_image
from physlit_aug.physics.geometry import inverse_depth_to_depth

VERSION = "1"
"""Code version in :attr:`HFDepth.identity`; bump when preprocessing or conversion changes."""

CONFIG_FILE = "config.json"
PREPROCESSOR_FILE = "preprocessor_config.json"
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
                "pytorch_model.bin.index.json")
METRIC_MODEL_TYPES = ("zoedepth", "glpn", "depth_pro")
"""``config.model_type`` values whose ``predicted_depth`` is metric depth."""

OUTPUT_KINDS = ("auto", "relative_inverse", "metric")
MIN_METRIC_DEPTH = 1e-3
"""Metric predictions are clamped below at this depth (a sigmoid head can output 0)."""

IMAGENET_STANDARD = (0.5, 0.5, 0.5)
"""``transformers``' default mean/std of the DPT image processor."""

_PIL_RESAMPLE_TO_TORCH = {0: "nearest", 1: "bicubic", 2: "bilinear", 3: "bicubic",
                          4: "bilinear", 5: "bilinear"}
"""PIL filter codes (NEAREST, LANCZOS, BILINEAR, BICUBIC, BOX, HAMMING) -> closest torch mode."""

HOW_TO_GET = ("save a model directory once with AutoModelForDepthEstimation.from_pretrained(name)"
              ".save_pretrained(dir) and AutoImageProcessor.from_pretrained(name)"
              ".save_pretrained(dir), e.g. name='depth-anything/Depth-Anything-V2-Small-hf'")


def _import_auto_model() -> Any:
    try:
        from transformers import AutoModelForDepthEstimation
    except ImportError as error:
        raise ImportError("HFDepth needs the optional dependency 'transformers' (the 'hf' "
                          "extra): pip install 'physlit-aug[hf]'") from error
    return AutoModelForDepthEstimation


class ProcessorSpec:
    """The fields of a ``preprocessor_config.json`` that shape the network input."""

    def __init__(self, config: dict[str, Any]) -> None:
        self.do_resize = bool(config.get("do_resize", True))
        size = config.get("size", {"height": 384, "width": 384})
        if isinstance(size, int):
            size = {"height": size, "width": size}
        if "height" in size and "width" in size:
            self.height, self.width = int(size["height"]), int(size["width"])
            self.shortest_edge: int | None = None
        elif "shortest_edge" in size:
            self.height = self.width = 0
            self.shortest_edge = int(size["shortest_edge"])
        else:
            raise ValueError(f"{PREPROCESSOR_FILE}: unsupported size {size!r}")
        self.keep_aspect_ratio = bool(config.get("keep_aspect_ratio", False))
        self.multiple = int(config.get("ensure_multiple_of") or 1)
        self.mode = _PIL_RESAMPLE_TO_TORCH.get(int(config.get("resample", 3)), "bicubic")
        rescale = float(config.get("rescale_factor", 1.0 / 255.0))
        # Our images are pixel / 255; the processor multiplies pixels by rescale_factor.
        self.value_scale = 255.0 * rescale if config.get("do_rescale", True) else 255.0
        self.do_normalize = bool(config.get("do_normalize", True))
        self.mean = tuple(float(v) for v in config.get("image_mean", IMAGENET_STANDARD))
        self.std = tuple(float(v) for v in config.get("image_std", IMAGENET_STANDARD))
        self.pad_divisor = int(config.get("size_divisor") or 1) if config.get("do_pad") else 1

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """Resized size per the DPT image processor (scale closest to 1 keeps the aspect).

        Example:
            >>> spec = ProcessorSpec({"size": {"height": 518, "width": 518},
            ...                       "keep_aspect_ratio": True, "ensure_multiple_of": 14})
            >>> spec.input_size(480, 640)
            (518, 686)
        """
        if not self.do_resize:
            return height, width
        if self.shortest_edge is not None:
            scale = self.shortest_edge / min(height, width)
            scale_h = scale_w = scale
        else:
            scale_h, scale_w = self.height / height, self.width / width
            if self.keep_aspect_ratio:
                if abs(1 - scale_w) < abs(1 - scale_h):
                    scale_h = scale_w
                else:
                    scale_w = scale_h
        multiple = self.multiple
        return (max(multiple, round(scale_h * height / multiple) * multiple),
                max(multiple, round(scale_w * width / multiple) * multiple))


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; {HOW_TO_GET}")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise RuntimeError(f"could not read {path} as JSON (corrupt?): {error}") from error
    if not isinstance(data, dict):
        raise RuntimeError(f"{path} must hold a JSON object")
    return data


def _center_pad(image: Tensor, divisor: int) -> tuple[Tensor, tuple[int, int, int, int]]:
    """Zero-pad ``(B,C,h,w)`` symmetrically to multiples of ``divisor`` (as DPT's ``do_pad``)."""
    height, width = image.shape[-2:]
    pad_h = math.ceil(height / divisor) * divisor - height
    pad_w = math.ceil(width / divisor) * divisor - width
    top, left = pad_h // 2, pad_w // 2
    padding = (left, pad_w - left, top, pad_h - top)
    return F.pad(image, padding), padding


class HFDepth:
    """A ``transformers`` depth model from a local directory.

    Args:
        model_dir: directory with ``config.json``, the weights (``model.safetensors`` or
            ``pytorch_model.bin``) and ``preprocessor_config.json``.
        near, far: depth range assumed for relative models (see the module docstring).
        output: ``"auto"`` (from the config), ``"relative_inverse"`` or ``"metric"``.

    Raises:
        FileNotFoundError: a missing directory or file (the message names it and says how to
            get it). ImportError: ``transformers`` is not installed.
        RuntimeError: the model cannot be loaded from the files.

    The model runs on the device of the images it is called with, in float32.
    """

    def __init__(self, model_dir: str | Path, near: float = 1.0, far: float = 10.0,
                 output: str = "auto") -> None:
        if not 0 < near < far:
            raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
        if output not in OUTPUT_KINDS:
            raise ValueError(f"output must be one of {OUTPUT_KINDS}, got {output!r}")
        directory = Path(model_dir).expanduser()
        if not directory.is_dir():
            raise FileNotFoundError(f"HF model directory not found: {directory}; {HOW_TO_GET}")
        config = _read_json(directory / CONFIG_FILE)
        self.processor = ProcessorSpec(_read_json(directory / PREPROCESSOR_FILE))
        weights = [directory / name for name in WEIGHT_FILES if (directory / name).is_file()]
        if not weights:
            raise FileNotFoundError(f"no weights in {directory} (expected one of "
                                    f"{', '.join(WEIGHT_FILES)}); {HOW_TO_GET}")
        auto_model = _import_auto_model()
        try:
            model = auto_model.from_pretrained(str(directory), local_files_only=True)
        except Exception as error:
            raise RuntimeError(f"could not load a depth model from {directory} "
                               f"({', '.join(p.name for p in weights)} corrupt or not matching "
                               f"{CONFIG_FILE}?): {error}") from error
        if not isinstance(model, nn.Module):
            raise TypeError(f"{directory} did not load as a torch model")
        self.model: nn.Module = model.float().eval().requires_grad_(False)
        self.model_type = str(config.get("model_type", "unknown"))
        if output == "auto":
            metric = (self.model_type in METRIC_MODEL_TYPES
                      or config.get("depth_estimation_type") == "metric")
            output = "metric" if metric else "relative_inverse"
        self.output = output
        self.model_dir = directory
        self.near = float(near)
        self.far = float(far)
        self._files = [directory / CONFIG_FILE, directory / PREPROCESSOR_FILE, *weights]
        self._identity: str | None = None

    @property
    def identity(self) -> str:
        """``hf/<model_type>@v<VERSION>:<hash of config, processor and weights>:<settings>``."""
        if self._identity is None:
            digest = hashlib.sha256()
            for path in self._files:
                with open(path, "rb") as handle:
                    while chunk := handle.read(HASH_CHUNK_BYTES):
                        digest.update(chunk)
            settings = settings_hash({"near": self.near, "far": self.far, "output": self.output})
            self._identity = (f"hf/{self.model_type}@v{VERSION}:"
                              f"{digest.hexdigest()[:IDENTITY_HASH_CHARS]}:{settings}")
        return self._identity

    def preprocess(self, image: Tensor) -> tuple[Tensor, tuple[int, int, int, int]]:
        """sRGB ``(B,3,H,W)`` in [0, 1] -> network input and the padding applied (l, r, t, b)."""
        spec = self.processor
        size = spec.input_size(image.shape[-2], image.shape[-1])
        if size != tuple(image.shape[-2:]):
            shrinking = size[0] < image.shape[-2] or size[1] < image.shape[-1]
            antialias = shrinking and spec.mode in ("bilinear", "bicubic")
            image = F.interpolate(image, size=size, mode=spec.mode, antialias=antialias,
                                  **({} if spec.mode == "nearest" else {"align_corners": False}))
            image = image.clamp(0.0, 1.0)
        values = image * spec.value_scale
        if spec.do_normalize:
            values = normalize_image(values, spec.mean, spec.std)
        if spec.pad_divisor > 1:
            return _center_pad(values, spec.pad_divisor)
        return values, (0, 0, 0, 0)

    @torch.no_grad()
    def __call__(self, image: Tensor) -> DepthPrediction:
        """Depth ``(B,1,H,W)`` for ``image`` ``(B,3,H,W)`` sRGB in [0, 1]."""
        batch, _, height, width = image.shape
        model = self.model.to(image.device)
        inputs, (left, right, top, bottom) = self.preprocess(image.float())
        outputs = model(pixel_values=inputs)
        raw = as_depth_map(outputs.predicted_depth, batch, f"HF model in {self.model_dir}")
        if left or right or top or bottom:
            # The prediction may have another size than the input: crop proportionally.
            in_h, in_w = inputs.shape[-2:]
            out_h, out_w = raw.shape[-2:]
            y0, y1 = round(top * out_h / in_h), out_h - round(bottom * out_h / in_h)
            x0, x1 = round(left * out_w / in_w), out_w - round(right * out_w / in_w)
            raw = raw[..., y0:y1, x0:x1]
        raw = F.interpolate(raw.float(), size=(height, width), mode="bicubic",
                            align_corners=False)
        if self.output == "metric":
            depth = raw.clamp_min(MIN_METRIC_DEPTH)
        else:
            depth = inverse_depth_to_depth(raw, near=self.near, far=self.far)
        return DepthPrediction(depth=depth.to(image.dtype), is_metric=self.output == "metric")
