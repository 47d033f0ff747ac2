"""Whether ``torch.compile`` is tracing (code that picks a form inductor fuses better asks this),
and small constant tensors that stay constants there.

``torch.compiler.is_compiling`` came with torch 2.3; on 2.1 and 2.2 the same answer comes from
``torch._dynamo``. Under tracing the answer is a constant, so the branch costs nothing.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import torch
import torch._dynamo
from torch import Tensor

if hasattr(torch.compiler, "is_compiling"):
    is_compiling = torch.compiler.is_compiling
else:  # torch 2.1 and 2.2

    def is_compiling() -> bool:
        """Whether ``torch.compile`` is tracing the caller."""
        import torch._dynamo

        return bool(torch._dynamo.is_compiling())


def constant(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """``values`` as a 1-d tensor, built once per dtype and device and kept (a normal tensor even
    when first asked for under ``torch.inference_mode``, so autograd can use it later); while
    compiling, built in the graph instead (dynamo does not trace through ``lru_cache``), where it
    is a constant."""
    if is_compiling():
        return torch.tensor(values, dtype=dtype, device=device)
    return _kept(values, dtype, device)


@functools.lru_cache(maxsize=32)
def _kept(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    with torch.inference_mode(False), torch.no_grad():
        return torch.tensor(values, dtype=dtype, device=device)


LAMP_SLOTS = 1
SUN_SLOTS = 1
"""Point and directional lights a compiled shading graph is built for: a lighting with fewer is
padded with lights that are off (zero power), so the presence of a lamp or a sun never changes
the graph (what :func:`~physlit_aug.lighting.relit_lighting` returns always has one of each)."""

OFF_LAMP_POSITION = (0.0, 0.0, -1.0)
"""Where a padding lamp sits: behind the camera, so its distance to every visible point
(``z > 0``) is at least 1 and its zero power stays an exact zero."""


def with_light_slots(lighting: Any, visibility: Tensor | None, channels: Sequence[int],
                     pixels: int, lamps: int = LAMP_SLOTS, suns: int = SUN_SLOTS
                     ) -> tuple[Any, Tensor]:
    """``lighting`` with at least ``lamps`` point lights and ``suns`` directional lights (the
    missing ones off), and the visibility of all its lights as one flat tensor.

    Args:
        lighting: a :class:`~physlit_aug.physics.lights.Lighting` of batch ``B``.
        visibility: ``(B, len(channels), H, W)`` visibility of the lights ``channels`` (indices
            into ``lighting``'s lights, point lights first), or None.
        channels: which lights ``visibility`` holds (the others are fully visible).
        pixels: ``H*W``.
        lamps, suns: slots to fill.

    Returns:
        The padded lighting (the caller's lights first in each kind) and its visibility
        ``(B, N+M, H*W)``, 1 where not given.
    """
    from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights

    sh = lighting.sh
    batch, dtype, device = sh.shape[0], sh.dtype, sh.device
    points, suns_now = lighting.point_lights, lighting.directional_lights
    have_lamps = 0 if points is None else points.count
    have_suns = 0 if suns_now is None else suns_now.count
    if have_lamps < lamps:
        pad = lamps - have_lamps
        position = torch.tensor(OFF_LAMP_POSITION, dtype=dtype, device=device).expand(
            batch, pad, 3)
        zeros = torch.zeros(batch, pad, 3, dtype=dtype, device=device)
        points = PointLights.trusted(
            position=position if points is None else torch.cat([points.position, position], 1),
            intensity=zeros if points is None else torch.cat([points.intensity, zeros], 1))
    if have_suns < suns:
        pad = suns - have_suns
        direction = torch.tensor((0.0, 0.0, -1.0), dtype=dtype, device=device).expand(
            batch, pad, 3)
        zeros = torch.zeros(batch, pad, 3, dtype=dtype, device=device)
        suns_now = DirectionalLights.trusted(
            direction=direction if suns_now is None
            else torch.cat([suns_now.direction, direction], 1),
            irradiance=zeros if suns_now is None
            else torch.cat([suns_now.irradiance, zeros], 1))
    # Lights the caller had keep their indices: its lamps come first, then the padding lamps,
    # whose visibility channels are shifted in past the caller's lamps.
    total_lamps, total_suns = max(lamps, have_lamps), max(suns, have_suns)
    remap = [index if index < have_lamps else index - have_lamps + total_lamps
             for index in channels]
    flat = torch.ones(batch, total_lamps + total_suns, pixels, dtype=dtype, device=device)
    if visibility is not None and remap:
        flat[:, remap] = visibility.flatten(2).to(dtype)
    return Lighting.trusted(sh, points, suns_now), flat


def mark_dynamic_dims(tensor: Tensor | None, dims: Sequence[int]) -> None:
    """Tell ``torch.compile`` that ``dims`` of ``tensor`` vary between calls (one graph for
    all their sizes instead of a recompile per size); sizes 0 and 1 keep their own graph."""
    if tensor is None:
        return
    for dim in dims:
        torch._dynamo.maybe_mark_dynamic(tensor, dim)
