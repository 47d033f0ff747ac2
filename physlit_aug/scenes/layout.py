"""Room layouts: the geometry, materials and camera of procedural bedrooms, batched.

A room is the interior of an axis-aligned box in a right-handed **world frame** with ``y`` up, in
metres: ``x`` in ``[0, width]``, ``y`` in ``[0, height]`` (floor at 0), ``z`` in ``[0, depth]``.
Furniture is a fixed number of oriented boxes (rotated about the world ``y`` axis by ``yaw``);
unused slots are inactive so that every scene in a batch has the same primitive count. The camera
is a pinhole with world-to-camera rotation ``R`` (rows: camera right, down and forward, the OpenCV
frame of DESIGN.md): ``p_cam = R (p_world - camera_position)``.

Every object has an id (used as the per-pixel ``object_id`` and to index the material tables):

====  ===============  =======================================================================
id    object           notes
====  ===============  =======================================================================
0     floor            ``y = 0``
1     ceiling          ``y = height``
2     wall ``x = 0``
3     wall ``x = W``
4     wall ``z = 0``   the wall behind the camera's start position
5     wall ``z = D``   the wall the bed's headboard stands against
6     window           a glazed rectangle in one wall, the only aperture directional light enters
                       by; the pane is a glossy surface lit like any other (not an emitter), so
                       ``radiance = albedo * shading + specular`` holds on every pixel
7+k   box slot ``k``   see :data:`BOX_SLOTS`
====  ===============  =======================================================================

The layout of a scene is a deterministic function of its seed (its own ``torch.Generator``); the
lighting is sampled separately (:mod:`physlit_aug.scenes.lighting`), so the same room can be
rendered under any lighting.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes.room_ids import (
    BOX_SLOTS,
    CEILING,
    DOTS,
    FABRIC,
    FIRST_BOX,
    FLOOR,
    LIGHT_ANCHORS,
    MATERIAL_PARAMS,
    NUM_BOXES,
    NUM_LIGHT_ANCHORS,
    NUM_OBJECTS,
    PAINT,
    PAINTING,
    ROOM_FACES,
    SLOT,
    STRIPES,
    TILES,
    WALL_X0,
    WALL_X1,
    WALL_Z0,
    WALL_Z1,
    WINDOW,
    WINDOW_PANE,
    WOOD,
)
from physlit_aug.scenes.room_recipe import _Box, _Material, _Room, _sample_room

__all__ = [
    "BOX_SLOTS", "CEILING", "DEFAULT_SIZE", "DOTS", "FABRIC", "FIRST_BOX", "FLOOR",
    "LIGHT_ANCHORS", "MATERIAL_PARAMS", "NUM_BOXES", "NUM_LIGHT_ANCHORS", "NUM_OBJECTS", "PAINT",
    "PAINTING", "ROOM_FACES", "SLOT", "STRIPES", "TILES", "WALL_X0", "WALL_X1", "WALL_Z0",
    "WALL_Z1", "WINDOW", "WINDOW_PANE", "WOOD", "BoxSpec", "RoomBatch", "box_room",
    "camera_rotation_from_angles", "cat_rooms", "sample_rooms"
]

DEFAULT_SIZE = (128, 128)


@dataclass(frozen=True)
class RoomBatch:
    """Geometry, materials and camera of ``B`` rooms (world frame, metres; see module docstring).

    Shapes use ``K = NUM_BOXES``, ``O = NUM_OBJECTS``, ``A = NUM_LIGHT_ANCHORS``.

    Args:
        seeds: the seed of each room (``-1`` for hand-built rooms).
        size: image size ``(H, W)`` the camera renders.
        room_size: ``(B,3)`` width (x), height (y), depth (z).
        box_center: ``(B,K,3)`` box centres.
        box_half: ``(B,K,3)`` half extents along the box's own axes.
        box_yaw: ``(B,K)`` rotation about world ``y`` in radians (local to world:
            ``x = cos * x_l + sin * z_l``, ``z = -sin * x_l + cos * z_l``).
        box_active: ``(B,K)`` bool; inactive slots are ignored by every ray.
        material_kind: ``(B,O)`` long, a texture kind (``PAINT``, ``WOOD``, ...).
        material_color_a: ``(B,O,3)`` main linear albedo.
        material_color_b: ``(B,O,3)`` secondary linear albedo (grain, stripes, grout, frame).
        material_scale: ``(B,O)`` pattern period in metres.
        material_roughness: ``(B,O,2)`` perceptual roughness of the main and secondary parts.
        material_f0: ``(B,O,3)`` Fresnel reflectance at normal incidence.
        material_params: ``(B,O,4)`` kind-specific parameters (see textures.py).
        material_seed: ``(B,O)`` long, the seed of the object's procedural noise.
        window_wall: ``(B,)`` long, object id (2..5) of the wall holding the window.
        window_rect: ``(B,4)`` ``(u0, u1, v0, v1)``: the window in the wall's coordinates (``u``
            is z on the x-walls and x on the z-walls, ``v`` is y).
        camera_position: ``(B,3)`` world position of the camera centre.
        camera_rotation: ``(B,3,3)`` world-to-camera rotation (rows: right, down, forward).
        K: ``(B,3,3)`` intrinsics from the horizontal field of view.
        fov_deg: ``(B,)`` horizontal field of view in degrees.
        light_anchor: ``(B,A,3)`` world positions of the room's own lamps.
        light_anchor_active: ``(B,A)`` bool, whether that lamp exists in the room.
    """

    seeds: tuple[int, ...]
    size: tuple[int, int]
    room_size: Tensor
    box_center: Tensor
    box_half: Tensor
    box_yaw: Tensor
    box_active: Tensor
    material_kind: Tensor
    material_color_a: Tensor
    material_color_b: Tensor
    material_scale: Tensor
    material_roughness: Tensor
    material_f0: Tensor
    material_params: Tensor
    material_seed: Tensor
    window_wall: Tensor
    window_rect: Tensor
    camera_position: Tensor
    camera_rotation: Tensor
    K: Tensor
    fov_deg: Tensor
    light_anchor: Tensor
    light_anchor_active: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.room_size.shape[0])

    @property
    def device(self) -> torch.device:
        return self.room_size.device

    @property
    def dtype(self) -> torch.dtype:
        return self.room_size.dtype

    def select(self, index: int | slice) -> RoomBatch:
        """Rows of the batch, keeping the batch dimension (``rooms.select(0)`` has ``B = 1``)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        values: dict[str, Any] = {f.name: getattr(self, f.name)[index] for f in fields(self)
                                  if isinstance(getattr(self, f.name), Tensor)}
        values["seeds"] = tuple(self.seeds[index])
        return replace(self, **values)

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> RoomBatch:
        """Move every tensor; ``dtype`` applies to the floating-point ones."""
        values: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                values[f.name] = value.to(device=device,
                                          dtype=dtype if value.is_floating_point() else None)
        return replace(self, **values)


def cat_rooms(rooms: Sequence[RoomBatch]) -> RoomBatch:
    """Concatenate room batches of the same image size along the batch dimension."""
    first = rooms[0]
    if any(r.size != first.size for r in rooms):
        raise ValueError(f"rooms must share one image size, got {[r.size for r in rooms]}")
    values: dict[str, Any] = {f.name: torch.cat([getattr(r, f.name) for r in rooms])
                              for f in fields(first) if isinstance(getattr(first, f.name), Tensor)}
    values["seeds"] = tuple(s for r in rooms for s in r.seeds)
    return replace(first, **values)


def camera_rotation_from_angles(yaw_rad: Tensor, pitch_rad: Tensor) -> Tensor:
    """World-to-camera rotation of a camera with no roll.

    The forward axis is ``f = (sin(yaw) cos(pitch), sin(pitch), cos(yaw) cos(pitch))`` (yaw from
    +z toward +x, pitch up positive); right ``= f x up / |f x up|``, down ``= f x right``, which
    makes (right, down, forward) right-handed like the OpenCV camera frame.

    Shape:
        ``(B,), (B,) -> (B,3,3)``

    Example:
        >>> camera_rotation_from_angles(torch.zeros(1), torch.zeros(1))[0]
        tensor([[-1.,  0.,  0.],
                [ 0., -1.,  0.],
                [ 0.,  0.,  1.]])
    """
    forward = torch.stack([torch.sin(yaw_rad) * torch.cos(pitch_rad), torch.sin(pitch_rad),
                           torch.cos(yaw_rad) * torch.cos(pitch_rad)], dim=-1)
    up = torch.zeros_like(forward)
    up[..., 1] = 1.0
    right = torch.linalg.cross(forward, up)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right)
    return torch.stack([right, down, forward], dim=-2)


def _stack_rooms(rooms: Sequence[_Room], size: tuple[int, int], device: torch.device | str | None,
                 dtype: torch.dtype) -> RoomBatch:
    def t(values: object, kind: torch.dtype = dtype) -> Tensor:
        return torch.tensor(values, dtype=kind, device=device)

    def colour(values: object) -> Tensor:
        return srgb_to_linear(torch.tensor(values, dtype=torch.float64)).to(device=device,
                                                                            dtype=dtype)

    fov = t([r.fov_deg for r in rooms])
    yaw = t([r.camera_yaw for r in rooms], torch.float64)
    pitch = t([r.camera_pitch for r in rooms], torch.float64)
    return RoomBatch(
        seeds=tuple(r.seed for r in rooms),
        size=size,
        room_size=t([r.room_size for r in rooms]),
        box_center=t([[b.center for b in r.boxes] for r in rooms]),
        box_half=t([[b.half for b in r.boxes] for r in rooms]),
        box_yaw=t([[b.yaw for b in r.boxes] for r in rooms]),
        box_active=t([[b.active for b in r.boxes] for r in rooms], torch.bool),
        material_kind=t([[m.kind for m in r.materials] for r in rooms], torch.long),
        material_color_a=colour([[m.color_a for m in r.materials] for r in rooms]),
        material_color_b=colour([[m.color_b for m in r.materials] for r in rooms]),
        material_scale=t([[m.scale for m in r.materials] for r in rooms]),
        material_roughness=t([[m.roughness for m in r.materials] for r in rooms]),
        material_f0=t([[m.f0 for m in r.materials] for r in rooms]),
        material_params=t([[m.params for m in r.materials] for r in rooms]),
        material_seed=t([[m.seed % 2**31 for m in r.materials] for r in rooms], torch.long),
        window_wall=t([r.window_wall for r in rooms], torch.long),
        window_rect=t([r.window_rect for r in rooms]),
        camera_position=t([r.camera_position for r in rooms]),
        camera_rotation=camera_rotation_from_angles(yaw, pitch).to(dtype),
        K=intrinsics_from_fov(fov, size[0], size[1], batch_size=len(rooms)),
        fov_deg=fov,
        light_anchor=t([r.anchors for r in rooms]),
        light_anchor_active=t([r.anchors_active for r in rooms], torch.bool),
    )


def _as_size(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int):
        size = (size, size)
    height, width = (int(s) for s in size)
    if height < 1 or width < 1:
        raise ValueError(f"size must be positive (H, W), got {size}")
    return height, width


def sample_rooms(seeds: Sequence[int], size: int | tuple[int, int] = DEFAULT_SIZE,
                 device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> RoomBatch:
    """Procedural bedrooms, one per seed; a deterministic function of each seed.

    The recipe: a room of 3.2-5.5 m by 3.6-6 m, 2.4-3 m high; a bed (base, duvet, headboard,
    one or two pillows, up to 3 degrees of yaw) against the back wall with nightstands and
    bedside lamps; a wardrobe on one side wall, a dresser or a desk on the other, a rug, a
    ceiling fixture and a picture, each present with some probability and slightly rotated; a
    window in the side wall without the wardrobe (or behind the camera). Materials: painted,
    striped or patterned walls; varnished planks, glossy tiles or carpet on the floor; wood,
    lacquer, fabric, ceramic or metal furniture. The camera (horizontal field of view 50-75
    degrees, 1.15-1.65 m high, clear of the furniture) stands in the front of the room and looks
    at the bed with random yaw and pitch offsets.

    Args:
        seeds: one integer per room (the room is the same whatever the batch it is drawn in).
        size: image size ``(H, W)`` or a single int for square images.
        device: device of the tensors.
        dtype: floating-point dtype of the tensors.

    Returns:
        A :class:`RoomBatch` of ``len(seeds)`` rooms.

    Example:
        >>> rooms = sample_rooms([0, 1], size=(24, 32))
        >>> rooms.batch_size, rooms.box_center.shape, rooms.K.shape
        (2, torch.Size([2, 15, 3]), torch.Size([2, 3, 3]))
    """
    if len(seeds) == 0:
        raise ValueError("seeds must hold at least one seed")
    if not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating-point dtype, got {dtype}")
    return _stack_rooms([_sample_room(int(s)) for s in seeds], _as_size(size), device, dtype)


BoxSpec = tuple[tuple[float, float, float], tuple[float, float, float], float]
"""A hand-placed box: ``(center, half_extents, yaw_rad)`` in the world frame."""


def box_room(room_size: tuple[float, float, float], camera_position: tuple[float, float, float],
             yaw_deg: float = 0.0, pitch_deg: float = 0.0, fov_deg: float = 60.0,
             size: int | tuple[int, int] = (32, 32), boxes: Sequence[BoxSpec] = (),
             albedo: float = 0.5, window_rect: tuple[float, float, float, float] | None = None,
             window_wall: int = WALL_X0, dtype: torch.dtype = torch.float32) -> RoomBatch:
    """A hand-built room with plain grey materials (for tests and examples); ``B = 1``.

    Args:
        room_size: ``(width, height, depth)`` in metres.
        camera_position: world position of the camera.
        yaw_deg: camera yaw (from +z toward +x), degrees.
        pitch_deg: camera pitch (up positive), degrees.
        fov_deg: horizontal field of view, degrees.
        size: image size.
        boxes: up to ``NUM_BOXES`` ``(center, half_extents, yaw_rad)`` triples.
        albedo: grey albedo of every surface (linear); roughness 1, F0 0 (diffuse only).
        window_rect: ``(u0, u1, v0, v1)`` of the window; ``None`` puts a zero-size window at the
            wall's corner (no aperture: directional light never enters).
        window_wall: object id of the wall holding the window.

    Example:
        >>> room = box_room((4.0, 2.5, 5.0), (2.0, 1.2, 1.0))
        >>> room.batch_size, bool(room.box_active.any())
        (1, False)
    """
    if len(boxes) > NUM_BOXES:
        raise ValueError(f"at most {NUM_BOXES} boxes, got {len(boxes)}")
    items = [_Box(center=c, half=h, yaw=y, active=True) for c, h, y in boxes]
    items += [_Box() for _ in range(NUM_BOXES - len(items))]
    plain = [_Material(kind=PAINT, color_a=(albedo,) * 3, color_b=(albedo,) * 3,
                       roughness=(1.0, 1.0), f0=(0.0, 0.0, 0.0))
             for _ in range(NUM_OBJECTS)]
    room = _Room(seed=-1, room_size=room_size, boxes=items, materials=plain,
                 window_wall=window_wall, window_rect=window_rect or (0.0, 0.0, 0.0, 0.0),
                 camera_position=camera_position, camera_yaw=math.radians(yaw_deg),
                 camera_pitch=math.radians(pitch_deg), fov_deg=fov_deg,
                 anchors=[(room_size[0] / 2, room_size[1] / 2, room_size[2] / 2)]
                 * NUM_LIGHT_ANCHORS,
                 anchors_active=[False] * NUM_LIGHT_ANCHORS)
    batch = _stack_rooms([room], _as_size(size), None, dtype)
    # Plain materials are given in linear albedo already (no sRGB decoding).
    linear = torch.full_like(batch.material_color_a, albedo)
    return replace(batch, material_color_a=linear, material_color_b=linear)
