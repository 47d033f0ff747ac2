"""Lighting for procedural rooms: sky through the window, the sun, the room's lamps.

Sample, then apply: :func:`sample_lighting_params` draws a :class:`RoomLightingParams` (small
batch tensors, physical quantities) from its own ``torch.Generator``; :func:`room_lighting`
turns it into a :class:`~physlit_aug.physics.lights.Lighting` in the camera frame of each room.

Every room gets the same light count so batches stack: ``N = 3`` point lights (ceiling lamp, left
and right bedside lamps, at the room's light anchors; intensity 0 when off or absent) and
``M = 1`` directional light (the sun, entering only through the window; the renderer's shadow
rays enforce the aperture). The SH environment holds what the discrete lights do not:

* the sky seen through the window, a uniform disk (:func:`~physlit_aug.physics.sh.sh_project_disk`)
  around the window's outward direction whose half angle is the window's angular radius seen
  from the room centre;
* interreflected light, a uniform environment from the integrating-sphere (split-flux) estimate
  of a room's indirect irradiance ``E_ind = rho / (1 - rho) * Phi / A`` for total flux ``Phi``
  entering the room, mean reflectance ``rho`` and surface area ``A`` (Moon, "The Scientific
  Basis of Illuminating Engineering", 1936; IES Lighting Handbook, "interreflections"). The
  flux of a point light of intensity ``I`` is ``4 pi I``; the sun and the sky bring
  ``E * window area * cos`` through the window. ``rho`` is the per-channel mean albedo of the
  room's faces, so indirect light takes their colour.

Light colours are black bodies (:func:`~physlit_aug.physics.color.kelvin_to_rgb`, white-balanced
to :data:`WHITE_BALANCE_K`); units follow :mod:`physlit_aug.physics.lights`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from physlit_aug.physics.color import kelvin_to_rgb
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.sh import sh_project_disk
from physlit_aug.scenes.layout import (
    CEILING,
    FLOOR,
    LIGHT_ANCHORS,
    NUM_LIGHT_ANCHORS,
    WALL_X0,
    WALL_X1,
    WALL_Z0,
    WALL_Z1,
    RoomBatch,
)

WHITE_BALANCE_K = 5000.0
"""Camera white balance: a black body at this temperature renders neutral."""
MAX_REFLECTANCE = 0.85
"""Cap on the mean reflectance in the interreflection estimate (keeps 1 / (1 - rho) finite)."""
SKY_ELEVATION_DEG = 15.0
"""The sky disk is centred this far above the window's outward horizontal direction."""
SKY_HALF_ANGLE_RANGE_DEG = (12.0, 50.0)

SCENARIOS = ("day", "overcast", "evening", "night")
SCENARIO_WEIGHTS = (0.35, 0.2, 0.2, 0.25)

_OUTWARD = {WALL_X0: (-1.0, 0.0, 0.0), WALL_X1: (1.0, 0.0, 0.0), WALL_Z0: (0.0, 0.0, -1.0),
            WALL_Z1: (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class RoomLightingParams:
    """Physical parameters of the lighting of ``B`` rooms (world frame, before projection).

    Args:
        sun_elevation_deg: ``(B,)`` sun elevation above the horizon.
        sun_azimuth_deg: ``(B,)`` sun azimuth from the window's outward normal (toward the wall's
            horizontal tangent ``up x outward``).
        sun_irradiance: ``(B,)`` irradiance on a surface facing the sun (0: no sun).
        sun_kelvin: ``(B,)`` colour temperature of the sun.
        sky_radiance: ``(B,)`` radiance of the sky seen through the window (0: dark outside).
        sky_kelvin: ``(B,)`` colour temperature of the sky.
        lamp_intensity: ``(B,3)`` radiant intensity of the ceiling, left and right lamps.
        lamp_kelvin: ``(B,3)`` their colour temperatures.
        indirect_scale: ``(B,)`` multiplier of the interreflection estimate (1: as estimated).
    """

    sun_elevation_deg: Tensor
    sun_azimuth_deg: Tensor
    sun_irradiance: Tensor
    sun_kelvin: Tensor
    sky_radiance: Tensor
    sky_kelvin: Tensor
    lamp_intensity: Tensor
    lamp_kelvin: Tensor
    indirect_scale: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.sun_irradiance.shape[0])


def cat_lighting_params(params: Sequence[RoomLightingParams]) -> RoomLightingParams:
    """Concatenate parameter batches along the batch dimension."""
    return RoomLightingParams(**{f.name: torch.cat([getattr(p, f.name) for p in params])
                                 for f in fields(RoomLightingParams)})


def cat_lightings(lightings: Sequence[Lighting]) -> Lighting:
    """Concatenate :class:`Lighting` batches with the same light counts."""
    first = lightings[0]
    points = directional = None
    if first.point_lights is not None:
        points = PointLights(
            position=torch.cat([lt.point_lights.position for lt in lightings]),  # type: ignore[union-attr]
            intensity=torch.cat([lt.point_lights.intensity for lt in lightings]))  # type: ignore[union-attr]
    if first.directional_lights is not None:
        directional = DirectionalLights(
            direction=torch.cat([lt.directional_lights.direction for lt in lightings]),  # type: ignore[union-attr]
            irradiance=torch.cat([lt.directional_lights.irradiance for lt in lightings]))  # type: ignore[union-attr]
    return Lighting(sh=torch.cat([lt.sh for lt in lightings]), point_lights=points,
                    directional_lights=directional)


def scale_lighting(lighting: Lighting, factor: Tensor) -> Lighting:
    """Every light of scene ``b`` multiplied by ``factor[b]`` (for example an exposure).

    Shape:
        factor ``(B,)``.

    Example:
        >>> lt = scale_lighting(Lighting(sh=torch.ones(2, 9, 3)), torch.tensor([1.0, 2.0]))
        >>> lt.sh[:, 0, 0].tolist()
        [1.0, 2.0]
    """
    f = factor.to(lighting.sh.dtype)[:, None, None]
    points = directional = None
    if lighting.point_lights is not None:
        points = PointLights(position=lighting.point_lights.position,
                             intensity=lighting.point_lights.intensity * f)
    if lighting.directional_lights is not None:
        directional = DirectionalLights(direction=lighting.directional_lights.direction,
                                        irradiance=lighting.directional_lights.irradiance * f)
    return Lighting(sh=lighting.sh * f, point_lights=points, directional_lights=directional)


def _vec(values: Sequence[Sequence[float]], like: Tensor) -> Tensor:
    return torch.tensor(values, dtype=like.dtype, device=like.device)


def window_frame(rooms: RoomBatch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Outward normal, horizontal tangent, centre and area of each room's window (world frame).

    Returns:
        ``(outward (B,3), tangent (B,3), centre (B,3), area (B,))``.
    """
    like = rooms.room_size
    outward = _vec([_OUTWARD[int(w)] for w in rooms.window_wall.tolist()], like)
    up = torch.zeros_like(outward)
    up[:, 1] = 1.0
    tangent = torch.linalg.cross(up, outward)
    rect = rooms.window_rect
    u, v = (rect[:, 0] + rect[:, 1]) / 2, (rect[:, 2] + rect[:, 3]) / 2
    size = rooms.room_size
    wall = rooms.window_wall
    on_x_wall = (wall == WALL_X0) | (wall == WALL_X1)
    zero = torch.zeros_like(u)
    x = torch.where(on_x_wall, torch.where(wall == WALL_X0, zero, size[:, 0]), u)
    z = torch.where(on_x_wall, u, torch.where(wall == WALL_Z0, zero, size[:, 2]))
    centre = torch.stack([x, v, z], dim=-1)
    area = ((rect[:, 1] - rect[:, 0]) * (rect[:, 3] - rect[:, 2])).clamp_min(0.0)
    return outward, tangent, centre, area


def sun_direction(rooms: RoomBatch, elevation_deg: Tensor, azimuth_deg: Tensor) -> Tensor:
    """World unit vector toward the sun: ``cos(el) (cos(az) n + sin(az) t) + sin(el) up``.

    Shape:
        ``(B,), (B,) -> (B,3)``.
    """
    outward, tangent, _, _ = window_frame(rooms)
    el, az = torch.deg2rad(elevation_deg), torch.deg2rad(azimuth_deg)
    horizontal = torch.cos(az)[:, None] * outward + torch.sin(az)[:, None] * tangent
    direction = torch.cos(el)[:, None] * horizontal
    direction[:, 1] = direction[:, 1] + torch.sin(el)
    return direction / direction.norm(dim=-1, keepdim=True)


def room_reflectance(rooms: RoomBatch) -> Tensor:
    """Area-weighted mean albedo (main colour) of the floor, ceiling and walls, ``(B,3)``."""
    w, h, d = rooms.room_size.unbind(-1)
    areas = torch.stack([w * d, w * d, h * d, h * d, h * w, h * w], dim=-1)  # (B,6)
    faces = [FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1]
    albedo = rooms.material_color_a[:, faces]  # (B,6,3)
    mean = (albedo * areas[..., None]).sum(1) / areas.sum(-1, keepdim=True)
    return mean.clamp(0.0, MAX_REFLECTANCE)


def _to_camera_points(rooms: RoomBatch, points: Tensor) -> Tensor:
    """World points ``(B,N,3)`` -> camera frame."""
    rel = points - rooms.camera_position[:, None]
    return torch.einsum("bij,bnj->bni", rooms.camera_rotation, rel)


def _to_camera_directions(rooms: RoomBatch, directions: Tensor) -> Tensor:
    """World directions ``(B,N,3)`` -> camera frame."""
    return torch.einsum("bij,bnj->bni", rooms.camera_rotation, directions)


def room_lighting(rooms: RoomBatch, params: RoomLightingParams) -> Lighting:
    """The :class:`Lighting` (camera frame) of each room under the given parameters.

    Args:
        rooms: the rooms (window, lamp anchors, camera).
        params: lighting parameters with the same batch size.

    Returns:
        ``Lighting`` with ``sh (B,9,3)``, 3 point lights and 1 directional light.
    """
    like = rooms.room_size
    dtype = like.dtype
    outward, _, centre, area = window_frame(rooms)
    batch = rooms.batch_size

    # Point lights at the anchors; absent lamps are off.
    on = rooms.light_anchor_active.to(dtype)
    lamp_rgb = kelvin_to_rgb(params.lamp_kelvin.to(torch.float64),
                             white_balance_k=WHITE_BALANCE_K).to(dtype)  # (B,3,3)
    intensity = (params.lamp_intensity * on)[..., None] * lamp_rgb
    position = _to_camera_points(rooms, rooms.light_anchor)

    # The sun, through the window.
    sun_dir = sun_direction(rooms, params.sun_elevation_deg, params.sun_azimuth_deg)
    sun_rgb = kelvin_to_rgb(params.sun_kelvin.to(torch.float64),
                            white_balance_k=WHITE_BALANCE_K).to(dtype)
    sun_irradiance = params.sun_irradiance[:, None] * sun_rgb  # (B,3)

    # Sky disk through the window.
    room_centre = rooms.room_size / 2
    distance = (centre - room_centre).norm(dim=-1).clamp_min(0.5)
    radius = torch.sqrt(area / math.pi)
    low, high = (math.radians(a) for a in SKY_HALF_ANGLE_RANGE_DEG)
    half_angle = torch.atan(radius / distance).clamp(low, high)
    sky_dir = outward.clone()
    sky_dir[:, 1] = math.tan(math.radians(SKY_ELEVATION_DEG))
    sky_dir = sky_dir / sky_dir.norm(dim=-1, keepdim=True)
    sky_rgb = kelvin_to_rgb(params.sky_kelvin.to(torch.float64),
                            white_balance_k=WHITE_BALANCE_K).to(dtype)
    sky_radiance = params.sky_radiance[:, None] * sky_rgb
    sh = sh_project_disk(_to_camera_directions(rooms, sky_dir[:, None])[:, 0], half_angle,
                         sky_radiance)

    # Interreflections: uniform environment from the split-flux estimate.
    w, h, d = rooms.room_size.unbind(-1)
    surface = 2 * (w * d + w * h + h * d)
    rho = room_reflectance(rooms)
    sun_cos = (sun_dir * outward).sum(-1).clamp_min(0.0)
    sky_flux = math.pi * torch.sin(half_angle)[:, None] ** 2 * sky_radiance  # on the pane
    flux = (4 * math.pi * intensity.sum(1) + area[:, None] * (sun_irradiance * sun_cos[:, None]
                                                              + sky_flux))
    indirect = rho / (1 - rho) * flux / surface[:, None] * params.indirect_scale[:, None]
    everywhere = torch.full((batch,), math.pi, dtype=dtype, device=like.device)
    sh = sh + sh_project_disk(outward, everywhere, indirect / math.pi)

    return Lighting(
        sh=sh,
        point_lights=PointLights(position=position, intensity=intensity),
        directional_lights=DirectionalLights(
            direction=_to_camera_directions(rooms, sun_dir[:, None]),
            irradiance=sun_irradiance[:, None]),
    )


class _Uniform:
    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator

    def __call__(self, low: float, high: float, n: int = 1) -> Tensor:
        u = torch.rand(n, generator=self.generator, dtype=torch.float64)
        return low + (high - low) * u


def sample_lighting_params(rooms: RoomBatch, generator: torch.Generator,
                           scenario: str | None = None) -> RoomLightingParams:
    """Draw lighting parameters for each room.

    Scenarios (drawn with :data:`SCENARIO_WEIGHTS` unless given): ``day`` (sun through the
    window, bright sky, lamps mostly off), ``overcast`` (bright sky, no sun), ``evening`` (dim
    warm sky, low sun half the time, lamps mostly on), ``night`` (lamps only, at least one on).

    The rooms draw from ``generator`` one after the other, so a room's lighting depends on its
    place in the batch; give each room its own generator (as
    :class:`~physlit_aug.scenes.dataset.SyntheticRooms` does) for batch-independent draws.

    Args:
        rooms: the rooms (only their batch size, dtype and lamp presence are used).
        generator: the source of randomness (a CPU ``torch.Generator``).
        scenario: one of :data:`SCENARIOS` for every room, or ``None`` to draw per room.

    Returns:
        A :class:`RoomLightingParams` of batch ``B``.
    """
    if scenario is not None and scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS} or None, got {scenario!r}")
    u = _Uniform(generator)
    rows = []
    present = rooms.light_anchor_active.tolist()
    for b in range(rooms.batch_size):
        if scenario is None:
            pick = float(u(0.0, 1.0))
            cumulative = 0.0
            name = SCENARIOS[-1]
            for candidate, weight in zip(SCENARIOS, SCENARIO_WEIGHTS, strict=True):
                cumulative += weight
                if pick < cumulative:
                    name = candidate
                    break
        else:
            name = scenario
        elevation = float(u(15.0, 60.0))
        azimuth = float(u(-50.0, 50.0))
        sun_k = float(u(4800.0, 5800.0))
        sky_k = float(u(6500.0, 10000.0))
        lamp_k = u(2500.0, 3300.0, NUM_LIGHT_ANCHORS)
        lamp_k[0] = float(u(2800.0, 4000.0))  # ceiling lamps are often cooler
        lamp = torch.stack([u(3.0, 8.0)[0], u(0.7, 2.0)[0], u(0.7, 2.0)[0]])
        on_draw = u(0.0, 1.0, NUM_LIGHT_ANCHORS)
        sun = sky = 0.0
        if name == "day":
            sun = float(u(3.0, 8.0)) if float(u(0.0, 1.0)) < 0.85 else 0.0
            sky = float(u(0.6, 1.5))
            on = on_draw < 0.12
        elif name == "overcast":
            sky = float(u(1.0, 2.5))
            sky_k = float(u(6000.0, 7500.0))
            on = on_draw < 0.2
        elif name == "evening":
            elevation = float(u(5.0, 18.0))
            sun_k = float(u(2800.0, 4000.0))
            sun = float(u(2.0, 5.0)) if float(u(0.0, 1.0)) < 0.5 else 0.0
            sky = float(u(0.05, 0.3))
            sky_k = float(u(4000.0, 7000.0))
            on = on_draw < 0.7
        else:  # night
            sky = float(u(0.0, 0.03))
            sky_k = float(u(8000.0, 12000.0))
            on = on_draw < 0.6
            exists = [i for i in range(NUM_LIGHT_ANCHORS) if present[b][i]]
            if exists and not any(on[i] for i in exists):
                on[exists[int(u(0.0, 1.0) * len(exists)) % len(exists)]] = True
        rows.append((elevation, azimuth, sun, sun_k, sky, sky_k, lamp * on, lamp_k,
                     float(u(0.8, 1.2))))
    like = rooms.room_size

    def col(i: int) -> Tensor:
        return torch.tensor([r[i] for r in rows], dtype=like.dtype, device=like.device)

    return RoomLightingParams(
        sun_elevation_deg=col(0), sun_azimuth_deg=col(1), sun_irradiance=col(2),
        sun_kelvin=col(3), sky_radiance=col(4), sky_kelvin=col(5),
        lamp_intensity=torch.stack([r[6] for r in rows]).to(device=like.device, dtype=like.dtype),
        lamp_kelvin=torch.stack([r[7] for r in rows]).to(device=like.device, dtype=like.dtype),
        indirect_scale=col(8))


def sample_room_lighting(rooms: RoomBatch, generator: torch.Generator,
                         scenario: str | None = None) -> Lighting:
    """Sample lighting parameters and project them: ``room_lighting(rooms, sample(...))``.

    Example:
        >>> from physlit_aug.scenes.layout import sample_rooms
        >>> rooms = sample_rooms([3], size=(8, 8))
        >>> light = sample_room_lighting(rooms, torch.Generator().manual_seed(0))
        >>> light.sh.shape, light.num_point_lights, light.num_directional_lights
        (torch.Size([1, 9, 3]), 3, 1)
    """
    return room_lighting(rooms, sample_lighting_params(rooms, generator, scenario))


PRESETS = ("bedside lamp", "ceiling lamp", "sun 30deg", "sun 60deg", "overcast", "dusk",
           "all lamps")
"""Named lightings for demos: :func:`lighting_preset`."""


def lighting_preset(rooms: RoomBatch, name: str, generator: torch.Generator,
                    sun_azimuth_deg: Tensor | None = None) -> tuple[Lighting, list[str]]:
    """A named lighting (its free parameters drawn from ``generator``) and a label per room.

    ``bedside lamp`` lights one bedside lamp (the one on the image's left when both exist,
    labelled ``lamp left``/``lamp right``); ``sun 30deg``/``sun 60deg`` put the sun at that
    elevation with a dim sky; ``overcast`` is a bright sky alone; ``dusk`` a low warm sun with
    the lamps on; ``all lamps`` every lamp at night. A room without the requested lamp falls
    back to any lamp it has.

    Args:
        rooms: the rooms.
        name: one of :data:`PRESETS`.
        generator: source of the presets' free parameters.
        sun_azimuth_deg: optional ``(B,)`` sun azimuth (see :class:`RoomLightingParams`);
            drawn when ``None``.

    Returns:
        ``(lighting, labels)``.
    """
    if name not in PRESETS:
        raise ValueError(f"name must be one of {PRESETS}, got {name!r}")
    params = sample_lighting_params(rooms, generator, scenario="night")
    batch = rooms.batch_size
    like = rooms.room_size
    zeros = torch.zeros(batch, dtype=like.dtype, device=like.device)
    u = _Uniform(generator)
    lamps = torch.zeros(batch, NUM_LIGHT_ANCHORS, dtype=like.dtype, device=like.device)
    sun = zeros.clone()
    sky = zeros.clone()
    elevation = params.sun_elevation_deg.clone()
    sun_k = params.sun_kelvin.clone()
    labels: list[str] = []
    present = rooms.light_anchor_active.tolist()
    anchor_x = _to_camera_points(rooms, rooms.light_anchor)[..., 0].tolist()
    for b in range(batch):
        label = name
        if name in ("bedside lamp", "ceiling lamp"):
            bedside = [i for i in (1, 2) if present[b][i]]
            if name == "bedside lamp" and bedside:
                pick = min(bedside, key=lambda i: anchor_x[b][i])
                label = "lamp left" if anchor_x[b][pick] < 0 else "lamp right"
            elif name == "ceiling lamp" and present[b][0]:
                pick = 0
            elif name == "ceiling lamp" and bedside:  # no fixture: the other bedside lamp
                pick = max(bedside, key=lambda i: anchor_x[b][i])
                label = "lamp left" if anchor_x[b][pick] < 0 else "lamp right"
            else:
                options = [i for i in range(NUM_LIGHT_ANCHORS) if present[b][i]] or [0]
                pick = options[0]
                label = LIGHT_ANCHORS[pick].replace("_", " ")
            power = float(u(5.0, 7.0)) if pick == 0 else float(u(1.5, 2.0))
            lamps[b, pick] = power
        elif name.startswith("sun"):
            elevation[b] = float(name.split()[1].removesuffix("deg"))
            sun[b] = float(u(5.0, 8.0))
            sky[b] = float(u(0.3, 0.6))
            sun_k[b] = float(u(5000.0, 5800.0))
        elif name == "overcast":
            sky[b] = float(u(1.5, 2.5))
        elif name == "dusk":
            elevation[b] = float(u(6.0, 12.0))
            sun[b] = float(u(3.0, 5.0))
            sun_k[b] = float(u(2600.0, 3200.0))
            sky[b] = float(u(0.05, 0.15))
            lamps[b] = torch.tensor([4.0, 1.2, 1.2], dtype=like.dtype)
        else:  # all lamps
            lamps[b] = torch.tensor([5.0, 1.5, 1.5], dtype=like.dtype)
        labels.append(label)
    azimuth = params.sun_azimuth_deg if sun_azimuth_deg is None else sun_azimuth_deg.to(zeros)
    preset = RoomLightingParams(
        sun_elevation_deg=elevation, sun_azimuth_deg=azimuth, sun_irradiance=sun,
        sun_kelvin=sun_k, sky_radiance=sky, sky_kelvin=params.sky_kelvin * 0 + 7000.0,
        lamp_intensity=lamps, lamp_kelvin=params.lamp_kelvin,
        indirect_scale=torch.ones_like(zeros))
    return room_lighting(rooms, preset), labels
