"""The value study's data: rendered images read back into tensors, and the cached relit copies
every arm and every test set needs (computed once, so training epochs only index them)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from benchmarks.value_study.scenes import FAMILIES, TEST_FAMILIES, TRAIN_FAMILY
from physlit_aug.io import atomic_write

PHYSICS_SEVERITY = 3
PHYSICS_VARIANTS = 6
BENCH_SEVERITIES = (1, 2, 3, 4, 5)
BRIGHTNESS_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5)
"""ImageNet-C's brightness severities: ``c`` added to the HSV value channel."""
MIN_TRUE_ALBEDO = 0.02
"""Albedo floor when the true shading is taken as ``image / albedo`` (lamp pixels, black)."""
CACHE_FORMAT = 1


@dataclass
class Split:
    """One split's images under every family (uint8 ``(N,3,H,W)``) and its labels."""

    images: dict[str, Tensor]
    albedo_class: Tensor  # long (N,)
    segmentation: Tensor  # long (N,H,W)
    seeds: list[int]


@dataclass
class StudyData:
    train: Split
    test: Split
    true_scene: dict[str, Tensor]  # the training images' maps from the renderer (lamps family)
    variants: dict[str, Tensor] = field(default_factory=dict)  # arm -> uint8 (N,V,3,H,W)
    test_sets: dict[str, Tensor] = field(default_factory=dict)  # extra test sets (relit, ...)
    info: dict[str, Any] = field(default_factory=dict)


def read_split(root: Path, split: str, limit: int | None = None,
               families: Sequence[str] = FAMILIES) -> tuple[Split, dict[str, Tensor]]:
    """Every scene of ``split`` rendered under all ``families`` (others are skipped), in seed
    order, and the maps of its training-family renders."""
    folder = root / "renders" / split
    seeds = sorted({int(p.name.split("_")[0]) for p in folder.glob("*.npz")
                    if not p.name.endswith(".tmp.npz")})
    seeds = [s for s in seeds if all((folder / f"{s:06d}_{f}.npz").exists() for f in families)]
    seeds = seeds[:limit] if limit is not None else seeds
    if not seeds:
        raise FileNotFoundError(f"no complete scene of split {split!r} under {folder}; render "
                                "with `python -m benchmarks.value_study.render`")
    images: dict[str, list[np.ndarray]] = {f: [] for f in families}
    maps: dict[str, list[np.ndarray]] = {k: [] for k in ("depth", "normals", "albedo", "linear",
                                                         "K")}
    albedo_class, segmentation = [], []
    for seed in seeds:
        for family in families:
            with np.load(folder / f"{seed:06d}_{family}.npz") as item:
                images[family].append(item["image"])
                if family == families[0]:
                    albedo_class.append(int(item["albedo_class"]))
                    segmentation.append(item["segmentation"])
                    for key in maps:
                        maps[key].append(item[key].astype(np.float32))
    split_data = Split(
        images={f: torch.from_numpy(np.stack(v)).permute(0, 3, 1, 2).contiguous()
                for f, v in images.items()},
        albedo_class=torch.tensor(albedo_class, dtype=torch.long),
        segmentation=torch.from_numpy(np.stack(segmentation)).long(), seeds=seeds)
    channel_first = {"depth": lambda a: a[:, None], "K": lambda a: a}
    scene = {k: torch.from_numpy(channel_first.get(k, lambda a: a.transpose(0, 3, 1, 2))(
        np.stack(v))).float().contiguous() for k, v in maps.items()}
    return split_data, scene


def to_uint8(images: Tensor) -> Tensor:
    return (images.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)


def true_scene_estimate(maps: dict[str, Tensor]) -> Any:
    """The renderer's scene in the image's units: ``shading = linear image / albedo``."""
    from physlit_aug import SceneEstimate

    albedo = maps["albedo"].clamp(0.0, 1.0)
    shading = (maps["linear"] / albedo.clamp_min(MIN_TRUE_ALBEDO)).clamp(0.0, 1e3)
    # Stored in float16: normalised again to unit length.
    normals = torch.nn.functional.normalize(maps["normals"], dim=1)
    return SceneEstimate(depth=maps["depth"], normals=normals, albedo=albedo,
                         shading=shading, K=maps["K"].double().float())


def physics_transform(severity: int = PHYSICS_SEVERITY) -> Any:
    """The product's transform at the study's severity, every call relit (the arm's own ``p``,
    :data:`benchmarks.value_study.arms.PHYSICS_P`, picks between a variant and the original)."""
    import physlit_aug as pa

    return pa.PhysicsRelight(severity=severity, p=1.0, seed=0)


@torch.no_grad()
def relit_variants(images: Tensor, draws: int, seed: int, severity: int = PHYSICS_SEVERITY,
                   scenes: Callable[[Tensor, slice], Any] | None = None,
                   chunk: int = 64) -> Tensor:
    """``draws`` physically relit copies per image, uint8 ``(N,draws,3,H,W)``.

    ``scenes(batch, rows)`` gives the scene of a chunk (default: the transform's estimators).
    """
    transform = physics_transform(severity)
    generator = torch.Generator().manual_seed(seed)
    out = []
    for start in range(0, images.shape[0], chunk):
        rows = slice(start, start + chunk)
        batch = images[rows].float() / 255.0
        scene = transform.estimate_scene(batch) if scenes is None else scenes(batch, rows)
        context = transform.prepare(batch, scene)
        out.append(torch.stack([to_uint8(transform.transform(
            batch, scene, transform.make_params(scene, context, generator),
            context=context)) for _ in range(draws)], dim=1))
    return torch.cat(out)


def bench_relit_sets(images: Tensor, labels: Tensor, folder: Path,
                     severities: Sequence[int] = BENCH_SEVERITIES) -> dict[str, Tensor]:
    """Relit copies of the clean test set made by the library's benchmark builder
    (``physlit_aug.bench.build_relit_set``, what ``physlit-aug bench build`` runs): the images are
    written as an ImageFolder tree, built (resumably), and read back in the same order."""
    from PIL import Image

    from physlit_aug.bench import build_relit_set

    clean = folder / "clean"
    names = []
    for index, (image, label) in enumerate(zip(images, labels.tolist(), strict=True)):
        path = clean / f"class_{label}" / f"{index:05d}.png"
        names.append(path.relative_to(clean))
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(image.permute(1, 2, 0).numpy()).save(path)
    build_relit_set(clean, folder / "relit", severities=severities, seed=0, progress=False)
    out = {}
    for severity in severities:
        root = folder / "relit" / f"severity_{severity}"
        out[f"relit s{severity}"] = torch.stack([
            torch.from_numpy(np.array(Image.open(root / name).convert("RGB"))).permute(2, 0, 1)
            for name in names])
    return out


def brightness_sets(images: Tensor) -> dict[str, Tensor]:
    """ImageNet-C-style brightness: ``c`` added to the HSV value, hue and saturation kept
    (Hendrycks & Dietterich 2019), at the five levels of :data:`BRIGHTNESS_LEVELS`."""
    floats = images.float() / 255.0
    value = floats.amax(dim=1, keepdim=True)
    out = {}
    for level, c in enumerate(BRIGHTNESS_LEVELS, start=1):
        scale = (value + c).clamp(max=1.0) / value.clamp_min(1e-6)
        brightened = torch.where(value > 0, floats * scale, floats + c)
        out[f"brightness s{level}"] = to_uint8(brightened)
    return out


def albumentations_test_set(images: Tensor, seed: int = 7) -> dict[str, Tensor]:
    """The albumentations lighting transforms (the 2D arm's pipeline) applied to the test set."""
    from benchmarks.value_study.arms import albumentations_pipeline

    pipeline = albumentations_pipeline(seed)
    arrays = images.permute(0, 2, 3, 1).numpy()
    out = np.stack([pipeline(image=np.ascontiguousarray(a))["image"] for a in arrays])
    return {"albumentations": torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()}


def cache_key(train: Split, test: Split, draws: int, severity: int = PHYSICS_SEVERITY) -> str:
    estimator = physics_transform().estimator_identity()
    import physlit_aug as pa
    from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
    from physlit_aug.transforms import RELIGHT_MODEL_VERSION

    text = json.dumps([CACHE_FORMAT, train.seeds, test.seeds, draws, severity,
                       estimator, pa.__version__, RELIGHT_MODEL_VERSION,
                       list(BENCH_SEVERITIES), list(BRIGHTNESS_LEVELS),
                       SEVERITY_SCALE_VERSION])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def load_data(root: Path, train_limit: int | None = None, test_limit: int | None = None,
              draws: int = PHYSICS_VARIANTS, log: Callable[[str], None] = print,
              bench: bool = True, severity: int = PHYSICS_SEVERITY,
              test_split: str = "test") -> StudyData:
    """Read the renders; compute (or load from ``root/cache``) the relit variants of the
    training images and the relit / brightness / albumentations copies of the clean test set.

    ``test_split="second"`` tests on the confirmation scenes (``render --second``) instead.
    """
    if test_split not in ("test", "second"):
        raise ValueError(f"test_split must be 'test' or 'second', got {test_split!r}")
    train, true_maps = read_split(root, "train", train_limit)
    test, _ = read_split(root, test_split, test_limit)
    data = StudyData(train=train, test=test, true_scene=true_maps)
    key = cache_key(train, test, draws, severity)
    path = root / "cache" / f"derived-{key}.pt"
    if path.exists():
        stored = torch.load(path, weights_only=True)
        data.variants = {k.removeprefix("variants:"): v for k, v in stored.items()
                         if k.startswith("variants:")}
        data.test_sets = {k.removeprefix("test:"): v for k, v in stored.items()
                          if k.startswith("test:")}
        data.info = json.loads(stored["info"])
        log(f"derived data loaded from {path}")
        return data
    import time

    timings = {}
    start = time.perf_counter()
    images = train.images[TRAIN_FAMILY]
    data.variants["physics"] = relit_variants(images, draws, seed=10, severity=severity)
    timings["physics_variants_s"] = time.perf_counter() - start
    start = time.perf_counter()
    true_scene = true_scene_estimate(true_maps)

    def true_rows(batch: Tensor, rows: slice) -> Any:
        from physlit_aug.physics.scene import SceneEstimate

        return SceneEstimate(**{f: getattr(true_scene, f)[rows] for f in
                                ("depth", "normals", "albedo", "shading", "K")})

    data.variants["physics_true_scene"] = relit_variants(images, draws, seed=11,
                                                         severity=severity, scenes=true_rows)
    timings["physics_true_variants_s"] = time.perf_counter() - start
    clean = test.images[TRAIN_FAMILY]
    start = time.perf_counter()
    if bench:
        data.test_sets.update(bench_relit_sets(clean, test.albedo_class, root / "bench" / key))
    timings["bench_build_s"] = time.perf_counter() - start
    data.test_sets.update(brightness_sets(clean))
    data.test_sets.update(albumentations_test_set(clean))
    data.info = {"estimator": physics_transform().estimator_identity(), "timings_s": timings,
                 "train_scenes": len(train.seeds), "test_scenes": len(test.seeds),
                 "test_families": list(TEST_FAMILIES), "physics_severity": severity,
                 "test_split": test_split}
    log(f"derived data computed: {timings}")
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {f"variants:{k}": v for k, v in data.variants.items()}
    payload.update({f"test:{k}": v for k, v in data.test_sets.items()})
    payload["info"] = json.dumps(data.info)
    # atomic, with the umask's mode (a bare mkstemp leaves 0600)
    atomic_write(path, lambda handle: torch.save(payload, handle))
    return data
