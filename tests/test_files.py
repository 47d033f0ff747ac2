"""Relighting files: outputs, resumability, order-independent determinism, the CLI; fault
injection (a disk full in the middle of a run, a run killed with SIGKILL, --strict)."""

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.cli import main
from physlit_aug.estimators.base import DepthPrediction, register_depth_estimator
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.files import (
    SETTINGS_FILE,
    FileFailedError,
    find_images,
    iter_relight,
    relight_files,
)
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


# --- fault injection: nothing lost, nothing corrupted ---------------------------------------------

def _photos(root: Path, count: int) -> Path:
    rng = np.random.default_rng(1)
    folder = root / "photos"
    folder.mkdir(parents=True)
    for i in range(count):
        Image.fromarray((rng.random((20, 24, 3)) * 255).astype(np.uint8)).save(folder / f"{i}.png")
    return folder


def _tree(out: Path) -> dict[str, bytes]:
    """The files under ``out`` (not the settings record of a relight folder)."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != SETTINGS_FILE}


def test_a_write_failing_mid_run_loses_nothing_already_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno
    import os

    source = _photos(tmp_path, 4)
    reference = tmp_path / "reference"
    list(relight_files([source], reference, variants=2, transform=_transform(), progress=False))
    expected = _tree(reference)
    assert len(expected) == 8

    out = tmp_path / "out"
    real_fsync = os.fsync

    def disk_full_at_one_write(fd: int) -> None:
        written = os.readlink(f"/proc/self/fd/{fd}")  # the temporary file of one output
        if Path(written).name.startswith(".1_v1.png."):  # variant 1 of the second image
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", disk_full_at_one_write)
    steps = list(iter_relight([source], out, variants=2, transform=_transform(),
                              progress=False))
    monkeypatch.setattr(os, "fsync", real_fsync)
    failed = [step for step in steps if step.error is not None]
    assert [(s.source.name, s.error) for s in failed] == [("1.png", "[Errno 28] No space left "
                                                                    "on device")]
    assert [p.name for p in failed[0].written] == ["1_v0.png"]  # its first variant was kept
    assert sum(len(s.written) for s in steps) == 7  # the run went on past the failure
    partial = _tree(out)
    assert set(partial) == set(expected) - {"1_v1.png"}  # no temporary file left behind
    assert all(partial[name] == expected[name] for name in partial)  # every file complete
    again = list(relight_files([source], out, variants=2, transform=_transform(),
                               progress=False))
    assert [p.name for p in again] == ["1_v1.png"]
    assert _tree(out) == expected


def test_strict_raises_at_the_first_failure_naming_it(tmp_path: Path) -> None:
    source = _photos(tmp_path, 3)
    (source / "1.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.warns(UserWarning, match=r"1.png: unreadable"):
        written = list(relight_files([source], tmp_path / "lenient", variants=1,
                                     transform=_transform(), progress=False))
    assert sorted(p.name for p in written) == ["0_v0.png", "2_v0.png"]
    with pytest.raises(FileFailedError, match=r"photos/1.png: unreadable"):
        list(relight_files([source], tmp_path / "strict", variants=1, transform=_transform(),
                           progress=False, strict=True))
    assert sorted(_tree(tmp_path / "strict")) == ["0_v0.png"]


_SLOW_CLI = '''
import sys, time, torch
from physlit_aug.estimators.base import DepthPrediction, register_depth_estimator
from physlit_aug.estimators.base import register_decomposer
from physlit_aug.estimators.retinex import RetinexDecomposer


class SlowWall:
    identity = "slow_wall_test"
    resolution_free = True

    def __call__(self, image):
        time.sleep(0.25)  # room for the test to kill the run in the middle
        rows = torch.linspace(2.0, 4.0, image.shape[-2], dtype=image.dtype)
        return DepthPrediction(depth=rows.view(1, 1, -1, 1).expand_as(image[:, :1]).clone())


register_depth_estimator("slow_wall_test", SlowWall)
register_decomposer("slow_fast_retinex", lambda: RetinexDecomposer(iterations=2, levels=1))
from physlit_aug.cli import main
sys.exit(main(sys.argv[1:]))
'''


def test_a_killed_run_resumes_to_the_same_files(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    source = _photos(tmp_path, 10)
    script = tmp_path / "slow_cli.py"
    script.write_text(_SLOW_CLI)

    def command(out: Path) -> list[str]:
        return [sys.executable, str(script), "relight", str(source), "--out", str(out),
                "--variants", "3", "--depth", "slow_wall_test", "--intrinsics",
                "slow_fast_retinex", "--quiet"]

    reference = tmp_path / "reference"  # the same estimators, in this process, not killed
    list(relight_files([source], reference, variants=3, transform=_transform(), progress=False))
    expected = _tree(reference)
    assert len(expected) == 30

    out = tmp_path / "out"
    process = subprocess.Popen(command(out), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while len(list(out.rglob("*_v*.png"))) < 7 and time.monotonic() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)  # no handler runs: as a power cut or the OOM killer
    process.wait(timeout=60)
    done = {p.relative_to(out).as_posix() for p in out.glob("*_v*.png")}
    assert 7 <= len(done) < 30
    partial = _tree(out)
    # every visible output is complete; a killed write can only leave a hidden temporary file
    assert all(partial[name] == expected[name] for name in done)
    assert all(name.startswith(".") and name.endswith(".tmp") for name in set(partial) - done)
    result = subprocess.run(command(out), check=True, capture_output=True, text=True,
                            timeout=300)
    assert f"{30 - len(done)} files written" in result.stdout
    final = {name: data for name, data in _tree(out).items() if not name.startswith(".")}
    assert final == expected


def test_every_writer_gives_the_mode_the_umask_gives(tmp_path: Path) -> None:
    """Files written through a temporary file (mkstemp: 0600) or by safetensors' save_file
    (0600) would be unreadable to the other users of a shared folder."""
    import os
    import stat

    from physlit_aug.bench import build_relit_set
    from physlit_aug.cache import SceneCache, cache_key
    from physlit_aug.estimators.bundled import save_net
    from physlit_aug.estimators.nets import UNet, UNetConfig
    from physlit_aug.io import atomic_write_bytes
    from physlit_aug.latent.loaders import save_tensors_atomic, write_json_atomic
    from physlit_aug.relighting import fit_lighting
    from physlit_aug.scenes.export import export_scenes

    source = _photos(tmp_path, 1)
    image = torch.rand(1, 3, 20, 24)
    transform = _transform()
    previous = os.umask(0o027)
    try:
        written = [atomic_write_bytes(tmp_path / "w" / "bytes.bin", b"x")]
        written += list(relight_files([source], tmp_path / "relit", variants=1,
                                      transform=transform, progress=False))
        build_relit_set(source, tmp_path / "bench", severities=[1], transform=transform,
                        progress=False)
        export_scenes(n=1, size=16, out=tmp_path / "scenes", shadows=False, progress=False)
        scene = transform.estimate_scene(image)
        written.append(SceneCache(tmp_path / "cache").save(
            cache_key(image, "test", "0"), scene, fit_lighting(image, scene)))
        save_net(UNet(UNetConfig(3, (4, 8), {"out": (1, 0)})),
                 tmp_path / "net.safetensors")
        save_tensors_atomic(tmp_path / "bank.safetensors", {"w": torch.zeros(2)})
        write_json_atomic(tmp_path / "bank.json", {"a": 1})
    finally:
        os.umask(previous)
    files = [p for p in tmp_path.rglob("*") if p.is_file() and "photos" not in p.parts]
    assert len(files) >= 10 and all(p in files for p in written)
    modes = {p.relative_to(tmp_path).as_posix(): oct(stat.S_IMODE(p.stat().st_mode))
             for p in files if p.name != "slow_cli.py"}
    assert set(modes.values()) == {"0o640"}, modes


def test_a_damaged_export_shard_is_named_and_rendered_again(tmp_path: Path) -> None:
    from physlit_aug.scenes.export import export_scenes

    out = tmp_path / "scenes"
    export_scenes(n=3, size=16, out=out, shard_size=2, shadows=False, progress=False)
    expected = _tree(out)
    shard = out / "shards" / "shard_00001.npz"
    shard.write_bytes(shard.read_bytes()[:40])  # cut: what a broken copy leaves
    (out / "shards" / "shard_00000.npz").unlink()  # gone: what an interrupted export leaves
    with pytest.warns(UserWarning, match=r"shard_00001.npz cannot be read .*rendering it again"):
        export_scenes(n=3, size=16, out=out, shard_size=2, shadows=False, progress=False)
    assert _tree(out) == expected


def test_ctrl_c_ends_relight_with_130_and_a_resume_hint(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    import physlit_aug.files as files

    source = _photos(tmp_path, 3)
    real = files._relight_one
    calls = {"n": 0}

    def interrupted_on_the_second(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(files, "_relight_one", interrupted_on_the_second)
    code = main(["relight", str(source), "--out", str(tmp_path / "out"), "--variants", "1",
                 "--depth", "wall_test", "--intrinsics", "retinex", "--quiet"])
    err = capsys.readouterr().err
    assert code == 130 and "interrupted after 1 new images" in err and "rerun" in err
    assert "Traceback" not in err and sorted(_tree(tmp_path / "out")) == ["0_v0.png"]


def test_a_rerun_removes_the_temporaries_of_killed_writers_but_not_fresh_ones(
        tmp_path: Path) -> None:
    import os
    import time

    source, out = _photos(tmp_path, 1), tmp_path / "out"
    (out / "deep").mkdir(parents=True)
    stale = [out / ".0_v0.png.k1ll3d.tmp", out / "deep" / ".x.png.0ld.tmp"]
    fresh = out / ".0_v1.png.wr1t1ng.tmp"  # may belong to a process writing right now
    for path in [*stale, fresh]:
        path.write_bytes(b"half a png")
    hour_ago = time.time() - 3600
    for path in stale:
        os.utime(path, (hour_ago, hour_ago))
    list(relight_files([source], out, variants=2, transform=_transform(), progress=False))
    assert not any(path.exists() for path in stale) and fresh.exists()
    assert sorted(_tree(out)) == [".0_v1.png.wr1t1ng.tmp", "0_v0.png", "0_v1.png"]
