"""``SyntheticRooms``: a map-style dataset of procedural rooms with exact ground truth.

Item ``i`` is the room of seed ``seed_offset + i`` (:func:`~physlit_aug.scenes.layout.sample_rooms`)
lit by ``lighting_sampler(room, generator)`` with a generator seeded from the room's seed
(:func:`lighting_seed`), so an item is the same whatever the batch, worker or epoch it is drawn
in, and ``render_batch`` returns exactly the stacked items.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.utils.data import Dataset

from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes.layout import RoomBatch, sample_rooms
from physlit_aug.scenes.lighting import cat_lightings, sample_room_lighting
from physlit_aug.scenes.render import RoomRender, render_room

LIGHTING_SEED_OFFSET = 2**40
"""The lighting of the room of seed ``s`` is drawn from a generator seeded with ``s + this``."""

LightingSampler = Callable[[RoomBatch, torch.Generator], Lighting]
"""``(rooms, generator) -> Lighting`` with a fixed number of lights (so items batch)."""

IMAGE_FIELDS = ("image", "radiance", "depth", "normals", "albedo", "shading", "specular",
                "roughness", "f0", "visibility", "mask", "object_id")
"""Per-pixel ``(C,H,W)`` entries of an item."""


def lighting_seed(seed: int) -> int:
    """Seed of the lighting generator of the room of seed ``seed``."""
    return int(seed) + LIGHTING_SEED_OFFSET


def render_to_dict(render: RoomRender, seeds: Sequence[int]) -> dict[str, Tensor]:
    """Batched ``(B, ...)`` tensors of a :class:`RoomRender` (the keys of :class:`SyntheticRooms`).

    Lighting tensors are flattened into ``lighting_sh`` ``(B,9,3)``, ``point_position`` and
    ``point_intensity`` ``(B,N,3)`` and ``directional_direction`` and
    ``directional_irradiance`` ``(B,M,3)`` (empty when the lighting has none).
    """
    lighting = render.lighting
    batch = lighting.batch_size
    empty = render.radiance.new_zeros(batch, 0, 3)
    points = lighting.point_lights
    distant = lighting.directional_lights
    return {
        "image": render.image_srgb, "radiance": render.radiance, "depth": render.depth,
        "normals": render.normals, "albedo": render.albedo, "shading": render.shading,
        "specular": render.specular, "roughness": render.roughness, "f0": render.f0,
        "visibility": render.visibility, "mask": render.mask, "object_id": render.object_id,
        "K": render.K, "exposure": render.exposure,
        "seed": torch.tensor(list(seeds), dtype=torch.long),
        "lighting_sh": lighting.sh,
        "point_position": empty if points is None else points.position,
        "point_intensity": empty if points is None else points.intensity,
        "directional_direction": empty if distant is None else distant.direction,
        "directional_irradiance": empty if distant is None else distant.irradiance,
    }


class SyntheticRooms(Dataset[dict[str, Tensor]]):
    """Procedural bedrooms rendered on the fly, one dict of tensors per index.

    Args:
        length: number of items.
        size: image size ``(H, W)`` or an int for square images.
        seed_offset: item ``i`` is the room of seed ``seed_offset + i``.
        lighting_sampler: ``(rooms, generator) -> Lighting``; default
            :func:`~physlit_aug.scenes.lighting.sample_room_lighting`. It is called once per
            room with that room's own generator.
        shadows: trace shadow rays.
        dtype: floating-point dtype of the tensors.

    Items hold ``(C,H,W)`` maps (:data:`IMAGE_FIELDS`: ``image`` sRGB, ``radiance``,
    ``depth``, ``normals``, ``albedo``, ``shading``, ``specular``, ``roughness``, ``f0``,
    ``visibility``, ``mask`` bool, ``object_id`` long), ``K`` ``(3,3)``, ``exposure`` and
    ``seed`` scalars and the lighting tensors of :func:`render_to_dict`.

    Example:
        >>> ds = SyntheticRooms(4, size=(16, 24))
        >>> item = ds[0]
        >>> item["image"].shape, item["depth"].shape, item["K"].shape, len(ds)
        (torch.Size([3, 16, 24]), torch.Size([1, 16, 24]), torch.Size([3, 3]), 4)
    """

    def __init__(self, length: int, size: int | tuple[int, int] = 128, seed_offset: int = 0,
                 lighting_sampler: LightingSampler | None = None, shadows: bool = True,
                 dtype: torch.dtype = torch.float32) -> None:
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        if isinstance(size, int):
            size = (size, size)
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"size must be a positive int or (H, W), got {size}")
        if lighting_sampler is not None and not callable(lighting_sampler):
            raise TypeError(f"lighting_sampler must be callable, got {type(lighting_sampler)}")
        self.length = int(length)
        self.size = (int(size[0]), int(size[1]))
        self.seed_offset = int(seed_offset)
        self.lighting_sampler: LightingSampler = lighting_sampler or sample_room_lighting
        self.shadows = bool(shadows)
        self.dtype = dtype

    def __len__(self) -> int:
        return self.length

    def seed(self, index: int) -> int:
        """The room seed of item ``index``."""
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} items")
        return self.seed_offset + (index % self.length if self.length else 0)

    def render(self, indices: Sequence[int]) -> RoomRender:
        """The :class:`RoomRender` of several items, batched."""
        seeds = [self.seed(int(i)) for i in indices]
        rooms = sample_rooms(seeds, size=self.size, dtype=self.dtype)
        lightings = [self.lighting_sampler(rooms.select(b),
                                           torch.Generator().manual_seed(lighting_seed(s)))
                     for b, s in enumerate(seeds)]
        return render_room(rooms, cat_lightings(lightings), shadows=self.shadows)

    def render_batch(self, indices: Sequence[int]) -> dict[str, Tensor]:
        """Several items at once (one batched render): the items' tensors stacked on dim 0."""
        if len(indices) == 0:
            raise ValueError("indices must not be empty")
        seeds = [self.seed(int(i)) for i in indices]
        return render_to_dict(self.render(indices), seeds)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        batch = self.render_batch([index])
        return {key: value[0] for key, value in batch.items()}
