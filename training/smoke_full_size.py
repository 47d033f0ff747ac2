"""The direction trainer with a full-size StyleGAN2 (NVlabs config-F layout, 256 x 256, random
weights): seconds per iteration and peak memory, on the CPU or CUDA.

Usage:
    python -m training.smoke_full_size [--device cpu|cuda] [--iterations 2]
        [--batch 2] [--resolution 256] [--out benchmarks/results/directions_full_<device>.json]

The generator is config-F (StyleGAN2, Karras et al. 2020): z and w 512, an 8-layer mapping
network, ``channel_base`` 32768 and ``channel_max`` 512, so 512 channels up to 64 x 64, 256 at
128 and 128 at 256. Random weights: the cost does not depend on them. It is written to a
temporary ``.safetensors`` and trained by ``training/train_directions.py`` with the impl2 config
(the bundled bank's), with the batch, iterations and outputs set here. The first iteration
carries the one-off costs (estimator weights, held-out batches) and is reported apart.

Run from the repository root (``training`` is imported as a package). Issue 26's smoke test
at full size: too slow for the test suite on the CPU (18 minutes for 2 iterations at batch 2 on a
shared 2-core machine), so a script; ``benchmarks/gpu_check.sh`` runs it on CUDA.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import yaml

from physlit_aug.latent.loaders import save_generator
from physlit_aug.latent.stylegan2 import Generator
from training import train_directions as td

ROOT = Path(__file__).resolve().parent.parent

CONFIG_F: dict[str, Any] = {"z_dim": 512, "c_dim": 0, "w_dim": 512, "img_channels": 3,
            "mapping_kwargs": {"num_layers": 8},
            "synthesis_kwargs": {"channel_base": 32768, "channel_max": 512}}
"""StyleGAN2 config-F (NVlabs stylegan2 / stylegan2-ada-pytorch ``--cfg=stylegan2``)."""


def full_size_generator(resolution: int, seed: int = 0) -> Generator:
    """A config-F generator at ``resolution`` with random weights."""
    torch.manual_seed(seed)
    return Generator(CONFIG_F["z_dim"], CONFIG_F["c_dim"], CONFIG_F["w_dim"], resolution,
                     CONFIG_F["img_channels"], mapping_kwargs=CONFIG_F["mapping_kwargs"],
                     synthesis_kwargs=CONFIG_F["synthesis_kwargs"])


def run(device: str, iterations: int, batch: int, resolution: int, workdir: Path
        ) -> dict[str, Any]:
    """Train ``iterations`` steps with the full-size generator; times and peak memory."""
    G = full_size_generator(resolution)
    parameters = sum(p.numel() for p in G.parameters())
    generator_path = workdir / "G_config_f.safetensors"
    save_generator(G, generator_path, training={"what": "random weights, config-F layout"})
    del G
    raw = yaml.safe_load((ROOT / "training" / "configs" / "impl2.yaml").read_text())
    raw.update({"generator": str(generator_path), "device": device,
                "output": {"out": str(workdir / "run")}})
    raw["train"].update({"iterations": iterations, "batch_size": batch, "checkpoint_every": 1000,
                         "log_every": 1, "sample_every": 100000, "time_budget_minutes": 0.0,
                         "validation_batches": 1})
    config_path = workdir / "config.yaml"
    config_path.write_text(yaml.safe_dump(raw))
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    metrics = td.main(["--config", str(config_path)])
    total = time.perf_counter() - start
    rows = list(csv.DictReader((workdir / "run" / "train.csv").open()))
    result = {
        "generator": {"layout": "StyleGAN2 config-F", "resolution": resolution,
                      "parameters": parameters, "weights": "random"},
        "device": device, "batch": batch, "iterations": iterations,
        "total seconds (build, estimators, validation, training, bank)": total,
        "iterations run": float(metrics.get("iterations", len(rows))),
        "peak RSS MB (this process)": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    for key in ("seconds", "elapsed", "time"):
        if rows and key in rows[0]:
            result[f"train.csv {key} per step"] = [float(r[key]) for r in rows]
    if device.startswith("cuda"):
        result["peak GPU memory GB"] = torch.cuda.max_memory_allocated() / 1e9
        result["GPU"] = torch.cuda.get_device_name()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as workdir:
        result = run(args.device, args.iterations, args.batch, args.resolution, Path(workdir))
    result["machine"] = {"platform": platform.platform(), "torch": torch.__version__,
                         "threads": args.threads}
    print(json.dumps(result, indent=2))
    out = Path(args.out or ROOT / "benchmarks" / "results"
               / f"directions_full_{args.device.split(':')[0]}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
