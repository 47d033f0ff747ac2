"""``RelitDataset``: any map-style dataset, with K physically relit variants per item.

Each item is a dict::

    {"image": (3,H,W) float, "variants": (K,3,H,W) float, "params": RelightParams (batch K),
     "target": the base dataset's target (or None), "index": int}

Images come out as float sRGB tensors in [0, 1] whatever the base yields (tensor, PIL image or
numpy array; 1- and 4-channel images are reduced to RGB as in :mod:`physlit_aug.image_types`).

Randomness is keyed by the item, not by the worker that happens to load it: the variants of item
``i`` in epoch ``e`` come from a generator seeded with ``(transform seed, i, e)``, so they are
distinct across items and workers and identical across runs, whatever ``num_workers`` is. Call
:meth:`RelitDataset.set_epoch` each epoch (as with ``DistributedSampler``) for new variants.

With ``cache_dir`` the scene estimate of every image (and its fitted lighting) is cached on disk
(:mod:`physlit_aug.cache`), so epochs after the first cost shading only.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from physlit_aug._version import __version__
from physlit_aug.cache import SceneCache, cache_key
from physlit_aug.image_types import (
    IMAGE_SUFFIXES,
    UnreadableImageError,
    keep_grayscale,
    read_image,
    to_batch,
)
from physlit_aug.lighting import RelightParams
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting
from physlit_aug.transforms import PhysicsRelight

__all__ = ["IMAGE_SUFFIXES", "ImageFiles", "RelitDataset", "item_seed", "resize_and_crop"]


def item_seed(seed: int, index: int, epoch: int) -> int:
    """A 63-bit seed for one item in one epoch."""
    digest = hashlib.sha256(f"{seed}:{index}:{epoch}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % (1 << 63)


def _stack_params(params: Sequence[RelightParams]) -> RelightParams:
    first = params[0]
    return RelightParams(**{name: torch.cat([getattr(p, name) for p in params])
                            for name in first.__dataclass_fields__
                            if getattr(first, name) is not None})


def resize_and_crop(image: Tensor, size: tuple[int, int]) -> Tensor:
    """A float ``(B,C,H,W)`` image scaled (bilinear, antialiased) to cover ``size = (height,
    width)`` with its aspect kept, then centre-cropped to exactly ``size``."""
    height, width = image.shape[-2:]
    scale = max(size[0] / height, size[1] / width)
    scaled = (max(size[0], round(height * scale)), max(size[1], round(width * scale)))
    if scaled != (height, width):
        image = F.interpolate(image, size=scaled, mode="bilinear", align_corners=False,
                              antialias=True).clamp(0.0, 1.0)
    top, left = (scaled[0] - size[0]) // 2, (scaled[1] - size[1]) // 2
    return image[..., top:top + size[0], left:left + size[1]]


def _check_size(size: int | Sequence[int] | None) -> tuple[int, int] | None:
    if size is None:
        return None
    pair = (size, size) if isinstance(size, int) else tuple(size)
    if (len(pair) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 1
                              for v in pair)):
        raise ValueError(f"size must be a positive int or (height, width), got {size!r}")
    return int(pair[0]), int(pair[1])


class ImageFiles(Dataset):
    """Image files under a folder, sorted; the target is the parent folder's name relative to
    ``root`` (ImageFolder style) or None for files directly in it.

    Images load as RGB uint8 ``(3,H,W)`` tensors through
    :func:`~physlit_aug.image_types.read_image`: EXIF orientation applied, 16-bit images scaled
    to 8 bits (not clipped), grey images as three equal channels, alpha dropped. A file that
    cannot be read raises :class:`~physlit_aug.image_types.UnreadableImageError` naming it.

    Args:
        root: the folder.
        size: ``S`` or ``(height, width)``: every image is scaled to cover that size (aspect
            kept, bilinear with antialiasing) and centre-cropped to it, so a folder of photos
            of different sizes stacks into batches. None: each image keeps its own size.
        skip_unreadable: decode every file once at construction and leave out (with one
            warning listing them and why) those that cannot be read.
    """

    def __init__(self, root: str | Path, size: int | Sequence[int] | None = None,
                 skip_unreadable: bool = False) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"image folder {self.root} does not exist")
        self.size = _check_size(size)
        self.files = sorted(p for p in self.root.rglob("*")
                            if p.suffix.lower() in IMAGE_SUFFIXES and not p.is_dir())
        if skip_unreadable:
            bad: dict[Path, str] = {}
            for path in self.files:
                try:
                    read_image(path)
                except UnreadableImageError as error:
                    bad[path] = str(error)
            if bad:
                warnings.warn(f"{len(bad)} unreadable image(s) left out:\n  "
                              + "\n  ".join(bad.values()), stacklevel=2)
                self.files = [p for p in self.files if p not in bad]
        if not self.files:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) under {self.root}")

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> tuple[Tensor, str | None]:
        path = self.files[index]
        rgb, _, _ = read_image(path)
        if self.size is not None:
            rgb = resize_and_crop(rgb, self.size)
        image = rgb[0].mul(255.0).round().to(torch.uint8)
        parent = path.parent.relative_to(self.root)
        return image, (None if str(parent) == "." else str(parent))


class RelitDataset(Dataset):
    """Wrap ``base`` so each item carries ``num_variants`` relit copies.

    Args:
        base: a map-style dataset yielding an image, ``(image, target)`` or a dict with
            ``"image"`` (other keys become the target dict).
        transform: the :class:`PhysicsRelight` that draws and applies the lighting (severity,
            seed, estimators); default ``PhysicsRelight(seed=0)``.
        num_variants: K, relit copies per item.
        cache_dir: folder for cached scene estimates (None: no cache).
        return_params: include the drawn :class:`RelightParams` (batch K) in each item.
        depth_key: when base items are dicts, the key of a depth map ``(1,H,W)`` to use instead
            of the depth estimator.
    """

    def __init__(self, base: Dataset, transform: PhysicsRelight | None = None,
                 num_variants: int = 4, cache_dir: str | Path | None = None,
                 return_params: bool = True, depth_key: str | None = None) -> None:
        if isinstance(num_variants, bool) or not isinstance(num_variants, int) or num_variants < 1:
            raise ValueError(f"num_variants must be a positive int, got {num_variants!r}")
        if transform is not None and not isinstance(transform, PhysicsRelight):
            raise TypeError("transform must be a physlit_aug.PhysicsRelight, got "
                            f"{type(transform).__name__}")
        self.base = base
        self.transform = transform if transform is not None else PhysicsRelight(seed=0)
        self.num_variants = num_variants
        self.cache = None if cache_dir is None else SceneCache(cache_dir)
        self.return_params = return_params
        self.depth_key = depth_key
        self.epoch = 0

    @classmethod
    def from_folder(cls, path: str | Path, size: int | Sequence[int] | None = None,
                    skip_unreadable: bool = False, **kwargs: Any) -> RelitDataset:
        """A :class:`RelitDataset` over the image files under ``path`` (see :class:`ImageFiles`).

        Args:
            path: the folder (ImageFolder tree or flat).
            size: ``S`` or ``(height, width)``: scale each image to cover it and centre-crop
                (needed to batch photos of different sizes; see :class:`ImageFiles`).
            skip_unreadable: leave out, with one warning naming them, files that cannot be read.
            **kwargs: :class:`RelitDataset` arguments.
        """
        return cls(ImageFiles(path, size=size, skip_unreadable=skip_unreadable), **kwargs)

    @staticmethod
    def from_generator(generator: Any = None, directions: Any = None, n: int = 1000,
                       num_variants: int = 4, seed: int = 0,
                       alpha_range: tuple[float, float] | None = None) -> Dataset:
        """Generated scenes with ``num_variants`` latent relightings each (the latent path).

        Args:
            generator: a :class:`~physlit_aug.latent.stylegan2.Generator` or checkpoint path
                (None: the embedded generator).
            directions: a direction bank or its path (None: the bundled bank), trained for that
                generator (a bank for another one is refused).
            n: number of scenes; item ``i`` is generated from seed ``seed + i``.
            num_variants: K.
            seed: seed of item 0.
            alpha_range: edit strengths (default: the bank's training range).

        Returns:
            A :class:`~physlit_aug.latent.relight.GeneratedRelit` yielding dicts with
            ``original``, ``variants`` (K,3,R,R), ``ws``, ``z``, ``sh`` and ``alpha``.
        """
        from physlit_aug.latent.relight import DEFAULT_ALPHA_RANGE, GeneratedRelit, LatentRelight

        relight = LatentRelight(directions, generator, alpha_range or DEFAULT_ALPHA_RANGE,
                                seed=seed)
        return GeneratedRelit(relight, n=n, num_variants=num_variants, seed=seed)

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of an epoch (variants differ per epoch, repeat per run)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def _split(self, item: Any) -> tuple[Any, Any, Tensor | None]:
        if isinstance(item, dict):
            rest = {k: v for k, v in item.items() if k not in ("image", self.depth_key)}
            depth = item.get(self.depth_key) if self.depth_key is not None else None
            return item["image"], rest, depth
        if isinstance(item, (tuple, list)):
            return item[0], (item[1] if len(item) == 2 else tuple(item[1:])), None
        return item, None, None

    def scene_for(self, image: Tensor, depth: Tensor | None) -> tuple[SceneEstimate, Lighting]:
        """The scene estimate and fitted lighting of one image ``(1,3,H,W)``, cached if enabled."""
        key = None
        if self.cache is not None:
            identity = self.transform.estimator_identity(given_depth=depth is not None)
            source = image if depth is None else torch.cat([image.flatten(), depth.flatten()])
            key = cache_key(source, identity, __version__)
            hit = self.cache.load(key, image)
            if hit is not None:
                return hit
        scene = self.transform.estimate_scene(image, None if depth is None else depth[None]
                                              if depth.ndim == 3 else depth)
        lighting = fit_lighting(image, scene)
        if self.cache is not None and key is not None:
            self.cache.save(key, scene, lighting, {"version": __version__})
            # Use what the cache holds, so the first epoch equals every later one exactly.
            hit = self.cache.load(key, image)
            if hit is not None:
                return hit
        return scene, lighting

    @staticmethod
    def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """``DataLoader(collate_fn=RelitDataset.collate)``: stacks images ``(B,3,H,W)`` and
        variants ``(B,K,3,H,W)``, concatenates params (batch ``B*K``, item-major) and keeps
        targets as a list (they may be None).

        Raises:
            ValueError: when the items' images differ in size, naming them (give
                ``RelitDataset.from_folder(..., size=...)`` or resize in the base dataset).
        """
        sizes = [tuple(item["image"].shape[-2:]) for item in items]
        if len(set(sizes)) > 1:
            shown = ", ".join(f"item {item['index']}: {h}x{w}"
                              for item, (h, w) in list(zip(items, sizes, strict=True))[:6])
            raise ValueError(f"cannot batch images of different sizes ({shown}); pass size= to "
                             "RelitDataset.from_folder / ImageFiles, or resize in the base "
                             "dataset")
        batch: dict[str, Any] = {
            "image": torch.stack([item["image"] for item in items]),
            "variants": torch.stack([item["variants"] for item in items]),
            "target": [item["target"] for item in items],
            "index": torch.tensor([item["index"] for item in items]),
        }
        if all("params" in item for item in items):
            batch["params"] = _stack_params([item["params"] for item in items])
        return batch

    def __getitem__(self, index: int) -> dict[str, Any]:
        image, target, depth = self._split(self.base[index])
        try:
            rgb, _, fmt = to_batch("image", image)
        except (TypeError, ValueError) as error:  # say which item of the dataset it was
            raise type(error)(f"item {index} of {type(self.base).__name__}: {error}") from None
        rgb = rgb.float()
        scene, lighting = self.scene_for(rgb, depth)
        generator = torch.Generator().manual_seed(item_seed(self.transform.seed, index,
                                                            self.epoch))
        variants, drawn = [], []
        context = self.transform.prepare(rgb, scene, lighting)
        for _ in range(self.num_variants):
            params = self.transform.make_params(scene, context=context, generator=generator)
            variants.append(keep_grayscale(
                self.transform.transform(rgb, scene, params, context=context), fmt.grayscale))
            drawn.append(params)
        item: dict[str, Any] = {"image": rgb[0], "variants": torch.cat(variants),
                                "target": target, "index": index}
        if self.return_params:
            item["params"] = _stack_params(drawn)
        return item
