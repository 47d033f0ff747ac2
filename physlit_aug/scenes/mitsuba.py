"""Path-traced scenes from an independent renderer (Mitsuba 3): training and evaluation data.

Optional dependency: ``pip install physlit-aug[render]``. Mitsuba is imported on first use.

:func:`random_scene` (:mod:`~physlit_aug.scenes.mitsuba_layouts`) describes a domain-randomised
scene in plain dataclasses (:mod:`~physlit_aug.scenes.mitsuba_scene`: geometry, materials,
lights, camera; world frame y up, metres): rooms, kitchens, offices, corridors, close-ups of
objects on a table and outdoor-like ground + sky + sun, curved and mesh geometry, photo
textures by split, diffuse, glossy and metallic materials, coloured point, spot and area lights.

``render(scene, lighting, size, spp)`` path-traces it (``path`` integrator, interreflection up to
``max_depth`` path vertices, wrapped in ``aov``) and returns, in this project's conventions
(OpenCV camera frame: x right, y down, z forward):

* ``image`` (3,H,W): linear RGB radiance (physical units of the scene's lights, not exposed);
* ``albedo`` (3,H,W): linear diffuse reflectance (Mitsuba's ``albedo`` AOV);
* ``normals`` (3,H,W): unit shading normals in the camera frame, oriented toward the camera;
* ``depth`` (1,H,W): z-depth along the optical axis in metres (Mitsuba's ``depth`` AOV is the
  distance along the ray; it is converted with each pixel centre's ray);
* ``mask`` (1,H,W) bool: pixels fully covered by geometry (no environment seen through them);
* ``K`` (3,3): intrinsics with pixel centres at integer coordinates
  (:func:`physlit_aug.physics.geometry.intrinsics_from_fov`).

:func:`render_example` adds the exact render of a known added lamp or sun (evaluation);
:func:`read_shards` loads the shards that ``training/render_mitsuba.py`` writes.
"""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes.mitsuba_layouts import KIND_WEIGHTS, KINDS, TEXTURE_SIZE, random_scene
from physlit_aug.scenes.mitsuba_scene import (
    Camera,
    Light,
    Material,
    MitsubaScene,
    Shape,
    blob_mesh,
    kelvin_rgb,
    rect_frame,
    torus_mesh,
    unit,
)

__all__ = ["EVAL_SEED_OFFSET", "KINDS", "KIND_WEIGHTS", "MAPS_VERSION", "MIN_NORMAL_COHERENCE",
           "NEAR_CLIP", "SAMPLER", "TEXTURE_SIZE", "VARIANT_ENV", "Camera", "Light", "Material",
           "MitsubaScene", "Shape", "added_lamp", "added_sun", "blob_mesh", "choose_variant",
           "exposure_for", "mitsuba_module", "pixel_rays", "random_scene", "read_manifest",
           "read_shards", "render", "render_example", "to_mitsuba", "torus_mesh"]

VARIANT_ENV = "PHYSLIT_MITSUBA_VARIANT"
"""Environment variable naming the Mitsuba variant to use (default: :func:`choose_variant`)."""
LLVM_VARIANT, SCALAR_VARIANT = "llvm_ad_rgb", "scalar_rgb"
EVAL_SEED_OFFSET = 10_000_000
"""Evaluation scenes use seeds from here (training seeds start at 0)."""
SAMPLER = "multijitter"
MAPS_VERSION = 2
"""Version of :func:`render`'s maps (recorded in a shard folder's manifest). 1: depth short by
:data:`NEAR_CLIP` and ``mask`` from alpha alone (true at silhouettes against an environment
light); 2: depth from the camera centre and ``mask`` from :data:`MIN_NORMAL_COHERENCE`."""
MIN_NORMAL_COHERENCE = 0.98
"""Length of a pixel's mean sample normal above which the pixel is valid (``mask``): 2% of its
samples may miss the geometry, or its normals spread by about 11 degrees."""
NEAR_CLIP = 0.01
"""The camera's near clipping distance along the optical axis (metres). Mitsuba starts each
camera ray on that plane, so its ``depth`` AOV is the distance from there: :func:`render` adds
it back (``z = t / |r| + NEAR_CLIP`` for the pixel's ray ``r`` with ``r_z = 1``)."""

# --------------------------------------------------------------------------- Mitsuba


def _probe_llvm() -> bool:
    """Whether the LLVM variant renders in this environment (probed in a subprocess: a broken
    libLLVM aborts the process that loads it)."""
    code = ("import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); s = mi.load_dict("
            "{'type': 'scene', 'e': {'type': 'constant'}, 'b': {'type': 'sphere', 'center': "
            "[0, 0, 3]}, 'integrator': {'type': 'path'}, 'sensor': {'type': 'perspective', "
            "'film': {'type': 'hdrfilm', 'width': 4, 'height': 4}}}); mi.render(s, spp=1)")
    try:
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120,
                                check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


@functools.lru_cache(maxsize=1)
def choose_variant() -> str:
    """:data:`VARIANT_ENV` if set; else ``llvm_ad_rgb`` where ``DRJIT_LIBLLVM_PATH`` names a
    libLLVM that works (much faster); else ``scalar_rgb`` (always available)."""
    chosen = os.environ.get(VARIANT_ENV)
    if chosen:
        return chosen
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path and Path(path).exists() and _probe_llvm():
        return LLVM_VARIANT
    return SCALAR_VARIANT


def mitsuba_module(variant: str | None = None, threads: int | None = None) -> Any:
    """Import Mitsuba, set ``variant`` (default :func:`choose_variant`) and, if given, the number
    of render threads.

    Raises:
        ImportError: Mitsuba is not installed (with the install command).
    """
    try:
        import drjit
        import mitsuba
    except ImportError as error:
        raise ImportError("path-traced scenes need Mitsuba 3: pip install 'physlit-aug[render]' "
                          "(or pip install mitsuba)") from error
    wanted = variant or choose_variant()
    if mitsuba.variant() != wanted:
        mitsuba.set_variant(wanted)
    if threads is not None:
        drjit.set_thread_count(threads)
    return mitsuba


def _rgb(value: Sequence[float]) -> dict[str, Any]:
    return {"type": "rgb", "value": [float(x) for x in value]}


def _bsdf(mi: Any, scene: MitsubaScene, material: Material) -> dict[str, Any]:
    reflectance: dict[str, Any] = _rgb(material.rgb)
    if material.texture is not None:
        array = scene.textures[material.texture].permute(1, 2, 0).contiguous().numpy()
        reflectance = {"type": "bitmap", "bitmap": mi.Bitmap(array.astype(np.float32)),
                       "raw": True, "filter_type": "bilinear",
                       "to_uv": mi.ScalarTransform4f().scale([material.uv_scale,
                                                              material.uv_scale, 1.0])}
    if material.kind == "metal":
        inner = {"type": "roughconductor", "material": "none", "alpha": material.roughness,
                 "specular_reflectance": _rgb(material.rgb)}
    elif material.kind == "plastic":
        inner = {"type": "roughplastic", "alpha": material.roughness,
                 "diffuse_reflectance": reflectance}
    else:
        inner = {"type": "diffuse", "reflectance": reflectance}
    return {"type": "twosided", "material": inner}


def _mesh(mi: Any, name: str, vertices: np.ndarray, faces: np.ndarray, bsdf: Any) -> Any:
    props = mi.Properties()
    props["bsdf"] = bsdf
    mesh = mi.Mesh(name, len(vertices), len(faces), props=props, has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = vertices.astype(np.float32).ravel()
    params["faces"] = faces.astype(np.uint32).ravel()
    params.update()
    return mesh


def _emitter(mi: Any, light: Light) -> dict[str, Any]:
    if light.kind == "point":
        return {"type": "point", "position": list(light.position), "intensity": _rgb(light.rgb)}
    if light.kind == "spot":
        return {"type": "spot", "intensity": _rgb(light.rgb), "cutoff_angle": light.cutoff_deg,
                "beam_width": 0.7 * light.cutoff_deg,
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=list(light.position), target=list(light.target),
                    up=list(_orthogonal(np.subtract(light.target, light.position))))}
    if light.kind == "constant":
        return {"type": "constant", "radiance": _rgb(light.rgb)}
    if light.kind == "sun":
        return {"type": "directional", "direction": [-float(x) for x in unit(light.direction)],
                "irradiance": _rgb(light.rgb)}
    raise ValueError(f"unknown light kind {light.kind!r}")


def _orthogonal(v: np.ndarray) -> np.ndarray:
    axis = np.array([0.0, 1.0, 0.0]) if abs(unit(v)[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return unit(np.cross(v, axis))


def to_mitsuba(scene: MitsubaScene, lighting: Sequence[Light] | None = None,
               size: tuple[int, int] = (128, 160), spp: int = 64, max_depth: int = 5,
               aovs: bool = True) -> dict[str, Any]:
    """The Mitsuba scene dictionary (for ``mi.load_dict``) of ``scene`` lit by ``lighting``
    (default: the scene's own lights), rendered at ``size`` = (H, W) with ``spp`` samples per
    pixel, ``max_depth`` path vertices (>= 4: interreflection) and, with ``aovs``, depth,
    shading-normal and albedo outputs beside the image."""
    mi = mitsuba_module()
    height, width = size
    camera = scene.camera
    integrator: dict[str, Any] = {"type": "path", "max_depth": int(max_depth)}
    if aovs:
        integrator = {"type": "aov", "aovs": "dd:depth,nn:sh_normal,alb:albedo",
                      "img": integrator}
    result: dict[str, Any] = {
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective", "fov": float(camera.fov_deg), "fov_axis": "x",
            "near_clip": NEAR_CLIP,
            "to_world": mi.ScalarTransform4f().look_at(origin=list(camera.origin),
                                                       target=list(camera.target),
                                                       up=list(camera.up)),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgba"},
            "sampler": {"type": SAMPLER, "sample_count": int(spp)},
        },
    }
    bsdfs = [mi.load_dict(_bsdf(mi, scene, m)) for m in scene.materials]
    for index, shape in enumerate(scene.shapes):
        if shape.kind == "mesh":
            assert shape.mesh is not None
            vertices, faces = scene.meshes[shape.mesh]
            homogeneous = np.c_[vertices, np.ones(len(vertices))] @ np.asarray(shape.to_world).T
            result[f"shape{index}"] = _mesh(mi, f"shape{index}", homogeneous[:, :3], faces,
                                            bsdfs[shape.material])
        else:
            result[f"shape{index}"] = {"type": shape.kind, "bsdf": bsdfs[shape.material],
                                       "to_world": mi.ScalarTransform4f(shape.to_world)}
    black = {"type": "diffuse", "reflectance": _rgb((0.0, 0.0, 0.0))}
    for index, light in enumerate(scene.lights if lighting is None else lighting):
        if light.kind == "area":
            result[f"light{index}"] = {
                "type": "rectangle", "to_world": mi.ScalarTransform4f(
                    rect_frame(light.position, light.axis_u, light.axis_v)),
                "bsdf": black, "emitter": {"type": "area", "radiance": _rgb(light.rgb)}}
        else:
            result[f"light{index}"] = _emitter(mi, light)
    return result


def pixel_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Camera-frame directions ``K^-1 (u, v, 1)`` through the pixel centres, ``(3,H,W)``
    (z component 1)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    K = K.double()
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)])


def render(scene: MitsubaScene, lighting: Sequence[Light] | None = None,
           size: tuple[int, int] = (128, 160), spp: int = 64, seed: int = 0,
           max_depth: int = 5, aovs: bool = True) -> dict[str, Tensor]:
    """Path-trace ``scene`` under ``lighting`` (default its own lights); see the module
    docstring for the returned maps (float32 tensors; ``mask`` bool). Without ``aovs`` only
    ``image`` and ``K`` are returned."""
    mi = mitsuba_module()
    height, width = size
    loaded = mi.load_dict(to_mitsuba(scene, lighting, size, spp, max_depth, aovs))
    mi.render(loaded, spp=spp, seed=seed)
    bitmap = loaded.sensors()[0].film().bitmap(raw=False)
    channels = {name: np.atleast_3d(np.array(part, dtype=np.float32))
                for name, part in bitmap.split()}
    root = channels.get("<root>", next(iter(channels.values())))
    K = intrinsics_from_fov(scene.camera.fov_deg, height, width, dtype=torch.float64)[0]
    image = torch.from_numpy(root[..., :3].copy()).permute(2, 0, 1).float()
    out = {"image": image, "K": K.float()}
    if not aovs:
        return out
    alpha = torch.from_numpy(root[..., 3].copy())
    distance = torch.from_numpy(channels["dd"][..., 0].copy()).double()
    rays = pixel_rays(K, height, width)
    norm = rays.norm(dim=0)
    # The ray starts on the near plane, NEAR_CLIP |r| along r: z = t / |r| + NEAR_CLIP for the
    # pixel centre's ray r (r_z = 1).
    depth = distance / norm + NEAR_CLIP
    world_n = torch.from_numpy(channels["nn"].copy()).double().permute(2, 0, 1)
    rotation = torch.from_numpy(scene.camera.rotation())
    normals = torch.einsum("ij,jhw->ihw", rotation, world_n)
    # The AOVs are pixel means over the samples, and with an environment light Mitsuba's alpha is
    # 1 for samples that miss the geometry too (their depth and normal are 0). A pixel is valid
    # where its samples' unit normals agree: their mean's length is the share of samples on the
    # geometry times their spread's cosine (silhouettes and creases drop out).
    coherence = normals.norm(dim=0)
    normals = normals / coherence.clamp_min(1e-8)
    facing = (normals * rays).sum(dim=0, keepdim=True) > 0  # pointing away from the camera
    normals = torch.where(facing, -normals, normals)
    mask = ((alpha > 0.999) & torch.isfinite(distance) & (distance > 0)
            & (coherence > MIN_NORMAL_COHERENCE))
    normals = torch.where(mask[None], normals, torch.zeros_like(normals))
    depth = torch.where(mask, depth, torch.zeros_like(depth))
    albedo = torch.from_numpy(channels["alb"].copy()).permute(2, 0, 1).float()
    return {**out, "albedo": albedo, "normals": normals.float(), "depth": depth[None].float(),
            "mask": mask[None]}


def exposure_for(image: Tensor, target: float = 0.18) -> float:
    """Gain that brings the image's mean luminance to ``target`` (an averaging auto-exposure)."""
    weights = torch.tensor([0.2126, 0.7152, 0.0722], dtype=image.dtype)
    mean = float((image * weights[:, None, None]).sum(0).mean())
    return target / max(mean, 1e-8)


# --------------------------------------------------------------------------- target lightings


def added_lamp(scene: MitsubaScene, depth: Tensor, mask: Tensor, K: Tensor,
               rng: np.random.Generator, source_image: Tensor) -> tuple[Light, np.ndarray]:
    """A point lamp for the relight evaluation: on the camera ray to a visible surface point in
    the upper 70% of the view, at 35-75% of its distance (free space by construction), with an
    intensity that brings about the view's mean irradiance at the median scene distance.

    Returns the light (world frame) and its position in the camera frame."""
    height, width = depth.shape[-2:]
    valid = mask[0].clone()
    valid[int(0.7 * height):] = False
    rows, cols = torch.nonzero(valid, as_tuple=True)
    if len(rows) == 0:
        rows, cols = torch.nonzero(mask[0], as_tuple=True)
    pick = int(rng.integers(len(rows)))
    r, c = int(rows[pick]), int(cols[pick])
    ray = pixel_rays(K, height, width)[:, r, c]
    anchor = ray * float(depth[0, r, c])
    position_cam = (anchor * rng.uniform(0.35, 0.75)).numpy()
    median = float(depth[mask].median()) if mask.any() else 2.0
    weights = torch.tensor([0.2126, 0.7152, 0.0722])
    mean_radiance = float((source_image * weights[:, None, None]).sum(0).mean())
    # A diffuse surface of albedo 0.5 at the median distance facing the lamp gets
    # 0.5 * I / d^2 / pi radiance: size I to add 0.5-1.5x the view's mean radiance.
    share = rng.uniform(0.5, 1.5)
    intensity = share * mean_radiance * math.pi / 0.5 * median**2
    colour = kelvin_rgb(rng.uniform(2700, 4500))
    colour = colour / float((colour * weights.numpy()).sum())
    world = scene.camera.to_world(position_cam)
    lamp = Light("point", tuple(float(x) for x in intensity * colour),
                 position=tuple(float(x) for x in world))
    return lamp, position_cam


def added_sun(scene: MitsubaScene, rng: np.random.Generator, source_image: Tensor
              ) -> tuple[Light, np.ndarray]:
    """A sun for the relight evaluation of an outdoor scene: 20-65 degrees above the horizon,
    irradiance about 1-3x the view's mean irradiance. Returns the light and its direction in the
    camera frame (unit, toward the sun)."""
    elevation, azimuth = math.radians(rng.uniform(20, 65)), rng.uniform(-math.pi, math.pi)
    direction = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                          math.cos(elevation) * math.cos(azimuth)])
    weights = torch.tensor([0.2126, 0.7152, 0.0722])
    mean_radiance = float((source_image * weights[:, None, None]).sum(0).mean())
    colour = kelvin_rgb(rng.uniform(4500, 6500))
    colour = colour / float((colour * weights.numpy()).sum())
    irradiance = rng.uniform(1.0, 3.0) * mean_radiance * math.pi * colour
    sun = Light("sun", tuple(float(x) for x in irradiance), direction=tuple(direction))
    return sun, scene.camera.rotation() @ direction


def render_example(scene: MitsubaScene, size: tuple[int, int] = (128, 160), spp: int = 64,
                   max_depth: int = 5, relight: bool = False) -> dict[str, Tensor]:
    """One shard row: the scene's maps (:func:`render`) with the image auto-exposed
    (:func:`exposure_for`; ``exposure`` is the gain), ``fov_deg``, ``seed`` and ``kind`` (index
    into :data:`KINDS`).

    With ``relight``, also the exact render of a known lighting change that
    :func:`physlit_aug.relight` can express: the scene's lights plus a point lamp
    (:func:`added_lamp`; outdoor scenes: plus a sun, :func:`added_sun`). ``target_image`` is
    that render at the same exposure (linear; the added light's image is rendered alone and
    added, light being additive); ``target_lamp_on``, ``target_lamp_position`` (camera frame,
    metres), ``target_lamp_intensity``, ``target_sun_on``, ``target_sun_direction`` (camera
    frame, unit, toward the sun) and ``target_sun_irradiance`` describe the added light in the
    exposed image's units (see ``benchmarks/transfer_eval.py`` for the relight parameters).
    """
    out = render(scene, size=size, spp=spp, seed=scene.seed % 2**31, max_depth=max_depth)
    gain = exposure_for(out["image"])
    example = {
        "image": out["image"] * gain, "albedo": out["albedo"], "normals": out["normals"],
        "depth": out["depth"], "mask": out["mask"],
        "fov_deg": torch.tensor(scene.camera.fov_deg, dtype=torch.float32),
        "seed": torch.tensor(scene.seed, dtype=torch.int64),
        "exposure": torch.tensor(gain, dtype=torch.float32),
        "kind": torch.tensor(KINDS.index(scene.kind), dtype=torch.int64),
    }
    if not relight:
        return example
    rng = np.random.default_rng([scene.seed, 7])
    zero3 = torch.zeros(3)
    lamp_on = scene.kind != "outdoor"
    if lamp_on:
        light, position = added_lamp(scene, out["depth"], out["mask"], out["K"].double(), rng,
                                     out["image"])
        example.update(target_lamp_position=torch.tensor(position, dtype=torch.float32),
                       target_lamp_intensity=torch.tensor(light.rgb) * gain,
                       target_sun_direction=torch.tensor([0.0, -1.0, 0.0]),
                       target_sun_irradiance=zero3)
    else:
        light, direction = added_sun(scene, rng, out["image"])
        example.update(target_lamp_position=torch.tensor([0.0, 0.0, 1.0]),
                       target_lamp_intensity=zero3,
                       target_sun_direction=torch.tensor(direction, dtype=torch.float32),
                       target_sun_irradiance=torch.tensor(light.rgb) * gain)
    example["target_lamp_on"] = torch.tensor(lamp_on)
    example["target_sun_on"] = torch.tensor(not lamp_on)
    # The area lights' rectangles stay as (dark) geometry: they occlude the added light.
    occluders = [replace(x, rgb=(0.0, 0.0, 0.0)) for x in scene.lights if x.kind == "area"]
    added = render(scene, [*occluders, light], size=size, spp=spp,
                   seed=(scene.seed + 1) % 2**31, max_depth=max_depth, aovs=False)["image"]
    example["target_image"] = (out["image"] + added) * gain
    return example


# --------------------------------------------------------------------------- shards


def read_shards(folder: str | Path) -> dict[str, Tensor]:
    """Every ``shard_*.safetensors`` of ``folder`` concatenated along the first dimension, in
    shard order (see ``training/render_mitsuba.py`` for the keys).

    Raises:
        FileNotFoundError: ``folder`` has no shard.
        ValueError: a shard lacks a key the first one has (names the shard).
    """
    from safetensors.torch import load_file

    paths = sorted(Path(folder).glob("shard_*.safetensors"))
    if not paths:
        raise FileNotFoundError(f"no shard_*.safetensors in {folder}")
    parts: dict[str, list[Tensor]] = {}
    for path in paths:
        tensors = load_file(str(path))
        if parts and set(tensors) != set(parts):
            raise ValueError(f"{path}: keys {sorted(tensors)} differ from the first shard's "
                             f"{sorted(parts)}")
        for key, value in tensors.items():
            parts.setdefault(key, []).append(value)
    return {key: torch.cat(values) for key, values in parts.items()}


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """The ``manifest.json`` of a shard folder."""
    return dict(json.loads((Path(folder) / "manifest.json").read_text()))
