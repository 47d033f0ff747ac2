"""Every latent seed has a ground-truth scene: procedural rooms as a function of ``z``.

The embedded generator (``physlit_aug/assets/generator.safetensors``) is trained so that
``G(z)`` reproduces the render of :func:`scene_from_latent` ``(z)``; latent relighting can then be
judged against the exact albedo, normals and relit renders of the same scene.

The map ``z -> scene``:

1. ``z (B, Z_DIM)`` is split into a layout block ``z[:, :LAYOUT_DIMS]`` (geometry, materials,
   camera) and a lighting block ``z[:, LAYOUT_DIMS:]``.
2. Each block is normalised to unit second moment, ``x = z_blk / sqrt(mean(z_blk^2))``, the
   normalisation StyleGAN's mapping network applies to the whole ``z`` (Karras et al. 2019).
   ``G`` cannot tell ``z`` from ``c z``; the scene cannot either, and changing the lighting block
   leaves the room unchanged (and vice versa).
3. The sampler's uniforms are ridge functions of ``x``: ``u_k = Phi(a_k . x)`` with fixed unit
   directions ``a_k`` (:func:`projection_directions`, one per uniform slot, seeded) and the
   standard normal CDF ``Phi``. For ``z ~ N(0, I)`` each ``a_k . x`` is close to ``N(0, 1)``
   (exactly the first coordinate of a uniform point on the sphere of radius ``sqrt(d)``), so
   every scene parameter keeps nearly its sampler's marginal distribution, while the whole room
   varies along only ``LAYOUT_DIMS`` latent directions (and the lighting along
   ``LIGHTING_DIMS``): a low-dimensional family of rooms that a small generator can learn from a
   few thousand renders. (One coordinate per uniform, ~300 of them, was tried first: the
   generator then saw too few renders per latent dimension and learnt only the mean image.)
4. The unmodified scene sampler (:func:`~physlit_aug.scenes.layout.sample_rooms`, then
   :func:`~physlit_aug.scenes.lighting.sample_lighting_params`) runs with its uniform draws
   replaced by these ``u``. Each draw is identified by its **call path** in the sampler's source
   (the functions and line offsets from the sampler's entry function down to the draw, plus how
   many times that path has drawn in this room) and every call path owns one fixed slot ``k``
   (:func:`coordinate_tables`, built once from a recording pass over :data:`TABLE_ROOMS` seeded
   rooms, sorted). So the bed width always comes from the same slot, whichever optional furniture
   came before it; call paths unseen in the recording pass take the spare slots in order of use
   (cycling if they run out).
5. The procedural-noise seeds of the textures (``integer()`` draws) are not latent: each is a
   constant of its call path, so the wood grain of a given object never jumps with ``z``.

The room template: the layout sampler's discrete choices (furniture present or not, wall, floor
and material kinds, wood species) are constants of their call path, not latent, so every latent
room has the same furniture (see ``_LayoutDraws``); its geometry and camera draws stay within
:data:`GEOMETRY_SPREAD` of their range around the template's value (a constant of the call
path), while material draws (palette colours, roughness, pattern strengths: the draws inside
:data:`MATERIAL_FUNCTIONS` and every palette pick or jitter) take their whole range, and a
palette pick interpolates between neighbouring palette colours. Lighting keeps its whole range.
So ``z`` chooses materials and lighting of one room seen from nearly one viewpoint. Two wider
families were tried first, with a small generator trained by regression on 2 CPU cores: rooms
whose furniture appears and disappears on hyperplanes of ``z`` (it learnt blurred averages of
both sides of every jump), then one furniture template with the full range of geometry and
camera (after 20 minutes still a blur: moving edges are slow to learn by regression).

Continuity, honestly: every layout parameter (sizes, positions, colours, roughness, camera) is then
a smooth function of ``z`` (composition of the normalisation, ``Phi`` and the sampler's affine maps,
interpolations and clamps, which are continuous), except where the sampler retries a camera that
would start inside furniture. The lighting keeps its discrete choices (the lighting scenario,
lamps on or off, sun or not): thresholds on single uniforms, piecewise constant in the lighting
block, jumping on the hyperplanes ``a_k . x = Phi^-1(t)``; the room never changes with them. The
rendered image is continuous where the scene parameters are, up to pixel-level edges.

References:
    T. Karras, S. Laine, T. Aila, "A Style-Based Generator Architecture for Generative
    Adversarial Networks", CVPR 2019 (z normalisation of the mapping network).
    L. Devroye, "Non-Uniform Random Variate Generation", Springer 1986, Ch. II.2 (inversion:
    ``Phi(x)`` of a standard normal ``x`` is uniform).
"""

from __future__ import annotations

import functools
import sys
import threading
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from types import FrameType
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes import layout as layout_module
from physlit_aug.scenes import lighting as lighting_module
from physlit_aug.scenes import room_recipe
from physlit_aug.scenes.layout import RoomBatch
from physlit_aug.scenes.lighting import cat_lighting_params, room_lighting
from physlit_aug.scenes.render import RoomRender, render_room

LAYOUT_DIMS = 8
"""Latent coordinates of the layout block (geometry, materials, camera)."""
LIGHTING_DIMS = 4
"""Latent coordinates of the lighting block."""
Z_DIM = LAYOUT_DIMS + LIGHTING_DIMS
"""Latent size of the embedded generator and of :func:`scene_from_latent`."""
LAYOUT_SLICE = slice(0, LAYOUT_DIMS)
LIGHTING_SLICE = slice(LAYOUT_DIMS, Z_DIM)
LAYOUT_SLOTS = 344
"""Scene uniforms of the layout sampler (one per call path, plus spares)."""
LIGHTING_SLOTS = 40
"""Scene uniforms of the lighting sampler."""
PROJECTION_SEED = 20_240_601
"""Seed of the fixed projection directions (:func:`projection_directions`)."""
TABLE_ROOMS = 400
"""Seeded rooms (seeds ``0..TABLE_ROOMS-1``) of the recording pass that assigns coordinates."""
UNIFORM_EPS = 1e-9
"""``u`` is clamped to ``[UNIFORM_EPS, 1 - UNIFORM_EPS]``."""
NORMALIZE_EPS = 1e-8
DEFAULT_SIZE = (64, 64)
SEED_MASK = 0x7FFFFFFF
GEOMETRY_SPREAD = 0.15
"""Geometry and camera uniforms move this fraction of their range around the room template."""
MATERIAL_FUNCTIONS = frozenset({"_wood", "_fabric", "_wall_material", "_floor_material",
                                "_lacquer", "_lamp_material"})
"""Layout-sampler functions whose draws are materials (fully latent, not template-bound)."""

_LAYOUT_ROOT = "_sample_room"
_LIGHTING_ROOT = "sample_lighting_params"
_PATCH_LOCK = threading.RLock()

CallPath = tuple[Any, ...]


def _call_path(frame: FrameType | None, filename: str, root: str, skip: str) -> tuple:
    """Functions and line offsets (outermost first) from ``root`` down to a draw in ``filename``.

    Frames of the draw helper class (qualified name starting with ``skip``) are left out, so
    ``d.jitter(...)`` keys on the line that calls ``jitter``.
    """
    parts = []
    while frame is not None:
        code = frame.f_code
        if code.co_filename == filename and not code.co_qualname.startswith(skip):
            parts.append((code.co_qualname, frame.f_lineno - code.co_firstlineno))
            if code.co_name == root:
                break
        frame = frame.f_back
    return tuple(reversed(parts))


class _Stream:
    """Uniforms keyed by call path: from a coordinate table (latent) or a generator (recording).

    Args:
        filename: the sampler's source file.
        root: name of its entry function.
        skip: qualified-name prefix of its draw helper class.
        table: call path + occurrence -> coordinate (latent mode).
        values: the block's uniforms (latent mode); ``None`` records instead.
        generator: source of the recorded draws (recording mode).
    """

    def __init__(self, filename: str, root: str, skip: str,
                 table: dict[CallPath, int] | None = None, values: list[float] | None = None,
                 generator: torch.Generator | None = None) -> None:
        self.filename, self.root, self.skip = filename, root, skip
        self.table = table or {}
        self.values = values
        self.generator = generator
        self.counts: dict[tuple, int] = {}
        self.seen: list[CallPath] = []
        self._spare = len(self.table)
        self.colour_draw = False  # set by the layout draws while a palette colour is drawn

    def _key(self) -> CallPath:
        path = _call_path(sys._getframe(2), self.filename, self.root, self.skip)
        occurrence = self.counts.get(path, 0)
        self.counts[path] = occurrence + 1
        return (*path, occurrence)

    def take(self) -> float:
        key = self._key()
        if self.values is None:
            self.seen.append(key)
            assert self.generator is not None
            return float(torch.rand((), generator=self.generator, dtype=torch.float64))
        index = self.table.get(key)
        if index is None:  # a call path the recording pass never met: next spare coordinate
            index = self._spare
            self._spare += 1
        value = self.values[index % len(self.values)]
        if self.root == _LAYOUT_ROOT and not self._is_material(key):
            # Geometry and camera: the template's value, moved by a small latent offset.
            centre = (zlib.crc32(repr(key).encode()) & SEED_MASK) / (SEED_MASK + 1)
            value = min(max(centre + GEOMETRY_SPREAD * (value - 0.5), UNIFORM_EPS),
                        1.0 - UNIFORM_EPS)
        return value

    def _is_material(self, key: CallPath) -> bool:
        return self.colour_draw or any(
            isinstance(part, tuple) and part[0] in MATERIAL_FUNCTIONS for part in key)

    def constant_seed(self) -> int:
        return zlib.crc32(repr(self._key()).encode()) & SEED_MASK

    def constant_uniform(self) -> float:
        """A fixed number in ``[0, 1)`` for this call path (a discrete choice of the template)."""
        return (zlib.crc32(repr(self._key()).encode()) & SEED_MASK) / (SEED_MASK + 1)


class _LayoutDraws(room_recipe._Draws):
    """Stand-in for the layout sampler's draw object, fed by a :class:`_Stream`.

    Continuous draws come from the latent; discrete ones (``chance``, ``index``) are constants of
    their call path, so every latent room has the same furniture and material kinds (the room
    template) and varies smoothly; ``pick`` interpolates between neighbouring palette entries.
    """

    def __init__(self, stream: _Stream) -> None:
        self._stream = stream

    def uniform(self, low: float = 0.0, high: float = 1.0) -> float:
        return low + (high - low) * self._stream.take()

    def chance(self, probability: float) -> bool:
        return self._stream.constant_uniform() < probability

    def index(self, count: int) -> int:
        return min(int(self._stream.constant_uniform() * count), count - 1)

    def jitter(self, colour: Sequence[float], amount: float = 0.04) -> tuple[float, float, float]:
        self._stream.colour_draw = True
        try:
            return super().jitter(colour, amount)
        finally:
            self._stream.colour_draw = False

    def pick(self, options: Sequence[tuple[float, float, float]]) -> tuple[float, float, float]:
        self._stream.colour_draw = True
        try:
            t = self.uniform() * (len(options) - 1)
        finally:
            self._stream.colour_draw = False
        i = min(int(t), len(options) - 2) if len(options) > 1 else 0
        if len(options) == 1:
            return options[0]
        f = t - i
        a, b = options[i], options[i + 1]
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))

    def integer(self) -> int:
        return self._stream.constant_seed()


class _LightingUniform(lighting_module._Uniform):
    """Stand-in for the lighting sampler's ``_Uniform``: ``u(low, high, n)`` from a stream."""

    def __init__(self, stream: _Stream) -> None:
        self._stream = stream

    def __call__(self, low: float, high: float, n: int = 1) -> Tensor:
        u = torch.tensor([self._stream.take() for _ in range(n)], dtype=torch.float64)
        return low + (high - low) * u


@contextmanager
def _sampler_draws(layout_streams: list[_Stream] | None,
                   lighting_stream: _Stream | None) -> Iterator[None]:
    """Route the samplers' draws to streams while inside (a process-wide lock serialises users).

    The scene sampler builds its own draw object from a seed (``room_recipe._Draws(seed)``) and
    the lighting sampler its own ``lighting._Uniform(generator)``; both names are swapped for the
    duration, the seed passed to the layout sampler being the index of the stream.
    """
    with _PATCH_LOCK:
        saved = room_recipe._Draws, lighting_module._Uniform
        try:
            if layout_streams is not None:
                streams = layout_streams
                def draws(seed: int) -> _LayoutDraws:
                    return _LayoutDraws(streams[int(seed)])

                room_recipe._Draws = draws  # type: ignore[misc,assignment]
            if lighting_stream is not None:
                stream = lighting_stream
                def uniform(generator: torch.Generator) -> _LightingUniform:
                    return _LightingUniform(stream)

                lighting_module._Uniform = uniform  # type: ignore[misc,assignment]
            yield
        finally:
            room_recipe._Draws, lighting_module._Uniform = saved  # type: ignore[misc]


def _layout_stream(**kwargs: Any) -> _Stream:
    return _Stream(room_recipe.__file__, _LAYOUT_ROOT, "_Draws.", **kwargs)


def _lighting_stream(**kwargs: Any) -> _Stream:
    return _Stream(lighting_module.__file__, _LIGHTING_ROOT, "_Uniform.", **kwargs)


def _table(keys: set[CallPath], dims: int, what: str) -> dict[CallPath, int]:
    ordered = sorted(keys, key=repr)
    if len(ordered) > dims:
        raise RuntimeError(f"the {what} sampler draws along {len(ordered)} call paths, more than "
                           f"its {dims} uniform slots")
    return {key: index for index, key in enumerate(ordered)}


@functools.lru_cache(maxsize=1)
def coordinate_tables() -> tuple[dict[CallPath, int], dict[CallPath, int]]:
    """Coordinate of every call path of the layout and lighting samplers (cached).

    A recording pass samples the rooms and lightings of seeds ``0..TABLE_ROOMS-1`` with their
    usual random draws, collects every (call path, occurrence) that draws, and numbers them in
    sorted order. Deterministic: a function of the samplers' source code only.

    Returns:
        ``(layout_table, lighting_table)``, each mapping a call path to a coordinate of its block.
    """
    layout_keys: set[CallPath] = set()
    lighting_keys: set[CallPath] = set()
    for seed in range(TABLE_ROOMS):
        rng = torch.Generator().manual_seed(seed)
        stream = _layout_stream(generator=rng)
        with _sampler_draws([stream], None):
            room = layout_module.sample_rooms([0], size=(1, 1))
        layout_keys.update(stream.seen)
        light = _lighting_stream(generator=rng)
        with _sampler_draws(None, light):
            lighting_module.sample_lighting_params(room, rng)
        lighting_keys.update(light.seen)
    return (_table(layout_keys, LAYOUT_SLOTS, "layout"),
            _table(lighting_keys, LIGHTING_SLOTS, "lighting"))


def normalize_block(z: Tensor, eps: float = NORMALIZE_EPS) -> Tensor:
    """``z / sqrt(mean(z^2) + eps)`` over the last dimension.

    Example:
        >>> round(normalize_block(torch.tensor([[3.0, 4.0]])).pow(2).mean().item(), 6)
        1.0
    """
    return z * (z.square().mean(dim=-1, keepdim=True) + eps).rsqrt()


@functools.lru_cache(maxsize=1)
def projection_directions() -> tuple[Tensor, Tensor]:
    """Fixed unit directions ``a_k`` of the uniform slots, layout and lighting.

    Shapes ``(LAYOUT_SLOTS, LAYOUT_DIMS)`` and ``(LIGHTING_SLOTS, LIGHTING_DIMS)``: standard normal
    rows (seed :data:`PROJECTION_SEED`, float64) normalised to unit length.

    Example:
        >>> layout_dirs, _ = projection_directions()
        >>> layout_dirs.shape, round(float(layout_dirs[0].norm()), 6)
        (torch.Size([344, 8]), 1.0)
    """
    generator = torch.Generator().manual_seed(PROJECTION_SEED)
    out = []
    for slots, dims in ((LAYOUT_SLOTS, LAYOUT_DIMS), (LIGHTING_SLOTS, LIGHTING_DIMS)):
        rows = torch.randn(slots, dims, generator=generator, dtype=torch.float64)
        out.append(rows / rows.norm(dim=1, keepdim=True))
    return out[0], out[1]


def latent_uniforms(z: Tensor) -> tuple[Tensor, Tensor]:
    """Scene uniforms ``u_k = Phi(a_k . normalize_block(z_block))`` of both blocks (float64).

    Args:
        z: ``(B, Z_DIM)`` latents.

    Returns:
        ``(u_layout (B, LAYOUT_SLOTS), u_lighting (B, LIGHTING_SLOTS))`` in ``(0, 1)``.

    Example:
        >>> u_layout, u_light = latent_uniforms(torch.zeros(1, Z_DIM))
        >>> u_layout.shape, float(u_light[0, 0])
        (torch.Size([1, 344]), 0.5)
    """
    z = checks.check_tensor("z", z)
    checks.check_shape("z", z, ("B", Z_DIM))
    checks.check_finite("z", z)
    z = z.detach().to(device="cpu", dtype=torch.float64)
    directions = projection_directions()
    blocks = (z[:, LAYOUT_SLICE], z[:, LIGHTING_SLICE])
    return tuple(torch.special.ndtr(normalize_block(b) @ a.T).clamp(UNIFORM_EPS, 1 - UNIFORM_EPS)
                 for b, a in zip(blocks, directions, strict=True))


def scene_from_latent(z: Tensor, size: int | tuple[int, int] = DEFAULT_SIZE,
                      device: torch.device | str | None = None,
                      dtype: torch.dtype = torch.float32) -> tuple[RoomBatch, Lighting]:
    """The ground-truth scene of each latent: rooms and their lighting (see the module docstring).

    Args:
        z: ``(B, Z_DIM)`` latents (any float dtype and device; only their values are used).
        size: image size ``(H, W)`` (or one int) the rooms' camera renders.
        device: device of the returned tensors (default: the device of ``z``).
        dtype: floating-point dtype of the returned tensors.

    Returns:
        ``(rooms, lighting)``: a :class:`~physlit_aug.scenes.layout.RoomBatch` (``seeds`` are
        ``-1``: not seeded rooms) and its camera-frame :class:`~physlit_aug.physics.lights.Lighting`
        (3 point lights, 1 directional light).

    Example:
        >>> rooms, light = scene_from_latent(torch.zeros(2, Z_DIM), size=(8, 8))
        >>> rooms.batch_size, light.sh.shape
        (2, torch.Size([2, 9, 3]))
    """
    u_layout, u_lighting = latent_uniforms(z)
    device = z.device if device is None else device
    layout_table, lighting_table = coordinate_tables()
    batch = z.shape[0]
    streams = [_layout_stream(table=layout_table, values=u_layout[b].tolist())
               for b in range(batch)]
    with _sampler_draws(streams, None):
        rooms = layout_module.sample_rooms(list(range(batch)), size=size, device="cpu",
                                           dtype=torch.float64)
    params = []
    for b in range(batch):
        stream = _lighting_stream(table=lighting_table, values=u_lighting[b].tolist())
        with _sampler_draws(None, stream):
            params.append(lighting_module.sample_lighting_params(rooms.select(b),
                                                                 torch.Generator()))
    lighting = room_lighting(rooms, cat_lighting_params(params))
    rooms = replace(rooms, seeds=(-1,) * batch).to(device=device, dtype=dtype)
    return rooms, lighting.to(device=device, dtype=dtype)


def render_latent(z: Tensor, size: int | tuple[int, int] = DEFAULT_SIZE,
                  shadows: bool = True, dtype: torch.dtype = torch.float32) -> RoomRender:
    """Render the scene of each latent: :func:`scene_from_latent` then ``render_room``.

    Args:
        z: ``(B, Z_DIM)`` latents.
        size: image size ``(H, W)`` or one int.
        shadows: trace shadow rays.
        dtype: dtype of the render.

    Returns:
        The :class:`~physlit_aug.scenes.render.RoomRender` (image, depth, normals, albedo, ...),
        on the device of ``z``.

    Example:
        >>> render_latent(torch.zeros(1, Z_DIM), size=(8, 8)).image_srgb.shape
        torch.Size([1, 3, 8, 8])
    """
    rooms, lighting = scene_from_latent(z, size=size, dtype=dtype)
    return render_room(rooms, lighting, shadows=shadows)


def latent_image(z: Tensor, size: int = DEFAULT_SIZE[0], supersample: int = 2,
                 chunk: int = 16) -> Tensor:
    """Anti-aliased sRGB render of each latent's scene: the target the generator is trained on.

    The scene is rendered at ``supersample * size`` and box-filtered down (2x2 mean per level of
    supersampling, in sRGB like an image resize), in chunks of ``chunk`` scenes.

    Args:
        z: ``(B, Z_DIM)`` latents.
        size: output side ``R`` (square images).
        supersample: render at ``supersample * R`` (1: the exact render).
        chunk: scenes rendered per call of the renderer.

    Returns:
        ``(B, 3, R, R)`` float32 in ``[0, 1]`` on the device of ``z``.

    Example:
        >>> latent_image(torch.zeros(1, Z_DIM), size=4).shape
        torch.Size([1, 3, 4, 4])
    """
    if supersample < 1 or size < 1:
        raise ValueError(f"size and supersample must be >= 1, got {size}, {supersample}")
    images = []
    for start in range(0, z.shape[0], chunk):
        image = render_latent(z[start:start + chunk].cpu(), size=size * supersample).image_srgb
        if supersample > 1:
            image = F.avg_pool2d(image, supersample)
        images.append(image)
    return torch.cat(images).to(z.device)


def latent_seed_z(seeds: list[int] | range, device: torch.device | str | None = None) -> Tensor:
    """Standard normal latents, one per integer seed (``torch.Generator().manual_seed(seed)``).

    Example:
        >>> latent_seed_z([0, 1]).shape
        torch.Size([2, 12])
    """
    rows = [torch.randn(Z_DIM, generator=torch.Generator().manual_seed(int(s)))
            for s in seeds]
    return torch.stack(rows).to(device)


def scene_fingerprint(z: Tensor) -> str:
    """Short fingerprint of the scenes of ``z``: CRC32 of their parameters rounded to 1e-4.

    Changes when the scene recipe (or the latent map) changes: the embedded generator records it
    in its manifest so a stale generator can be detected.

    Example:
        >>> len(scene_fingerprint(torch.zeros(1, Z_DIM)))
        8
    """
    rooms, lighting = scene_from_latent(z, size=(8, 8), dtype=torch.float64)
    parts = [rooms.room_size, rooms.box_center, rooms.box_half, rooms.box_active.double(),
             rooms.material_color_a, rooms.camera_position, rooms.fov_deg, lighting.sh,
             lighting.point_lights.intensity if lighting.point_lights is not None else None,
             (lighting.directional_lights.irradiance
              if lighting.directional_lights is not None else None)]
    crc = 0
    for part in parts:
        if part is not None:
            rounded = torch.round(part.double() * 1e4).to(torch.int64).reshape(-1).tolist()
            crc = zlib.crc32(repr(rounded).encode(), crc)
    return f"{crc:08x}"


__all__ = [
    "LAYOUT_DIMS",
    "LAYOUT_SLICE",
    "LIGHTING_DIMS",
    "LIGHTING_SLICE",
    "Z_DIM",
    "coordinate_tables",
    "latent_image",
    "latent_seed_z",
    "latent_uniforms",
    "normalize_block",
    "render_latent",
    "scene_fingerprint",
    "scene_from_latent",
]
