"""Procedural bedrooms with exact ground truth: training data, tests and the demo.

``sample_rooms(seeds, size)`` builds the geometry, materials and camera of rooms (a deterministic
function of each seed); ``sample_room_lighting(rooms, generator)`` draws a lighting from its own
generator; ``render_room(rooms, lighting)`` returns the image with every buffer (depth, normals,
albedo, shading, specular, roughness, F0, visibility, ...). Rendering the same rooms under another
lighting gives the exact relit ground truth.
"""

import warnings
from typing import Any

from physlit_aug.scenes.dataset import SyntheticRooms
from physlit_aug.scenes.layout import RoomBatch, box_room, cat_rooms, sample_rooms
from physlit_aug.scenes.lighting import (
    RoomLightingParams,
    cat_lightings,
    lighting_preset,
    room_lighting,
    sample_lighting_params,
    sample_room_lighting,
    scale_lighting,
)
from physlit_aug.scenes.render import (
    RoomGeometry,
    RoomRender,
    auto_exposure,
    render_room,
    room_visibility,
    trace_rooms,
)

__all__ = [
    "RoomBatch",
    "RoomGeometry",
    "RoomLightingParams",
    "RoomRender",
    "SyntheticRooms",
    "auto_exposure",
    "box_room",
    "cat_lightings",
    "cat_rooms",
    "lighting_preset",
    "render_room",
    "room_lighting",
    "room_visibility",
    "sample_lighting_params",
    "sample_room_lighting",
    "sample_rooms",
    "scale_lighting",
    "trace_rooms",
]


def __getattr__(name: str) -> Any:
    """``render_relit`` lives in :mod:`physlit_aug.ground_truth`; the old name warns."""
    if name != "render_relit":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn("physlit_aug.scenes.render_relit is deprecated; import it from "
                  "physlit_aug.ground_truth", DeprecationWarning, stacklevel=2)
    from physlit_aug.ground_truth import render_relit

    return render_relit
