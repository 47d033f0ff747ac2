"""Weight-space interpolation of two estimator weight sets (WiSE-FT, Wortsman et al. 2022).

    python -m training.estimators_soup --base physlit_aug/assets \\
        --tuned runs/estimators_v2/assets --config training/configs/estimators_v2.yaml \\
        --pool-dir runs/estimators_v2/pool --alphas 0.3 0.5 0.7 1.0 \\
        --max-normals-increase-deg 0.5 --out runs/estimators_v2/soup

A net fine-tuned on wider data (``--tuned``, e.g. phase 3) from another (``--base``, the weights
it started from) forgets some of the base's domain. Interpolating their weights, ``(1 - a) base +
a tuned`` (parameters and BatchNorm statistics; both come from one lineage, so they lie in one
basin), trades the two: Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022,
found intermediate ``a`` keeps most of the fine-tune's gain off the base domain while recovering
the base's accuracy on it.

``a`` is chosen on the **validation rooms** of the config (seeds ``data.val_seeds``, disjoint
from the held-out evaluation rooms and the Mitsuba eval split, so no test number picks it): the
largest of ``--alphas`` whose validation normals median exceeds the base's by at most
``--max-normals-increase-deg`` (the base itself, ``a = 0``, when none does). The chosen weights
and a manifest (the tuned run's, with ``soup``: both sources' SHA-256, ``a``, the validation
metrics of every ``a`` tried) go to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from physlit_aug.estimators.bundled import (
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
    load_net,
    sha256_file,
)
from physlit_aug.estimators.nets import UNet

FILES = (DEPTH_WEIGHTS_FILE, INTRINSICS_WEIGHTS_FILE)


def interpolate(base: UNet, tuned: UNet, alpha: float) -> UNet:
    """A copy of ``tuned`` with every floating tensor ``(1 - alpha) base + alpha tuned`` (integer
    buffers such as BatchNorm's batch count from ``tuned``). A head only ``tuned`` has (one
    added by the fine-tuning, such as the sky head) is taken from ``tuned`` as it is.

    Raises:
        ValueError: ``alpha`` outside [0, 1], or the nets differ in architecture.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    shared = {name: head for name, head in tuned.config.heads.items()
              if name in base.config.heads}
    if dataclasses.replace(tuned.config, heads=shared) != base.config:
        raise ValueError(f"the nets differ in architecture: {base.config} vs {tuned.config}")
    out = UNet(tuned.config)
    base_state, tuned_state = base.state_dict(), tuned.state_dict()
    out.load_state_dict({key: (torch.lerp(base_state[key].float(), value.float(), alpha)
                               .to(value.dtype) if value.is_floating_point()
                               and key in base_state else value)
                         for key, value in tuned_state.items()})
    return out.train(False)


def choose_alpha(metrics: dict[float, dict[str, float]], max_increase_deg: float) -> float:
    """The largest ``a`` whose ``normals_median_deg`` is within ``max_increase_deg`` of ``a = 0``'s.

    Example:
        >>> choose_alpha({0.0: {"normals_median_deg": 6.0}, 0.5: {"normals_median_deg": 6.4},
        ...               1.0: {"normals_median_deg": 7.5}}, 0.5)
        0.5
    """
    limit = metrics[0.0]["normals_median_deg"] + max_increase_deg
    return max((a for a, m in metrics.items() if m["normals_median_deg"] <= limit), default=0.0)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    from training.estimators_config import load_config
    from training.estimators_losses import Nets
    from training.train_estimators import render_val_set, validate, write_assets

    parser = argparse.ArgumentParser(prog="python -m training.estimators_soup",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--base", required=True, help="assets folder the fine-tune started from")
    parser.add_argument("--tuned", required=True, help="assets folder of the fine-tune")
    parser.add_argument("--config", required=True, help="the fine-tune's config (val rooms)")
    parser.add_argument("--pool-dir", required=True, help="where the val rooms are cached")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.3, 0.5, 0.7, 1.0])
    parser.add_argument("--max-normals-increase-deg", type=float, default=0.5)
    parser.add_argument("--out", required=True, help="assets folder to write")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = load_config(args.config)
    device = torch.device("cpu")
    base_dir, tuned_dir = Path(args.base), Path(args.tuned)
    nets = {name: (load_net(base_dir / name), load_net(tuned_dir / name)) for name in FILES}
    val = render_val_set(config, Path(args.pool_dir), device, print)
    metrics: dict[float, dict[str, float]] = {}
    for alpha in sorted({0.0, *args.alphas}):
        mixed = Nets(interpolate(*nets[DEPTH_WEIGHTS_FILE], alpha),
                     interpolate(*nets[INTRINSICS_WEIGHTS_FILE], alpha), ())
        metrics[alpha] = validate(mixed, val, device)
        print(f"alpha {alpha:.2f}: " + ", ".join(f"{k} {v:.4g}"
                                                 for k, v in metrics[alpha].items()))
    alpha = choose_alpha(metrics, args.max_normals_increase_deg)
    manifest = json.loads((tuned_dir / MANIFEST_FILE).read_text())
    manifest["soup"] = {
        "alpha": alpha, "rule": f"largest alpha with validation normals median <= alpha 0's + "
                                f"{args.max_normals_increase_deg} deg",
        "base": {name: sha256_file(base_dir / name) for name in FILES},
        "tuned": {name: sha256_file(tuned_dir / name) for name in FILES},
        "base_dir": str(base_dir), "tuned_dir": str(tuned_dir),
        "validation": {f"{a:.2f}": m for a, m in metrics.items()},
        "reference": "Wortsman et al., Robust fine-tuning of zero-shot models, CVPR 2022"}
    manifest.setdefault("metrics", {})["validation_rooms"] = metrics[alpha]
    chosen = Nets(interpolate(*nets[DEPTH_WEIGHTS_FILE], alpha),
                  interpolate(*nets[INTRINSICS_WEIGHTS_FILE], alpha), ())
    write_assets(chosen, Path(args.out), manifest)
    print(f"alpha {alpha}: wrote {args.out}")
    return manifest


if __name__ == "__main__":
    main()


__all__ = ["choose_alpha", "interpolate", "main"]
