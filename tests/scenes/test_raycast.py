"""Primary rays against closed forms (ray-plane depth, box faces) and a brute-force reference."""

import math

import torch

from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.scenes.layout import (
    CEILING,
    FIRST_BOX,
    FLOOR,
    WALL_X0,
    WALL_X1,
    WALL_Z1,
    WINDOW,
    box_room,
    sample_rooms,
)
from physlit_aug.scenes.raycast import TileLayout, ray_room_exit, segments_hit
from physlit_aug.scenes.render import trace_rooms


def _world_rays(room) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit-z camera rays and their world directions, (3,H,W), written out independently."""
    height, width = room.size
    K = room.K[0].double()
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])
    world = torch.einsum("ji,jhw->ihw", room.camera_rotation[0].double(), cam)
    return cam, world


def test_ray_room_exit_axis_faces() -> None:
    one = torch.ones(6)
    origin = (one * 1.0, one * 1.0, one * 2.0)
    dx = torch.tensor([1.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    dy = torch.tensor([0.0, 0.0, 1.0, -1.0, 0.0, 0.0])
    dz = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, -1.0])
    t, face = ray_room_exit(origin, (dx, dy, dz), (one * 4, one * 2.5, one * 5))
    assert torch.allclose(t, torch.tensor([3.0, 1.0, 1.5, 1.0, 3.0, 2.0]))
    assert face.tolist() == [WALL_X1, WALL_X0, CEILING, FLOOR, WALL_Z1, 4]


def test_segments_hit_limits() -> None:
    zero, one = torch.zeros(4), torch.ones(4)
    # Segments along x from x = -3 with lengths 1.5 (stops short), 2.5 (enters), 10, and one
    # starting inside the box.
    ox = torch.tensor([-3.0, -3.0, -3.0, 0.0])
    dx = torch.tensor([1.5, 2.5, 10.0, 0.1])
    hit = segments_hit((ox, zero, zero), (dx, zero, zero), (one, one, one))
    assert hit.tolist() == [False, True, True, True]
    # Parallel to a slab and outside it: never hits.
    miss = segments_hit((ox, 2 * one, zero), (dx, zero, zero), (one, one, one))
    assert not bool(miss.any())


def test_tile_layout_round_trip_odd_size() -> None:
    layout = TileLayout(batch=2, height=13, width=9)
    image = torch.arange(2 * 2 * 13 * 9, dtype=torch.float32).reshape(2, 2, 13, 9)
    rows = layout.to_tiles(image)
    assert rows.shape == (2, 2 * layout.tiles, 64)
    assert torch.equal(layout.from_tiles(rows), image)


def test_depth_matches_ray_plane_intersection() -> None:
    room = box_room((4.0, 2.5, 5.0), (1.3, 1.1, 0.7), yaw_deg=20.0, pitch_deg=-15.0,
                    fov_deg=70.0, size=(24, 32), dtype=torch.float64)
    geometry = trace_rooms(room)
    _, world = _world_rays(room)
    origin = room.camera_position[0].double()
    # Independent: nearest positive intersection with the six planes x=0, x=W, y=0, y=H, z=0, z=D.
    candidates = []
    for axis, bounds in enumerate(((0.0, 4.0), (0.0, 2.5), (0.0, 5.0))):
        for plane in bounds:
            t = (plane - origin[axis]) / world[axis]
            candidates.append(torch.where(t > 1e-9, t, torch.full_like(t, math.inf)))
    t_expected = torch.stack(candidates).amin(0)
    # Rays have unit camera z, so t is the z-depth.
    assert torch.allclose(geometry.depth[0, 0], t_expected, atol=1e-9)
    assert bool(geometry.mask.all())
    # The camera-frame points are depth * K^-1 (u, v, 1).
    assert torch.allclose(geometry.points, depth_to_points(geometry.depth, geometry.K), atol=1e-9)


def test_box_front_face_depth_and_normal() -> None:
    # Camera at z = 1 looking along +z at a box whose front face is the plane z = 2.5.
    box = ((2.0, 1.0, 3.0), (0.5, 0.5, 0.5), 0.0)
    room = box_room((4.0, 2.5, 5.0), (2.0, 1.0, 1.0), size=(33, 33), boxes=[box],
                    dtype=torch.float64)
    geometry = trace_rooms(room)
    on_box = geometry.object_id[0, 0] == FIRST_BOX
    assert int(on_box.sum()) > 50
    assert torch.allclose(geometry.depth[0, 0][on_box], torch.full_like(
        geometry.depth[0, 0][on_box], 1.5), atol=1e-9)
    front = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    assert torch.allclose(geometry.normals[0][:, on_box], front[:, None].expand(3, -1),
                          atol=1e-9)
    # Closed form of the box's silhouette: |x| <= 0.5 and |y| <= 0.5 at z-depth 1.5.
    points = geometry.points[0]
    inside = (points[0].abs() < 0.5 - 1e-6) & (points[1].abs() < 0.5 - 1e-6) & \
        (geometry.depth[0, 0] < 1.5 + 1e-6)
    assert torch.equal(inside, on_box)


def test_window_pixels_lie_on_their_wall_inside_the_rectangle() -> None:
    room = box_room((4.0, 2.5, 5.0), (3.0, 1.2, 1.0), yaw_deg=-70.0, size=(32, 32),
                    window_rect=(1.5, 3.5, 0.8, 2.0), window_wall=WALL_X0, dtype=torch.float64)
    geometry = trace_rooms(room)
    window = geometry.object_id[0, 0] == WINDOW
    assert int(window.sum()) > 20
    _, world = _world_rays(room)
    hit = room.camera_position[0].double()[:, None, None] + geometry.depth[0] * world
    assert torch.allclose(hit[0][window], torch.zeros_like(hit[0][window]), atol=1e-9)
    z, y = hit[2][window], hit[1][window]
    assert bool(((z > 1.5) & (z < 3.5) & (y > 0.8) & (y < 2.0)).all())
    wall = geometry.object_id[0, 0] == WALL_X0
    zw, yw = hit[2][wall], hit[1][wall]
    assert not bool(((zw > 1.5 + 1e-6) & (zw < 3.5 - 1e-6) & (yw > 0.8 + 1e-6)
                     & (yw < 2.0 - 1e-6)).any())


def _brute_force_hits(rooms) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest box per pixel, every box on every pixel, with the textbook two-plane slab."""
    batch = rooms.batch_size
    height, width = rooms.size
    depth_all = torch.full((batch, height, width), math.inf, dtype=torch.float64)
    ids = torch.full((batch, height, width), -1, dtype=torch.long)
    for b in range(batch):
        room = rooms.select(b)
        _, world = _world_rays(room)
        origin = room.camera_position[0].double()
        for k in range(rooms.box_center.shape[1]):
            if not bool(room.box_active[0, k]):
                continue
            c, s = math.cos(float(room.box_yaw[0, k])), math.sin(float(room.box_yaw[0, k]))
            rel = origin - room.box_center[0, k].double()
            o = torch.tensor([c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]])
            d = torch.stack([c * world[0] - s * world[2], world[1], s * world[0] + c * world[2]])
            half = room.box_half[0, k].double()
            t1 = (-half[:, None, None] - o[:, None, None]) / d
            t2 = (half[:, None, None] - o[:, None, None]) / d
            near = torch.minimum(t1, t2).amax(0)
            far = torch.maximum(t1, t2).amin(0)
            hit = (near <= far) & (near > 0) & (near < depth_all[b])
            depth_all[b] = torch.where(hit, near, depth_all[b])
            ids[b] = torch.where(hit, FIRST_BOX + k, ids[b])
    return depth_all, ids


def test_culled_primary_rays_match_brute_force() -> None:
    rooms = sample_rooms([0, 1, 2, 3, 11, 12], size=(40, 52), dtype=torch.float64)
    geometry = trace_rooms(rooms)
    depth, ids = _brute_force_hits(rooms)
    box = ids >= 0
    closer_than_room = box & (depth <= geometry.depth[:, 0] + 1e-9)
    got = geometry.object_id[:, 0]
    assert int(box.sum()) > 1000
    assert torch.equal(got[closer_than_room], ids[closer_than_room])
    assert torch.allclose(geometry.depth[:, 0][closer_than_room], depth[closer_than_room],
                          atol=1e-9)
    # Pixels not on a box are on the room's faces or the window.
    assert bool((got[~box] < FIRST_BOX).all())


def test_normals_unit_and_facing_the_camera() -> None:
    rooms = sample_rooms(list(range(8)), size=(48, 64))
    geometry = trace_rooms(rooms)
    norm = geometry.normals.norm(dim=1)
    assert torch.allclose(norm, torch.ones_like(norm), atol=1e-5)
    facing = (geometry.normals * geometry.points).sum(dim=1)
    assert bool((facing < 0).all())
    assert bool((geometry.depth > 0).all())
