"""Light-conditioned direction banks in W+ and their checkpoint format.

A bank holds ``K`` directions made of coarse-layer offsets ``D_k^c (L_c, w_dim)`` and mid-layer
offsets ``D_k^f (L_f, w_dim)`` placed on configured W+ layer ranges, zeros elsewhere. A light
encoder maps SH lighting ``L (B,9,3)`` to weights ``w(L)`` over the ``K`` directions and

    Delta W+(L) = sum_k w_k(L) [D_k^c || D_k^f || 0],      W+_alpha = W+_base + alpha Delta W+(L)

(the seed document, Sec. 5.5; single fixed directions as in StyLitGAN are the one-hot case).

Three choices are recorded with the bank (``encoder`` in the metadata):

* ``weighting``: ``"softmax"`` (a convex combination of the directions) or ``"linear"`` (any
  ``w(L)`` in ``R^K``, as the seed writes it: edits can be stronger than one direction, or
  negative along one).
* ``condition``: what ``L`` is. ``"lighting"``: the target's SH environment. ``"change"``: the
  change of the *whole* lighting seen from the scene's centre, target minus the image's own
  (:func:`lighting_change`: lamps and sun projected as distant lights), so the encoder learns a
  relative operator and knows where added light comes from; such a bank also carries
  ``condition_prior``, the distribution of changes it was trained on, which the latent mode
  samples. ``"shading"``: that change followed by where a physics relighting of the image
  changes it (:func:`shading_change`), so the encoder sees what the edit must do in this
  image; the latent mode follows a physics relighting of each image.
* ``weights_per``: ``"direction"`` (one weight per direction, the seed's ``w(L) in R^K``) or
  ``"layer"`` (one weight per direction and W+ layer of the bank, ``w(L) in R^{K x n}``: the
  coarse and mid parts of a direction, and each layer within them, are mixed separately,
  a basis of ``K n`` single-layer offsets). A single direction ``k`` is the whole
  ``[D_k^c || D_k^f]`` either way.

File format: ``name.safetensors`` (the tensors) + ``name.json``::

    {"format": "physlit_aug.direction_bank", "format_version": 3,
     "generator": {"sha256", "num_ws", "w_dim", "z_dim", "img_resolution", "img_channels"},
     "num_directions": K, "num_ws", "w_dim", "coarse_layers": [start, stop],
     "mid_layers": [start, stop],
     "encoder": {"hidden_features": H, "weighting": "softmax"|"linear",
                 "condition": "lighting"|"change"|"shading",
                 "weights_per": "direction"|"layer"},
     "training": {...}, "metrics": {...}, "source": {...}, "lighting_prior": {...},
     "condition_prior": {...}, "weights_sha256": "..."}

Version 1 files (written before ``weighting``, ``condition`` and ``condition_prior`` existed) are
read as ``"softmax"`` and ``"lighting"`` banks, version 2 files (before ``weights_per``) as
``"direction"`` banks; readers of an older version refuse newer files rather than misread them.

Loading with ``generator=G`` refuses a bank whose recorded generator differs from ``G``.

References:
    A. Bhattad, D. A. Forsyth et al., "StyLitGAN: Image-Based Relighting via Latent Control",
    CVPR 2024 (W+ relighting directions).
    Y. Shen, B. Zhou, "Closed-Form Factorization of Latent Semantics in GANs", CVPR 2021
    (per-layer latent directions).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug import checks
from physlit_aug.latent.loaders import (
    CheckpointError,
    check_keys,
    load_tensors,
    read_json,
    save_tensors_atomic,
    sidecar_path,
    state_dict_sha256,
    write_json_atomic,
)
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting, lighting_as_sh
from physlit_aug.physics.sh import SH_COEFFICIENTS

BANK_FORMAT = "physlit_aug.direction_bank"
BANK_FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
SH_FEATURES = SH_COEFFICIENTS * 3
DEFAULT_HIDDEN_FEATURES = 64
DEFAULT_INIT_STD = 0.01
DEFAULT_COARSE_STOP = 4  # W+ layers 0..3: the 4x4 and 8x8 blocks (layout, light placement)
DEFAULT_MID_STOP = 8
WEIGHTINGS = ("softmax", "linear")
CONDITIONS = ("lighting", "change", "shading")
SHADING_GRID = 4
"""A ``"shading"`` bank reads the target's change of log linear RGB averaged over this grid."""
LOG_EPS = 1e-3
"""Added to linear RGB before the logarithm of :func:`shading_change`."""
WEIGHTS_PER = ("direction", "layer")
IDENTITY_KEYS = ("sha256", "num_ws", "w_dim", "z_dim", "img_resolution", "img_channels")

LayerRange = tuple[int, int]


def generator_identity(G: Generator) -> dict[str, Any]:
    """What a direction bank must match: weight hash and the W+ / image geometry of ``G``.

    Returns:
        ``{"sha256", "num_ws", "w_dim", "z_dim", "img_resolution", "img_channels"}``; ``sha256`` is
        :func:`~physlit_aug.latent.loaders.state_dict_sha256` of all parameters and buffers.

    Example:
        >>> G = Generator(8, 0, 8, 8, 3, mapping_kwargs={"num_layers": 1})
        >>> sorted(generator_identity(G))[:3], generator_identity(G)["num_ws"]
        (['img_channels', 'img_resolution', 'num_ws'], 4)
    """
    return {"sha256": state_dict_sha256(G.state_dict()), "num_ws": G.num_ws, "w_dim": G.w_dim,
            "z_dim": G.z_dim, "img_resolution": G.img_resolution,
            "img_channels": G.img_channels}


def default_layer_ranges(num_ws: int) -> tuple[LayerRange, LayerRange]:
    """Coarse ``[0, 4)`` and mid ``[4, 8)`` W+ layers, clipped to ``num_ws``.

    Example:
        >>> default_layer_ranges(14), default_layer_ranges(6)
        (((0, 4), (4, 8)), ((0, 4), (4, 6)))
    """
    coarse_stop = min(DEFAULT_COARSE_STOP, num_ws)
    return (0, coarse_stop), (coarse_stop, min(DEFAULT_MID_STOP, num_ws))


def _describe(identity: Mapping[str, Any] | None) -> str:
    if identity is None:
        return "an unspecified generator"
    sha = identity.get("sha256")
    return (f"generator sha256={sha[:12] + '...' if isinstance(sha, str) else None} "
            f"(num_ws={identity.get('num_ws')}, w_dim={identity.get('w_dim')}, "
            f"resolution={identity.get('img_resolution')})")


def scene_centre(depth: Tensor, K: Tensor) -> Tensor:
    """Mean camera-frame point ``(B,3)`` of each depth map ``(B,1,H,W)`` with intrinsics ``K``.

    Example:
        >>> K = torch.tensor([[[2.0, 0.0, 1.5], [0.0, 2.0, 1.5], [0.0, 0.0, 1.0]]])
        >>> scene_centre(torch.full((1, 1, 4, 4), 3.0), K).tolist()
        [[0.0, 0.0, 3.0]]
    """
    return depth_to_points(depth, K).flatten(2).mean(2)


def lighting_change(target: Lighting, own: Lighting, centre: Tensor) -> Tensor:
    """SH change ``(B,9,3)`` from ``own`` to ``target`` lighting, each whole lighting seen from
    ``centre (B,3)`` (:func:`~physlit_aug.physics.lights.lighting_as_sh`): what a ``"change"``
    bank is conditioned on.

    Example:
        >>> own = Lighting(sh=torch.zeros(1, 9, 3))
        >>> brighter = Lighting(sh=torch.ones(1, 9, 3))
        >>> lighting_change(brighter, own, torch.zeros(1, 3)).sum().item()
        27.0
    """
    return lighting_as_sh(target, centre) - lighting_as_sh(own.to(target.sh.device,
                                                                  target.sh.dtype), centre)


def shading_change(image: Tensor, relit: Tensor, grid: int = SHADING_GRID) -> Tensor:
    """Where and how the light changes from ``image`` to ``relit`` (sRGB ``(B,3,H,W)``): the log
    ratio of their linear RGB, ``log(relit + eps) - log(image + eps)`` (``eps``:
    :data:`LOG_EPS`), averaged over a ``grid x grid`` grid of cells -> ``(B, 3 grid^2)``. Over
    a fixed scene the ratio is the ratio of shadings (the albedo cancels).

    Example:
        >>> image = torch.full((1, 3, 8, 8), 0.5)
        >>> shading_change(image, image).abs().max().item(), shading_change(image, image).shape
        (0.0, torch.Size([1, 48]))
    """
    ratio = (torch.log(srgb_to_linear(relit.clamp(0.0, 1.0)) + LOG_EPS)
             - torch.log(srgb_to_linear(image.clamp(0.0, 1.0)) + LOG_EPS))
    return F.adaptive_avg_pool2d(ratio, grid).flatten(1)


class DirectionBank(nn.Module):
    """``K`` light directions in W+ (coarse + mid layers) and a light encoder over them.

    Args:
        num_directions: ``K``.
        num_ws: W+ layers of the generator.
        w_dim: width of ``w``.
        coarse_layers: ``(start, stop)`` W+ layers of the coarse offsets (default ``(0, 4)``).
        mid_layers: ``(start, stop)`` of the mid offsets (default ``(4, 8)``), disjoint from
            the coarse range.
        hidden_features: width of the encoder's two hidden layers.
        init_std: standard deviation of the initial offsets.
        generator: optional identity dict (:func:`generator_identity`) the bank belongs to.
        training: JSON-serialisable training configuration, saved with the bank.
        metrics: JSON-serialisable evaluation results, saved with the bank.
        source: JSON-serialisable provenance (e.g. an imported StyLitGAN file).
        lighting_prior: JSON-serialisable distribution of SH lighting learnt with the bank
            (``{"kind": "gaussian_sh", "mean": [27], "cholesky": [27][27], ...}``: the SH
            coefficients the trainer's light encoder ``g(z)`` produces), or empty.
        weighting: ``"softmax"`` or ``"linear"`` weights ``w(L)`` (module docstring).
        condition: ``"lighting"`` (target SH), ``"change"`` (:func:`lighting_change`) or
            ``"shading"`` (that change and :func:`shading_change`; :meth:`condition_of`).
        condition_prior: for a ``"change"`` bank, the distribution of the changes it was trained
            on (same form as ``lighting_prior``), or empty.
        weights_per: ``"direction"`` or ``"layer"`` (one weight per direction and each of the
            bank's ``bank_layers`` W+ layers; module docstring).

    Parameters: ``coarse (K, L_c, w_dim)``, ``mid (K, L_f, w_dim)``, ``encoder.*``.

    Example:
        >>> bank = DirectionBank(3, num_ws=10, w_dim=16)
        >>> bank.apply(torch.zeros(2, 10, 16), torch.zeros(2, 9, 3), alpha=1.0).shape
        torch.Size([2, 10, 16])
    """

    def __init__(self, num_directions: int, num_ws: int, w_dim: int,
                 coarse_layers: LayerRange | None = None, mid_layers: LayerRange | None = None,
                 hidden_features: int = DEFAULT_HIDDEN_FEATURES,
                 init_std: float = DEFAULT_INIT_STD, generator: Mapping[str, Any] | None = None,
                 training: Mapping[str, Any] | None = None,
                 metrics: Mapping[str, Any] | None = None,
                 source: Mapping[str, Any] | None = None,
                 lighting_prior: Mapping[str, Any] | None = None,
                 weighting: str = "softmax", condition: str = "lighting",
                 condition_prior: Mapping[str, Any] | None = None,
                 weights_per: str = "direction") -> None:
        super().__init__()
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        if weights_per not in WEIGHTS_PER:
            raise ValueError(f"weights_per must be one of {WEIGHTS_PER}, got {weights_per!r}")
        if condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
        if num_directions < 1 or num_ws < 1 or w_dim < 1 or hidden_features < 1:
            raise ValueError("num_directions, num_ws, w_dim and hidden_features must be >= 1, "
                             f"got {num_directions}, {num_ws}, {w_dim}, {hidden_features}")
        default_coarse, default_mid = default_layer_ranges(num_ws)
        coarse = tuple(coarse_layers) if coarse_layers is not None else default_coarse
        mid = tuple(mid_layers) if mid_layers is not None else default_mid
        for name, (start, stop) in (("coarse_layers", coarse), ("mid_layers", mid)):
            if not 0 <= start <= stop <= num_ws:
                raise ValueError(f"{name} must satisfy 0 <= start <= stop <= num_ws={num_ws}, "
                                 f"got {(start, stop)}")
        if max(coarse[0], mid[0]) < min(coarse[1], mid[1]):
            raise ValueError(f"coarse_layers {coarse} and mid_layers {mid} overlap")
        self.num_directions = num_directions
        self.num_ws = num_ws
        self.w_dim = w_dim
        self.coarse_layers: LayerRange = (int(coarse[0]), int(coarse[1]))
        self.mid_layers: LayerRange = (int(mid[0]), int(mid[1]))
        self.hidden_features = hidden_features
        self.coarse = nn.Parameter(torch.randn(num_directions, coarse[1] - coarse[0], w_dim)
                                   * init_std)
        self.mid = nn.Parameter(torch.randn(num_directions, mid[1] - mid[0], w_dim) * init_std)
        self.weights_per = weights_per
        self.bank_layers = (coarse[1] - coarse[0]) + (mid[1] - mid[0])
        per_direction = self.bank_layers if weights_per == "layer" else 1
        self.condition = condition
        self.encoder = nn.Sequential(
            nn.Linear(self.condition_features, hidden_features), nn.SiLU(),
            nn.Linear(hidden_features, hidden_features), nn.SiLU(),
            nn.Linear(hidden_features, num_directions * per_direction))
        self.generator_identity = dict(generator) if generator is not None else None
        self.training_config: dict[str, Any] = dict(training or {})
        self.metrics: dict[str, Any] = dict(metrics or {})
        self.source: dict[str, Any] = dict(source or {})
        self.lighting_prior: dict[str, Any] = dict(lighting_prior or {})
        self.weighting = weighting
        self.condition_prior: dict[str, Any] = dict(condition_prior or {})

    # ---------------------------------------------------------------------------------------

    def directions(self) -> Tensor:
        """The full offsets ``[D^c || D^f || 0]`` laid on W+: ``(K, num_ws, w_dim)``."""
        full = self.coarse.new_zeros(self.num_directions, self.num_ws, self.w_dim)
        full[:, self.coarse_layers[0]:self.coarse_layers[1]] = self.coarse
        full[:, self.mid_layers[0]:self.mid_layers[1]] = self.mid
        return full

    @property
    def condition_features(self) -> int:
        """Numbers the encoder reads: the 27 SH coefficients, and for a ``"shading"`` bank the
        :func:`shading_change` after them."""
        return SH_FEATURES + (3 * SHADING_GRID ** 2 if self.condition == "shading" else 0)

    def light_weights(self, sh: Tensor) -> Tensor:
        """Weights over the ``K`` directions from the bank's condition (:meth:`condition_of`:
        SH ``(B,9,3)``, or ``(B, condition_features)`` for a ``"shading"`` bank) -> ``(B,K)``, or
        ``(B,K,n)`` for a bank with ``weights_per="layer"`` (one weight per direction and W+
        layer of the bank's ``n`` layers): softmax over the directions or linear (the bank's
        ``weighting``)."""
        sh = checks.check_tensor("sh", sh)
        checks.check_floating("sh", sh)
        if self.condition == "shading":
            checks.check_shape("sh", sh, ("B", self.condition_features))
        else:
            checks.check_shape("sh", sh, ("B", SH_COEFFICIENTS, 3))
        weights = self.encoder(sh.to(self.coarse.dtype).flatten(1))
        if self.weights_per == "layer":
            weights = weights.view(-1, self.num_directions, self.bank_layers)
        return F.softmax(weights, dim=1) if self.weighting == "softmax" else weights

    def combine(self, weights: Tensor) -> Tensor:
        """``Delta W+ (B, num_ws, w_dim)`` of weights ``(B,K)`` (each direction whole) or
        ``(B,K,n)`` (per direction and bank layer, as :meth:`light_weights` gives them)."""
        if weights.ndim == 2:
            return torch.einsum("bk,klc->blc", weights, self.directions())
        if weights.shape[1:] != (self.num_directions, self.bank_layers):
            raise ValueError(f"per-layer weights must have shape (B, {self.num_directions}, "
                             f"{self.bank_layers}), got {tuple(weights.shape)}")
        (c0, c1), (m0, m1) = self.coarse_layers, self.mid_layers
        coarse = torch.einsum("bkl,klc->blc", weights[:, :, :c1 - c0], self.coarse)
        mid = torch.einsum("bkl,klc->blc", weights[:, :, c1 - c0:], self.mid)
        full = coarse.new_zeros(coarse.shape[0], self.num_ws, self.w_dim)
        full[:, c0:c1] = coarse
        full[:, m0:m1] = mid
        return full

    def condition_of(self, target: Lighting, own: Lighting | None = None,
                     centre: Tensor | None = None, image: Tensor | None = None,
                     relit: Tensor | None = None) -> Tensor:
        """What this bank is conditioned on for a relighting from ``own`` to ``target``:
        ``target.sh`` (``"lighting"``), :func:`lighting_change` (``"change"``, which needs
        ``own`` and the scenes' ``centre (B,3)``, e.g. :func:`scene_centre`), or that change
        flattened, followed by :func:`shading_change` from ``image`` to its physics relighting
        ``relit`` (``"shading"``: ``(B, condition_features)``)."""
        if self.condition == "lighting":
            return target.sh
        if own is None or centre is None:
            raise TypeError("a bank conditioned on the lighting change needs the image's own "
                            "lighting and the scene centre (own=, centre=)")
        change = lighting_change(target, own, centre)
        if self.condition == "change":
            return change
        if image is None or relit is None:
            raise TypeError("a bank conditioned on the shading change needs the image and its "
                            "physics relighting (image=, relit=)")
        return torch.cat([change.flatten(1), shading_change(image, relit).to(change)], 1)

    def _weights(self, lighting_or_k: Lighting | Tensor | int) -> Tensor:
        if isinstance(lighting_or_k, Lighting):
            if self.condition == "shading":
                raise TypeError("a bank conditioned on the shading change reads "
                                "condition_of(target, own, centre, image=, relit=), not a Lighting")
            return self.light_weights(lighting_or_k.sh.to(self.coarse.device))
        if isinstance(lighting_or_k, bool):
            raise TypeError("lighting_or_k must be a Lighting, an SH tensor or a direction index, "
                            "got bool")
        if isinstance(lighting_or_k, int):
            index = torch.tensor([lighting_or_k], device=self.coarse.device)
        else:
            value = checks.check_tensor("lighting_or_k", lighting_or_k)
            if value.is_floating_point():
                return self.light_weights(value)
            if value.ndim > 1:
                raise ValueError(f"direction indices must have shape (B,), got "
                                 f"{tuple(value.shape)}")
            index = value.reshape(-1).to(self.coarse.device)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= self.num_directions):
            raise ValueError(f"direction index must lie in [0, {self.num_directions}), got "
                             f"{index.tolist()}")
        return F.one_hot(index.long(), self.num_directions).to(self.coarse.dtype)

    def delta(self, lighting_or_k: Lighting | Tensor | int) -> Tensor:
        """``Delta W+``: ``(B, num_ws, w_dim)`` (``B = 1`` for a single index)."""
        return self.combine(self._weights(lighting_or_k))

    def apply(self, ws: Tensor,  # type: ignore[override]
              lighting_or_k: Lighting | Tensor | int | None = None,
              alpha: float | Tensor = 1.0) -> Tensor:
        """Edited latents ``ws + alpha * Delta W+(lighting_or_k)``.

        This name shadows ``nn.Module.apply(fn)``; called with a single function (as a parent
        module's ``apply`` does for its children) it still behaves like ``nn.Module.apply``.

        Args:
            ws: ``(B, num_ws, w_dim)`` base latents.
            lighting_or_k: a :class:`~physlit_aug.physics.lights.Lighting`, SH coefficients
                ``(B,9,3)`` (light-conditioned weights), a direction index ``k`` or indices
                ``(B,)`` (one direction per sample).
            alpha: edit strength, a float or ``(B,)``.

        Returns:
            ``(B, num_ws, w_dim)`` in the dtype of ``ws``.
        """
        if callable(ws) and not isinstance(ws, Tensor):
            return super().apply(ws)
        ws = checks.check_tensor("ws", ws)
        checks.check_floating("ws", ws)
        checks.check_shape("ws", ws, ("B", self.num_ws, self.w_dim))
        if lighting_or_k is None:
            raise TypeError("apply needs lighting_or_k: a Lighting, SH (B,9,3) or an index")
        delta = self.delta(lighting_or_k).to(ws.dtype)
        if delta.shape[0] not in (1, ws.shape[0]):
            raise ValueError(f"lighting_or_k gives {delta.shape[0]} edits for {ws.shape[0]} "
                             "latents")
        strength = torch.as_tensor(alpha, dtype=ws.dtype, device=ws.device)
        if strength.ndim not in (0, 1) or (strength.ndim == 1
                                            and strength.shape[0] not in (1, ws.shape[0])):
            raise ValueError(f"alpha must be a float or have shape ({ws.shape[0]},), got "
                             f"{tuple(strength.shape)}")
        return ws + strength.reshape(-1, 1, 1) * delta

    def forward(self, ws: Tensor, lighting_or_k: Lighting | Tensor | int,
                alpha: float | Tensor = 1.0) -> Tensor:
        """Same as :meth:`apply`."""
        return self.apply(ws, lighting_or_k, alpha)

    # ---------------------------------------------------------------------------------------

    def bind(self, G: Generator) -> DirectionBank:
        """Record ``G``'s identity (after checking its W+ shape); returns ``self``."""
        if (G.num_ws, G.w_dim) != (self.num_ws, self.w_dim):
            raise ValueError(f"bank has W+ shape ({self.num_ws}, {self.w_dim}), generator has "
                             f"({G.num_ws}, {G.w_dim})")
        self.generator_identity = generator_identity(G)
        return self

    def metadata(self) -> dict[str, Any]:
        """The JSON metadata written next to the tensors."""
        return {"format": BANK_FORMAT, "format_version": BANK_FORMAT_VERSION,
                "generator": self.generator_identity, "num_directions": self.num_directions,
                "num_ws": self.num_ws, "w_dim": self.w_dim,
                "coarse_layers": list(self.coarse_layers), "mid_layers": list(self.mid_layers),
                "encoder": {"hidden_features": self.hidden_features,
                            "weighting": self.weighting, "condition": self.condition,
                            "weights_per": self.weights_per},
                "training": self.training_config, "metrics": self.metrics, "source": self.source,
                "lighting_prior": self.lighting_prior, "condition_prior": self.condition_prior,
                "weights_sha256": state_dict_sha256(self.state_dict())}

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``path`` (``.safetensors``) and its ``.json``; returns the JSON path."""
        path = Path(path)
        if path.suffix != ".safetensors":
            raise ValueError(f"a direction bank must be written to a .safetensors file, got {path}")
        meta = self.metadata()
        json.dumps(meta, allow_nan=False)  # fail on non-JSON metrics before writing anything
        save_tensors_atomic(path, self.state_dict())
        write_json_atomic(sidecar_path(path), meta)
        return sidecar_path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str], generator: Generator | None = None,
             device: torch.device | str = "cpu") -> DirectionBank:
        """Read a bank written by :meth:`save`.

        Args:
            path: the ``.safetensors`` file (its ``.json`` beside it).
            generator: when given, the bank must have been made for it: equal weight hash (if the
                bank records one) and equal ``num_ws``, ``w_dim``, ``img_resolution``.
            device: where to put the bank.

        Raises:
            CheckpointError: missing/truncated/corrupt files, unknown metadata keys, a format
                version we do not read, weights that do not match their metadata, or a bank
                made for another generator (the message names both).
        """
        path = Path(path)
        json_path = sidecar_path(path)
        meta = read_json(json_path, f"metadata of the direction bank {path.name}")
        required = {"format", "format_version", "generator", "num_directions", "num_ws", "w_dim",
                    "coarse_layers", "mid_layers", "encoder", "weights_sha256"}
        check_keys(meta, required, {"training", "metrics", "source", "lighting_prior",
                                    "condition_prior"}, json_path)
        if meta["format"] != BANK_FORMAT or meta["format_version"] not in READABLE_VERSIONS:
            readable = ", ".join(map(str, READABLE_VERSIONS[:-1]))
            raise CheckpointError(f"{json_path}: format {meta['format']!r} version "
                                  f"{meta['format_version']!r}; expected {BANK_FORMAT!r} version "
                                  f"{readable} or {READABLE_VERSIONS[-1]}")
        if generator is not None:
            actual = generator_identity(generator)
            _check_identity(meta["generator"], actual, path)
            if (meta["num_ws"], meta["w_dim"]) != (actual["num_ws"], actual["w_dim"]):
                raise CheckpointError(f"{path}: direction bank has W+ shape num_ws="
                                      f"{meta['num_ws']}, w_dim={meta['w_dim']}; the given "
                                      f"generator has num_ws={actual['num_ws']}, "
                                      f"w_dim={actual['w_dim']}")
        try:
            bank = cls(int(meta["num_directions"]), int(meta["num_ws"]), int(meta["w_dim"]),
                       coarse_layers=_layer_range(meta["coarse_layers"]),
                       mid_layers=_layer_range(meta["mid_layers"]),
                       hidden_features=int(meta["encoder"]["hidden_features"]),
                       generator=meta["generator"], training=meta.get("training"),
                       metrics=meta.get("metrics"), source=meta.get("source"),
                       lighting_prior=meta.get("lighting_prior"),
                       weighting=str(meta["encoder"].get("weighting", "softmax")),
                       condition=str(meta["encoder"].get("condition", "lighting")),
                       condition_prior=meta.get("condition_prior"),
                       weights_per=str(meta["encoder"].get("weights_per", "direction")))
        except (TypeError, ValueError, KeyError, AttributeError) as error:
            raise CheckpointError(f"{json_path}: invalid bank metadata ({error})") from error
        state = load_tensors(path, "direction bank tensors")
        if state_dict_sha256(state) != meta["weights_sha256"]:
            raise CheckpointError(f"{path}: tensors hash {state_dict_sha256(state)[:12]}... "
                                  f"differs from {meta['weights_sha256'][:12]}... recorded in "
                                  f"{json_path}; the two files do not belong together")
        expected = {k: tuple(v.shape) for k, v in bank.state_dict().items()}
        found = {k: tuple(v.shape) for k, v in state.items()}
        if expected != found:
            raise CheckpointError(f"{path}: tensors {found} do not match the metadata, which "
                                  f"expects {expected}")
        bank.load_state_dict(state, strict=True)
        return bank.to(device)

    @classmethod
    def from_stylitgan(cls, path: str | os.PathLike[str], generator: Generator | None = None,
                       coarse_layers: LayerRange | None = None,
                       mid_layers: LayerRange | None = None,
                       hidden_features: int = DEFAULT_HIDDEN_FEATURES) -> DirectionBank:
        """Import StyLitGAN's direction file (e.g. ``stylitgan_directions_7.npy``) as a bank.

        The file holds ``K`` full W+ offsets, ``(K, num_ws, w_dim)``; they are split onto the
        coarse and mid ranges, which must cover every non-zero layer (nothing is dropped
        silently). The default ranges are ``(0, 4)`` and ``(4, num_ws)``: all layers. The
        light encoder is untrained: use the bank with direction indices.

        Args:
            path: the ``.npy`` file (read with ``allow_pickle=False``).
            generator: optional generator; its ``num_ws``/``w_dim`` must match and its identity
                is recorded.
            coarse_layers: optional ``(start, stop)``.
            mid_layers: optional ``(start, stop)``.
            hidden_features: encoder width.

        Raises:
            CheckpointError: unreadable file, wrong shape or dtype, a generator with other
                ``num_ws``/``w_dim``, or non-zero offsets outside the ranges.
        """
        path = Path(path)
        try:
            array = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError) as error:
            raise CheckpointError(f"{path}: unreadable or truncated .npy ({error}); expected a "
                                  "(K, num_ws, w_dim) float array") from error
        if array.ndim != 3 or array.dtype.kind != "f" or 0 in array.shape:
            raise CheckpointError(f"{path}: array of shape {array.shape} and dtype {array.dtype}; "
                                  "expected StyLitGAN's (K, num_ws, w_dim) float directions")
        if not np.isfinite(array).all():
            raise CheckpointError(f"{path}: directions contain NaN/Inf")
        num_directions, num_ws, w_dim = (int(n) for n in array.shape)
        if generator is not None and (generator.num_ws, generator.w_dim) != (num_ws, w_dim):
            raise CheckpointError(f"{path}: directions of shape {array.shape} need a generator "
                                  f"with num_ws={num_ws}, w_dim={w_dim}; the given one has "
                                  f"num_ws={generator.num_ws}, w_dim={generator.w_dim}")
        coarse_stop = min(DEFAULT_COARSE_STOP, num_ws)
        coarse = coarse_layers if coarse_layers is not None else (0, coarse_stop)
        mid = mid_layers if mid_layers is not None else (coarse_stop, num_ws)
        try:
            bank = cls(num_directions, num_ws, w_dim, coarse, mid, hidden_features, init_std=0.0,
                       generator=generator_identity(generator) if generator is not None else None,
                       source={"kind": "stylitgan", "file": path.name,
                               "sha256": _file_sha256(path)})
        except ValueError as error:
            raise CheckpointError(f"{path}: {error}") from error
        covered = np.zeros(num_ws, dtype=bool)
        covered[bank.coarse_layers[0]:bank.coarse_layers[1]] = True
        covered[bank.mid_layers[0]:bank.mid_layers[1]] = True
        dropped = [i for i in range(num_ws) if not covered[i] and np.any(array[:, i] != 0)]
        if dropped:
            raise CheckpointError(f"{path}: W+ layers {dropped} hold non-zero offsets outside "
                                  f"coarse_layers={bank.coarse_layers} and "
                                  f"mid_layers={bank.mid_layers}; widen the ranges")
        values = torch.from_numpy(array.astype(np.float32))
        with torch.no_grad():
            bank.coarse.copy_(values[:, bank.coarse_layers[0]:bank.coarse_layers[1]])
            bank.mid.copy_(values[:, bank.mid_layers[0]:bank.mid_layers[1]])
        return bank


def _layer_range(value: object) -> LayerRange:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ValueError(f"a layer range must be [start, stop], got {value!r}")
    return int(value[0]), int(value[1])


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_identity(recorded: object, actual: Mapping[str, Any], path: Path) -> None:
    """Refuse a bank made for another generator; the message names both."""
    if recorded is None:
        return
    if not isinstance(recorded, dict):
        raise CheckpointError(f"{sidecar_path(path)}: 'generator' must be an object or null")
    mismatched = [key for key in IDENTITY_KEYS
                  if recorded.get(key) is not None and recorded.get(key) != actual[key]]
    if mismatched:
        raise CheckpointError(f"{path}: direction bank was made for {_describe(recorded)}, but "
                              f"the given generator is {_describe(actual)} (differs in "
                              f"{', '.join(mismatched)})")
