"""``MiDaSDepth``: MiDaS / DPT monocular depth from a local ``torch.hub`` repository.

Nothing is downloaded. The model is built by the repository's own ``hubconf.py`` entry point
(``torch.hub.load(repo_dir, model_type, source="local", pretrained=False)``) and its weights are
read from a local checkpoint with ``torch.load(..., weights_only=True)`` (tensors only, no code
runs from the file). Get both with::

    git clone https://github.com/isl-org/MiDaS /path/to/MiDaS
    # then put e.g. dpt_hybrid_384.pt (from the MiDaS releases page) in /path/to/MiDaS/weights/

The MiDaS input transforms are re-implemented in torch (no OpenCV): resize keeping the aspect
ratio to a multiple of 32 near the network size (``"upper_bound"``: no side above it;
``"minimal"``: the scale closest to 1, as the MiDaS ``Resize`` transform does), bicubic, then
normalise with the model's mean and std. The network predicts affine-invariant inverse depth
(larger is closer) at that size; it is resized back bicubically and mapped to depth by
:func:`physlit_aug.physics.geometry.inverse_depth_to_depth`, which assumes that the scene spans
``[near, far]`` with its 2nd/98th inverse-depth percentiles at ``far``/``near`` and that the
output is affine in true inverse depth (MiDaS's training objective). Depth is therefore not
metric; its units are those of ``near``/``far``.

Reference:
    R. Ranftl et al., "Towards Robust Monocular Depth Estimation: Mixing Datasets for Zero-shot
    Cross-dataset Transfer", TPAMI 2022; R. Ranftl et al., "Vision Transformers for Dense
    Prediction" (DPT), ICCV 2021.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug.estimators.base import (
    IDENTITY_HASH_CHARS,
    DepthPrediction,
    settings_hash,
    sha256_file,
)
from physlit_aug.physics.geometry import inverse_depth_to_depth

VERSION = "1"
"""Code version in :attr:`MiDaSDepth.identity`; bump when preprocessing or conversion changes."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)
RESIZE_MODES = ("upper_bound", "lower_bound", "minimal")
DEFAULT_MODEL_TYPE = "DPT_Hybrid"
DEFAULT_NEAR = 1.0
DEFAULT_FAR = 10.0


@dataclass(frozen=True)
class MiDaSInput:
    """How a MiDaS model expects its input (the MiDaS ``run.py``/``hubconf`` transforms)."""

    checkpoint: str
    net_size: int
    resize_mode: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    keep_aspect_ratio: bool = True
    multiple: int = 32


MIDAS_MODELS: dict[str, MiDaSInput] = {
    "MiDaS_small": MiDaSInput("midas_v21_small_256.pt", 256, "upper_bound", IMAGENET_MEAN,
                              IMAGENET_STD),
    "MiDaS": MiDaSInput("midas_v21_384.pt", 384, "upper_bound", IMAGENET_MEAN, IMAGENET_STD),
    "DPT_Large": MiDaSInput("dpt_large_384.pt", 384, "minimal", HALF, HALF),
    "DPT_Hybrid": MiDaSInput("dpt_hybrid_384.pt", 384, "minimal", HALF, HALF),
    "DPT_BEiT_L_512": MiDaSInput("dpt_beit_large_512.pt", 512, "minimal", HALF, HALF),
    "DPT_BEiT_L_384": MiDaSInput("dpt_beit_large_384.pt", 384, "minimal", HALF, HALF),
    "DPT_BEiT_B_384": MiDaSInput("dpt_beit_base_384.pt", 384, "minimal", HALF, HALF),
    "DPT_SwinV2_L_384": MiDaSInput("dpt_swin2_large_384.pt", 384, "minimal", HALF, HALF, False),
    "DPT_SwinV2_B_384": MiDaSInput("dpt_swin2_base_384.pt", 384, "minimal", HALF, HALF, False),
    "DPT_SwinV2_T_256": MiDaSInput("dpt_swin2_tiny_256.pt", 256, "minimal", HALF, HALF, False),
    "DPT_Swin_L_384": MiDaSInput("dpt_swin_large_384.pt", 384, "minimal", HALF, HALF, False),
    "DPT_Next_ViT_L_384": MiDaSInput("dpt_next_vit_large_384.pt", 384, "minimal", HALF, HALF),
    "DPT_LeViT_224": MiDaSInput("dpt_levit_224.pt", 224, "minimal", HALF, HALF, False),
}
"""Entry points of the MiDaS v2.1/v3/v3.1 ``hubconf.py`` with their release checkpoint name and
input transform (network size, resize rule, normalisation; Swin and LeViT backbones take a square
input). Unknown model types need ``net_size``/``mean``/``std`` passed explicitly."""


def _to_multiple(value: float, multiple: int, rule: str) -> int:
    """``value`` rounded to a multiple of ``multiple`` (``floor``/``ceil``/``round``), >= it."""
    ratio = value / multiple
    steps = math.floor(ratio) if rule == "floor" else math.ceil(ratio) if rule == "ceil" \
        else round(ratio)
    return max(multiple, steps * multiple)


def midas_input_size(height: int, width: int, net_size: int, resize_mode: str = "minimal",
                     keep_aspect_ratio: bool = True, multiple: int = 32) -> tuple[int, int]:
    """Network input size for an ``(H, W)`` image, per the MiDaS ``Resize`` rules.

    With the per-axis scales ``s_h = N / H``, ``s_w = N / W`` (``N = net_size``) and
    ``keep_aspect_ratio``, one scale serves both axes: ``"upper_bound"`` takes the smaller (no
    side exceeds ``N``; sides floored to the multiple), ``"lower_bound"`` the larger (no side below
    ``N``; ceiled), ``"minimal"`` the one closer to 1 (rounded). Without it, ``(N, N)``.

    Example:
        >>> midas_input_size(480, 640, 384, "upper_bound"), midas_input_size(480, 640, 384)
        ((288, 384), (384, 512))
    """
    if resize_mode not in RESIZE_MODES:
        raise ValueError(f"resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
    if not keep_aspect_ratio:
        return _to_multiple(net_size, multiple, "round"), _to_multiple(net_size, multiple, "round")
    scale_h, scale_w = net_size / height, net_size / width
    if resize_mode == "upper_bound":
        scale, rule = min(scale_h, scale_w), "floor"
    elif resize_mode == "lower_bound":
        scale, rule = max(scale_h, scale_w), "ceil"
    else:
        scale = scale_h if abs(1 - scale_h) < abs(1 - scale_w) else scale_w
        rule = "round"
    return _to_multiple(scale * height, multiple, rule), _to_multiple(scale * width, multiple, rule)


def resize_image(image: Tensor, size: tuple[int, int]) -> Tensor:
    """Bicubic resize of an image batch in ``[0, 1]`` (antialiased when shrinking), clamped back
    to ``[0, 1]`` (bicubic overshoots at edges)."""
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    shrinking = size[0] < image.shape[-2] or size[1] < image.shape[-1]
    out = F.interpolate(image, size=size, mode="bicubic", align_corners=False,
                        antialias=shrinking)
    return out.clamp(0.0, 1.0)


def normalize_image(image: Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> Tensor:
    """``(image - mean) / std`` per channel.

    Example:
        >>> normalize_image(torch.full((1, 3, 1, 1), 0.5), HALF, HALF).flatten().tolist()
        [0.0, 0.0, 0.0]
    """
    mean_t = torch.tensor(mean, device=image.device, dtype=image.dtype).view(1, -1, 1, 1)
    std_t = torch.tensor(std, device=image.device, dtype=image.dtype).view(1, -1, 1, 1)
    return (image - mean_t) / std_t


def as_depth_map(prediction: object, batch: int, name: str) -> Tensor:
    """A network's raw depth output as ``(B,1,h,w)`` (accepts ``(B,h,w)`` and ``(B,1,h,w)``)."""
    if not isinstance(prediction, Tensor):
        raise TypeError(f"{name} must return a tensor, got {type(prediction).__name__}")
    if prediction.ndim == 3:
        prediction = prediction[:, None]
    if prediction.ndim != 4 or prediction.shape[:2] != (batch, 1):
        raise ValueError(f"{name} must return (B,H,W) or (B,1,H,W) with B={batch}, got "
                         f"{tuple(prediction.shape)}")
    return prediction


def load_state_dict_file(path: Path, how_to_get: str) -> dict[str, Tensor]:
    """Read a checkpoint of tensors only (``weights_only=True``); unwrap ``{"model": ...}`` /
    ``{"state_dict": ...}`` training checkpoints.

    Raises:
        FileNotFoundError: missing file (the message says how to get it).
        RuntimeError: unreadable or not a state dict (names the file).
    """
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}; {how_to_get}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise RuntimeError(f"could not read checkpoint {path} as a tensor state dict "
                           f"(corrupt or not a weights file?): {error}; {how_to_get}") from error
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise RuntimeError(f"checkpoint {path} does not hold a state dict of tensors; "
                           f"{how_to_get}")
    return state


class MiDaSDepth:
    """MiDaS / DPT depth through a local ``torch.hub`` repository and checkpoint.

    Args:
        repo_dir: directory with the repository's ``hubconf.py`` (a MiDaS clone).
        model_type: the hub entry point, e.g. ``"DPT_Hybrid"``, ``"MiDaS_small"``.
        checkpoint: the weights file; default ``repo_dir/weights/<release name>`` from
            :data:`MIDAS_MODELS`.
        near, far: the depth range assumed for the scene (see the module docstring).
        net_size, resize_mode, mean, std, keep_aspect_ratio, multiple: override the input
            transform of :data:`MIDAS_MODELS` (required for model types not listed there).

    Raises:
        FileNotFoundError: missing ``repo_dir``/``hubconf.py``/checkpoint (says how to get it).
        RuntimeError: a corrupt checkpoint or one that does not fit the model.

    The model runs on the device of the images it is called with, in float32.
    """

    def __init__(self, repo_dir: str | Path, model_type: str = DEFAULT_MODEL_TYPE,
                 checkpoint: str | Path | None = None, near: float = DEFAULT_NEAR,
                 far: float = DEFAULT_FAR, *, net_size: int | None = None,
                 resize_mode: str | None = None, mean: tuple[float, float, float] | None = None,
                 std: tuple[float, float, float] | None = None,
                 keep_aspect_ratio: bool | None = None, multiple: int | None = None) -> None:
        if not 0 < near < far:
            raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
        repo = Path(repo_dir).expanduser()
        get_repo = f"clone it with `git clone https://github.com/isl-org/MiDaS {repo}`"
        if not (repo / "hubconf.py").is_file():
            raise FileNotFoundError(f"MiDaS repository not found: {repo / 'hubconf.py'} is "
                                    f"missing; {get_repo}")
        known = MIDAS_MODELS.get(model_type)
        if known is None:
            if net_size is None or mean is None or std is None:
                raise ValueError(f"unknown MiDaS model_type {model_type!r}: pass net_size, mean "
                                 f"and std (known: {', '.join(MIDAS_MODELS)})")
            known = MiDaSInput("", net_size, "minimal", mean, std)
        overrides: dict[str, Any] = {
            "net_size": net_size, "resize_mode": resize_mode, "mean": mean, "std": std,
            "keep_aspect_ratio": keep_aspect_ratio, "multiple": multiple}
        self.spec = replace(known, **{k: v for k, v in overrides.items() if v is not None})
        if self.spec.resize_mode not in RESIZE_MODES:
            raise ValueError(f"resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
        if checkpoint is None:
            if not self.spec.checkpoint:
                raise ValueError(f"pass checkpoint= for model_type {model_type!r}")
            checkpoint = repo / "weights" / self.spec.checkpoint
        self.checkpoint = Path(checkpoint).expanduser()
        how_to_get = (f"download {self.checkpoint.name} from "
                      "https://github.com/isl-org/MiDaS/releases and pass its path as "
                      "checkpoint= (or put it in <repo_dir>/weights/)")
        state = load_state_dict_file(self.checkpoint, how_to_get)
        self.model = self._build(repo, model_type)
        try:
            self.model.load_state_dict(state, strict=True)
        except RuntimeError as error:
            raise RuntimeError(f"checkpoint {self.checkpoint} does not fit MiDaS model "
                               f"{model_type!r} from {repo}: {error}") from error
        self.model.eval().requires_grad_(False)
        self.repo_dir = repo
        self.model_type = model_type
        self.near = float(near)
        self.far = float(far)
        self._identity: str | None = None

    @staticmethod
    def _build(repo: Path, model_type: str) -> nn.Module:
        try:
            model: Any = torch.hub.load(str(repo), model_type, source="local", pretrained=False)
        except (RuntimeError, ImportError) as error:
            raise RuntimeError(f"could not build MiDaS model {model_type!r} from "
                               f"{repo / 'hubconf.py'}: {error}") from error
        if not isinstance(model, nn.Module):
            raise TypeError(f"{repo}/hubconf.py:{model_type} returned {type(model).__name__}, "
                            "expected a torch.nn.Module")
        return model

    @property
    def identity(self) -> str:
        """``midas/<model_type>@v<VERSION>:<checkpoint sha256>:<settings hash>`` (the checkpoint
        is hashed on first access)."""
        if self._identity is None:
            weights = sha256_file(self.checkpoint)[:IDENTITY_HASH_CHARS]
            settings = settings_hash({"spec": self.spec, "near": self.near, "far": self.far})
            self._identity = f"midas/{self.model_type}@v{VERSION}:{weights}:{settings}"
        return self._identity

    def preprocess(self, image: Tensor) -> Tensor:
        """sRGB ``(B,3,H,W)`` in ``[0, 1]`` -> normalised network input ``(B,3,h,w)``."""
        spec = self.spec
        size = midas_input_size(image.shape[-2], image.shape[-1], spec.net_size,
                                spec.resize_mode, spec.keep_aspect_ratio, spec.multiple)
        return normalize_image(resize_image(image, size), spec.mean, spec.std)

    @torch.no_grad()
    def __call__(self, image: Tensor) -> DepthPrediction:
        """Depth ``(B,1,H,W)`` in ``[near, far]`` for ``image`` ``(B,3,H,W)`` sRGB in [0, 1]."""
        batch, _, height, width = image.shape
        model = self.model.to(image.device)
        inputs = self.preprocess(image.float())
        raw = as_depth_map(model(inputs), batch, f"MiDaS model {self.model_type}")
        inverse = F.interpolate(raw.float(), size=(height, width), mode="bicubic",
                                align_corners=False)
        depth = inverse_depth_to_depth(inverse, near=self.near, far=self.far)
        return DepthPrediction(depth=depth.to(image.dtype), is_metric=False)
