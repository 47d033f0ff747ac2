"""The recipe of one procedural bedroom (:func:`_sample_room`): room size, furniture, materials,
window, camera and light anchors drawn as Python numbers from the room's own seeded stream;
:func:`~physlit_aug.scenes.layout.sample_rooms` stacks rooms into a batch.

The draws are consumed in program order, so the room of a seed is fixed by the code of this
file: :mod:`physlit_aug.latent.scene_latent` feeds them from a latent instead of a seed by
standing in for :class:`_Draws`, and keys each draw by its place in this file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from physlit_aug.scenes.room_ids import (
    BOX_SLOTS,
    CEILING,
    DOTS,
    FABRIC,
    FIRST_BOX,
    FLOOR,
    LIGHT_ANCHORS,
    NUM_LIGHT_ANCHORS,
    NUM_OBJECTS,
    PAINT,
    PAINTING,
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
