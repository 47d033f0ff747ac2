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

FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1, WINDOW = range(7)
ROOM_FACES = (FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1)
"""Object ids of the six faces of the room box."""
FIRST_BOX = 7
"""Object id of box slot 0."""

BOX_SLOTS = (
    "bed_base", "duvet", "headboard", "pillow_left", "pillow_right", "nightstand_left",
    "nightstand_right", "lamp_left", "lamp_right", "wardrobe", "dresser", "desk_top", "rug",
    "ceiling_fixture", "picture",
)
"""Names of the furniture box slots, in slot order (object id ``FIRST_BOX + slot``)."""
NUM_BOXES = len(BOX_SLOTS)
NUM_OBJECTS = FIRST_BOX + NUM_BOXES
SLOT = {name: index for index, name in enumerate(BOX_SLOTS)}

LIGHT_ANCHORS = ("ceiling", "lamp_left", "lamp_right")
"""Where the room's own point lights sit: below the ceiling fixture, above each bedside lamp."""
NUM_LIGHT_ANCHORS = len(LIGHT_ANCHORS)

# Material kinds understood by physlit_aug.scenes.textures.
PAINT, WOOD, STRIPES, TILES, FABRIC, DOTS, WINDOW_PANE, PAINTING = range(8)
MATERIAL_PARAMS = 4
"""Length of the per-object kind-specific parameter vector (see textures.py for each kind)."""

DEFAULT_SIZE = (128, 128)
RANDOM_BLOCK = 512
CAMERA_CLEARANCE_M = 0.3
"""Minimum horizontal distance between the camera and any piece of furniture."""
CAMERA_ATTEMPTS = 40

# sRGB palettes (converted to linear albedo when a room is sampled).
WALL_PAINTS = (
    (0.93, 0.91, 0.86), (0.86, 0.81, 0.72), (0.73, 0.80, 0.86), (0.71, 0.78, 0.69),
    (0.80, 0.79, 0.77), (0.88, 0.75, 0.63), (0.63, 0.67, 0.74), (0.91, 0.86, 0.70),
    (0.84, 0.70, 0.72),
)
WOODS = (  # (light, dark) tones
    ((0.78, 0.61, 0.40), (0.62, 0.45, 0.28)), ((0.45, 0.30, 0.19), (0.31, 0.20, 0.12)),
    ((0.62, 0.37, 0.23), (0.47, 0.26, 0.15)), ((0.68, 0.64, 0.58), (0.53, 0.49, 0.44)),
    ((0.86, 0.72, 0.50), (0.72, 0.56, 0.36)),
)
FABRICS = (
    (0.92, 0.92, 0.90), (0.75, 0.77, 0.80), (0.35, 0.45, 0.62), (0.64, 0.27, 0.25),
    (0.82, 0.66, 0.30), (0.42, 0.55, 0.43), (0.55, 0.50, 0.62), (0.88, 0.80, 0.70),
    (0.28, 0.30, 0.34),
)
TILE_COLOURS = ((0.90, 0.90, 0.88), (0.70, 0.70, 0.70), (0.82, 0.74, 0.62), (0.70, 0.42, 0.30),
                (0.22, 0.22, 0.24))
LACQUERS = ((0.95, 0.95, 0.93), (0.20, 0.22, 0.25), (0.50, 0.62, 0.66), (0.86, 0.80, 0.70))
METALS_F0 = ((0.91, 0.78, 0.48), (0.95, 0.93, 0.88), (0.95, 0.64, 0.54))  # brass, steel, copper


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


class _Draws:
    """Uniform numbers from one seeded generator, consumed one Python float at a time."""

    def __init__(self, seed: int) -> None:
        self._generator = torch.Generator().manual_seed(int(seed))
        self._block: list[float] = []

    def uniform(self, low: float = 0.0, high: float = 1.0) -> float:
        if not self._block:
            block = torch.rand(RANDOM_BLOCK, generator=self._generator, dtype=torch.float64)
            self._block = block.tolist()[::-1]
        return low + (high - low) * self._block.pop()

    def chance(self, probability: float) -> bool:
        return self.uniform() < probability

    def index(self, count: int) -> int:
        return min(int(self.uniform() * count), count - 1)

    def pick(self, options: Sequence[tuple[float, float, float]]) -> tuple[float, float, float]:
        return options[self.index(len(options))]

    def jitter(self, colour: Sequence[float], amount: float = 0.04) -> tuple[float, float, float]:
        r, g, b = (min(max(c + self.uniform(-amount, amount), 0.02), 0.98) for c in colour)
        return (r, g, b)

    def integer(self) -> int:
        return int(self.uniform() * 2**31)


@dataclass
class _Material:
    kind: int = PAINT
    color_a: tuple[float, float, float] = (0.7, 0.7, 0.7)  # sRGB, linearised on stacking
    color_b: tuple[float, float, float] = (0.5, 0.5, 0.5)
    scale: float = 0.5
    roughness: tuple[float, float] = (0.8, 0.8)
    f0: tuple[float, float, float] = (0.04, 0.04, 0.04)
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    seed: int = 0


@dataclass
class _Box:
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half: tuple[float, float, float] = (0.1, 0.1, 0.1)
    yaw: float = 0.0
    active: bool = False


@dataclass
class _Room:
    """One room as Python numbers, before stacking into a batch."""

    seed: int
    room_size: tuple[float, float, float]
    boxes: list[_Box]
    materials: list[_Material]
    window_wall: int
    window_rect: tuple[float, float, float, float]
    camera_position: tuple[float, float, float]
    camera_yaw: float
    camera_pitch: float
    fov_deg: float
    anchors: list[tuple[float, float, float]]
    anchors_active: list[bool]


def _footprint_radius(box: _Box) -> tuple[float, float]:
    """Half extents in x and z of the world-axis-aligned bound of a yawed box."""
    c, s = abs(math.cos(box.yaw)), abs(math.sin(box.yaw))
    hx, _, hz = box.half
    return c * hx + s * hz, s * hx + c * hz


def _wall_margin(half_x: float, half_z: float, yaw: float) -> float:
    """How far a box yawed by ``yaw`` must move off a wall to clear it (bound minus half depth)."""
    return abs(math.sin(yaw)) * half_x + (abs(math.cos(yaw)) - 1.0) * half_z + 0.01


def _wood(d: _Draws, gloss: bool = False) -> _Material:
    light, dark = WOODS[d.index(len(WOODS))]
    rough = d.uniform(0.18, 0.35) if gloss else d.uniform(0.45, 0.7)
    return _Material(kind=WOOD, color_a=d.jitter(light, 0.03), color_b=d.jitter(dark, 0.03),
                     scale=d.uniform(0.09, 0.2), roughness=(rough, min(rough + 0.35, 1.0)),
                     f0=(0.04, 0.04, 0.04),
                     params=(float(d.chance(0.5)), d.uniform(0.7, 1.6), 0.0, 0.0),
                     seed=d.integer())


def _fabric(d: _Draws, patterned: float = 0.5) -> _Material:
    base = d.jitter(d.pick(FABRICS), 0.05)
    other = d.jitter(d.pick(FABRICS), 0.05)
    strength = d.uniform(0.5, 1.0) if d.chance(patterned) else 0.0
    return _Material(kind=FABRIC, color_a=base, color_b=other, scale=d.uniform(0.12, 0.4),
                     roughness=(d.uniform(0.8, 0.95), 0.9), f0=(0.03, 0.03, 0.03),
                     params=(strength, float(d.chance(0.4)), 0.0, 0.0), seed=d.integer())


def _wall_material(d: _Draws) -> _Material:
    paint = d.jitter(d.pick(WALL_PAINTS))
    other = d.jitter(d.pick((*WALL_PAINTS, (0.6, 0.55, 0.5), (0.45, 0.5, 0.58))), 0.05)
    style = d.uniform()
    if style < 0.45:
        return _Material(kind=PAINT, color_a=paint, color_b=paint, scale=1.0,
                         roughness=(d.uniform(0.7, 0.9), 0.8),
                         params=(d.uniform(0.04, 0.12), 0.0, 0.0, 0.0), seed=d.integer())
    if style < 0.75:
        return _Material(kind=STRIPES, color_a=paint, color_b=other, scale=d.uniform(0.08, 0.3),
                         roughness=(0.8, 0.75),
                         params=(d.uniform(0.3, 0.6), float(d.chance(0.5)), 0.0, 0.0),
                         seed=d.integer())
    return _Material(kind=DOTS, color_a=paint, color_b=other, scale=d.uniform(0.1, 0.25),
                     roughness=(0.8, 0.7), params=(d.uniform(0.15, 0.3), float(d.chance(0.5)),
                                                   0.0, 0.0), seed=d.integer())


def _floor_material(d: _Draws) -> _Material:
    style = d.uniform()
    if style < 0.55:
        return _wood(d, gloss=True)
    if style < 0.8:
        tile = d.jitter(d.pick(TILE_COLOURS), 0.03)
        checker = d.chance(0.3)
        other = d.jitter(d.pick(TILE_COLOURS), 0.03) if checker else (0.55, 0.53, 0.5)
        rough = d.uniform(0.12, 0.3)
        return _Material(kind=TILES, color_a=tile, color_b=other, scale=d.uniform(0.25, 0.6),
                         roughness=(rough, 0.85), f0=(0.045, 0.045, 0.045),
                         params=(d.uniform(0.004, 0.01), float(checker), 0.0, 0.0),
                         seed=d.integer())
    carpet = _fabric(d, patterned=0.2)
    carpet.scale = d.uniform(0.3, 0.8)
    return carpet


def _lacquer(d: _Draws) -> _Material:
    if d.chance(0.5):
        return _wood(d, gloss=True)
    colour = d.jitter(d.pick(LACQUERS), 0.03)
    rough = d.uniform(0.15, 0.3)
    return _Material(kind=PAINT, color_a=colour, color_b=colour, scale=1.0,
                     roughness=(rough, rough), f0=(0.05, 0.05, 0.05),
                     params=(0.03, 0.0, 0.0, 0.0), seed=d.integer())


def _lamp_material(d: _Draws) -> _Material:
    if d.chance(0.5):  # metal: dark diffuse, coloured specular
        f0 = d.pick(METALS_F0)
        return _Material(kind=PAINT, color_a=(0.08, 0.08, 0.08), color_b=(0.08, 0.08, 0.08),
                         roughness=(d.uniform(0.2, 0.4), 0.3), f0=(f0[0], f0[1], f0[2]),
                         seed=d.integer())
    colour = d.jitter(d.pick(FABRICS), 0.05)  # glazed ceramic
    return _Material(kind=PAINT, color_a=colour, color_b=colour,
                     roughness=(d.uniform(0.1, 0.25), 0.2), f0=(0.05, 0.05, 0.05),
                     seed=d.integer())


def _sample_room(seed: int) -> _Room:
    d = _Draws(seed)
    width, height, depth = d.uniform(3.2, 5.5), d.uniform(2.4, 3.0), d.uniform(3.6, 6.0)
    boxes = [_Box() for _ in BOX_SLOTS]
    materials = [_Material() for _ in range(NUM_OBJECTS)]

    # Bed against the back wall (z = depth): base, duvet, headboard, pillows.
    bed_w, bed_l = d.uniform(1.2, 1.9), d.uniform(1.95, 2.2)
    base_h, duvet_h = d.uniform(0.25, 0.4), d.uniform(0.18, 0.3)
    head_t, head_h = d.uniform(0.05, 0.1), d.uniform(0.9, 1.35)
    head_w = bed_w + d.uniform(0.0, 0.08)
    ns_w, ns_d, ns_h = d.uniform(0.4, 0.55), d.uniform(0.35, 0.45), d.uniform(0.45, 0.62)
    span = bed_w / 2 + 0.06 + ns_w + 0.05
    if span < width - span:
        bed_x = 0.4 * (width / 2) + 0.6 * d.uniform(span, width - span)
    else:
        bed_x = width / 2
    bed_yaw = math.radians(d.uniform(-3.0, 3.0))
    back = depth - 0.01 - abs(math.sin(bed_yaw)) * head_w / 2
    head_z = back - head_t / 2
    bed_z = back - head_t - bed_l / 2

    def bed_part(dx: float, y: float, dz: float, half: tuple[float, float, float]) -> _Box:
        # (dx, dz): offset from the bed centre in the bed's frame, rotated with the bed.
        c, s = math.cos(bed_yaw), math.sin(bed_yaw)
        return _Box(center=(bed_x + c * dx + s * dz, y, bed_z - s * dx + c * dz), half=half,
                    yaw=bed_yaw, active=True)

    boxes[SLOT["bed_base"]] = bed_part(0.0, base_h / 2, 0.0, (bed_w / 2, base_h / 2, bed_l / 2))
    boxes[SLOT["duvet"]] = bed_part(0.0, base_h + duvet_h / 2, -0.015,
                                    (bed_w / 2 + 0.02, duvet_h / 2, bed_l / 2 - 0.015))
    boxes[SLOT["headboard"]] = bed_part(0.0, head_h / 2, head_z - bed_z,
                                        (head_w / 2, head_h / 2, head_t / 2))
    pillow_w, pillow_d, pillow_h = d.uniform(0.5, 0.65), d.uniform(0.32, 0.42), d.uniform(0.1, 0.16)
    pillow_z = bed_l / 2 - 0.04 - pillow_d / 2
    pillow_y = base_h + duvet_h + pillow_h / 2
    two = bed_w > 1.35
    for slot, sign in (("pillow_left", -1.0), ("pillow_right", 1.0)):
        if not two and sign > 0:
            continue
        dx = sign * bed_w / 4 if two else 0.0
        pillow = bed_part(dx, pillow_y, pillow_z, (pillow_w / 2, pillow_h / 2, pillow_d / 2))
        pillow.yaw += math.radians(d.uniform(-6.0, 6.0))
        boxes[SLOT[slot]] = pillow

    # Nightstands and bedside lamps; "left" is toward x = 0.
    # Absent lamps keep a harmless anchor inside the room (their intensity is always 0).
    anchors = [(width / 2, height - 0.3, depth / 2)] * NUM_LIGHT_ANCHORS
    anchors_active = [False] * NUM_LIGHT_ANCHORS
    for side, sign in (("left", -1.0), ("right", 1.0)):
        if not d.chance(0.9):
            continue
        yaw = math.radians(d.uniform(-6.0, 6.0))
        x = bed_x + sign * (bed_w / 2 + 0.06 + ns_w / 2 + 0.02)
        z = depth - 0.02 - ns_d / 2 - _wall_margin(ns_w / 2, ns_d / 2, yaw)
        stand = _Box(center=(x, ns_h / 2, z), half=(ns_w / 2, ns_h / 2, ns_d / 2), yaw=yaw,
                     active=True)
        hx, _ = _footprint_radius(stand)
        if x - hx < 0.01 or x + hx > width - 0.01:
            continue
        boxes[SLOT[f"nightstand_{side}"]] = stand
        if d.chance(0.85):
            lamp_w, lamp_h = d.uniform(0.1, 0.17), d.uniform(0.18, 0.35)
            lx = x + d.uniform(-0.05, 0.05)
            lz = z + d.uniform(-0.04, 0.04)
            boxes[SLOT[f"lamp_{side}"]] = _Box(center=(lx, ns_h + lamp_h / 2, lz),
                                               half=(lamp_w / 2, lamp_h / 2, lamp_w / 2),
                                               yaw=math.radians(d.uniform(0, 90)), active=True)
            index = LIGHT_ANCHORS.index(f"lamp_{side}")
            anchors[index] = (lx, ns_h + lamp_h + d.uniform(0.1, 0.16), lz)
            anchors_active[index] = True

    # Occupied x-range of the bed group, to keep other furniture clear of it.
    group = [boxes[SLOT[n]] for n in ("bed_base", "duvet", "headboard", "nightstand_left",
                                      "nightstand_right") if boxes[SLOT[n]].active]
    group_x0 = min(b.center[0] - _footprint_radius(b)[0] for b in group)
    group_x1 = max(b.center[0] + _footprint_radius(b)[0] for b in group)
    bed_front = bed_z - bed_l / 2

    def along_side_wall(side_x0: bool, box_d: float, box_w: float, h: float, y: float,
                        yaw: float) -> _Box | None:
        """A box with its back to a side wall (x = 0 or x = W), clear of the bed group."""
        x = box_d / 2 + 0.02 + _wall_margin(box_w / 2, box_d / 2, yaw)
        x = x if side_x0 else width - x
        overlaps = (x - box_d / 2 < group_x1 + 0.1) and (x + box_d / 2 > group_x0 - 0.1)
        z_hi = (bed_front - 0.15 if overlaps else depth - 0.05) - box_w / 2
        z_lo = 0.05 + box_w / 2
        if z_hi < z_lo:
            return None
        # Side walls hold the furniture along its width: local x runs along world z.
        return _Box(center=(x, y, d.uniform(z_lo, z_hi)), half=(box_w / 2, h / 2, box_d / 2),
                    yaw=math.pi / 2 + yaw, active=True)

    wardrobe_side = d.chance(0.5)  # True: wardrobe on the x = 0 wall
    if d.chance(0.8):
        wardrobe = along_side_wall(wardrobe_side, d.uniform(0.55, 0.65), d.uniform(1.0, 2.0),
                                   h := min(d.uniform(1.9, 2.3), height - 0.35), h / 2,
                                   math.radians(d.uniform(-2.0, 2.0)))
        if wardrobe is not None:
            boxes[SLOT["wardrobe"]] = wardrobe
    has_desk = d.chance(0.45)
    if d.chance(0.8):
        yaw = math.radians(d.uniform(-4.0, 4.0))
        if has_desk:
            top_w, top_d, top_y = d.uniform(1.0, 1.4), d.uniform(0.55, 0.7), d.uniform(0.72, 0.76)
            top = along_side_wall(not wardrobe_side, top_d, top_w, 0.035, top_y, yaw)
            if top is not None:
                boxes[SLOT["desk_top"]] = top
                ped_h = top_y - 0.0175
                c, s = math.cos(top.yaw), math.sin(top.yaw)
                offset = (top_w / 2 - 0.22) * (1.0 if d.chance(0.5) else -1.0)
                boxes[SLOT["dresser"]] = _Box(
                    center=(top.center[0] + c * offset, ped_h / 2, top.center[2] - s * offset),
                    half=(0.2, ped_h / 2, top_d / 2 - 0.03), yaw=top.yaw, active=True)
        else:
            dresser = along_side_wall(not wardrobe_side, d.uniform(0.42, 0.5), d.uniform(0.8, 1.3),
                                      h := d.uniform(0.75, 1.0), h / 2, yaw)
            if dresser is not None:
                boxes[SLOT["dresser"]] = dresser

    if d.chance(0.6):
        rug_w, rug_d = d.uniform(1.2, 2.2), d.uniform(0.9, 1.6)
        rug_x = min(max(bed_x + d.uniform(-0.2, 0.2), rug_w / 2 + 0.05), width - rug_w / 2 - 0.05)
        rug_z = min(max(bed_front + d.uniform(-0.3, 0.3), rug_d / 2 + 0.05), depth - rug_d / 2)
        boxes[SLOT["rug"]] = _Box(center=(rug_x, 0.006, rug_z), half=(rug_w / 2, 0.006, rug_d / 2),
                                  yaw=math.radians(d.uniform(-5.0, 5.0)), active=True)
    if d.chance(0.9):
        fix_w, fix_h = d.uniform(0.25, 0.5), d.uniform(0.05, 0.12)
        fx, fz = width / 2 + d.uniform(-0.3, 0.3), depth / 2 + d.uniform(-0.3, 0.3)
        boxes[SLOT["ceiling_fixture"]] = _Box(center=(fx, height - fix_h / 2, fz),
                                              half=(fix_w / 2, fix_h / 2, fix_w / 2),
                                              yaw=math.radians(d.uniform(0, 90)), active=True)
        index = LIGHT_ANCHORS.index("ceiling")
        anchors[index] = (fx, height - fix_h - d.uniform(0.08, 0.15), fz)
        anchors_active[index] = True
    if d.chance(0.65):
        pic_w = d.uniform(0.5, min(1.2, bed_w))
        pic_h = d.uniform(0.35, 0.7)
        bottom = head_h + d.uniform(0.15, 0.3)
        pic_h = min(pic_h, height - 0.15 - bottom)
        if pic_h > 0.25:
            boxes[SLOT["picture"]] = _Box(center=(bed_x, bottom + pic_h / 2, depth - 0.015),
                                          half=(pic_w / 2, pic_h / 2, 0.012), active=True)
            materials[FIRST_BOX + SLOT["picture"]] = _Material(
                kind=PAINTING, color_a=d.pick(FABRICS), color_b=d.pick(WALL_PAINTS),
                scale=d.uniform(0.1, 0.3), roughness=(0.6, 0.4),
                params=(pic_w, pic_h, d.uniform(0.025, 0.05), 0.0), seed=d.integer())

    # Window on the side wall without the wardrobe (or, sometimes, behind the camera).
    if d.chance(0.8):
        window_wall = WALL_X1 if wardrobe_side else WALL_X0
        wall_length = depth
    else:
        window_wall, wall_length = WALL_Z0, width
    win_w = min(d.uniform(0.8, 1.8), wall_length - 0.8)
    sill = d.uniform(0.7, 1.0)
    win_h = min(d.uniform(1.0, 1.6), height - 0.12 - sill)
    win_u = d.uniform(0.4 + win_w / 2, wall_length - 0.4 - win_w / 2)
    window_rect = (win_u - win_w / 2, win_u + win_w / 2, sill, sill + win_h)
    frame = _Material(kind=WINDOW_PANE, color_a=(0.9, 0.93, 0.95),
                      color_b=d.pick(((0.95, 0.95, 0.95), (0.55, 0.4, 0.28), (0.25, 0.25, 0.27))),
                      scale=1.0, roughness=(0.05, 0.5), f0=(0.04, 0.04, 0.04),
                      params=(win_w, win_h, d.uniform(0.04, 0.07), float(d.index(3))),
                      seed=d.integer())
    materials[WINDOW] = frame

    # Materials of the room and the furniture.
    wall = _wall_material(d)
    for face in (WALL_X0, WALL_X1, WALL_Z0, WALL_Z1):
        materials[face] = replace(wall, seed=wall.seed + face)
    if d.chance(0.25):  # an accent wall behind the bed
        materials[WALL_Z1] = _wall_material(d)
    materials[FLOOR] = _floor_material(d)
    ceiling = d.jitter((0.93, 0.93, 0.91), 0.02)
    materials[CEILING] = _Material(kind=PAINT, color_a=ceiling, color_b=ceiling,
                                   roughness=(0.9, 0.9), params=(0.04, 0.0, 0.0, 0.0),
                                   seed=d.integer())
    bed_wood = _wood(d)
    for slot in ("bed_base", "nightstand_left", "nightstand_right"):
        materials[FIRST_BOX + SLOT[slot]] = replace(bed_wood, seed=d.integer())
    materials[FIRST_BOX + SLOT["duvet"]] = _fabric(d, patterned=0.6)
    materials[FIRST_BOX + SLOT["headboard"]] = _fabric(d, 0.2) if d.chance(0.5) else bed_wood
    pillow_fabric = _fabric(d, patterned=0.2)
    for slot in ("pillow_left", "pillow_right"):
        materials[FIRST_BOX + SLOT[slot]] = pillow_fabric
    lamp = _lamp_material(d)
    for slot in ("lamp_left", "lamp_right"):
        materials[FIRST_BOX + SLOT[slot]] = lamp
    materials[FIRST_BOX + SLOT["wardrobe"]] = _lacquer(d)
    furniture = _wood(d, gloss=d.chance(0.5)) if d.chance(0.6) else _lacquer(d)
    for slot in ("dresser", "desk_top"):
        materials[FIRST_BOX + SLOT[slot]] = furniture
    rug = _fabric(d, patterned=0.8)
    rug.scale = d.uniform(0.15, 0.35)
    materials[FIRST_BOX + SLOT["rug"]] = rug
    fixture = d.jitter((0.92, 0.92, 0.9), 0.03)
    materials[FIRST_BOX + SLOT["ceiling_fixture"]] = _Material(
        kind=PAINT, color_a=fixture, color_b=fixture, roughness=(0.3, 0.3),
        f0=(0.05, 0.05, 0.05), seed=d.integer())

    # Camera in the front part of the room, looking at the bed.
    target = (bed_x + d.uniform(-0.4, 0.4), base_h + duvet_h, bed_z + d.uniform(-0.3, 0.5))
    obstacles = [b for name, b in zip(BOX_SLOTS, boxes, strict=True)
                 if b.active and name not in ("rug", "picture", "ceiling_fixture")]
    for _ in range(CAMERA_ATTEMPTS):
        # Stay at least a metre from the foot of the bed when the room allows it.
        cam = (d.uniform(0.45, width - 0.45), d.uniform(1.15, 1.65),
               d.uniform(0.35, max(0.36, min(0.3 * depth, 1.4, bed_front - 1.0))))
        clear = all(
            abs(cam[0] - b.center[0]) > _footprint_radius(b)[0] + CAMERA_CLEARANCE_M
            or abs(cam[2] - b.center[2]) > _footprint_radius(b)[1] + CAMERA_CLEARANCE_M
            or cam[1] > b.center[1] + b.half[1] + CAMERA_CLEARANCE_M
            for b in obstacles)
        if clear:
            break
    dx, dy, dz = target[0] - cam[0], target[1] - cam[1], target[2] - cam[2]
    yaw = math.atan2(dx, dz) + math.radians(d.uniform(-10.0, 10.0))
    pitch = math.atan2(dy, math.hypot(dx, dz)) + math.radians(d.uniform(-4.0, 6.0))
    pitch = min(max(pitch, math.radians(-32.0)), math.radians(2.0))

    return _Room(seed=seed, room_size=(width, height, depth), boxes=boxes, materials=materials,
                 window_wall=window_wall, window_rect=window_rect, camera_position=cam,
                 camera_yaw=yaw, camera_pitch=pitch, fov_deg=d.uniform(50.0, 75.0),
                 anchors=anchors, anchors_active=anchors_active)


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
