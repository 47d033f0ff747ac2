"""Bundled networks: depth + normals (:class:`BundledDepth`) and intrinsic images
(:class:`BundledIntrinsics`).

Two small fully convolutional U-Nets (Ronneberger et al. 2015) trained by
``python -m training.train_estimators`` on the procedural rooms of :mod:`physlit_aug.scenes`
(plus procedural curved shapes) with heavy domain randomisation; their weights ship in
``physlit_aug/assets`` (``*.safetensors``, with ``bundled_estimators.json`` saying how they were
trained and what they scored on held-out scenes).

What they predict:

* the depth net (:func:`depth_net_config`): per pixel **log z-depth** (the scale is learned from
  rooms, so depth is roughly in metres indoors but *not* metric: ``is_metric=False``) **and
  camera-frame normals** (unit, facing the camera). Normals are predicted directly rather than
  differentiated from the predicted depth: that is far more robust (a depth error of a few
  percent is a normal error of tens of degrees once differentiated).
* the intrinsics net (:func:`intrinsic_net_config`): one encoder, two decoders: **albedo** (3
  channels, linear, in [0, 1]) and **shading** (1 channel of log luminance shading plus a smooth
  3-channel tint of luminance 1), from the sRGB image and the normals.

The nets never run at the working resolution itself: their first convolution halves it and the
heads predict at half (depth, normals, albedo) or a quarter (shading) of it, which keeps them
fast on a CPU.

Inference runs the nets at a bounded working resolution (short side
:data:`WORKING_SHORT_SIDE`, long side at most :data:`MAX_ASPECT` times that, both multiples of
:data:`SIZE_MULTIPLE`) and upsamples: network memory is bounded by that size (about 25 MB of
activations per image in float32, processed in chunks of ``batch_size`` images) whatever the
input; only the output maps have the input's size. Albedo gets its high-frequency detail back
from the full-resolution image (detail transfer, Petschnigg et al. 2004), then the shading is
refined with the albedo fixed (:func:`refine_shading`: a few Jacobi iterations of
geometry-weighted smoothness at the net's resolution, the seed's section 5.2).

References:
    O. Ronneberger, P. Fischer, T. Brox, "U-Net: Convolutional Networks for Biomedical Image
    Segmentation", MICCAI 2015.
    D. Eigen, C. Puhrsch, R. Fergus, "Depth Map Prediction from a Single Image using a Multi-Scale
    Deep Network", NIPS 2014 (log depth, scale-invariant loss).
    W. Liu, A. Rabinovich, A. Berg, "ParseNet: Looking Wider to See Better", 2015 (global context).
    G. Petschnigg et al., "Digital Photography with Flash and No-Flash Image Pairs", SIGGRAPH 2004
    (detail transfer).
    Z. Farbman et al., "Edge-Preserving Decompositions for Multi-Scale Tone and Detail
    Manipulation", SIGGRAPH 2008 (weighted least squares smoothing).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug import checks
from physlit_aug.estimators.base import (
    IDENTITY_HASH_CHARS,
    DepthPrediction,
    EstimatorNotAvailableError,
    check_intrinsics,
    settings_hash,
    sha256_file,
    tensor_hash,
)
from physlit_aug.estimators.nets import (
    EPS,
    FACING_COSINE,
    LOG_DEPTH_RANGE,
    LOG_SHADING_RANGE,
    RAY_CHANNELS,
    SKY_HEAD,
    UNet,
    UNetConfig,
    _dot,
    camera_rays,
    decode_geometry,
    decode_intrinsics,
    depth_net_config,
    depth_net_input,
    face_camera,
    intrinsic_net_config,
    normalize_input,
    ray_channels,
    unit_vectors,
)
from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov, resize_intrinsics

VERSION = "1"
"""Code version in the identities; bump when the output for the same weights could change."""

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
DEPTH_WEIGHTS_FILE = "bundled_depth.safetensors"
INTRINSICS_WEIGHTS_FILE = "bundled_intrinsics.safetensors"
MANIFEST_FILE = "bundled_estimators.json"
TRAIN_COMMAND = ("python -m training.train_estimators --config training/configs/estimators.yaml, "
                 "then --config training/configs/estimators_pairs.yaml --init-from "
                 "physlit_aug/assets")
WEIGHTS_FORMAT = "physlit_aug.bundled/1"
"""``format`` entry of the safetensors metadata of a bundled weight file."""

WORKING_SHORT_SIDE = 128
"""Short side (pixels) of the working resolution the nets run at."""
DEPTH_SHORT_SIDE = 96
"""Short side of the depth net's second, coarser pass, which gives the depth (the first gives
the normals and the sky). The net learned from crops of 48-86% of a scene's short side, so a
whole scene seen at 96 pixels has the context of its training; on the path-traced tuning split
it lowers the depth error and raises the relight's PSNR, while normals are better at 128
(``benchmarks/results/estimators_phase7.md``)."""
MAX_ASPECT = 2.0
"""The long side of the working resolution is at most this times the short side."""
SIZE_MULTIPLE = 32
"""Working sizes are multiples of this (up to five stride-2 levels)."""
MIN_INPUT_SIZE = 8
"""Images with a side below this many pixels are refused (too little to estimate from)."""
DEFAULT_BATCH_SIZE = 16
"""Images per network call (bounds memory for large batches)."""

SKY_THRESHOLD = 0.9
"""A pixel shows no surface (sky, void) where the sky head's probability exceeds this. A surface
marked as sky is not relit at all, which costs more than a missed sky: on the path-traced eval
split 0.9 marks 26% of the sky at a precision of 100% (0.5: 45% at 67%, which cost the indoor
scenes 0.1 dB; ``benchmarks/results/estimators_phase5.md``)."""

FACING_MARGIN = 0.05
"""Facing margin at the net's resolution: larger than the ray change across a bilinear
upsampling footprint (``sqrt(2)`` net pixels, 0.026 rad for a 64-px-wide output at 60 deg)."""

DETAIL_RATIO_RANGE = (0.5, 2.0)
"""Bounds of the full-resolution detail ratio transferred to the albedo."""
REFINE_ITERATIONS = 8
REFINE_SMOOTHNESS = 2.0
"""Weight of the geometry-weighted smoothness relative to the data term in the refinement."""
REFINE_NORMAL_SIGMA = 0.02
"""Neighbour weight ``exp(-(1 - n_p . n_q) / sigma)``: a 20 degree crease weighs 0.05."""
REFINE_LOW_CONFIDENCE = 0.1
"""Data weight of clipped or nearly black pixels in the refinement (they say little about S)."""
CLIPPED_SRGB = 0.99
DARK_LINEAR = 0.002


class BundledWeightsError(EstimatorNotAvailableError):
    """A bundled weight file is missing, unreadable or does not match the network."""


# --- refinement ----------------------------------------------------------------------------------


def _neighbour_weights(normals: Tensor, sigma: float) -> list[Tensor]:
    """Weights ``(B,1,H,W)`` toward the up, down, left and right neighbours (replicated border)."""
    padded = F.pad(normals, (1, 1, 1, 1), mode="replicate")
    height, width = normals.shape[-2:]
    out = []
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        neighbour = padded[:, :, dy:dy + height, dx:dx + width]
        cosine = _dot(normals, neighbour)
        out.append(torch.exp(-(1.0 - cosine).clamp_min(0.0) / sigma))
    return out


def refine_shading(image_linear: Tensor, albedo: Tensor, log_shading: Tensor, tint: Tensor,
                   normals: Tensor, iterations: int = REFINE_ITERATIONS,
                   smoothness: float = REFINE_SMOOTHNESS,
                   normal_sigma: float = REFINE_NORMAL_SIGMA,
                   confidence: Tensor | None = None) -> Tensor:
    """Refine log luminance shading with the albedo fixed: geometry-weighted smoothness.

    Minimises ``sum_p w_p (s_p - t_p)^2 + lambda sum_{p~q} w_pq (s_p - s_q)^2`` over the log
    shading ``s``, where ``t = log(<I, g> / <g, g>)`` with ``g = albedo * tint`` is the per-pixel
    least-squares log shading given the fixed albedo (``I ~ g exp(s)``), ``w_p`` the data
    confidence and ``w_pq = exp(-(1 - n_p . n_q) / sigma)`` over 4-neighbours, by ``iterations``
    Jacobi sweeps started from the network's ``log_shading`` (Farbman et al. 2008's weighted least
    squares with geometric instead of luminance edge weights).

    Args:
        image_linear: ``(B,3,H,W)`` linear RGB image.
        albedo: ``(B,3,H,W)`` fixed albedo.
        log_shading: ``(B,1,H,W)`` initial log luminance shading.
        tint: ``(B,3,H,W)`` shading tint (luminance 1).
        normals: ``(B,3,H,W)`` unit normals (edge weights).
        iterations: Jacobi sweeps.
        smoothness: ``lambda``.
        normal_sigma: ``sigma`` of the neighbour weights.
        confidence: ``(B,1,H,W)`` data weights ``w_p`` (default ones).

    Returns:
        ``(B,1,H,W)`` refined log shading.

    Example:
        >>> I = torch.full((1, 3, 4, 4), 0.25); A = torch.full((1, 3, 4, 4), 0.5)
        >>> n = torch.zeros(1, 3, 4, 4); n[:, 2] = -1
        >>> s = refine_shading(I, A, torch.zeros(1, 1, 4, 4), torch.ones(1, 3, 4, 4), n,
        ...                    iterations=200)
        >>> round(s.exp().mean().item(), 4)  # the exact I / A
        0.5
    """
    guide = albedo * tint
    target = _dot(image_linear, guide) / _dot(guide, guide).clamp_min(EPS)
    target = target.clamp_min(EPS).log().clamp(*LOG_SHADING_RANGE)
    data = torch.ones_like(log_shading) if confidence is None else confidence
    weights = [w * smoothness for w in _neighbour_weights(normals, normal_sigma)]
    denominator = data + sum(weights)
    height, width = log_shading.shape[-2:]
    s = log_shading
    for _ in range(iterations):
        padded = F.pad(s, (1, 1, 1, 1), mode="replicate")
        neighbours = (padded[:, :, 0:height, 1:width + 1], padded[:, :, 2:height + 2, 1:width + 1],
                      padded[:, :, 1:height + 1, 0:width], padded[:, :, 1:height + 1, 2:width + 2])
        numerator = data * target
        for w, value in zip(weights, neighbours, strict=True):
            numerator = numerator + w * value
        s = numerator / denominator
    return s


def refinement_confidence(image_srgb: Tensor, image_linear: Tensor) -> Tensor:
    """Data weights of :func:`refine_shading`: low where clipped or nearly black, else 1.

    Example:
        >>> refinement_confidence(torch.ones(1, 3, 1, 1), torch.ones(1, 3, 1, 1)) < 1
        tensor([[[[True]]]])
    """
    clipped = image_srgb.amax(dim=1, keepdim=True) >= CLIPPED_SRGB
    dark = luminance(image_linear) <= DARK_LINEAR
    low = torch.full_like(image_linear[:, :1], REFINE_LOW_CONFIDENCE)
    return torch.where(clipped | dark, low, torch.ones_like(low))


def transfer_detail(albedo_up: Tensor, image_linear: Tensor, image_low_up: Tensor) -> Tensor:
    """Give an upsampled albedo the image's full-resolution detail: ``A * I / up(down(I))``.

    The ratio is bounded by :data:`DETAIL_RATIO_RANGE` and the result clamped to [0, 1]
    (Petschnigg et al. 2004, detail transfer).

    Example:
        >>> a = torch.full((1, 3, 2, 2), 0.25)
        >>> detail = transfer_detail(a, torch.full_like(a, 0.2), torch.full_like(a, 0.1))
        >>> round(detail.mean().item(), 4)
        0.5
    """
    ratio = (image_linear + EPS) / (image_low_up + EPS)
    return (albedo_up * ratio.clamp(*DETAIL_RATIO_RANGE)).clamp(0.0, 1.0)


# --- working resolution and weights ---------------------------------------------------------------


def working_size(height: int, width: int, short_side: int = WORKING_SHORT_SIDE) -> tuple[int, int]:
    """Working resolution for an ``(H, W)`` image: short side ``short_side``, aspect kept up to
    :data:`MAX_ASPECT`, both multiples of :data:`SIZE_MULTIPLE`.

    Example:
        >>> working_size(480, 640), working_size(1000, 100), working_size(256, 256)
        ((128, 160), (256, 128), (128, 128))
    """
    def snap(x: float) -> int:
        return max(SIZE_MULTIPLE, round(x / SIZE_MULTIPLE) * SIZE_MULTIPLE)

    aspect = min(max(height, width) / min(height, width), MAX_ASPECT)
    short, long = snap(short_side), snap(short_side * aspect)
    return (short, long) if height <= width else (long, short)


def resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize (antialiased when shrinking); identity when the size already matches."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    shrinking = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=shrinking)


def _not_available(path: Path, problem: str) -> BundledWeightsError:
    return BundledWeightsError(
        f"bundled estimator weights {path} {problem}. They ship with physlit_aug in "
        f"physlit_aug/assets/; reinstall the package, or regenerate them from a source checkout "
        f"with `{TRAIN_COMMAND}` (writes {DEPTH_WEIGHTS_FILE}, {INTRINSICS_WEIGHTS_FILE} and "
        f"{MANIFEST_FILE}); or use another estimator (depth='midas:...'/'hf:...', "
        f"intrinsics='retinex').")


def save_net(net: UNet, path: str | Path, extra: dict[str, str] | None = None) -> None:
    """Write a net's weights (float16) and architecture as safetensors (no code, no pickle)."""
    from safetensors.torch import save

    from physlit_aug.io import atomic_write_bytes

    metadata = {"format": WEIGHTS_FORMAT, "config": net.config.to_json(), **(extra or {})}
    # float16 storage halves the files; inference runs in float32 (the loader converts).
    state = {k: (v.half() if v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in net.state_dict().items()}
    # atomic, with the umask's mode (safetensors' save_file creates files 0600)
    atomic_write_bytes(path, save(state, metadata=metadata))


def load_net(path: str | Path) -> UNet:
    """Read a net written by :func:`save_net`; a clear :class:`BundledWeightsError` otherwise."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise _not_available(path, "are missing")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = handle.metadata() or {}
            state = {key: handle.get_tensor(key) for key in handle.keys()}
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    except Exception as error:  # safetensors raises several types for a damaged file
        raise _not_available(path, f"are corrupt or not a safetensors file ({error})") from None
    if metadata.get("format") != WEIGHTS_FORMAT or "config" not in metadata:
        raise _not_available(path, f"have no {WEIGHTS_FORMAT!r} metadata (not a bundled weight "
                                   "file)")
    try:
        net = UNet(UNetConfig.from_json(metadata["config"]))
        net.load_state_dict(state, strict=True)
    except (KeyError, ValueError, RuntimeError, TypeError) as error:
        raise _not_available(path, f"do not match the network ({error})") from None
    return net.eval()


def _resolve_weights(weights: str | Path | None, default_name: str) -> Path:
    if weights is None or str(weights) == "":
        return ASSETS_DIR / default_name
    path = Path(weights)
    return path / default_name if path.is_dir() else path


def _check_finite(name: str, value: Tensor) -> None:
    """``checks.check_finite``, after a cheap test: a sum is finite iff every (bounded) value is
    (inputs here are images and unit vectors, far from overflowing a float sum)."""
    if not bool(torch.isfinite(value.sum())):
        checks.check_finite(name, value)


def _check_image(name: str, image: object) -> Tensor:
    image = checks.check_tensor(name, image)
    checks.check_floating(name, image)
    checks.check_shape(name, image, ("B", 3, "H", "W"))
    _check_finite(name, image)
    if min(image.shape[-2:]) < MIN_INPUT_SIZE:
        raise ValueError(f"{name} is {tuple(image.shape[-2:])} pixels; the bundled estimators need "
                         f"at least {MIN_INPUT_SIZE} pixels on each side (resize it up first)")
    return image


class _BundledNet:
    """Shared plumbing: weights, device placement, chunked batches, identity."""

    kind = ""

    def __init__(self, weights: str | Path | None, default_name: str,
                 device: torch.device | str | None, batch_size: int,
                 short_side: int, net: UNet | None) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if short_side < SIZE_MULTIPLE:
            raise ValueError(f"short_side must be >= {SIZE_MULTIPLE}, got {short_side}")
        self.weights_path: Path | None = None
        if net is None:
            self.weights_path = _resolve_weights(weights, default_name)
            net = load_net(self.weights_path)
        self.net = net
        self.device = None if device is None else torch.device(device)
        if self.device is not None:
            self.net.to(self.device)
        self.batch_size = batch_size
        self.short_side = short_side
        self._identity: str | None = None

    def _settings(self) -> dict[str, Any]:
        return {"short_side": self.short_side}

    @property
    def identity(self) -> str:
        """``bundled-<kind>:v<VERSION>:<weights sha256>:<settings hash>`` (hash computed once)."""
        if self._identity is None:
            if self.weights_path is not None:
                digest = sha256_file(self.weights_path)[:IDENTITY_HASH_CHARS]
            else:  # an in-memory net (training): hash its current parameters
                # (flattened: base.tensor_hash cannot view 0-d tensors such as BN counters)
                digest = tensor_hash(*(v.reshape(-1) for v in self.net.state_dict().values()))
            self._identity = (f"bundled-{self.kind}:v{VERSION}:{digest}:"
                              f"{settings_hash(self._settings())}")
        return self._identity

    def _net_on(self, device: torch.device) -> UNet:
        target = self.device or device
        if next(self.net.parameters()).device != target:
            self.net.to(target)
        return self.net


class BundledDepth(_BundledNet):
    """Depth and camera-frame normals from the bundled depth net (:func:`depth_net_config`).

    Args:
        weights: a ``.safetensors`` file or a folder holding :data:`DEPTH_WEIGHTS_FILE`
            (default: the bundled asset). ``"bundled:/path"`` in the registry passes it.
        device: where the net runs; ``None`` follows the input (results are on the input's
            device either way).
        fov_deg: horizontal field of view used to make the normals face the camera (the
            prediction's ``K`` is ``None``, so callers assume :data:`DEFAULT_FOV_DEG` too).
        batch_size: images per network call.
        short_side: short side of the working resolution (the normals and the sky).
        net: an already built net (training and evaluation); ``weights`` is then not read and
            the identity hashes the net's current parameters.
        depth_short_side: short side of a second pass that gives the depth
            (:data:`DEPTH_SHORT_SIDE`); ``None`` or ``short_side``: one pass gives everything.

    The prediction: ``depth`` ``(B,1,H,W)`` > 0 in approximate metres for indoor scenes (not
    metric, ``is_metric=False``), ``normals`` ``(B,3,H,W)`` unit and facing the camera, ``K=None``.

    Raises:
        BundledWeightsError: missing or corrupt weight file (the message names it and how to
            regenerate it).
    """

    kind = "depth"
    takes_camera = True
    """``__call__`` accepts the image's intrinsics ``K`` (see :class:`~physlit_aug.estimators.
    base.DepthEstimator`)."""

    def __init__(self, weights: str | Path | None = None,
                 device: torch.device | str | None = None, fov_deg: float = DEFAULT_FOV_DEG,
                 batch_size: int = DEFAULT_BATCH_SIZE,
                 short_side: int = WORKING_SHORT_SIDE, net: UNet | None = None,
                 depth_short_side: int | None = DEPTH_SHORT_SIDE) -> None:
        if not 0.0 < float(fov_deg) < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        if depth_short_side is not None and depth_short_side < SIZE_MULTIPLE:
            raise ValueError(f"depth_short_side must be >= {SIZE_MULTIPLE} or None, got "
                             f"{depth_short_side}")
        self.fov_deg = float(fov_deg)
        self.depth_short_side = depth_short_side
        self._ray_cache: tuple[tuple[int, int, str], Tensor] | None = None
        super().__init__(weights, DEPTH_WEIGHTS_FILE, device, batch_size, short_side, net)

    def _settings(self) -> dict[str, Any]:
        settings: dict[str, Any] = {"short_side": self.short_side, "fov_deg": self.fov_deg}
        if self.depth_short_side not in (None, self.short_side):
            settings["depth_short_side"] = self.depth_short_side
        return settings

    def _rays(self, height: int, width: int, device: torch.device) -> Tensor:
        """Unit viewing rays ``(1,3,H,W)`` of the assumed camera (cached for the last size)."""
        key = (height, width, str(device))
        if self._ray_cache is None or self._ray_cache[0] != key:
            K = intrinsics_from_fov(self.fov_deg, height, width, device=device,
                                    dtype=torch.float32)
            self._ray_cache = (key, camera_rays(K, height, width))
        return self._ray_cache[1]

    @torch.no_grad()
    def _predict(self, image: Tensor, K: Tensor | None = None
                 ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Log depth, camera-facing normals (half the working resolution) and the sky logit
        (a quarter of it; None without a sky head), float32. ``K`` ``(B,3,3)``: the camera of
        ``image`` (None: the assumed :attr:`fov_deg`)."""
        net = self._net_on(image.device)
        size_in = (image.shape[-2], image.shape[-1])

        def camera(size: tuple[int, int], device: torch.device) -> Tensor:
            if K is None:
                return intrinsics_from_fov(self.fov_deg, *size, device=device,
                                           dtype=torch.float32)
            return resize_intrinsics(K.to(device=device, dtype=torch.float32), size_in, size)

        def run(short_side: int) -> dict[str, Tensor]:
            size = working_size(*size_in, short_side)
            x = resize(image.float(), size).to(next(net.parameters()).device)
            return net(depth_net_input(net, x, ray_channels(camera(size, x.device), *size)))

        heads = run(self.short_side)
        log_depth, normals = decode_geometry(heads["geometry"])
        out_size = (normals.shape[-2], normals.shape[-1])
        if self.depth_short_side not in (None, self.short_side):
            coarse, _ = decode_geometry(run(self.depth_short_side)["geometry"])
            log_depth = resize(coarse, out_size)
        rays = (self._rays(*out_size, normals.device) if K is None
                else camera_rays(camera(out_size, normals.device), *out_size))
        normals = face_camera(normals, rays, FACING_MARGIN)
        sky = heads.get(SKY_HEAD)
        return (log_depth.to(image.device), normals.to(image.device),
                None if sky is None else sky.to(image.device))

    def predict_working(self, image: Tensor, K: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Log depth and camera-facing normals at the net's output resolution (half the working
        resolution), float32.

        The normals face the camera with a margin (:data:`FACING_MARGIN`) so that bilinear
        upsampling keeps them facing: each upsampled normal is a convex combination of net
        normals whose rays differ from its own by less than the margin.
        """
        log_depth, normals, _ = self._predict(image, K)
        return log_depth, normals

    def __call__(self, image: Tensor, K: Tensor | None = None) -> DepthPrediction:
        """``image`` ``(B,3,H,W)`` sRGB in [0, 1] -> :class:`DepthPrediction` at ``(H, W)``;
        with a sky head its ``mask`` is ``False`` where the image shows no surface (sky or
        void: probability above :data:`SKY_THRESHOLD`), which relights leave as they are.

        ``K`` ``(B,3,3)`` or ``(3,3)``: the camera of ``image`` where it is known (the net then
        sees its rays instead of the assumed :attr:`fov_deg`'s, and the normals face them);
        :func:`~physlit_aug.estimators.estimate` passes the caller's ``K`` or ``fov_deg``."""
        image = _check_image("image", image)
        height, width = image.shape[-2:]
        cameras: list[Tensor | None] = [None] * image.shape[0]
        if K is not None:
            cameras = list(check_intrinsics("K", K, image.shape[0]).expand(
                image.shape[0], 3, 3).to(image.device).unbind(0))
        depths, normals_out, masks = [], [], []
        # Logits are upsampled: the sky's boundary is where they cross the threshold's logit.
        sky_logit = math.log(SKY_THRESHOLD / (1.0 - SKY_THRESHOLD))
        for start in range(0, image.shape[0], self.batch_size):
            chunk = image[start:start + self.batch_size]
            chunk_K = None if K is None else torch.stack(cameras[start:start + len(chunk)])
            log_depth, normals, sky = self._predict(chunk.clamp(0.0, 1.0), chunk_K)
            shrinking = height < normals.shape[-2] or width < normals.shape[-1]
            both = resize(torch.cat([log_depth, normals], dim=1), (height, width))
            depths.append(both[:, :1].exp())
            normals = unit_vectors(both[:, 1:])
            if shrinking:  # a wide antialiasing filter: check facing at the output rays
                rays = (self._rays(height, width, image.device) if chunk_K is None
                        else camera_rays(chunk_K.float(), height, width))
                normals = face_camera(normals, rays)
            normals_out.append(normals)
            if sky is not None:
                masks.append(resize(sky, (height, width)) <= sky_logit)
        return DepthPrediction(depth=torch.cat(depths).to(image.dtype),
                               normals=torch.cat(normals_out).to(image.dtype), K=None,
                               is_metric=False, mask=torch.cat(masks) if masks else None)


class BundledIntrinsics(_BundledNet):
    """Albedo and shading from the bundled intrinsics net, then the refinement with albedo fixed.

    Args:
        weights: a ``.safetensors`` file or a folder holding :data:`INTRINSICS_WEIGHTS_FILE`.
        device: where the net runs (``None``: the input's device).
        tinted: return 3-channel (tinted) shading; ``False`` gives luminance shading ``(B,1,H,W)``
            and the illuminant colour ends up in the albedo.
        refine_iterations: Jacobi sweeps of :func:`refine_shading` (0 disables the refinement).
        smoothness: its ``lambda``.
        batch_size: images per network call.
        short_side: short side of the working resolution.
        net: an already built net (training and evaluation), as for :class:`BundledDepth`.

    ``__call__(image, normals)`` returns albedo ``(B,3,H,W)`` in [0, 1] and shading ``(B,3,H,W)``
    (``(B,1,H,W)`` untinted) ``>= 0`` in linear RGB, with ``albedo * shading ~
    srgb_to_linear(image)`` (exact up to clipping and what the refinement smooths away). With
    ``normals=None`` the net sees flat normals (it was trained with that dropout) and the
    refinement is unweighted.
    """

    kind = "intrinsics"

    def __init__(self, weights: str | Path | None = None,
                 device: torch.device | str | None = None, tinted: bool = True,
                 refine_iterations: int = REFINE_ITERATIONS,
                 smoothness: float = REFINE_SMOOTHNESS, batch_size: int = DEFAULT_BATCH_SIZE,
                 short_side: int = WORKING_SHORT_SIDE, net: UNet | None = None) -> None:
        if refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {refine_iterations}")
        if smoothness < 0:
            raise ValueError(f"smoothness must be >= 0, got {smoothness}")
        self.tinted = bool(tinted)
        self.refine_iterations = int(refine_iterations)
        self.smoothness = float(smoothness)
        super().__init__(weights, INTRINSICS_WEIGHTS_FILE, device, batch_size, short_side, net)

    def _settings(self) -> dict[str, Any]:
        return {"short_side": self.short_side, "tinted": self.tinted,
                "refine_iterations": self.refine_iterations, "smoothness": self.smoothness}

    @torch.no_grad()
    def predict_working(self, image: Tensor, normals: Tensor
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The net at the working resolution; results at its albedo resolution (1/2 of it).

        Returns:
            ``(image_srgb, normals, albedo, log_shading, tint)``, all at the resolution of the
            albedo head (the shading head's quarter-resolution output upsampled bilinearly).
        """
        net = self._net_on(image.device)
        size = working_size(image.shape[-2], image.shape[-1], self.short_side)
        device = next(net.parameters()).device
        x = resize(image.float(), size).to(device)
        n = unit_vectors(resize(normals.float(), size).to(device))
        out = net(torch.cat([normalize_input(x), n], dim=1))
        albedo, log_shading, tint = decode_intrinsics(out["albedo"], out["shading"])
        half = (albedo.shape[-2], albedo.shape[-1])
        results = (resize(x, half), unit_vectors(resize(n, half)), albedo,
                   resize(log_shading, half), resize(tint, half))
        return tuple(r.to(image.device) for r in results)  # type: ignore[return-value]

    def __call__(self, image: Tensor, normals: Tensor | None) -> tuple[Tensor, Tensor]:
        """``image`` ``(B,3,H,W)`` sRGB, ``normals`` ``(B,3,H,W)`` or ``None`` -> (A, S)."""
        image = _check_image("image", image)
        batch, _, height, width = image.shape
        if normals is None:
            normals = torch.zeros_like(image)
            normals[:, 2] = -1.0
        else:
            checks.check_tensor("normals", normals)
            checks.check_shape("normals", normals, (batch, 3, height, width))
            _check_finite("normals", normals)
        albedos, shadings = [], []
        for image_chunk, normal_chunk in zip(image.split(self.batch_size),
                                             normals.split(self.batch_size), strict=True):
            albedo, shading = self._decompose(image_chunk.float().clamp(0.0, 1.0),
                                              normal_chunk.float())
            albedos.append(albedo)
            shadings.append(shading)
        return torch.cat(albedos).to(image.dtype), torch.cat(shadings).to(image.dtype)

    def _decompose(self, image: Tensor, normals: Tensor) -> tuple[Tensor, Tensor]:
        full = (image.shape[-2], image.shape[-1])
        srgb_w, normals_w, albedo_w, log_shading_w, tint_w = self.predict_working(image, normals)
        linear_w = srgb_to_linear(srgb_w)
        if not self.tinted:
            albedo_w = (albedo_w * tint_w).clamp(0.0, 1.0)
            tint_w = torch.ones_like(tint_w)
        if self.refine_iterations > 0:
            # At the net's resolution: shading is smooth, full-resolution detail is not needed.
            log_shading_w = refine_shading(linear_w, albedo_w, log_shading_w, tint_w, normals_w,
                                           self.refine_iterations, self.smoothness,
                                           confidence=refinement_confidence(srgb_w, linear_w))
        shading_w = log_shading_w.exp() * tint_w if self.tinted else log_shading_w.exp()
        if full == tuple(srgb_w.shape[-2:]):
            return albedo_w, shading_w
        linear = srgb_to_linear(image)
        albedo = transfer_detail(resize(albedo_w, full), linear, resize(linear_w, full))
        return albedo, resize(shading_w, full).clamp_min(0.0)


def bundled_manifest(assets_dir: str | Path | None = None) -> dict[str, Any]:
    """The training manifest of the bundled weights (data, steps, seed, metrics, config).

    Raises:
        BundledWeightsError: the manifest file is missing or not JSON.
    """
    path = Path(assets_dir or ASSETS_DIR) / MANIFEST_FILE
    if not path.is_file():
        raise _not_available(path, "(manifest) is missing")
    try:
        manifest: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise _not_available(path, f"(manifest) is not valid JSON ({error})") from None
    return manifest


__all__ = [
    "ASSETS_DIR",
    "DEPTH_WEIGHTS_FILE",
    "FACING_COSINE",
    "INTRINSICS_WEIGHTS_FILE",
    "LOG_DEPTH_RANGE",
    "LOG_SHADING_RANGE",
    "MANIFEST_FILE",
    "RAY_CHANNELS",
    "SKY_THRESHOLD",
    "BundledDepth",
    "BundledIntrinsics",
    "BundledWeightsError",
    "UNet",
    "UNetConfig",
    "bundled_manifest",
    "camera_rays",
    "decode_geometry",
    "decode_intrinsics",
    "depth_net_config",
    "depth_net_input",
    "face_camera",
    "intrinsic_net_config",
    "load_net",
    "normalize_input",
    "ray_channels",
    "refine_shading",
    "save_net",
    "transfer_detail",
    "unit_vectors",
    "working_size",
]
