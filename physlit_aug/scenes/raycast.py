"""Vectorised ray casting against a room box and oriented furniture boxes.

Layout: rays are processed in **tiles** of ``TILE x TILE`` pixels. A batch of ``B`` images of
``T`` tiles becomes ``R = B * T`` rows of ``S = TILE**2`` rays (:class:`TileLayout`); vectors are
``(3, R, S)`` (components first), per-ray scalars ``(R, S)``. Culling works on whole rows: a box
is tested only on the tiles that can see it (primary rays) or that it can shadow (shadow rays),
gathered with one row index, so the exact tests never touch the rest of the image.

Boxes use the slab method (Kay & Kajiya, "Ray tracing complex scenes", SIGGRAPH 1986; Williams
et al., "An efficient and robust ray-box intersection algorithm", JGT 2005): in the box's own
frame, with ``a = o / d`` and ``b = h / |d|`` per axis, the ray ``o + t d`` is inside the slab
``|x| <= h`` for ``t`` in ``[-a - b, -a + b]``, so ``t_near = -min(a + b)`` and
``t_far = -max(a - b)`` over the three axes; it meets the box iff ``t_near <= t_far``. The room
is the inside of an axis-aligned box: a ray from inside leaves it at the nearest exit plane.

The loops below run over primitives (a dozen boxes, a few lights), never over pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from physlit_aug.scenes.layout import (
    CEILING,
    FIRST_BOX,
    FLOOR,
    WALL_X0,
    WALL_X1,
    WALL_Z0,
    WALL_Z1,
    WINDOW,
    RoomBatch,
)

TILE = 8
"""Tile edge in pixels: the unit of culling."""
TINY_DIRECTION = 1e-12
"""Added to direction components before inverting (keeps rays parallel to a slab finite)."""
NEAR_PLANE_M = 1e-2
"""A box with a corner closer to the camera plane than this is tested on the whole image."""
SHADOW_OFFSET_M = 2e-3
"""Shadow-ray origins are pushed this far along the surface normal (avoids self-intersection)."""

ROOM_FACE_NORMALS = {
    FLOOR: (0.0, 1.0, 0.0), CEILING: (0.0, -1.0, 0.0), WALL_X0: (1.0, 0.0, 0.0),
    WALL_X1: (-1.0, 0.0, 0.0), WALL_Z0: (0.0, 0.0, 1.0), WALL_Z1: (0.0, 0.0, -1.0),
}
"""Inward (room-facing) world normals of the room's faces."""


@dataclass(frozen=True)
class TileLayout:
    """Mapping between ``(B,C,H,W)`` images and ``(C, B*T, TILE**2)`` tile rows.

    Images whose size is not a multiple of the tile are padded (edge pixels repeated) on the way
    in and cropped on the way out.

    Example:
        >>> layout = TileLayout(batch=2, height=10, width=12)
        >>> x = torch.rand(2, 3, 10, 12)
        >>> rows = layout.to_tiles(x)
        >>> rows.shape, bool(torch.equal(layout.from_tiles(rows), x))
        (torch.Size([3, 8, 64]), True)
    """

    batch: int
    height: int
    width: int
    tile: int = TILE

    @property
    def tiles_h(self) -> int:
        return -(-self.height // self.tile)

    @property
    def tiles_w(self) -> int:
        return -(-self.width // self.tile)

    @property
    def tiles(self) -> int:
        """Tiles per image, ``T``."""
        return self.tiles_h * self.tiles_w

    @property
    def rows(self) -> int:
        """``R = B * T``."""
        return self.batch * self.tiles

    @property
    def size(self) -> int:
        """Rays per row, ``S = TILE**2``."""
        return self.tile * self.tile

    def to_tiles(self, image: Tensor) -> Tensor:
        """``(B,C,H,W) -> (C, B*T, S)``."""
        batch, channels = image.shape[:2]
        pad_h, pad_w = self.tiles_h * self.tile - self.height, self.tiles_w * self.tile - self.width
        if pad_h or pad_w:
            image = torch.cat([image, image[:, :, -1:].expand(-1, -1, pad_h, -1)], dim=2)
            image = torch.cat([image, image[:, :, :, -1:].expand(-1, -1, -1, pad_w)], dim=3)
        t = self.tile
        blocks = image.reshape(batch, channels, self.tiles_h, t, self.tiles_w, t)
        return blocks.permute(1, 0, 2, 4, 3, 5).reshape(channels, self.rows, self.size)

    def from_tiles(self, rows: Tensor) -> Tensor:
        """``(C, B*T, S) -> (B,C,H,W)``."""
        channels = rows.shape[0]
        t = self.tile
        blocks = rows.reshape(channels, self.batch, self.tiles_h, self.tiles_w, t, t)
        image = blocks.permute(1, 0, 2, 4, 3, 5).reshape(self.batch, channels,
                                                         self.tiles_h * t, self.tiles_w * t)
        return image[:, :, : self.height, : self.width].contiguous()

    def pixel_grid(self, device: torch.device | str | None, dtype: torch.dtype
                   ) -> tuple[Tensor, Tensor]:
        """Column ``u`` and row ``v`` of every ray slot of one image, ``(T, S)`` each."""
        t, th, tw = self.tile, self.tiles_h, self.tiles_w
        tile_v = torch.arange(th, device=device, dtype=dtype)[:, None, None, None] * t
        tile_u = torch.arange(tw, device=device, dtype=dtype)[None, :, None, None] * t
        step = torch.arange(t, device=device, dtype=dtype)
        v = (tile_v + step[None, None, :, None]).expand(th, tw, t, t)
        u = (tile_u + step[None, None, None, :]).expand(th, tw, t, t)
        return u.reshape(self.tiles, self.size), v.reshape(self.tiles, self.size)

    def per_row(self, values: Tensor) -> Tensor:
        """Per-scene values ``(B, ...)`` repeated for each of the scene's rows, ``(R, ...)``."""
        return values.repeat_interleave(self.tiles, dim=0)

    def scene_of_row(self, rows: Tensor) -> Tensor:
        """Scene index of row indices."""
        return torch.div(rows, self.tiles, rounding_mode="floor")


def _reciprocal(x: Tensor) -> Tensor:
    """``1 / (x + TINY_DIRECTION)``: finite for ``x = 0`` (rays parallel to a slab)."""
    return (x + TINY_DIRECTION).reciprocal_()


def ray_room_exit(origin: Sequence[Tensor], direction: Sequence[Tensor], room_size: Sequence[Tensor]
                  ) -> tuple[Tensor, Tensor]:
    """Where rays starting inside the room ``[0, W] x [0, H] x [0, D]`` leave it.

    Args:
        origin: ``(x, y, z)`` components of the ray origins (inside the room).
        direction: ``(x, y, z)`` components of the directions (need not be unit).
        room_size: ``(W, H, D)``; all arguments broadcast together.

    Returns:
        ``(t, face)``: the exit parameter and the object id of the exit face (0..5).

    Example:
        >>> one = torch.ones(1)
        >>> t, face = ray_room_exit((one, one, one), (0 * one, 0 * one, one),
        ...                         (4 * one, 2.5 * one, 5 * one))
        >>> float(t), int(face)
        (4.0, 5)
    """
    best_t: Tensor | None = None
    best_face: Tensor | None = None
    faces = ((WALL_X0, WALL_X1), (FLOOR, CEILING), (WALL_Z0, WALL_Z1))
    for o, d, size, (low, high) in zip(origin, direction, room_size, faces, strict=True):
        nudged = d + TINY_DIRECTION
        forward = nudged > 0  # a zero component counts as forward: its exit is at infinity
        inverse = nudged.reciprocal_()
        t = torch.where(forward, (size - o) * inverse, -o * inverse)
        face = torch.where(forward, high, low)
        if best_t is None or best_face is None:
            best_t, best_face = t, face
        else:
            closer = t < best_t
            best_t = torch.where(closer, t, best_t)
            best_face = torch.where(closer, face, best_face)
    assert best_t is not None and best_face is not None
    return best_t, best_face


def box_local(points: Sequence[Tensor] | Tensor, center: Sequence[Tensor | float] | Tensor,
              cos_yaw: Tensor, sin_yaw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Components of points in a yawed box's own frame (arguments broadcast).

    ``x_l = cos (x - c_x) - sin (z - c_z)``, ``y_l = y - c_y``, ``z_l = sin (x - c_x) +
    cos (z - c_z)``: the inverse of the rotation about ``y`` documented in
    :class:`~physlit_aug.scenes.layout.RoomBatch`. With ``center = 0`` it rotates directions.

    Example:
        >>> zero, one = torch.zeros(1), torch.ones(1)
        >>> [float(c) for c in box_local((one, zero, zero), (zero, zero, zero), zero, one)]
        [0.0, 0.0, 1.0]
    """
    rx, rz = points[0] - center[0], points[2] - center[2]
    return cos_yaw * rx - sin_yaw * rz, points[1] - center[1], sin_yaw * rx + cos_yaw * rz


def slab_terms(origin: Sequence[Tensor], direction: Sequence[Tensor], half: Sequence[Tensor]
               ) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor]:
    """``(a + b)`` per axis and ``max(a - b)`` of the slab test in a box's frame (module docs).

    Returns:
        ``((p_x, p_y, p_z), m)`` with ``t_near = -min(p)``, ``t_far = -m``.
    """
    sums = []
    m: Tensor | None = None
    for o, d, h in zip(origin, direction, half, strict=True):
        inverse = _reciprocal(d)
        a = o * inverse
        b = inverse.abs_().mul_(h)
        sums.append(a + b)
        diff = a.sub_(b)
        m = diff if m is None else torch.maximum(m, diff)
    assert m is not None
    return (sums[0], sums[1], sums[2]), m


def segments_hit(origin: Sequence[Tensor], direction: Sequence[Tensor], half: Sequence[Tensor],
                 t_max: float = 1.0) -> Tensor:
    """Whether box-frame segments ``o + t d``, ``0 < t < t_max``, meet ``|x_a| <= h_a``.

    An origin inside the box counts as a hit. Arguments broadcast.

    Example:
        >>> z, one = torch.zeros(1), torch.ones(1)
        >>> hit = segments_hit((-3 * one, z, z), (6 * one, z, z), (one, one, one))
        >>> bool(hit)
        True
    """
    (px, py, pz), m = slab_terms(origin, direction, half)
    p = torch.minimum(torch.minimum(px, py), pz)
    return (m <= p) & (m < 0) & (p > -t_max)


def _box_frames(rooms: RoomBatch) -> tuple[Tensor, Tensor]:
    return torch.cos(rooms.box_yaw), torch.sin(rooms.box_yaw)


def active_slots(rooms: RoomBatch) -> list[int]:
    """Box slots active in at least one scene of the batch (the others are skipped entirely)."""
    return [k for k, on in enumerate(rooms.box_active.any(dim=0).tolist()) if on]


def box_corners(rooms: RoomBatch, slot: int) -> Tensor:
    """World positions of the 8 corners of box ``slot`` in every scene, ``(B,8,3)``."""
    signs = torch.tensor([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)
                          for sz in (-1.0, 1.0)], dtype=rooms.dtype, device=rooms.device)
    local = signs * rooms.box_half[:, slot, None]
    c = torch.cos(rooms.box_yaw[:, slot, None])
    s = torch.sin(rooms.box_yaw[:, slot, None])
    lx, ly, lz = local.unbind(-1)
    world = torch.stack([c * lx + s * lz, ly, -s * lx + c * lz], dim=-1)
    return world + rooms.box_center[:, slot, None]


def screen_bounds(rooms: RoomBatch, points: Tensor, active: Tensor) -> Tensor:
    """Pixel rectangle ``(u0, u1, v0, v1)`` bounding the projection of point sets (with margin).

    A set with a point at or behind the camera plane (``z <= NEAR_PLANE_M``) gets the whole
    image; an inactive one an empty rectangle (``u0 > u1``).

    Shape:
        points ``(B,Q,3)`` world, active ``(B,)`` bool -> ``(B,4)``.
    """
    height, width = rooms.size
    cam = torch.einsum("bij,bqj->bqi", rooms.camera_rotation,
                       points - rooms.camera_position[:, None])
    z = cam[..., 2]
    safe_z = z.clamp_min(NEAR_PLANE_M)
    K = rooms.K
    y = cam[..., 1] / safe_z
    u = K[:, 0, 0, None] * cam[..., 0] / safe_z + K[:, 0, 1, None] * y + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * y + K[:, 1, 2, None]
    rect = torch.stack([u.amin(1) - 1, u.amax(1) + 1, v.amin(1) - 1, v.amax(1) + 1], dim=1)
    full = rect.new_tensor([0.0, width - 1.0, 0.0, height - 1.0])
    rect = torch.where((z <= NEAR_PLANE_M).any(dim=1)[:, None], full, rect)
    return torch.where(active[:, None], rect, rect.new_tensor([1.0, 0.0, 1.0, 0.0]))


def tiles_in_rect(layout: TileLayout, rect: Tensor) -> Tensor:
    """Row indices of the tiles overlapping each scene's pixel rectangle, ``(Q,)`` long."""
    t = layout.tile
    start_u = torch.arange(layout.tiles_w, device=rect.device, dtype=rect.dtype) * t
    start_v = torch.arange(layout.tiles_h, device=rect.device, dtype=rect.dtype) * t
    in_u = (start_u <= rect[:, 1, None]) & (start_u + (t - 1) >= rect[:, 0, None])
    in_v = (start_v <= rect[:, 3, None]) & (start_v + (t - 1) >= rect[:, 2, None])
    return (in_v[:, :, None] & in_u[:, None, :]).reshape(-1).nonzero().squeeze(1)


def _gather_rows(values: Sequence[Tensor], rows: Tensor) -> list[Tensor]:
    """Rows of per-row tensors ``(R, ...)``."""
    return [v.index_select(0, rows) for v in values]


def _per_scene(values: Sequence[Tensor], scene: Tensor) -> list[Tensor]:
    """Per-scene scalars ``(B,)`` for a list of rows, as ``(Q,1)`` columns."""
    table = torch.stack(list(values)).index_select(1, scene)
    return list(table[:, :, None])


def trace_primary(rooms: RoomBatch, layout: TileLayout, origin: Tensor, direction: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest hit of rays from the camera: the room's faces and the active boxes.

    Each box is tested only on the tiles overlapping the screen rectangle that bounds its
    projection (:func:`screen_bounds`).

    Args:
        rooms: the scenes.
        layout: the tile layout of the rays.
        origin: ``(B,3)`` camera centre of each scene (inside the room).
        direction: ``(3,R,S)`` world ray directions.

    Returns:
        ``(t, object_id, axis)``: hit parameter, object id (:mod:`~physlit_aug.scenes.layout`;
        a hit on the window wall inside the window rectangle reports ``WINDOW``) and, for box
        hits, the box-frame axis of the entry face (0 elsewhere). All ``(R,S)``.
    """
    o_rows = layout.per_row(origin)[:, :, None]  # (R,3,1)
    size = layout.per_row(rooms.room_size)[:, :, None]
    t_best, object_id = ray_room_exit(o_rows.unbind(1), direction.unbind(0), size.unbind(1))
    axis = torch.zeros_like(object_id)
    cos_yaw, sin_yaw = _box_frames(rooms)
    for k in active_slots(rooms):
        rect = screen_bounds(rooms, box_corners(rooms, k), rooms.box_active[:, k])
        rows = tiles_in_rect(layout, rect)
        if rows.numel() == 0:
            continue
        scene = layout.scene_of_row(rows)
        c, s = cos_yaw[:, k], sin_yaw[:, k]
        local = box_local(origin.unbind(1), rooms.box_center[:, k].unbind(1), c, s)
        half = rooms.box_half[:, k]
        ox, oy, oz, cq, sq, hx, hy, hz = _per_scene((*local, c, s, *half.unbind(1)), scene)
        dx, dy, dz = direction.index_select(1, rows)
        d_local = (cq * dx - sq * dz, dy, sq * dx + cq * dz)
        (px, py, pz), m = slab_terms((ox, oy, oz), d_local, (hx, hy, hz))
        p = torch.minimum(torch.minimum(px, py), pz)
        t_rows, id_rows, axis_rows = _gather_rows((t_best, object_id, axis), rows)
        closer = (m <= p) & (p < 0) & (p + t_rows > 0)
        entry = torch.where((px <= py) & (px <= pz), 0, torch.where(py <= pz, 1, 2))
        t_best.index_copy_(0, rows, torch.where(closer, -p, t_rows))
        object_id.index_copy_(0, rows, id_rows.masked_fill(closer, FIRST_BOX + k))
        axis.index_copy_(0, rows, torch.where(closer, entry, axis_rows))
    points = o_rows.transpose(0, 1) + t_best * direction
    in_window = ((object_id == layout.per_row(rooms.window_wall)[:, None])
                 & window_contains(rooms, layout, points))
    return t_best, object_id.masked_fill(in_window, WINDOW), axis


def wall_coordinates(points: Tensor, wall: Tensor) -> tuple[Tensor, Tensor]:
    """``(u, v)`` of points on a wall: ``u`` is z on the x-walls, x on the z-walls; ``v`` is y.

    Shape:
        points ``(3, ...)``, wall: object ids broadcastable to ``points[0]``.
    """
    on_x_wall = (wall == WALL_X0) | (wall == WALL_X1)
    return torch.where(on_x_wall, points[2], points[0]), points[1]


def window_contains(rooms: RoomBatch, layout: TileLayout, points: Tensor) -> Tensor:
    """Whether points of the window's wall plane lie strictly inside the window rectangle.

    Shape:
        points ``(3,R,S)`` -> ``(R,S)`` bool (meaningful only for points on that wall).
    """
    u, v = wall_coordinates(points, layout.per_row(rooms.window_wall)[:, None])
    rect = layout.per_row(rooms.window_rect)[:, :, None]
    return (u > rect[:, 0]) & (u < rect[:, 1]) & (v > rect[:, 2]) & (v < rect[:, 3])


def box_surface_frame(rooms: RoomBatch, points: Tensor, scene: Tensor, slot: Tensor,
                      axis: Tensor) -> tuple[Tensor, Tensor]:
    """Box-frame coordinates and world normals of points on box faces (a flat list).

    Args:
        rooms: the scenes.
        points: ``(3,Q)`` world points, each on face ``axis`` of box ``slot`` of scene ``scene``.
        scene: ``(Q,)`` long scene index.
        slot: ``(Q,)`` long box slot.
        axis: ``(Q,)`` long box-frame axis of the face.

    Returns:
        ``(local, normal)``: ``(3,Q)`` box-frame coordinates shifted to ``[0, 2h]`` and ``(3,Q)``
        unit outward world normals (``sign(x_axis)`` along the face axis, rotated to the world).
    """
    row = scene * rooms.box_center.shape[1] + slot
    center = rooms.box_center.reshape(-1, 3).index_select(0, row).T
    half = rooms.box_half.reshape(-1, 3).index_select(0, row).T
    yaw = rooms.box_yaw.reshape(-1).index_select(0, row)
    c, s = torch.cos(yaw), torch.sin(yaw)
    local = torch.stack(box_local(points, center, c, s))
    side = torch.gather(local, 0, axis[None]).sign()
    side = torch.where(side == 0, torch.ones_like(side), side)
    nx, ny, nz = torch.zeros_like(local).scatter_(0, axis[None], side)
    normal = torch.stack([c * nx + s * nz, ny, -s * nx + c * nz])
    return local + half, normal


def room_normals(object_id: Tensor, window_wall: Tensor, dtype: torch.dtype) -> Tensor:
    """Inward world normals of room-face (and window) hits; zeros for box hits.

    Shape:
        object_id ``(...)``, window_wall broadcastable to it -> ``(3, ...)``.
    """
    table = torch.zeros(3, FIRST_BOX, dtype=dtype, device=object_id.device)
    for room_face, normal in ROOM_FACE_NORMALS.items():
        table[:, room_face] = torch.tensor(normal, dtype=dtype)
    face = torch.where(object_id == WINDOW, window_wall, object_id).clamp(max=FIRST_BOX - 1)
    return torch.stack([torch.take(table[i], face) for i in range(3)])


def through_window(rooms: RoomBatch, layout: TileLayout, origin: Tensor, direction: Tensor
                   ) -> tuple[Tensor, Tensor]:
    """Where rays leave the room, and whether they leave through the window aperture.

    Shape:
        origin ``(3,R,S)``, direction ``(3,R,S|1)`` -> ``(t_exit, through)``, ``(R,S)`` each.
    """
    size = layout.per_row(rooms.room_size)[:, :, None]
    t_exit, face = ray_room_exit(origin.unbind(0), direction.unbind(0), size.unbind(1))
    exit_points = origin + t_exit * direction
    through = ((face == layout.per_row(rooms.window_wall)[:, None])
               & window_contains(rooms, layout, exit_points))
    return t_exit, through


def _tile_spheres(origin: Tensor) -> tuple[Tensor, Tensor]:
    """Bounding-box centre ``(3,R)`` and half diagonal ``(R,)`` of each row's points."""
    high, low = origin.amax(dim=2), origin.amin(dim=2)
    extent = (high - low) / 2
    return (high + low) / 2, (extent * extent).sum(0).sqrt()


def occluded_by_boxes(rooms: RoomBatch, layout: TileLayout, origin: Tensor,
                      targets: Tensor | None, directions: Tensor | None,
                      candidates: Tensor, slots: list[int]) -> Tensor:
    """Whether shadow rays from ``origin`` toward each light meet any of the given boxes.

    Point lights: segments ``o + t (L - o)``, ``0 < t < 1``. Distant lights: rays ``o + t d``,
    ``t > 0``. An origin inside a box counts as occluded (no light reaches inside furniture).

    Culling: each tile row has a bounding sphere (centre ``c``, radius ``R``). If the segment from
    a point ``p`` of the tile toward ``L`` meets a box at ``L + s (p - L)``, the segment from ``c``
    passes within ``s R <= R`` of it (for parallel rays within ``R``), so it meets the box grown
    by ``R``; the exact test runs only on the rows whose centre ray meets the grown box and that
    hold a candidate ray.

    Args:
        rooms: the scenes.
        layout: the tile layout.
        origin: ``(3,R,S)`` ray origins (surface points pushed along their normal).
        targets: ``(B,N,3)`` world positions of point lights, or ``None``.
        directions: ``(B,M,3)`` world unit directions toward distant lights, or ``None``.
        candidates: ``(N+M,R,S)`` bool, the rays that need an answer.
        slots: box slots to test.

    Returns:
        ``(N+M,R,S)`` bool, True where occluded (only meaningful on candidates).
    """
    lights: list[tuple[Tensor, bool]] = []
    if targets is not None:
        lights += [(targets[:, n], True) for n in range(targets.shape[1])]
    if directions is not None:
        lights += [(directions[:, m], False) for m in range(directions.shape[1])]
    blocked = torch.zeros_like(candidates)
    wanted_rows = candidates.any(dim=2)  # (N+M, R)
    centre, radius = _tile_spheres(origin)
    cos_yaw, sin_yaw = _box_frames(rooms)
    for k in slots:
        c, s = cos_yaw[:, k], sin_yaw[:, k]
        c_rows, s_rows = layout.per_row(c), layout.per_row(s)
        center = rooms.box_center[:, k]
        half = rooms.box_half[:, k]
        grown = [layout.per_row(half[:, a]) + radius for a in range(3)]
        tile_local = box_local(centre, layout.per_row(center).unbind(1), c_rows, s_rows)
        active = layout.per_row(rooms.box_active[:, k])
        for n, (light, is_point) in enumerate(lights):
            if is_point:
                light_local = box_local(light.unbind(1), center.unbind(1), c, s)
                end = [layout.per_row(a) for a in light_local]
                span = [e - o for e, o in zip(end, tile_local, strict=True)]
                coarse = segments_hit(tile_local, span, grown)
            else:
                d_local = box_local(light.unbind(1), (0.0, 0.0, 0.0), c, s)
                span = [layout.per_row(a) for a in d_local]
                coarse = segments_hit(tile_local, span, grown, t_max=math.inf)
            rows = (coarse & active & wanted_rows[n]).nonzero().squeeze(1)
            if rows.numel() == 0:
                continue
            scene = layout.scene_of_row(rows)
            px, py, pz = origin.index_select(1, rows)
            per_scene = (c, s, *center.unbind(1), *half.unbind(1))
            cq, sq, cx, cy, cz, hx, hy, hz = _per_scene(per_scene, scene)
            o_local = box_local((px, py, pz), (cx, cy, cz), cq, sq)
            if is_point:
                lx, ly, lz = _per_scene(box_local(light.unbind(1), center.unbind(1), c, s), scene)
                hit = segments_hit(o_local, (lx - o_local[0], ly - o_local[1], lz - o_local[2]),
                                   (hx, hy, hz))
            else:
                d_scene = _per_scene(box_local(light.unbind(1), (0.0, 0.0, 0.0), c, s), scene)
                hit = segments_hit(o_local, d_scene, (hx, hy, hz), t_max=math.inf)
            blocked[n].index_copy_(0, rows, blocked[n].index_select(0, rows) | hit)
    return blocked


def light_visibility(rooms: RoomBatch, layout: TileLayout, points: Tensor, normals: Tensor,
                     light_positions: Tensor | None, light_directions: Tensor | None,
                     casters: list[int] | None = None, lights_on: Tensor | None = None
                     ) -> Tensor:
    """Binary visibility of each light from each surface point (hard shadows).

    A point light at ``L`` is visible from ``p`` when the segment from ``p`` (pushed
    ``SHADOW_OFFSET_M`` along the normal) to ``L`` meets no box and, if ``L`` lies outside the
    room, leaves the room through the window. A directional light (the sun) enters only through
    the window: its ray must leave the room through the window rectangle without meeting a box.
    Points facing away from a light (``n . l <= 0``) are shadowed by their own surface:
    visibility 0.

    Args:
        rooms: the scenes.
        layout: the tile layout of ``points``.
        points: ``(3,R,S)`` world surface points.
        normals: ``(3,R,S)`` their unit world normals.
        light_positions: ``(B,N,3)`` world positions of point lights, or ``None``.
        light_directions: ``(B,M,3)`` unit world directions toward distant lights, or ``None``.
        casters: box slots that cast shadows (default: every slot active in the batch).
        lights_on: optional ``(B,N+M)`` bool; rays toward a light that is off in their scene
            are not traced (their visibility is reported as 0).

    Returns:
        ``(N+M,R,S)`` visibility in {0, 1} (points' dtype), point lights first.
    """
    slots = active_slots(rooms) if casters is None else casters
    origin = points + SHADOW_OFFSET_M * normals
    facing: list[Tensor] = []
    gate: list[Tensor | None] = []
    if light_positions is not None:
        size = rooms.room_size[:, None]
        inside = ((light_positions > 0) & (light_positions < size)).all(dim=-1)  # (B,N)
        for n in range(light_positions.shape[1]):
            to_light = layout.per_row(light_positions[:, n])[:, :, None].transpose(0, 1) - points
            facing.append((normals * to_light).sum(0) > 0)
            if bool(inside[:, n].all()):
                gate.append(None)
            else:
                t_exit, through = through_window(rooms, layout, origin, to_light)
                gate.append(layout.per_row(inside[:, n])[:, None] | (t_exit >= 1.0) | through)
    if light_directions is not None:
        for m in range(light_directions.shape[1]):
            direction = layout.per_row(light_directions[:, m])[:, :, None].transpose(0, 1)
            facing.append((normals * direction).sum(0) > 0)
            gate.append(through_window(rooms, layout, origin, direction)[1])
    if not facing:
        return points.new_zeros(0, *points.shape[1:])
    candidates = torch.stack([f if g is None else f & g for f, g in zip(facing, gate,
                                                                          strict=True)])
    if lights_on is not None:
        candidates &= layout.per_row(lights_on).T[:, :, None]
    blocked = occluded_by_boxes(rooms, layout, origin, light_positions, light_directions,
                                candidates, slots)
    return (candidates & ~blocked).to(points.dtype)
