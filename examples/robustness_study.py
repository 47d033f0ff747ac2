"""Does physical relighting make a classifier robust to lighting it never saw? A measured answer.

    python examples/robustness_study.py --out study_out            # full run (<= 25 min, 1 core)
    python examples/robustness_study.py --out study_out --quick    # smoke run (< 60 s)

Task: is the duvet on the bed light or dark? A material property that light must not change
(lightness constancy), and one the renderer knows exactly: the label comes from the mean linear
albedo luminance over the duvet's visible pixels (``object_id`` and ``albedo`` of the render),
1 (light) at or above :data:`LIGHT_DUVET_MIN`, 0 (dark) at or below :data:`DARK_DUVET_MAX`;
rooms in between, or whose duvet covers less than :data:`MIN_DUVET_FRACTION` of the image, are
dropped, and both classes are subsampled to the same count (chance is 50%). The duvet is the
large object in the middle of every view, so the label is visible; a lamp beside the bed, a sun
patch or a turned environment changes how bright it looks without changing what it is.

Training data: rooms rendered under ONE narrow lighting family, the renderer's ``overcast``
preset (a bright sky through the window, no sun, no lamps; its sky brightness is jittered) at
64x64. A small CNN (four 3x3 conv layers with batch norm) is trained in five arms that differ
only in the lighting augmentation (every arm also flips horizontally):

* ``none``: no lighting augmentation;
* ``physics``: :class:`physlit_aug.PhysicsRelight` at severity 3 (the README's setting) with its
  default estimators (their identity is recorded in the results) run once on every training
  image; :data:`PHYSICS_VARIANTS` relit variants per image are drawn once and cached (the
  ``RelitDataset`` pattern), and each step uses one of them with probability :data:`PHYSICS_P`;
* ``physics_true_scene``: the same, but relit from the render's true scene (depth, normals,
  albedo, shading) instead of the estimated one: what the physics path gives with perfect
  estimators, to tell estimation error from the augmentation itself;
* ``albumentations``: ``A.Illumination + A.RandomShadow + A.PlanckianJitter`` (library defaults,
  each with p = 0.5), the lighting transforms of the peer library, drawn on the fly;
* ``colorjitter``: ``torchvision.transforms.v2.ColorJitter(brightness=0.4, contrast=0.4)``.

Test data: held-out rooms (other seeds, never trained on):

* ``clean``: the training lighting family (``overcast``, other draws);
* ``relit s1..s5``: the clean test images relit by the physics path at severities 1..5 (default
  estimators, as ``physlit-aug bench build`` / ``pa.bench.relight_corrupt`` do, other draws than
  training). The ``physics`` arm was trained on this transform family, so these sets favour it
  by construction; read them as a check of the benchmark, not as the verdict;
* the renderer's own lighting scenarios, re-rendered with exact physics (the physically true
  shift that no arm saw): sampled ``day``, ``evening`` and ``night`` scenarios and the
  ``sun 30deg``, ``sun 60deg``, ``bedside lamp`` and ``dusk`` presets. This is the verdict.

Everything is rendered once and cached under ``--out/cache``; each arm is trained with several
seeds and the accuracy is reported as mean and standard deviation over seeds, with the command,
into ``--out`` (JSON, markdown table, PNG plot) and, for a full run, into
``benchmarks/results/robustness_study.{json,md}``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

import physlit_aug as pa
from physlit_aug.io import atomic_write, atomic_write_bytes
from physlit_aug.lighting import sample_relight_params
from physlit_aug.physics.color import luminance
from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes import (
    RoomBatch,
    RoomRender,
    cat_rooms,
    lighting_preset,
    render_room,
    sample_room_lighting,
    sample_rooms,
    trace_rooms,
)
from physlit_aug.scenes.layout import FIRST_BOX, SLOT
from physlit_aug.scenes.lighting import PRESETS, SCENARIOS

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
RESULTS_NAME = "robustness_study"

DUVET_ID = FIRST_BOX + SLOT["duvet"]
DARK_DUVET_MAX = 0.2
"""Mean linear albedo luminance of the duvet at or below which a room is 'dark' (sRGB ~0.48)."""
LIGHT_DUVET_MIN = 0.45
"""Mean linear albedo luminance of the duvet at or above which a room is 'light' (sRGB ~0.70)."""
MIN_DUVET_FRACTION = 0.03
"""Rooms whose duvet covers less of the image than this are dropped."""
TRAIN_LIGHTING = "overcast"
"""The single lighting family of the training set (a renderer preset)."""
SHIFT_LIGHTINGS = ("day", "evening", "night", "sun 30deg", "sun 60deg", "bedside lamp", "dusk")
"""Renderer lightings of the physically true test shift (scenarios or presets)."""
SEVERITIES = (1, 2, 3, 4, 5)
ARMS = ("none", "physics", "physics_true_scene", "albumentations", "colorjitter")
PHYSICS_SEVERITY = 3
PHYSICS_VARIANTS = 4
PHYSICS_P = 0.8
"""Probability that a training step sees a relit variant instead of the original (physics arm)."""
COLOR_JITTER = 0.4
"""Brightness and contrast strength of the ColorJitter arm."""
TRAIN_SEED_BASE = 0
TEST_SEED_BASE = 1_000_000
"""Room seeds of the test rooms start here (disjoint from the training rooms)."""
SELECTION_CHUNK = 128
RENDER_CHUNK = 128
CACHE_FORMAT = 2


def physics_transform() -> pa.PhysicsRelight:
    """The physics arm's transform (its data and the data's cache key both come from it)."""
    return pa.PhysicsRelight(severity=PHYSICS_SEVERITY, seed=0)


@dataclass(frozen=True)
class StudyConfig:
    """Sizes and training settings of one study (``--quick`` shrinks them)."""

    size: int = 64
    train_per_class: int = 600
    test_per_class: int = 300
    epochs: int = 15
    batch_size: int = 64
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    training_seeds: tuple[int, ...] = (0, 1)
    physics_variants: int = PHYSICS_VARIANTS
    shift_lightings: tuple[str, ...] = SHIFT_LIGHTINGS
    severities: tuple[int, ...] = SEVERITIES
    arms: tuple[str, ...] = ARMS
    quick: bool = False

    def __post_init__(self) -> None:
        if self.size < 16:
            raise ValueError(f"size must be >= 16 (the estimators refuse smaller images), got "
                             f"{self.size}")
        for name in ("train_per_class", "test_per_class", "epochs", "batch_size",
                     "physics_variants"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.training_seeds:
            raise ValueError("training_seeds must hold at least one seed")
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown or not self.arms:
            raise ValueError(f"arms must be a non-empty subset of {ARMS}, got {self.arms}")
        bad = [n for n in self.shift_lightings if n not in SCENARIOS and n not in PRESETS]
        if bad:
            raise ValueError(f"unknown shift lightings {bad}; expected scenarios {SCENARIOS} "
                             f"or presets {PRESETS}")
        bad_sev = [s for s in self.severities if s not in SEVERITIES]
        if bad_sev or not self.severities:
            raise ValueError(f"severities must be a non-empty subset of {SEVERITIES}, got "
                             f"{self.severities}")

    def data_key(self) -> str:
        """Hash of everything the cached data depends on (the estimators' identity included:
        the physics arm's variants are relit from their scenes)."""
        estimators = physics_transform().estimator_identity()
        text = json.dumps([CACHE_FORMAT, self.size, self.train_per_class, self.test_per_class,
                           self.physics_variants, list(self.shift_lightings),
                           list(self.severities), DARK_DUVET_MAX, LIGHT_DUVET_MIN,
                           MIN_DUVET_FRACTION, TRAIN_LIGHTING,
                           PHYSICS_SEVERITY, pa.__version__, estimators])
        return hashlib.sha256(text.encode()).hexdigest()[:12]


QUICK = StudyConfig(size=32, train_per_class=24, test_per_class=12, epochs=2, batch_size=16,
                    training_seeds=(0,), physics_variants=1,
                    shift_lightings=("night", "sun 30deg"), quick=True)


# ---------------------------------------------------------------------------------------------
# Data: rooms, labels, renders, relit copies


def duvet_lightness(object_id: Tensor, albedo: Tensor) -> tuple[Tensor, Tensor]:
    """Mean linear albedo luminance of the duvet's pixels and the fraction of the image they
    cover: ``(B,1,H,W), (B,3,H,W) -> (B,), (B,)`` (lightness 0 where no duvet is visible)."""
    mask = (object_id == DUVET_ID).to(albedo.dtype)
    count = mask.flatten(1).sum(dim=1)
    mean = (luminance(albedo, dim=1) * mask).flatten(1).sum(dim=1) / count.clamp_min(1.0)
    return mean, count / mask[0].numel()


def duvet_labels(lightness: Tensor, fraction: Tensor) -> Tensor:
    """1 (light duvet), 0 (dark duvet) or -1 (in between or too small: dropped), ``(B,)``.

    Example:
        >>> duvet_labels(torch.tensor([0.1, 0.3, 0.6, 0.6]), torch.tensor([0.2, 0.2, 0.2, 0.01]))
        tensor([ 0, -1,  1, -1])
    """
    labels = torch.full_like(lightness, -1, dtype=torch.long)
    labels[lightness <= DARK_DUVET_MAX] = 0
    labels[lightness >= LIGHT_DUVET_MIN] = 1
    labels[fraction < MIN_DUVET_FRACTION] = -1
    return labels


@dataclass(frozen=True)
class Selection:
    """Balanced rooms for one split: the rooms, their labels and what selection dropped."""

    rooms: RoomBatch
    labels: Tensor
    seeds_drawn: int
    dropped: int


def select_rooms(first_seed: int, per_class: int, size: int) -> Selection:
    """The first ``per_class`` rooms of each class in seed order from ``first_seed`` on."""
    kept: dict[int, list[RoomBatch]] = {0: [], 1: []}
    counts = {0: 0, 1: 0}
    seed, dropped = first_seed, 0
    while min(counts.values()) < per_class:
        rooms = sample_rooms(list(range(seed, seed + SELECTION_CHUNK)), size=size)
        geometry = trace_rooms(rooms)
        labels = duvet_labels(*duvet_lightness(geometry.object_id, geometry.albedo))
        dropped += int((labels < 0).sum())
        for index, label in enumerate(labels.tolist()):
            if label >= 0 and counts[label] < per_class:
                kept[label].append(rooms.select(index))
                counts[label] += 1
        seed += SELECTION_CHUNK
        if seed - first_seed > 200 * per_class + 10 * SELECTION_CHUNK:
            raise RuntimeError("room selection does not converge: one class is too rare")
    # Interleave the classes so that chunks (and any truncation) stay balanced.
    order = [room for pair in zip(kept[0], kept[1], strict=True) for room in pair]
    labels = torch.tensor([0, 1] * per_class, dtype=torch.long)
    return Selection(rooms=cat_rooms(order), labels=labels, seeds_drawn=seed - first_seed,
                     dropped=dropped)


def lighting_for(rooms: RoomBatch, name: str, generator: torch.Generator) -> Lighting:
    """A renderer lighting by name: a scenario of ``sample_lighting_params`` or a preset."""
    if name in SCENARIOS:
        return sample_room_lighting(rooms, generator, scenario=name)
    lighting, _ = lighting_preset(rooms, name, generator)
    return lighting


def name_seed(seed: int, name: str) -> int:
    digest = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % (1 << 63)


def to_uint8(images: Tensor) -> Tensor:
    """Float images in [0, 1] -> uint8 (as a dataset on disk would hold them)."""
    return (images.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)


RenderHook = Callable[[str, RoomRender, Tensor], None]
"""``(lighting name, render of a chunk, its uint8 images)``, called for every rendered chunk."""


def render_sets(rooms: RoomBatch, lightings: Sequence[str], lighting_seed: int,
                on_render: RenderHook | None = None) -> dict[str, Tensor]:
    """uint8 ``(B,3,H,W)`` renders of the rooms under each named lighting (auto exposure).

    Each chunk of rooms is traced once; every lighting re-shades the same geometry.
    ``on_render`` sees every chunk's render (with its ground-truth buffers) as it is made.
    """
    generators = {n: torch.Generator().manual_seed(name_seed(lighting_seed, n)) for n in lightings}
    parts: dict[str, list[Tensor]] = {n: [] for n in lightings}
    for start in range(0, rooms.batch_size, RENDER_CHUNK):
        chunk = rooms.select(slice(start, start + RENDER_CHUNK))
        geometry = trace_rooms(chunk)
        for name in lightings:
            render = render_room(chunk, lighting_for(chunk, name, generators[name]),
                                 geometry=geometry)
            images = to_uint8(render.image_srgb)
            parts[name].append(images)
            if on_render is not None:
                on_render(name, render, images)
    return {n: torch.cat(p) for n, p in parts.items()}


def relight_copies(images: Tensor, severities: Sequence[int], draws: int, seed: int,
                   transform: pa.PhysicsRelight, chunk: int = RENDER_CHUNK
                   ) -> dict[int, Tensor]:
    """Physically relit copies: ``{severity: uint8 (B,draws,3,H,W)}``.

    The scene of each image is estimated once (with ``transform``'s estimators) and shared by
    every severity and draw; the draws of severity ``s`` come from one generator seeded with
    ``(seed, s)``, as the benchmark builder does per file.
    """
    generators = severity_generators(seed, severities)
    out: dict[int, list[Tensor]] = {s: [] for s in severities}
    with torch.no_grad():
        for start in range(0, images.shape[0], chunk):
            batch = images[start:start + chunk]
            scene = transform.estimate_scene(batch.float() / 255.0)
            for severity, variants in relight_with_scene(batch, scene, draws, generators,
                                                         transform).items():
                out[severity].append(variants)
    return {s: torch.cat(v) for s, v in out.items()}


def severity_generators(seed: int, severities: Sequence[int]) -> dict[int, torch.Generator]:
    return {s: torch.Generator().manual_seed(name_seed(seed, f"severity {s}"))
            for s in severities}


@torch.no_grad()
def relight_with_scene(images: Tensor, scene: pa.SceneEstimate, draws: int,
                       generators: dict[int, torch.Generator], transform: pa.PhysicsRelight
                       ) -> dict[int, Tensor]:
    """``draws`` relit copies of uint8 ``images`` per severity (a key of ``generators``) from a
    given scene: ``{severity: uint8 (B,draws,3,H,W)}``."""
    batch = images.float() / 255.0
    context = transform.prepare(batch, scene)
    out = {}
    for severity, generator in generators.items():
        variants = [to_uint8(transform.transform(
            batch, scene, sample_relight_params(scene, severity, generator, p=1.0),
            context=context)) for _ in range(draws)]
        out[severity] = torch.stack(variants, dim=1)
    return out


@dataclass
class StudyData:
    """Everything the arms train and test on (uint8 images, long labels)."""

    train_images: Tensor
    train_labels: Tensor
    physics_variants: Tensor
    physics_true_variants: Tensor
    test_labels: Tensor
    test_sets: dict[str, Tensor]
    info: dict[str, Any] = field(default_factory=dict)


def build_data(config: StudyConfig, log: Callable[[str], None] = print) -> StudyData:
    """Select, render and relight every set of the study (no caching here)."""
    timings: dict[str, float] = {}
    start = time.perf_counter()
    train = select_rooms(TRAIN_SEED_BASE, config.train_per_class, config.size)
    test = select_rooms(TEST_SEED_BASE, config.test_per_class, config.size)
    timings["select_s"] = time.perf_counter() - start
    log(f"rooms: train {train.rooms.batch_size} (of {train.seeds_drawn} seeds drawn), test "
        f"{test.rooms.batch_size} (of {test.seeds_drawn}); {timings['select_s']:.1f} s")

    start = time.perf_counter()
    transform = physics_transform()
    true_generators = severity_generators(30, [PHYSICS_SEVERITY])
    true_parts: list[Tensor] = []

    def relight_true_scene(name: str, render: RoomRender, images: Tensor) -> None:
        # The render's own buffers in image units: the scene an ideal estimator would return.
        true_parts.append(relight_with_scene(images, render.image_scene,
                                             config.physics_variants, true_generators,
                                             transform)[PHYSICS_SEVERITY])

    train_images = render_sets(train.rooms, [TRAIN_LIGHTING], lighting_seed=1,
                               on_render=relight_true_scene)[TRAIN_LIGHTING]
    true_variants = torch.cat(true_parts)
    shifted = render_sets(test.rooms, [TRAIN_LIGHTING, *config.shift_lightings],
                          lighting_seed=2)
    timings["render_s"] = time.perf_counter() - start
    log(f"rendered train (+ true-scene relit variants) and {1 + len(config.shift_lightings)} "
        f"test lightings; {timings['render_s']:.1f} s")

    start = time.perf_counter()
    variants = relight_copies(train_images, [PHYSICS_SEVERITY], config.physics_variants,
                              seed=10, transform=transform)[PHYSICS_SEVERITY]
    timings["physics_train_variants_s"] = time.perf_counter() - start
    start = time.perf_counter()
    relit = relight_copies(shifted[TRAIN_LIGHTING], config.severities, 1, seed=20,
                           transform=transform)
    timings["physics_test_sets_s"] = time.perf_counter() - start
    log(f"physics relighting ({transform.estimator_identity()}): train variants "
        f"{timings['physics_train_variants_s']:.1f} s, test sets "
        f"{timings['physics_test_sets_s']:.1f} s")

    test_sets = {"clean": shifted[TRAIN_LIGHTING]}
    test_sets.update({f"relit s{s}": relit[s][:, 0] for s in config.severities})
    test_sets.update({name: shifted[name] for name in config.shift_lightings})
    info = {
        "train_rooms": train.rooms.batch_size, "test_rooms": test.rooms.batch_size,
        "train_seeds_drawn": train.seeds_drawn, "test_seeds_drawn": test.seeds_drawn,
        "rooms_dropped": {"train": train.dropped, "test": test.dropped},
        "positive_fraction": {"train": float(train.labels.float().mean()),
                              "test": float(test.labels.float().mean())},
        "estimator": transform.estimator_identity(), "timings_s": timings,
    }
    return StudyData(train_images=train_images, train_labels=train.labels,
                     physics_variants=variants, physics_true_variants=true_variants,
                     test_labels=test.labels, test_sets=test_sets,
                     info=info)


def load_or_build_data(config: StudyConfig, cache_dir: Path,
                       log: Callable[[str], None] = print, rebuild: bool = False) -> StudyData:
    """:func:`build_data`, cached in ``cache_dir/data-<key>.pt`` (written atomically)."""
    path = cache_dir / f"data-{config.data_key()}.pt"
    if path.exists() and not rebuild:
        stored = torch.load(path, weights_only=True)
        log(f"data: loaded from cache {path}")
        info = json.loads(stored.pop("info"))
        info["from_cache"] = True
        sets = {k.removeprefix("test:"): v for k, v in stored.items() if k.startswith("test:")}
        return StudyData(train_images=stored["train_images"], train_labels=stored["train_labels"],
                         physics_variants=stored["physics_variants"],
                         physics_true_variants=stored["physics_true_variants"],
                         test_labels=stored["test_labels"], test_sets=sets, info=info)
    data = build_data(config, log)
    cache_dir.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {"train_images": data.train_images,
                               "train_labels": data.train_labels,
                               "physics_variants": data.physics_variants,
                               "physics_true_variants": data.physics_true_variants,
                               "test_labels": data.test_labels, "info": json.dumps(data.info)}
    payload.update({f"test:{k}": v for k, v in data.test_sets.items()})
    # atomic, with the umask's mode (a bare mkstemp leaves 0600)
    atomic_write(path, lambda handle: torch.save(payload, handle))
    data.info["from_cache"] = False
    return data


# ---------------------------------------------------------------------------------------------
# Arms: the lighting augmentations under comparison

Augment = Callable[[Tensor, Tensor, torch.Generator], Tensor]
"""``(uint8 batch (B,3,H,W), item indices (B,), generator) -> float batch in [0, 1]``."""


def no_augment(images: Tensor, indices: Tensor, generator: torch.Generator) -> Tensor:
    return images.float() / 255.0


def physics_augment(variants: Tensor, p: float = PHYSICS_P) -> Augment:
    """Each item becomes one of its cached relit variants ``(N,V,3,H,W)`` with probability p."""
    def augment(images: Tensor, indices: Tensor, generator: torch.Generator) -> Tensor:
        count = variants.shape[1]
        pick = torch.randint(0, count, (len(indices),), generator=generator)
        relit = variants[indices, pick]
        use = torch.rand(len(indices), generator=generator) < p
        return torch.where(use[:, None, None, None], relit, images).float() / 255.0
    return augment


def albumentations_augment(seed: int) -> Augment:
    """The peer's lighting transforms with their defaults, each with p = 0.5, per image."""
    import albumentations as A

    pipeline = A.Compose([A.Illumination(p=0.5), A.RandomShadow(p=0.5),
                          A.PlanckianJitter(p=0.5)], seed=seed)

    def augment(images: Tensor, indices: Tensor, generator: torch.Generator) -> Tensor:
        arrays = images.permute(0, 2, 3, 1).numpy()
        out = np.stack([pipeline(image=np.ascontiguousarray(a))["image"] for a in arrays])
        return torch.from_numpy(out).permute(0, 3, 1, 2).float() / 255.0
    return augment


def colorjitter_augment() -> Augment:
    """torchvision v2 ColorJitter (brightness, contrast), one draw per image."""
    from torchvision.transforms import v2

    jitter = v2.ColorJitter(brightness=COLOR_JITTER, contrast=COLOR_JITTER)

    def augment(images: Tensor, indices: Tensor, generator: torch.Generator) -> Tensor:
        floats = images.float() / 255.0
        return torch.stack([jitter(image) for image in floats])
    return augment


def make_augment(arm: str, data: StudyData, seed: int) -> Augment:
    if arm == "none":
        return no_augment
    if arm == "physics":
        return physics_augment(data.physics_variants)
    if arm == "physics_true_scene":
        return physics_augment(data.physics_true_variants)
    if arm == "albumentations":
        return albumentations_augment(seed)
    if arm == "colorjitter":
        return colorjitter_augment()
    raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")


# ---------------------------------------------------------------------------------------------
# Model, training, evaluation


def small_cnn(classes: int = 2) -> nn.Module:
    """Four 3x3 conv layers (16-32-64-64 channels, batch norm, strides 1-2-2-2), global pooling,
    one linear layer: about 70k parameters."""
    def block(cin: int, cout: int, stride: int) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                nn.ReLU(inplace=True)]

    return nn.Sequential(*block(3, 16, 1), *block(16, 32, 2), *block(32, 64, 2),
                         *block(64, 64, 2), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                         nn.Linear(64, classes))


def train_classifier(augment: Augment, images: Tensor, labels: Tensor, config: StudyConfig,
                     seed: int) -> nn.Module:
    """Train :func:`small_cnn` (AdamW, one-cycle schedule, horizontal flips for every arm)."""
    torch.manual_seed(seed)  # model init and torchvision's own random draws
    generator = torch.Generator().manual_seed(seed)
    model = small_cnn(int(labels.max()) + 1)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(labels) / config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate,
                                                   total_steps=config.epochs * steps_per_epoch)
    model.train()
    for _ in range(config.epochs):
        order = torch.randperm(len(labels), generator=generator)
        for start in range(0, len(labels), config.batch_size):
            indices = order[start:start + config.batch_size]
            batch = augment(images[indices], indices, generator)
            flip = torch.rand(len(indices), generator=generator) < 0.5
            batch = torch.where(flip[:, None, None, None], batch.flip(-1), batch)
            loss = nn.functional.cross_entropy(model(batch), labels[indices])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
    return model.eval()


@torch.no_grad()
def accuracy(model: nn.Module, images: Tensor, labels: Tensor, batch_size: int = 256) -> float:
    correct = 0
    for start in range(0, len(labels), batch_size):
        logits = model(images[start:start + batch_size].float() / 255.0)
        correct += int((logits.argmax(dim=1) == labels[start:start + batch_size]).sum())
    return correct / len(labels)


# ---------------------------------------------------------------------------------------------
# The study and its report


def summarise(per_seed: dict[str, list[dict[str, float]]]) -> dict[str, dict[str, Any]]:
    """Mean and standard deviation over seeds of every test set, plus the group means."""
    summary: dict[str, dict[str, Any]] = {}
    for arm, runs in per_seed.items():
        table: dict[str, Any] = {}
        for name in runs[0]:
            values = np.array([run[name] for run in runs])
            table[name] = {"mean": float(values.mean()),
                           "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0}
        summary[arm] = table
    return summary


def group_means(run: dict[str, float], config: StudyConfig) -> dict[str, float]:
    """Per-run averages over the relit severities and over the renderer shifts."""
    relit = [run[f"relit s{s}"] for s in config.severities]
    shifts = [run[name] for name in config.shift_lightings]
    return {"relit mean": float(np.mean(relit)), "renderer shift mean": float(np.mean(shifts))}


def run_study(config: StudyConfig, out: Path, log: Callable[[str], None] = print,
              command: str = "", rebuild: bool = False) -> dict[str, Any]:
    """Build (or load) the data, train every arm with every seed, evaluate; the results dict."""
    start_all = time.perf_counter()
    data = load_or_build_data(config, out / "cache", log, rebuild)
    per_seed: dict[str, list[dict[str, float]]] = {arm: [] for arm in config.arms}
    train_times: dict[str, list[float]] = {arm: [] for arm in config.arms}
    for seed in config.training_seeds:
        for arm in config.arms:
            start = time.perf_counter()
            model = train_classifier(make_augment(arm, data, seed), data.train_images,
                                     data.train_labels, config, seed)
            train_times[arm].append(time.perf_counter() - start)
            run = {name: accuracy(model, images, data.test_labels)
                   for name, images in data.test_sets.items()}
            run.update(group_means(run, config))
            per_seed[arm].append(run)
            log(f"seed {seed} {arm:>18s}: clean {run['clean']:.3f}  relit mean "
                f"{run['relit mean']:.3f}  renderer shift mean {run['renderer shift mean']:.3f}"
                f"  ({train_times[arm][-1]:.1f} s)")
    return {
        "study": "light or dark duvet on procedural rooms; train under one lighting, test under "
                 "others",
        "command": command,
        "config": asdict(config),
        "label": {"light (1)": f"mean linear albedo luminance of the duvet >= {LIGHT_DUVET_MIN}",
                  "dark (0)": f"mean linear albedo luminance of the duvet <= {DARK_DUVET_MAX}",
                  "dropped": f"in between, or duvet under {MIN_DUVET_FRACTION:.0%} of the image",
                  "chance_accuracy": 0.5},
        "train_lighting": TRAIN_LIGHTING,
        "arms": {
            "none": "horizontal flip only",
            "physics": f"PhysicsRelight(severity={PHYSICS_SEVERITY}), default estimators "
                       f"({data.info['estimator']}), {config.physics_variants} cached variants "
                       f"per image, used with p={PHYSICS_P}",
            "physics_true_scene": "the same, from the render's true scene (depth, normals, "
                                  "albedo, shading) instead of the estimated one",
            "albumentations": "A.Illumination + A.RandomShadow + A.PlanckianJitter, defaults, "
                              "p=0.5 each",
            "colorjitter": f"torchvision v2 ColorJitter(brightness={COLOR_JITTER}, "
                           f"contrast={COLOR_JITTER})",
        },
        "test_sets": {
            "clean": f"held-out rooms, {TRAIN_LIGHTING} (the training family)",
            **{f"relit s{s}": f"clean test set relit by PhysicsRelight at severity {s} "
               "(default estimators)" for s in config.severities},
            **{name: "held-out rooms re-rendered under the renderer's "
               + ("scenario" if name in SCENARIOS else "preset") + f" {name!r}"
               for name in config.shift_lightings},
        },
        "data": data.info,
        "per_seed": per_seed,
        "summary": summarise(per_seed),
        "train_time_s": {arm: float(np.mean(t)) for arm, t in train_times.items()},
        "total_time_s": time.perf_counter() - start_all,
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                    "physlit_aug": pa.__version__},
    }


def command_line(argv: Sequence[str]) -> str:
    """How to rerun: ``[OMP_NUM_THREADS=n] python examples/robustness_study.py ARGS``."""
    threads = os.environ.get("OMP_NUM_THREADS")
    env = f"OMP_NUM_THREADS={threads} " if threads else ""
    script = Path(__file__).resolve()
    shown = script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else str(script)
    return f"{env}python {shown} " + " ".join(shlex.quote(str(a)) for a in argv)


def markdown_table(results: dict[str, Any]) -> str:
    """The results as markdown: accuracy (mean +- std over seeds) per arm and test set."""
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                              for k, v in results["config"].items()}
    config = StudyConfig(**values)
    summary = results["summary"]
    seeds = len(config.training_seeds)

    def cell(arm: str, name: str) -> str:
        value = summary[arm][name]
        text = f"{value['mean']:.3f}"
        if seeds > 1:
            text += f" ± {value['std']:.3f}"
        means = [summary[a][name]["mean"] for a in summary]
        unique_values = len(set(means)) > 1
        return f"**{text}**" if value["mean"] == max(means) and unique_values else text

    relit_names = ["clean", *[f"relit s{s}" for s in config.severities], "relit mean"]
    shift_names = [*config.shift_lightings, "renderer shift mean"]
    data = results["data"]
    lines = [
        "# Robustness study: light or dark duvet under unseen lighting",
        "",
        f"Command: `{results['command']}`",
        "",
        f"Train: {data['train_rooms']} procedural rooms ({config.size}x{config.size}) under one "
        f"lighting family (`{results['train_lighting']}`); test: {data['test_rooms']} held-out "
        f"rooms (other seeds). Classes are balanced (chance = 0.5). Accuracy, mean"
        + (f" ± std over {seeds} training seeds" if seeds > 1 else " (one training seed)")
        + f", {config.epochs} epochs; best per column in bold.",
        "",
        "Arms: " + "; ".join(f"`{arm}`: {text}" for arm, text in results["arms"].items()
                             if arm in summary) + ".",
        "",
        "Relit test sets (the physics path at severities 1..5; the `physics` arm was trained on "
        "this transform family, so these columns favour it by construction):",
        "",
        "| arm | " + " | ".join(relit_names) + " |",
        "|---|" + "---|" * len(relit_names),
    ]
    lines += [f"| {arm} | " + " | ".join(cell(arm, n) for n in relit_names) + " |"
              for arm in summary]
    lines += [
        "",
        "Physically true shift (the same held-out rooms re-rendered by the renderer under "
        "lightings no arm saw):",
        "",
        "| arm | " + " | ".join(shift_names) + " |",
        "|---|" + "---|" * len(shift_names),
    ]
    lines += [f"| {arm} | " + " | ".join(cell(arm, n) for n in shift_names) + " |"
              for arm in summary]
    if "none" in summary and len(summary) > 1:
        delta_names = ["clean", "relit mean", "renderer shift mean"]
        lines += [
            "",
            "Difference to `none` in percentage points of accuracy (the seed-to-seed std of "
            "each arm is in the tables above):",
            "",
            "| arm | " + " | ".join(delta_names) + " |",
            "|---|" + "---|" * len(delta_names),
        ]
        for arm in summary:
            if arm != "none":
                deltas = [100 * (summary[arm][n]["mean"] - summary["none"][n]["mean"])
                          for n in delta_names]
                lines.append(f"| {arm} | " + " | ".join(f"{d:+.1f}" for d in deltas) + " |")
    timings = data.get("timings_s", {})
    lines += [
        "",
        f"Data build: {sum(timings.values()):.0f} s"
        + (" (loaded from cache this run)" if data.get("from_cache") else "")
        + "; training per run: " + ", ".join(f"{arm} {t:.0f} s"
                                             for arm, t in results["train_time_s"].items())
        + f"; total {results['total_time_s']:.0f} s on {results['machine']['threads']} "
          "thread(s).",
        "",
    ]
    return "\n".join(lines)


def plot_results(results: dict[str, Any], path: Path) -> None:
    """Accuracy per severity (left) and per renderer lighting (right), one line/bar per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = results["summary"]
    config = results["config"]
    severities = config["severities"]
    shifts = config["shift_lightings"]
    figure, (left, right) = plt.subplots(1, 2, figsize=(10.5, 3.6),
                                         gridspec_kw={"width_ratios": [1, 1.5]})
    for arm, table in summary.items():
        names = ["clean", *[f"relit s{s}" for s in severities]]
        means = [table[n]["mean"] for n in names]
        stds = [table[n]["std"] for n in names]
        left.errorbar([0, *severities], means, yerr=stds, marker="o", capsize=3, label=arm)
    left.set_xticks([0, *severities], ["clean", *[str(s) for s in severities]])
    left.set_xlabel("physics relighting severity")
    left.set_ylabel("accuracy")
    left.set_title("relit test sets")
    left.axhline(0.5, color="grey", lw=0.8, ls=":")
    left.legend(fontsize=8)
    width = 0.8 / len(summary)
    x = np.arange(len(shifts) + 1)
    for k, (arm, table) in enumerate(summary.items()):
        names = [*shifts, "renderer shift mean"]
        right.bar(x + (k - (len(summary) - 1) / 2) * width, [table[n]["mean"] for n in names],
                  width, yerr=[table[n]["std"] for n in names], capsize=2, label=arm)
    right.set_xticks(x, [*shifts, "mean"], rotation=25, fontsize=8)
    right.axhline(0.5, color="grey", lw=0.8, ls=":")
    right.set_ylim(0.4, 1.0)
    right.set_title("renderer lightings never seen in training")
    figure.suptitle(f"light/dark duvet classifier trained under '{results['train_lighting']}' "
                    "lighting only", fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def write_json_atomic(value: dict[str, Any], path: Path) -> None:
    atomic_write_bytes(path, (json.dumps(value, indent=2) + "\n").encode("utf-8"))


def write_outputs(results: dict[str, Any], out: Path, results_dir: Path | None) -> list[Path]:
    """JSON, markdown and PNG under ``out``; JSON and markdown also under ``results_dir``."""
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results)
    written = [out / f"{RESULTS_NAME}.json", out / f"{RESULTS_NAME}.md",
               out / f"{RESULTS_NAME}.png"]
    write_json_atomic(results, written[0])
    written[1].write_text(table, encoding="utf-8")
    plot_results(results, written[2])
    if results_dir is not None:
        results_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(results, results_dir / f"{RESULTS_NAME}.json")
        (results_dir / f"{RESULTS_NAME}.md").write_text(table, encoding="utf-8")
        written += [results_dir / f"{RESULTS_NAME}.json", results_dir / f"{RESULTS_NAME}.md"]
    return written


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("robustness_study_out"),
                        help="folder for the cache and the outputs")
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes (a smoke run); never writes benchmarks/results")
    parser.add_argument("--seeds", type=int, default=None, help="number of training seeds")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=None,
                        help=f"arms to train (default: all of {', '.join(ARMS)})")
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--train-per-class", type=int, default=None)
    parser.add_argument("--test-per-class", type=int, default=None)
    parser.add_argument("--results-dir", type=Path, default=None,
                        help=f"where the committed results go (default {RESULTS_DIR} for a full "
                             "run, none for --quick)")
    parser.add_argument("--no-results", action="store_true",
                        help="do not write the committed results")
    parser.add_argument("--from-json", type=Path, default=None,
                        help="only rewrite the markdown and the plot of an earlier run's JSON "
                             "(into --out)")
    parser.add_argument("--rebuild", action="store_true",
                        help="render and relight again even if --out holds cached data (the "
                             "cache key covers the settings and the library version, not code "
                             "edits)")
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> StudyConfig:
    config = QUICK if args.quick else StudyConfig()
    changes: dict[str, Any] = {}
    if args.seeds is not None:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
        changes["training_seeds"] = tuple(range(args.seeds))
    if args.arms is not None:
        changes["arms"] = tuple(args.arms)
    for name in ("epochs", "train_per_class", "test_per_class"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    return replace(config, **changes)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.from_json is not None:
        results = json.loads(args.from_json.read_text(encoding="utf-8"))
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{RESULTS_NAME}.md").write_text(markdown_table(results), encoding="utf-8")
        plot_results(results, args.out / f"{RESULTS_NAME}.png")
        print(markdown_table(results))
        return results
    config = config_from_args(args)
    results_dir = None if args.no_results else (
        args.results_dir if args.results_dir is not None else (None if args.quick
                                                               else RESULTS_DIR))
    results = run_study(config, args.out, command=command_line(argv), rebuild=args.rebuild)
    for path in write_outputs(results, args.out, results_dir):
        print(f"wrote {path}")
    print(markdown_table(results))
    return results


if __name__ == "__main__":
    main()
