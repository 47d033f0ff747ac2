"""Training data of the bundled estimators: the room pool, the shapes pool, crops and the domain
randomisation that turns exact buffers into network input and targets.

Pools hold float16 buffers on the CPU: geometry per scene, radiance and shading per lighting.
Rooms come from :mod:`physlit_aug.scenes` (optionally with jittered camera pitch, roll and
field of view, :func:`jitter_cameras`, rendered exactly); shapes from
:mod:`training.estimators_shapes`; path-traced shards from :mod:`training.estimators_mitsuba`.
Every sample is re-composed from its buffers (``radiance = albedo * shading + specular``) after
crops and zoom, horizontal flips (normal x negated), natural-photo albedo textures mapped on the
surfaces (:func:`apply_photo_textures`), per-object albedo recolouring, exposure, white balance,
vignetting; then gamma, saturation, contrast, blur, noise and JPEG on the encoded image.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from physlit_aug.estimators.nets import ray_channels
from physlit_aug.physics.color import linear_to_srgb, luminance
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov
from physlit_aug.scenes import (
    RoomBatch,
    cat_lightings,
    render_room,
    sample_room_lighting,
    sample_rooms,
)
from training.common import save_checkpoint
from training.estimators_config import Config, DataConfig
from training.estimators_shapes import SHAPES_FORMAT, shapes_batch, uniform

EPS = 1e-6
DEPTH_RANGE = (1e-2, 1e2)
"""Target depths are clamped to this range before the log (a guard against bad buffers)."""
POOL_FORMAT = 1
MAX_OBJECTS = 256
"""Object ids are stored as uint8."""
TEXTURE_SIZE = 64
"""Side of the photo textures (texels); one tile covers :data:`TEXTURE_PERIOD_M` metres."""
TEXTURE_PERIOD_M = (0.4, 2.5)


@dataclass
class Pool:
    """Pre-rendered scenes (float16 on the CPU): geometry per scene, radiance per lighting.

    ``mask`` marks the pixels with ground truth (``None``: all of them), ``sky`` those that
    show no surface (``None``: none; the sky head's target); ``recolorable`` says whether
    per-object albedo changes re-render exactly (it needs the specular part apart)."""

    depth: Tensor       # (N,1,H,W)
    normals: Tensor     # (N,3,H,W)
    albedo: Tensor      # (N,3,H,W)
    object_id: Tensor   # (N,1,H,W) uint8
    radiance: Tensor    # (N,L,3,H,W)
    shading: Tensor     # (N,L,3,H,W)
    exposure: Tensor    # (N,L) float32
    K: Tensor           # (N,3,3) float32 intrinsics at (H, W)
    mask: Tensor | None = None  # (N,1,H,W) bool
    recolorable: bool = True
    sky: Tensor | None = None   # (N,1,H,W) bool

    @property
    def rooms(self) -> int:
        return int(self.depth.shape[0])

    @property
    def lightings(self) -> int:
        return int(self.radiance.shape[1])


# --- the room pool -------------------------------------------------------------------------------


def _camera_settings(data: DataConfig | None) -> dict[str, object]:
    """The camera jitter of ``data`` (empty when there is none: old pools keep their keys)."""
    if data is None or (data.camera_pitch_deg == 0.0 and data.camera_roll_deg == 0.0
                        and data.fov_range == (0.0, 0.0)):
        return {}
    return {"pitch": data.camera_pitch_deg, "roll": data.camera_roll_deg,
            "fov": list(data.fov_range)}


def _pool_key(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int,
              camera: dict[str, object] | None = None) -> str:
    fields: dict[str, object] = {"format": POOL_FORMAT, "seeds": [seeds[0], seeds[-1], len(seeds)],
                                 "lightings": lightings, "size": list(size), "seed": seed}
    if camera:
        fields["camera"] = camera
    return hashlib.sha256(json.dumps(fields).encode()).hexdigest()[:12]


def _lighting_seed(seed: int, room: int, lighting: int) -> int:
    digest = hashlib.sha256(f"{seed}/{room}/{lighting}".encode()).digest()
    return int.from_bytes(digest[:7], "little")


def jitter_cameras(rooms: RoomBatch, data: DataConfig | None, seed: int) -> RoomBatch:
    """Rooms seen by cameras with extra pitch and roll (uniform in ``+-data.camera_*_deg``) and
    a field of view from ``data.fov_range``; each room's draw depends on ``(seed, room seed)``
    only. The camera stays where it is; the renderer traces the new view exactly.

    Example:
        >>> rooms = sample_rooms([3], size=(8, 8))
        >>> cfg = DataConfig(camera_roll_deg=20.0, fov_range=(40.0, 40.0))
        >>> jitter_cameras(rooms, cfg, 0).fov_deg.tolist()
        [40.0]
    """
    if not _camera_settings(data):
        return rooms
    assert data is not None
    rotations, fovs = [], []
    for index, room_seed in enumerate(rooms.seeds):
        generator = torch.Generator().manual_seed(_lighting_seed(seed, int(room_seed), -7))
        u = torch.rand(3, generator=generator, dtype=torch.float64)
        pitch = math.radians(data.camera_pitch_deg * (2.0 * float(u[0]) - 1.0))
        roll = math.radians(data.camera_roll_deg * (2.0 * float(u[1]) - 1.0))
        cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
        # World-to-camera rows (right, down, forward): pitch about "right", then roll about
        # "forward", both in the camera frame.
        pitch_m = torch.tensor([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]],
                               dtype=torch.float64)
        roll_m = torch.tensor([[cr, sr, 0.0], [-sr, cr, 0.0], [0.0, 0.0, 1.0]],
                              dtype=torch.float64)
        base = rooms.camera_rotation[index].double().cpu()
        rotations.append(roll_m @ pitch_m @ base)
        low, high = data.fov_range
        fovs.append(float(rooms.fov_deg[index]) if high == 0.0
                    else low + (high - low) * float(u[2]))
    rotation = torch.stack(rotations).to(rooms.camera_rotation)
    fov = torch.tensor(fovs).to(rooms.fov_deg)
    K = intrinsics_from_fov(fov, rooms.size[0], rooms.size[1],
                            batch_size=rooms.batch_size).to(rooms.K)
    return dataclasses.replace(rooms, camera_rotation=rotation, fov_deg=fov, K=K)


def render_chunk(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int,
                 device: torch.device, data: DataConfig | None = None) -> dict[str, Tensor]:
    """Render rooms under ``lightings`` lightings each (lighting ``k`` of room ``s`` is drawn from
    a generator seeded by ``(seed, s, k)`` so chunks do not depend on the batching), seen by the
    cameras of :func:`jitter_cameras` (``data``'s jitter; none by default)."""
    rooms = jitter_cameras(sample_rooms(list(seeds), size=size, device=device), data, seed)
    radiance, shading, exposure = [], [], []
    geometry = None
    first = None
    for k in range(lightings):
        parts = []
        for s in seeds:
            generator = torch.Generator().manual_seed(_lighting_seed(seed, int(s), k))
            view = jitter_cameras(sample_rooms([s], size=(4, 4)), data, seed)
            parts.append(sample_room_lighting(view, generator))
        lighting = cat_lightings(parts)
        out = render_room(rooms, lighting, geometry=geometry)
        geometry = out.geometry if geometry is None else geometry
        first = out if first is None else first
        radiance.append(out.radiance.half().cpu())
        shading.append(out.shading.half().cpu())
        exposure.append(out.exposure.float().cpu())
    assert first is not None
    return {"K": first.K.float().cpu(),
            "depth": first.depth.half().cpu(), "normals": first.normals.half().cpu(),
            "albedo": first.albedo.half().cpu(),
            "object_id": first.object_id.clamp(0, MAX_OBJECTS - 1).to(torch.uint8).cpu(),
            "radiance": torch.stack(radiance, 1), "shading": torch.stack(shading, 1),
            "exposure": torch.stack(exposure, 1)}


def _cached_chunks(folder: Path, count: int, make: Callable[[int], dict[str, Tensor]],
                   label: str, log: Callable[[str], None],
                   fill_K: Callable[[], Tensor] | None = None) -> Pool:
    """Load or make ``count`` chunks under ``folder``; each finished chunk is saved at once, so a
    killed run keeps what it rendered."""
    folder.mkdir(parents=True, exist_ok=True)
    chunks = []
    start = time.time()
    for index in range(count):
        path = folder / f"chunk_{index:04d}.pt"
        if path.is_file():
            chunks.append(torch.load(path, weights_only=True))
            continue
        chunk = make(index)
        save_checkpoint(path, chunk)  # atomic: a killed build keeps whole chunks only
        chunks.append(chunk)
        log(f"{label}: chunk {index + 1}/{count} ({time.time() - start:.0f} s)")
    keys = set.intersection(*(set(c) for c in chunks))
    merged = {key: torch.cat([c[key] for c in chunks]) for key in keys}
    if "K" not in merged and fill_K is not None:  # chunks cached before K was stored
        merged["K"] = fill_K()
    return Pool(**merged)  # type: ignore[arg-type]


def build_pool(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int,
               batch: int, cache_dir: Path, device: torch.device,
               log: Callable[[str], None], data: DataConfig | None = None) -> Pool:
    """Render (or load the cached chunks of) the room pool (``data``: its camera jitter)."""
    camera = _camera_settings(data)
    folder = cache_dir / f"rooms_{_pool_key(seeds, lightings, size, seed, camera)}"
    count = math.ceil(len(seeds) / batch)

    def make(index: int) -> dict[str, Tensor]:
        return render_chunk(seeds[index * batch:(index + 1) * batch], lightings, size, seed,
                            device, data)

    return _cached_chunks(folder, count, make, f"rooms ({len(seeds)} x {lightings} lightings)",
                          log, fill_K=lambda: jitter_cameras(sample_rooms(list(seeds), size=size),
                                                             data, seed).K.float())


def build_shapes_pool(total: int, size: int, seed: int, batch: int, cache_dir: Path,
                      log: Callable[[str], None]) -> Pool:
    """Pre-generate :func:`shapes_batch` samples (chunk ``i`` from its own seeded generator)."""
    # Chunk i depends on (seed, i, size, batch) only, so a larger pool reuses a smaller one's.
    key = hashlib.sha256(json.dumps({"format": POOL_FORMAT, "shapes": SHAPES_FORMAT,
                                     "size": size, "seed": seed,
                                     "batch": batch}).encode()).hexdigest()[:12]
    count = math.ceil(total / batch)

    def make(index: int) -> dict[str, Tensor]:
        generator = torch.Generator().manual_seed(_lighting_seed(seed, -1, index))
        n = min(batch, total - index * batch)
        raw = shapes_batch(n, size, generator)
        K = raw.pop("K").float()
        out = {k: (v.half() if v.is_floating_point() else v) for k, v in raw.items()}
        out["K"] = K
        out["radiance"], out["shading"] = out["radiance"][:, None], out["shading"][:, None]
        out["exposure"] = raw["exposure"].float()[:, None]
        return out

    return _cached_chunks(cache_dir / f"shapes_{key}", count, make, f"shapes ({total})", log)


def build_texture_bank(count: int, seed: int) -> Tensor | None:
    """``count`` natural-photo albedo textures (train split only), or ``None`` for 0."""
    if count == 0:
        return None
    from physlit_aug.scenes.photo_textures import texture_bank

    generator = torch.Generator().manual_seed(_lighting_seed(seed, -3, 0))
    return texture_bank("train", (TEXTURE_SIZE, TEXTURE_SIZE), generator, count=count).float()


# --- crops ---------------------------------------------------------------------------------------


def _crop_resize(x: Tensor, top: int, left: int, side: int, size: int, mode: str) -> Tensor:
    patch = x[:, :, top:top + side, left:left + side].float()
    if side == size:
        return patch
    if mode == "nearest":
        return F.interpolate(patch, size=(size, size), mode="nearest")
    return F.interpolate(patch, size=(size, size), mode="bilinear", align_corners=False,
                         antialias=side > size)


def pool_samples(pool: Pool, count: int, config: Config, generator: torch.Generator,
                 pairs: bool = False) -> dict[str, Tensor]:
    """``count`` random crops (random room, lighting, zoom and position) of the pool.

    With ``pairs`` the second half repeats the first half's crops under another of the room's
    lightings; ``partner`` (``(count,)`` long) holds, for such a repeat, the index of the crop it
    repeats, and -1 elsewhere (:func:`compose_batch` gives partners the same flip and
    recolouring). ``rays`` are what the net is told (the true camera's or the default field of
    view's), ``true_rays`` the true camera's; ``mask`` the pixels with ground truth."""
    size = config.train.crop_size
    height, width = pool.depth.shape[-2:]
    zoom_low, zoom_high = config.augment.zoom_range
    assumed = intrinsics_from_fov(DEFAULT_FOV_DEG, height, width)
    first = count // 2 if pairs else count  # the crops that get a partner (pairs) or all
    crops = []
    for _ in range(first + (count % 2 if pairs else 0)):
        room = int(torch.randint(pool.rooms, (1,), generator=generator))
        light = int(torch.randint(pool.lightings, (1,), generator=generator))
        zoom = float(uniform(generator, zoom_low, zoom_high, 1))
        side = round(size / zoom * min(height, width) / 128)
        side = max(8, min(side, height, width))
        top = int(torch.randint(height - side + 1, (1,), generator=generator))
        left = int(torch.randint(width - side + 1, (1,), generator=generator))
        # The rays the net is told: the true camera's, or (as at inference, where the camera is
        # unknown) those of the default field of view.
        use_true = float(torch.rand(1, generator=generator)) >= config.augment.assumed_fov_prob
        crops.append((room, light, side, top, left, use_true))
    partner = [-1] * len(crops)
    if pairs:  # the partners, after the odd one out when count is odd
        for index in range(first):
            room, light, side, top, left, use_true = crops[index]
            other = int(torch.randint(pool.lightings - 1, (1,), generator=generator))
            crops.append((room, other + (other >= light), side, top, left, use_true))
            partner.append(index)
    fields: dict[str, list[Tensor]] = {k: [] for k in ("depth", "normals", "albedo", "object_id",
                                                       "radiance", "shading", "exposure",
                                                       "rays", "true_rays", "mask", "sky")}
    for room, light, side, top, left, use_true in crops:
        maps = {"depth": pool.depth[room:room + 1], "normals": pool.normals[room:room + 1],
                "albedo": pool.albedo[room:room + 1],
                "radiance": pool.radiance[room:room + 1, light],
                "shading": pool.shading[room:room + 1, light]}
        for key, value in maps.items():
            fields[key].append(_crop_resize(value, top, left, side, size, "bilinear"))
        fields["object_id"].append(_crop_resize(pool.object_id[room:room + 1].float(), top, left,
                                                side, size, "nearest").to(torch.uint8))
        mask = (pool.mask[room:room + 1].float() if pool.mask is not None
                else torch.ones(1, 1, height, width))
        fields["mask"].append(_crop_resize(mask, top, left, side, size, "nearest") > 0.5)
        sky = (pool.sky[room:room + 1].float() if pool.sky is not None
               else torch.zeros(1, 1, height, width))
        fields["sky"].append(_crop_resize(sky, top, left, side, size, "nearest") > 0.5)
        fields["exposure"].append(pool.exposure[room:room + 1, light])
        true_rays = ray_channels(pool.K[room:room + 1].float(), height, width)
        rays = true_rays if use_true else ray_channels(assumed, height, width)
        fields["rays"].append(_crop_resize(rays, top, left, side, size, "bilinear"))
        fields["true_rays"].append(_crop_resize(true_rays, top, left, side, size, "bilinear"))
    out = {key: torch.cat(values) for key, values in fields.items()}
    out["normals"] = out["normals"] / out["normals"].norm(dim=1, keepdim=True).clamp_min(EPS)
    out["partner"] = torch.tensor(partner, dtype=torch.long)
    out["recolorable"] = torch.full((len(crops),), pool.recolorable)
    return out


# --- camera and material randomisation ------------------------------------------------------------


def _gaussian_blur(image: Tensor, sigma: float) -> Tensor:
    radius = max(1, math.ceil(2.5 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    channels = image.shape[1]
    padded = F.pad(image, (radius, radius, radius, radius), mode="reflect")
    out = F.conv2d(padded, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    return F.conv2d(out, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)


def _jpeg(image: Tensor, quality: int) -> Tensor:
    """JPEG round trip of a ``(3,H,W)`` image in [0, 1] (Pillow's encoder, 4:2:0 chroma)."""
    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG", quality=quality)
    decoded = np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))
    return torch.from_numpy(decoded.copy()).permute(2, 0, 1).float() / 255.0


def vignetting(count: int, height: int, width: int, strength: Tensor) -> Tensor:
    """Radial falloff ``1 - strength * r^2`` ``(B,1,H,W)``, ``r`` = 1 at the corners.

    Example:
        >>> v = vignetting(1, 3, 3, torch.tensor([0.4]))
        >>> round(v[0, 0, 1, 1].item(), 3), round(v[0, 0, 0, 0].item(), 3)
        (1.0, 0.6)
    """
    y = torch.linspace(-1.0, 1.0, height)[:, None] * height
    x = torch.linspace(-1.0, 1.0, width)[None, :] * width
    r2 = (x * x + y * y) / float(height * height + width * width)
    return 1.0 - strength.view(count, 1, 1, 1) * r2[None, None]


def _bilinear_texels(bank: Tensor, index: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bank textures ``(T,3,S,S)`` sampled (bilinear, wrapping) at texel coordinates ``(N,)``:
    ``(N,3)``."""
    size = bank.shape[-1]
    flat = bank.permute(0, 2, 3, 1).reshape(-1, 3)
    x0, y0 = torch.floor(u), torch.floor(v)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    ix0, iy0 = x0.long() % size, y0.long() % size
    ix1, iy1 = (ix0 + 1) % size, (iy0 + 1) % size
    base = index * size * size

    def at(iy: Tensor, ix: Tensor) -> Tensor:
        return flat[base + iy * size + ix]

    top = at(iy0, ix0) * (1 - fx) + at(iy0, ix1) * fx
    bottom = at(iy1, ix0) * (1 - fx) + at(iy1, ix1) * fx
    return top * (1 - fy) + bottom * fy


def apply_photo_textures(albedo: Tensor, normals: Tensor, points: Tensor, object_id: Tensor,
                         bank: Tensor, probability: float, generator: torch.Generator,
                         source: Tensor | None = None) -> Tensor:
    """Replace the albedo of random objects (each with ``probability``) by a photo texture mapped
    on the surface: texture coordinates are the point's position along two tangents of its
    normal (planar faces get a correctly foreshortened, perspective texture), one tile per
    0.4-2.5 m with a random offset. ``source`` (``(B,)`` long) lets a crop reuse another crop's
    draw (a pair under two lightings). Shapes: ``(B,3,H,W)`` maps, ``object_id`` ``(B,1,H,W)``.
    """
    count = albedo.shape[0]
    source = torch.arange(count) if source is None else source
    chosen = (torch.rand(count, MAX_OBJECTS, generator=generator) < probability)[source]
    texture = torch.randint(bank.shape[0], (count, MAX_OBJECTS), generator=generator)[source]
    period = uniform(generator, *TEXTURE_PERIOD_M, count, MAX_OBJECTS)[source]
    offset = torch.rand(count, MAX_OBJECTS, 2, generator=generator)[source] * TEXTURE_SIZE
    ids = object_id[:, 0].long()
    batch_index = torch.arange(count)[:, None, None].expand_as(ids)
    apply = chosen[batch_index, ids]
    if not bool(apply.any()):
        return albedo
    # Tangent frame: t1 = normalize(n x a), a = world-ish "up" unless n is nearly along it.
    n = normals.permute(0, 2, 3, 1)[apply]
    p = points.permute(0, 2, 3, 1)[apply]
    up = torch.tensor([0.0, 1.0, 0.0]).expand_as(n)
    side = torch.tensor([1.0, 0.0, 0.0]).expand_as(n)
    axis = torch.where(n[:, 1:2].abs() > 0.9, side, up)
    t1 = torch.linalg.cross(n, axis)
    t1 = t1 / t1.norm(dim=1, keepdim=True).clamp_min(EPS)
    t2 = torch.linalg.cross(n, t1)
    b, i = batch_index[apply], ids[apply]
    scale = TEXTURE_SIZE / period[b, i]
    u = (p * t1).sum(1) * scale + offset[b, i, 0]
    v = (p * t2).sum(1) * scale + offset[b, i, 1]
    values = _bilinear_texels(bank, texture[b, i], u, v)
    out = albedo.permute(0, 2, 3, 1).clone()
    out[apply] = values.to(out.dtype)
    return out.permute(0, 3, 1, 2).contiguous()


def compose_batch(raw: dict[str, Tensor], config: Config, generator: torch.Generator,
                  recolor: bool, textures: Tensor | None = None) -> dict[str, Tensor]:
    """Domain randomisation of exact buffers -> network input and targets.

    Returns ``image`` (sRGB, what the nets see), ``normals``, ``log_depth``, ``albedo``,
    ``shading`` (image units, 3 channels), ``diffuse`` (``albedo * shading``), ``unclipped``,
    ``valid`` (pixels with ground truth, float), ``sky`` (pixels without a surface, float),
    ``rays``, ``true_rays`` and ``partner`` (from
    ``raw`` when given, else all -1). A crop with a partner takes the partner's flip, photo
    textures and recolouring (the same surfaces); its exposure, white balance, vignetting and
    camera tone are its own. Vignetting darkens the shading target with the image (the shading
    is what multiplies the albedo into the image).
    """
    aug = config.augment
    count, _, height, width = raw["depth"].shape
    partner = raw.get("partner", torch.full((count,), -1, dtype=torch.long))
    source = torch.where(partner >= 0, partner, torch.arange(count))
    normals, depth = raw["normals"].float(), raw["depth"].float()
    albedo, shading = raw["albedo"].float(), raw["shading"].float()
    radiance, object_id = raw["radiance"].float(), raw["object_id"].long()
    rays = raw["rays"].float() if "rays" in raw else ray_channels(
        raw["K"].float(), height, width)
    true_rays = raw["true_rays"].float() if "true_rays" in raw else rays
    valid = raw["mask"].float() if "mask" in raw else torch.ones_like(depth)
    sky = raw["sky"].float() if "sky" in raw else torch.zeros_like(depth)
    recolorable = raw.get("recolorable", torch.ones(count, dtype=torch.bool))
    flip = (torch.rand(count, generator=generator) < aug.flip_prob)[source]
    if bool(flip.any()):
        def flipped(x: Tensor) -> Tensor:
            return torch.where(flip[:, None, None, None], x.flip(-1), x)

        normals, depth, albedo = flipped(normals), flipped(depth), flipped(albedo)
        shading, radiance, object_id = flipped(shading), flipped(radiance), flipped(object_id)
        rays, true_rays, valid = flipped(rays), flipped(true_rays), flipped(valid)
        sky = flipped(sky)

        def mirror_x(x: Tensor) -> Tensor:  # a mirrored image: the view of a mirrored camera
            return torch.cat([torch.where(flip[:, None, None, None], -x[:, :1], x[:, :1]),
                              x[:, 1:]], dim=1)

        normals, rays, true_rays = mirror_x(normals), mirror_x(rays), mirror_x(true_rays)
    specular = (radiance - albedo * shading).clamp_min(0.0)
    if recolor and textures is not None and aug.photo_texture_prob > 0.0:
        points = torch.cat([true_rays, torch.ones_like(depth)], dim=1) * depth
        textured = apply_photo_textures(albedo, normals, points, object_id, textures,
                                        aug.photo_texture_prob, generator, source)
        albedo = torch.where(recolorable[:, None, None, None], textured, albedo)
    if recolor:
        gains = torch.exp(0.45 * torch.randn(count, MAX_OBJECTS, 3, generator=generator))
        apply = (torch.rand(count, generator=generator) < aug.recolor_prob).float()
        apply = apply * recolorable.float()
        gains = (1.0 + apply[:, None, None] * (gains - 1.0))[source]
        batch_index = torch.arange(count)[:, None, None].expand_as(object_id[:, 0])
        per_pixel = gains[batch_index, object_id[:, 0]].permute(0, 3, 1, 2)
        albedo = (albedo * per_pixel).clamp(0.0, 0.95)
    stops = uniform(generator, *aug.exposure_stops, count)
    exposure = raw["exposure"].float() * torch.pow(2.0, stops)
    red_blue = uniform(generator, -aug.white_balance, aug.white_balance, count)
    green = 0.05 * torch.randn(count, generator=generator)
    balance = torch.exp(torch.stack([red_blue, green, -red_blue], 1))
    balance = balance / luminance(balance[:, :, None, None]).view(count, 1)
    strength = uniform(generator, *aug.vignetting_strength, count) * (
        torch.rand(count, generator=generator) < aug.vignetting_prob).float()
    falloff = vignetting(count, height, width, strength)
    scale = (exposure[:, None] * balance)[:, :, None, None] * falloff
    shading_image = shading * scale
    diffuse = albedo * shading_image
    linear = diffuse + specular * scale
    if aug.sky_prob > 0.0:
        linear = randomise_sky(linear, sky, valid, generator, aug.sky_prob)
    unclipped = ((linear.amax(dim=1, keepdim=True) < 1.0)
                 & (specular.amax(1, keepdim=True) * exposure[:, None, None, None] < 0.05)
                 & (valid > 0.5))
    image = linear_to_srgb(linear.clamp(0.0, 1.0))

    # Camera-like tone changes on the encoded image (targets unchanged: robustness only).
    gamma = uniform(generator, *aug.gamma_range, count)[:, None, None, None]
    image = image.clamp_min(0.0) ** gamma
    grey = image.mean(dim=1, keepdim=True)
    saturation = uniform(generator, *aug.saturation_range, count)[:, None, None, None]
    image = grey + saturation * (image - grey)
    mean = image.mean(dim=(1, 2, 3), keepdim=True)
    contrast = uniform(generator, *aug.contrast_range, count)[:, None, None, None]
    image = (mean + contrast * (image - mean)).clamp(0.0, 1.0)
    rows = []
    for b in range(count):
        x = image[b:b + 1]
        if float(torch.rand(1, generator=generator)) < aug.blur_prob:
            x = _gaussian_blur(x, float(uniform(generator, *aug.blur_sigma, 1)))
        sigma = float(torch.rand(1, generator=generator)) * aug.noise_std_max
        x = x + sigma * torch.randn(x.shape, generator=generator) * (0.5 + x)
        if float(torch.rand(1, generator=generator)) < aug.jpeg_prob:
            low, high = aug.jpeg_quality
            quality = int(torch.randint(low, high + 1, (1,), generator=generator))
            x = _jpeg(x[0], quality)[None]
        rows.append(x.clamp(0.0, 1.0))
    return {"image": torch.cat(rows), "normals": normals,
            "log_depth": depth.clamp(DEPTH_RANGE[0], DEPTH_RANGE[1]).log(),
            "albedo": albedo, "shading": shading_image, "diffuse": diffuse,
            "unclipped": unclipped, "valid": valid, "sky": sky, "rays": rays,
            "true_rays": true_rays, "partner": partner}


SKY_PALETTES = torch.tensor([
    [0.35, 0.55, 1.00],   # clear blue
    [0.60, 0.75, 1.00],   # hazy blue
    [1.00, 1.00, 1.00],   # overcast white / grey
    [1.00, 0.70, 0.45],   # dusk near the horizon
    [0.15, 0.20, 0.45],   # night blue
])
"""Linear RGB directions of the sky colours :func:`randomise_sky` mixes."""


def randomise_sky(linear: Tensor, sky: Tensor, valid: Tensor, generator: torch.Generator,
                  prob: float) -> Tensor:
    """``linear`` ``(B,3,H,W)`` with the sky of each crop that has one replaced, with
    probability ``prob``, by a random sky: a vertical gradient between two palette colours
    (:data:`SKY_PALETTES`), brighter or darker than the crop's surfaces (0.1 to 4 times their
    mean, a fifth of the time 0.02 to 0.2: night), with low-frequency clouds. The path-traced
    scenes' sky is one constant colour; real skies are not, and the sky head must know them.
    Pixels with a surface are unchanged."""
    count, _, height, width = linear.shape
    has_sky = sky.flatten(1).amax(1) > 0.5
    apply = has_sky & (torch.rand(count, generator=generator) < prob)
    if not bool(apply.any()):
        return linear
    pick = torch.randint(len(SKY_PALETTES), (count, 2), generator=generator)
    top, bottom = SKY_PALETTES[pick[:, 0]], SKY_PALETTES[pick[:, 1]]
    rows = torch.linspace(0.0, 1.0, height).view(1, 1, height, 1)
    rows = rows ** uniform(generator, 0.5, 2.0, count).view(count, 1, 1, 1)
    gradient = torch.lerp(top[:, :, None, None], bottom[:, :, None, None], rows)
    surface_mean = ((linear * valid).sum((1, 2, 3)) / (3 * valid.sum((1, 2, 3))).clamp_min(1.0))
    level = torch.exp(uniform(generator, math.log(0.1), math.log(4.0), count))
    night = torch.rand(count, generator=generator) < 0.2
    level = torch.where(night, uniform(generator, 0.02, 0.2, count), level)
    brightness = (level * surface_mean.clamp_min(0.05)).view(count, 1, 1, 1)
    clouds = F.interpolate(torch.rand(count, 1, 4, 6, generator=generator), size=(height, width),
                           mode="bicubic", align_corners=False).clamp(0.0, 1.0)
    cover = uniform(generator, 0.0, 0.8, count).view(count, 1, 1, 1)
    new_sky = brightness * torch.lerp(gradient / gradient.amax(1, keepdim=True),
                                      torch.ones_like(gradient), cover * clouds)
    replace = (sky > 0.5) & apply.view(count, 1, 1, 1)
    return torch.where(replace, new_sky, linear)


def batch_counts(config: Config, mitsuba_available: bool) -> tuple[int, int, int]:
    """Crops per batch from (rooms, shapes, path-traced shards); without shards their share goes
    to the rooms."""
    count = config.train.batch_size
    from_shapes = round(count * config.data.shapes_fraction)
    from_mitsuba = round(count * config.data.mitsuba_fraction) if mitsuba_available else 0
    return count - from_shapes - from_mitsuba, from_shapes, from_mitsuba


def sample_batch(rooms: Pool, shapes: Pool, config: Config, generator: torch.Generator,
                 mitsuba: Pool | None = None, textures: Tensor | None = None
                 ) -> dict[str, Tensor]:
    """One training batch: room, shape and path-traced crops, composed and randomised."""
    n_rooms, n_shapes, n_mitsuba = batch_counts(config, mitsuba is not None)
    pairs = config.loss.albedo_pair_weight > 0.0
    sources = [(rooms, n_rooms), (shapes, n_shapes)]
    if mitsuba is not None:
        sources.append((mitsuba, n_mitsuba))
    raw = [pool_samples(pool, n, config, generator, pairs=pairs and pool is rooms)
           for pool, n in sources if n > 0]
    merged = {key: torch.cat([r[key] for r in raw]) for key in raw[0]}
    # Partners index the merged batch; the room crops come first.
    return compose_batch(merged, config, generator, recolor=True, textures=textures)


__all__ = ["DEPTH_RANGE", "MAX_OBJECTS", "Pool", "apply_photo_textures", "batch_counts",
           "build_pool", "build_shapes_pool", "build_texture_bank", "compose_batch",
           "jitter_cameras", "pool_samples", "render_chunk", "sample_batch", "vignetting"]
