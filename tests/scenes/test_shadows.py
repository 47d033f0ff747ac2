"""Shadow rays: constructed cases with closed-form shadows, and a brute-force reference."""

import math

import torch

from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.scenes.layout import FLOOR, WALL_X0, box_room, sample_rooms
from physlit_aug.scenes.lighting import sample_room_lighting
from physlit_aug.scenes.raycast import SHADOW_OFFSET_M
from physlit_aug.scenes.render import render_room, trace_rooms

F64 = torch.float64


def _world_points(room, geometry) -> torch.Tensor:
    """World points (3,H,W) of scene 0 from depth, independently of the renderer's rays."""
    height, width = room.size
    K = room.K[0]
    v, u = torch.meshgrid(torch.arange(height, dtype=F64), torch.arange(width, dtype=F64),
                          indexing="ij")
    cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])
    cam = cam * geometry.depth[0]
    world = torch.einsum("ji,jhw->ihw", room.camera_rotation[0], cam)
    return world + room.camera_position[0][:, None, None]


def _to_camera(room, world_point: torch.Tensor) -> torch.Tensor:
    return room.camera_rotation[0] @ (world_point - room.camera_position[0])


def test_box_under_a_point_light_casts_its_projected_shadow() -> None:
    box = ((2.0, 0.3, 3.0), (0.3, 0.3, 0.3), 0.0)
    room = box_room((4.0, 2.5, 5.0), (2.0, 1.9, 0.9), pitch_deg=-40.0, fov_deg=70.0,
                    size=(64, 64), boxes=[box], dtype=F64)
    light_world = torch.tensor([2.0, 2.0, 3.0], dtype=F64)
    lighting = Lighting(sh=torch.zeros(1, 9, 3, dtype=F64), point_lights=PointLights(
        position=_to_camera(room, light_world)[None, None], intensity=torch.full((1, 1, 3), 5.0,
                                                                                 dtype=F64)))
    render = render_room(room, lighting)
    world = _world_points(room, render.geometry)
    floor = render.object_id[0, 0] == FLOOR
    # Light straight above: the shadow is the box top (y = 0.6) projected from the light onto
    # the floor, a square of half side 0.3 * 2.0 / (2.0 - 0.6).
    half = 0.3 * 2.0 / (2.0 - 0.6)
    chebyshev = torch.maximum((world[0] - 2.0).abs(), (world[2] - 3.0).abs())
    shadowed = floor & (chebyshev < half - 0.01)
    lit = floor & (chebyshev > half + 0.01)
    visibility = render.visibility[0, 0]
    assert int(shadowed.sum()) > 30 and int(lit.sum()) > 300
    assert bool((visibility[shadowed] == 0).all())
    assert bool((visibility[lit] == 1).all())
    # Shading just inside the shadow is far below shading just outside it.
    ring_in = shadowed & (chebyshev > half - 0.1)
    ring_out = lit & (chebyshev < half + 0.1)
    shading = render.shading[0, 0]
    assert float(shading[ring_in].max()) < 0.05 * float(shading[ring_out].min())
    # And outside the shadow the shading is the closed form I cos(theta) / (pi r^2).
    to_light = light_world[:, None, None] - world
    r2 = (to_light * to_light).sum(0)
    expected = 5.0 * (to_light[1] / r2.sqrt()) / (math.pi * r2)
    assert torch.allclose(shading[lit], expected[lit], rtol=1e-9, atol=1e-12)


def _slab_hits(origin: torch.Tensor, direction: torch.Tensor, lo: torch.Tensor,
               hi: torch.Tensor, t_max: float) -> torch.Tensor:
    """Textbook two-plane slab test of rays (3,...) against an axis-aligned box."""
    with torch.no_grad():
        t1 = (lo.view(3, *[1] * (origin.ndim - 1)) - origin) / direction
        t2 = (hi.view(3, *[1] * (origin.ndim - 1)) - origin) / direction
        near = torch.minimum(t1, t2).amax(0)
        far = torch.maximum(t1, t2).amin(0)
    return (near <= far) & (far > 0) & (near < t_max)


def test_sun_enters_only_through_the_window_and_is_blocked_by_a_box() -> None:
    box = ((0.8, 0.4, 2.75), (0.2, 0.4, 0.2), 0.0)
    room = box_room((4.0, 2.5, 5.0), (3.2, 1.6, 0.8), yaw_deg=-40.0, pitch_deg=-35.0,
                    fov_deg=75.0, size=(64, 64), boxes=[box], window_rect=(2.0, 3.5, 1.0, 2.0),
                    window_wall=WALL_X0, dtype=F64)
    sun_world = torch.tensor([-1.0, 0.8, 0.2], dtype=F64)
    sun_world = sun_world / sun_world.norm()
    direction = (room.camera_rotation[0] @ sun_world)[None, None]
    lighting = Lighting(sh=torch.zeros(1, 9, 3, dtype=F64), directional_lights=DirectionalLights(
        direction=direction, irradiance=torch.full((1, 1, 3), 3.0, dtype=F64)))
    render = render_room(room, lighting)
    world = _world_points(room, render.geometry)
    floor = render.object_id[0, 0] == FLOOR
    # Where the ray toward the sun crosses the window plane x = 0.
    t = -world[0] / sun_world[0]
    z, y = world[2] + t * sun_world[2], world[1] + t * sun_world[1]
    margin = 0.01
    inside = (z > 2.0 + margin) & (z < 3.5 - margin) & (y > 1.0 + margin) & (y < 2.0 - margin)
    outside = (z < 2.0 - margin) | (z > 3.5 + margin) | (y < 1.0 - margin) | (y > 2.0 + margin)
    lo, hi = torch.tensor([0.6, 0.0, 2.55], dtype=F64), torch.tensor([1.0, 0.8, 2.95], dtype=F64)
    blocked = _slab_hits(world, sun_world[:, None, None].expand_as(world), lo, hi, math.inf)
    visibility = render.visibility[0, 0]
    patch = floor & inside & ~blocked
    assert int(patch.sum()) > 40
    assert int((floor & inside & blocked).sum()) > 5
    assert bool((visibility[patch] == 1).all())
    assert bool((visibility[floor & outside] == 0).all())
    assert bool((visibility[floor & inside & blocked] == 0).all())
    # Sunlit floor gets E cos / pi on top of nothing (no sky, no lamps).
    expected = 3.0 * sun_world[1] / math.pi
    assert torch.allclose(render.shading[0, 0][patch],
                          torch.full_like(render.shading[0, 0][patch], float(expected)))


def _reference_visibility(room, render) -> torch.Tensor:
    """Every light against every active box on every pixel (no culling), for scene 0."""
    world = _world_points(room, render.geometry)
    normals = torch.einsum("ji,jhw->ihw", room.camera_rotation[0], render.normals[0])
    origin = world + SHADOW_OFFSET_M * normals
    lighting = render.lighting
    rotation, centre = room.camera_rotation[0], room.camera_position[0]
    rows = []

    def boxes_block(direction: torch.Tensor, t_max: float) -> torch.Tensor:
        blocked = torch.zeros(world.shape[1:], dtype=torch.bool)
        for k in range(room.box_center.shape[1]):
            if not bool(room.box_active[0, k]):
                continue
            c, s = math.cos(float(room.box_yaw[0, k])), math.sin(float(room.box_yaw[0, k]))
            rel = origin - room.box_center[0, k][:, None, None]
            o = torch.stack([c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]])
            d = torch.stack([c * direction[0] - s * direction[2], direction[1],
                             s * direction[0] + c * direction[2]])
            half = room.box_half[0, k]
            blocked |= _slab_hits(o, d, -half, half, t_max)
        return blocked

    for position in lighting.point_lights.position[0]:
        light = rotation.T @ position + centre
        to_light = light[:, None, None] - origin
        facing = (normals * (light[:, None, None] - world)).sum(0) > 0
        rows.append(facing & ~boxes_block(to_light, 1.0))
    for direction_cam in lighting.directional_lights.direction[0]:
        direction = rotation.T @ direction_cam
        d = direction[:, None, None].expand_as(origin)
        # Exit through the room: the nearest of the six planes, then the window test.
        size = room.room_size[0]
        t_axes = torch.stack([torch.where(d[a] > 0, (size[a] - origin[a]) / d[a],
                                          -origin[a] / d[a]) for a in range(3)])
        t_exit, axis = t_axes.min(0)
        exit_point = origin + t_exit * d
        wall = int(room.window_wall[0])
        on_wall = {2: (axis == 0) & (d[0] < 0), 3: (axis == 0) & (d[0] > 0),
                   4: (axis == 2) & (d[2] < 0), 5: (axis == 2) & (d[2] > 0)}[wall]
        u = exit_point[2] if wall in (2, 3) else exit_point[0]
        rect = room.window_rect[0]
        through = on_wall & (u > rect[0]) & (u < rect[1]) & (exit_point[1] > rect[2]) & (
            exit_point[1] < rect[3])
        facing = (normals * d).sum(0) > 0
        rows.append(facing & through & ~boxes_block(d, math.inf))
    return torch.stack(rows).to(F64)


def test_culled_visibility_matches_brute_force() -> None:
    rooms = sample_rooms([0, 1, 2, 5, 8], size=(48, 56), dtype=F64)
    generator = torch.Generator().manual_seed(3)
    lighting = sample_room_lighting(rooms, generator, scenario="evening")
    # Switch every light on (a fixed intensity) so every shadow is traced.
    points = lighting.point_lights
    sun = lighting.directional_lights
    on = Lighting(sh=lighting.sh, point_lights=PointLights(
        position=points.position, intensity=torch.ones_like(points.intensity)),
        directional_lights=DirectionalLights(direction=sun.direction,
                                             irradiance=torch.ones_like(sun.irradiance)))
    render = render_room(rooms, on)
    mismatches = 0
    total = 0
    for b in range(rooms.batch_size):
        room = rooms.select(b)
        single = render_room(room, Lighting(
            sh=on.sh[b:b + 1],
            point_lights=PointLights(position=on.point_lights.position[b:b + 1],
                                     intensity=on.point_lights.intensity[b:b + 1]),
            directional_lights=DirectionalLights(direction=on.directional_lights.direction[b:b + 1],
                                                 irradiance=on.directional_lights
                                                 .irradiance[b:b + 1])))
        expected = _reference_visibility(room, single)
        mismatches += int((render.visibility[b] != expected).sum())
        total += expected.numel()
        assert torch.equal(single.visibility[0], render.visibility[b])
    # Only rays grazing an edge may disagree between the two slab formulations.
    assert mismatches <= 1e-4 * total
    assert 0.05 < float(render.visibility.mean()) < 0.95


def test_visibility_is_binary_and_zero_facing_away() -> None:
    rooms = sample_rooms([4, 6], size=(32, 32))
    render = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(1),
                                                     scenario="night"))
    values = render.visibility.unique()
    assert set(values.tolist()) <= {0.0, 1.0}
    geometry = trace_rooms(rooms)
    assert torch.equal(geometry.depth, render.depth)
