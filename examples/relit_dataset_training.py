"""RelitDataset in a tiny training loop with a lighting-consistency loss.

    python examples/relit_dataset_training.py [--rooms 16] [--size 64] [--epochs 2]

The task is a material property that light must not change: predict the mean albedo of a
procedural room from its image. Each batch carries the original image and K physically relit
variants (``RelitDataset``); the loss is the regression error on every view plus a consistency
term pulling the variants' predictions toward the original's. Depth comes with the rooms
(``depth_key="depth"``), so no depth network is needed; the scene estimates are cached on disk,
so the second epoch only re-shades (watch the epoch times).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from torch import nn

import physlit_aug as pa
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.scenes import SyntheticRooms


class RoomsWithTarget(torch.utils.data.Dataset):
    """Procedural rooms as ``{"image", "depth", "mean_albedo"}`` dicts."""

    def __init__(self, rooms: int, size: int) -> None:
        self.rooms = SyntheticRooms(rooms, size=size)

    def __len__(self) -> int:
        return len(self.rooms)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = self.rooms[index]
        return {"image": item["image"], "depth": item["depth"],
                "mean_albedo": item["albedo"].mean(dim=(1, 2))}


def small_cnn() -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(3, 16, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, 3),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=16)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--variants", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--consistency", type=float, default=1.0, help="weight of the term")
    args = parser.parse_args()
    torch.manual_seed(0)
    transform = pa.PhysicsRelight(severity=3, seed=0,
                                  intrinsics=RetinexDecomposer(iterations=20, levels=2))
    with tempfile.TemporaryDirectory() as cache:
        data = pa.RelitDataset(RoomsWithTarget(args.rooms, args.size), transform=transform,
                               num_variants=args.variants, cache_dir=cache, depth_key="depth")
        loader = torch.utils.data.DataLoader(data, batch_size=4, shuffle=True,
                                             collate_fn=pa.RelitDataset.collate)
        model = small_cnn()
        optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
        for epoch in range(args.epochs):
            data.set_epoch(epoch)
            start, total = time.perf_counter(), 0.0
            for batch in loader:
                target = torch.stack([t["mean_albedo"] for t in batch["target"]])
                views = torch.cat([batch["image"][:, None], batch["variants"]], dim=1)
                b, k1 = views.shape[:2]
                prediction = model(views.flatten(0, 1)).view(b, k1, 3)
                regression = (prediction - target[:, None]).abs().mean()
                consistency = (prediction[:, 1:] - prediction[:, :1].detach()).pow(2).mean()
                loss = regression + args.consistency * consistency
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                total += float(loss.detach()) * b
            print(f"epoch {epoch}: loss {total / len(data):.4f} "
                  f"({time.perf_counter() - start:.1f} s{', scene cache warm' if epoch else ''})")


if __name__ == "__main__":
    main()
