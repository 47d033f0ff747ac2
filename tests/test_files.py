"""Relighting files: outputs, resumability, order-independent determinism, the CLI."""

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.cli import main
from physlit_aug.estimators.base import DepthPrediction, register_depth_estimator
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.files import find_images, relight_files
from physlit_aug.transforms import PhysicsRelight


class _Wall:
    identity = "wall_test"
    resolution_free = True

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        rows = torch.linspace(2.0, 4.0, image.shape[-2], dtype=image.dtype)
        return DepthPrediction(depth=rows.view(1, 1, -1, 1).expand_as(image[:, :1]).clone())


register_depth_estimator("wall_test", _Wall)


def _inputs(root: Path) -> Path:
    rng = np.random.default_rng(0)
    for name in ("a.png", "sub/b.png"):
        path = root / "in" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((rng.random((20, 24, 3)) * 255).astype(np.uint8)).save(path)
    return root / "in"


def _transform() -> PhysicsRelight:
    return PhysicsRelight(severity=3, seed=0, depth="wall_test",
                          intrinsics=RetinexDecomposer(iterations=2, levels=1))


def test_outputs_resume_and_do_not_depend_on_what_was_done(tmp_path: Path) -> None:
    source, out = _inputs(tmp_path), tmp_path / "out"
    written = list(relight_files([source], out, variants=2, transform=_transform(),
                                 progress=False))
    assert sorted(p.relative_to(out).as_posix() for p in written) == [
        "a_v0.png", "a_v1.png", "sub/b_v0.png", "sub/b_v1.png"]
    assert not list(out.rglob("*.tmp*"))
    assert list(relight_files([source], out, variants=2, transform=_transform(),
                              progress=False)) == []
    before = np.asarray(Image.open(out / "sub" / "b_v1.png"))
    (out / "sub" / "b_v1.png").unlink()
    again = list(relight_files([source], out, variants=2, transform=_transform(),
                               progress=False))
    assert [p.name for p in again] == ["b_v1.png"]
    assert np.array_equal(np.asarray(Image.open(out / "sub" / "b_v1.png")), before)
    assert not np.array_equal(np.asarray(Image.open(out / "a_v0.png")),
                              np.asarray(Image.open(out / "a_v1.png")))


def test_missing_inputs_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_images([tmp_path / "nope.png"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        find_images([tmp_path / "empty"])


def test_cli_relight(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, out = _inputs(tmp_path), tmp_path / "cli"
    code = main(["relight", str(source), "--out", str(out), "--variants", "1", "--severity",
                 "2", "--depth", "wall_test", "--intrinsics", "retinex", "--quiet"])
    assert code == 0 and "relight: 2 done, 0 skipped as already done, 0 failed" in (
        capsys.readouterr().out)
    assert (out / "a_v0.png").exists() and (out / "sub" / "b_v0.png").exists()
    with pytest.raises(SystemExit):
        main(["relight", str(source), "--out", str(out), "--severity", "9"])
