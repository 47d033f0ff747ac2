"""The ``physlit-aug`` command on real files, as a user meets it: a folder mixing good images,
same-stem pairs, 16-bit PNGs and broken files; user errors (one ``error:`` line, exit code 2, no
traceback); ``--help`` with defaults and choices; ``--strict``, ``--shard``, ``--max-side``;
output modes under the umask."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.cli import build_parser, main
from physlit_aug.files import SETTINGS_FILE, relight_files, shard_of
from physlit_aug.transforms import PhysicsRelight
from tests.bench import test_build

assert test_build.SOURCES  # importing it registers bench_wall_test and bench_fast_retinex

ROOT = Path(__file__).resolve().parent.parent


# a tilted wall for depth and a two-iteration retinex, registered by the bench tests
FAST = ["--depth", "bench_wall_test", "--intrinsics", "bench_fast_retinex", "--quiet"]

GOOD = ("a.png", "a.jpg", "sub/a.png", "grey16.png", "rgb16.png")
BAD = ("zero.png", "cut.jpg", "text.jpg", "tiny.png", "loop.png")


def _photo(seed: int, height: int = 24, width: int = 28) -> np.ndarray:
    gen = np.random.default_rng(seed)
    base = np.linspace(40, 220, width)[None, :, None] * np.ones((height, 1, 3))
    return np.clip(base + gen.normal(0, 12, (height, width, 3)), 0, 255).astype(np.uint8)


def _grey16() -> np.ndarray:
    return _photo(3)[:, :, 0].astype(np.uint16) * 257 + 100


def _rgb16() -> np.ndarray:
    return _photo(4).astype(np.uint16) * 257 + 50


def _mixed_folder(root: Path) -> Path:
    """Good images (same-stem pairs, a subfolder, 16-bit grey and colour) and broken files."""
    import cv2

    folder = root / "photos"
    (folder / "sub").mkdir(parents=True)
    Image.fromarray(_photo(0)).save(folder / "a.png")
    Image.fromarray(_photo(1)).save(folder / "a.jpg", quality=95)
    Image.fromarray(_photo(2)).save(folder / "sub" / "a.png")
    Image.fromarray(_grey16()).save(folder / "grey16.png")
    cv2.imwrite(str(folder / "rgb16.png"), _rgb16()[:, :, ::-1])
    (folder / "zero.png").write_bytes(b"")
    data = (folder / "a.jpg").read_bytes()
    (folder / "cut.jpg").write_bytes(data[: len(data) // 2])
    (folder / "text.jpg").write_text("this is not an image\n")
    Image.fromarray(_photo(5, 8, 8)).save(folder / "tiny.png")
    (folder / "loop.png").symlink_to("loop.png")
    return folder


def _outputs(out: Path) -> dict[str, bytes]:
    """The files under ``out`` (not the settings record of a relight folder)."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != SETTINGS_FILE}


def _expected(variants: int) -> set[str]:
    stems = ("a", "a.jpg", "sub/a", "grey16", "rgb16")
    return {f"{stem}_v{k}.png" for stem in stems for k in range(variants)}


@pytest.fixture
def umask_022() -> Iterator[None]:
    previous = os.umask(0o022)
    yield
    os.umask(previous)


def test_mixed_folder_every_good_image_once_bad_files_listed_rerun_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], umask_022: None) -> None:
    folder, out = _mixed_folder(tmp_path), tmp_path / "relit"
    code = main(["relight", str(folder), "--out", str(out), "--variants", "2", *FAST])
    captured = capsys.readouterr()
    assert code == 1  # only because of the bad files
    assert "relight: 5 done, 0 skipped as already done, 5 failed (10 files written)" in (
        captured.out)
    assert "Traceback" not in captured.err
    summary = captured.err.split("physlit-aug relight: 5 file(s) failed:\n")[1]
    assert [line.split(": ")[0].strip() for line in summary.splitlines()] == [
        str(folder / name) for name in sorted(BAD)]
    reasons = dict(line.strip().split(": ", 1) for line in summary.splitlines())
    assert "empty (0 bytes)" in reasons[str(folder / "zero.png")]
    assert "truncated" in reasons[str(folder / "cut.jpg")].lower()
    assert "cannot identify image file" in reasons[str(folder / "text.jpg")]
    assert "8x8 pixels" in reasons[str(folder / "tiny.png")]
    assert "symbolic links" in reasons[str(folder / "loop.png")]

    written = _outputs(out)
    assert set(written) == _expected(2)  # same stems kept apart, every good image exactly once
    for path in out.rglob("*"):  # readable by the other users of a shared folder
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))

    # 16-bit in, 16-bit out: the picture of the 8-bit copy of the image (same name, same draw)
    eight = tmp_path / "eight"
    eight.mkdir()
    Image.fromarray((_grey16() / 257).round().astype(np.uint8)).save(eight / "grey16.png")
    Image.fromarray((_rgb16() / 257).round().astype(np.uint8)).save(eight / "rgb16.png")
    assert main(["relight", str(eight), "--out", str(tmp_path / "relit8"), "--variants", "1",
                 *FAST]) == 0
    relit16 = Image.open(out / "grey16_v0.png")
    assert relit16.mode == "I;16"
    values16 = np.asarray(relit16, dtype=np.float64) / 65535
    values8 = np.asarray(Image.open(tmp_path / "relit8" / "grey16_v0.png"), np.float64) / 255
    assert 0.05 < values16.mean() < 0.95  # not all white
    assert np.abs(values16 - values8).max() < 3 / 255
    assert len(np.unique(np.asarray(relit16))) > 2 * len(np.unique(values8))  # finer steps
    colour16 = cv2_read(out / "rgb16_v0.png")[:, :, ::-1] / 65535
    colour8 = np.asarray(Image.open(tmp_path / "relit8" / "rgb16_v0.png"), np.float64) / 255
    assert colour16.shape == (24, 28, 3) and 0.05 < colour16.mean() < 0.95
    assert np.abs(colour16 - colour8).max() < 3 / 255
    capsys.readouterr()

    code = main(["relight", str(folder), "--out", str(out), "--variants", "2", *FAST])
    captured = capsys.readouterr()
    assert code == 1 and "0 done, 5 skipped as already done, 5 failed (0 files written)" in (
        captured.out)
    assert _outputs(out) == written

    for name in BAD:
        (folder / name).unlink()
    code = main(["relight", str(folder), "--out", str(out), "--variants", "3", *FAST])
    assert code == 0 and "5 done, 0 skipped as already done, 0 failed (5 files written)" in (
        capsys.readouterr().out)
    assert set(_outputs(out)) == _expected(3)


def cv2_read(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return np.asarray(image)


def test_outputs_follow_the_umask(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(_photo(0)).save(folder / "a.png")
    previous = os.umask(0o027)
    try:
        assert main(["relight", str(folder), "--out", str(tmp_path / "out"), "--variants",
                     "1", *FAST]) == 0
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "out" / "a_v0.png").stat().st_mode) == 0o640


def test_strict_stops_at_the_first_bad_file(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    folder, out = _mixed_folder(tmp_path), tmp_path / "relit"
    code = main(["relight", str(folder), "--out", str(out), "--variants", "1", "--strict",
                 *FAST])
    captured = capsys.readouterr()
    assert code == 1 and "Traceback" not in captured.err
    # files are taken in sorted order: a.jpg, a.png, cut.jpg (the first bad one), ...
    assert f"physlit-aug relight: error: {folder / 'cut.jpg'}: unreadable:" in captured.err
    assert set(_outputs(out)) == {"a.jpg_v0.png", "a_v0.png"}


@pytest.mark.parametrize(("argv", "message"), [
    (["relight", "{tmp}/missing", "--out", "{tmp}/o"], "input {tmp}/missing does not exist"),
    (["relight", "{tmp}/empty", "--out", "{tmp}/o"], "no images"),
    (["relight", "{tmp}/in", "--out", "{tmp}/in/relit"], "must not be inside the input folder"),
    (["relight", "{tmp}/in/a.png", "--out", "{tmp}/in"], "is inside the output folder"),
    (["relight", "{tmp}/in", "{tmp}/other/in", "--out", "{tmp}/o"],
     "1 output name(s) would be shared by several inputs"),
    (["relight", "{tmp}/in", "--out", "{tmp}/o", "--depth", "midas:{tmp}/nothing"],
     "MiDaS repository not found: {tmp}/nothing"),
    (["bench", "build", "{tmp}/missing", "{tmp}/o"], "source folder {tmp}/missing does not exist"),
    (["bench", "build", "{tmp}/in", "{tmp}/in/o"], "must not be inside the input folder"),
])
def test_user_errors_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             argv: list[str], message: str) -> None:
    (tmp_path / "in").mkdir()
    (tmp_path / "other" / "in").mkdir(parents=True)
    (tmp_path / "empty").mkdir()
    for folder in (tmp_path / "in", tmp_path / "other" / "in"):
        Image.fromarray(_photo(0)).save(folder / "a.png")
    argv = [a.format(tmp=tmp_path) for a in argv]
    code = main([*argv, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"physlit-aug {' '.join(argv[:2] if argv[0] == 'bench' else argv[:1])}"
                          f": error: ")
    assert message.format(tmp=tmp_path) in err and "Traceback" not in err


@pytest.mark.parametrize(("argv", "message"), [
    (["relight", "x", "--out", "o", "--intrinsics", "nope"], "invalid choice: 'nope'"),
    (["relight", "x", "--out", "o", "--fov", "0"], "field of view must be in [1, 179]"),
    (["relight", "x", "--out", "o", "--severity", "9"], "severity must be in 1..5"),
    (["relight", "x", "--out", "o", "--variants", "0"], "expected a positive integer"),
    (["relight", "x", "--out", "o", "--max-side", "-4"], "expected a positive integer"),
    (["relight", "x", "--out", "o", "--shard", "2/2"], "0 <= index < count"),
    (["relight", "x", "--out", "o", "--shard", "half"], "shard must look like 'i/n'"),
    (["relight", "x"], "the following arguments are required: --out"),
    (["relight", "x", "--out", "o", "--device", "gpu0"], "not a torch device: 'gpu0'"),
    (["bench", "eval", "--model", "m", "--data", "d", "--device", "gpu0"],
     "not a torch device: 'gpu0'"),
    (["bench", "build", "x", "o", "--severities", "0-9"], "severity"),
])
def test_bad_options_are_usage_errors(capsys: pytest.CaptureFixture[str], argv: list[str],
                                      message: str) -> None:
    with pytest.raises(SystemExit) as caught:
        main(argv)
    err = capsys.readouterr().err
    assert caught.value.code == 2 and message in err and "Traceback" not in err


def test_user_errors_in_a_real_process_print_no_traceback(tmp_path: Path) -> None:
    # one process (a start costs seconds); the in-process tests above cover the other cases
    for argv in (["relight", str(tmp_path / "missing"), "--out", str(tmp_path / "o")],):
        result = subprocess.run([sys.executable, "-m", "physlit_aug", *argv], cwd=ROOT,
                                capture_output=True, text=True, check=False, timeout=120)
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr and "error:" in result.stderr
        assert result.stderr == (f"physlit-aug relight: error: input {tmp_path / 'missing'} "
                                 "does not exist\n")


def _subparsers(parser: object) -> Iterator[tuple[str, object]]:
    import argparse

    assert isinstance(parser, argparse.ArgumentParser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                for deeper, subsub in _subparsers(sub):
                    yield f"{name} {deeper}", subsub


def test_help_shows_every_default_and_the_choices() -> None:
    import argparse

    checked = 0
    for name, sub in _subparsers(build_parser()):
        assert isinstance(sub, argparse.ArgumentParser)
        text = " ".join(sub.format_help().split())
        for action in sub._actions:
            if not action.option_strings or action.help in (None, argparse.SUPPRESS):
                continue
            assert action.help, (name, action.dest)
            default = action.default
            if default is None or isinstance(default, bool) or default is argparse.SUPPRESS:
                continue
            shown = (",".join(map(str, default)) if isinstance(default, (list, tuple))
                     else str(default))
            assert f"default: {shown})" in text or f"default {shown})" in text, (
                name, action.dest, default)
            checked += 1
            if action.choices is not None:
                assert "{" + ",".join(map(str, action.choices)) + "}" in text
    assert checked >= 20
    relight = dict(_subparsers(build_parser()))["relight"]
    assert isinstance(relight, argparse.ArgumentParser)
    text = " ".join(relight.format_help().split())
    choices = text.split("--intrinsics {")[1].split("}")[0].split(",")
    assert {"bundled", "retinex"} <= set(choices)  # (tests register more)
    assert "--max-side MAX_SIDE working resolution" in text and "(default: 512)" in text
    assert "--shard SHARD" in text and "--strict" in text


def test_shards_split_the_work_and_max_side_reaches_the_transform(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(6):
        Image.fromarray(_photo(i, 40, 48)).save(folder / f"{i}.png")
    whole, split = tmp_path / "whole", tmp_path / "split"
    args = ["--variants", "2", "--max-side", "32", "--depth", "bench_wall_test", "--intrinsics",
            "retinex", "--quiet"]
    assert main(["relight", str(folder), "--out", str(whole), *args]) == 0
    capsys.readouterr()
    counts = []
    for index in range(2):
        assert main(["relight", str(folder), "--out", str(split), "--shard", f"{index}/2",
                     *args]) == 0
        out = capsys.readouterr().out
        assert f"shard {index}/2" in out
        counts.append(int(out.split("relight: ")[1].split(" done")[0]))
    assert sum(counts) == 6 and min(counts) >= 1
    assert _outputs(split) == _outputs(whole)
    torchrun = tmp_path / "torchrun"  # RANK / WORLD_SIZE when --shard is not given
    with pytest.MonkeyPatch.context() as env:
        env.setenv("RANK", "1")
        env.setenv("WORLD_SIZE", "2")
        assert main(["relight", str(folder), "--out", str(torchrun), *args]) == 0
    assert "shard 1/2" in capsys.readouterr().out
    assert set(_outputs(torchrun)) == {name for name in _outputs(split)
                                       if shard_of(Path(name.split("_v")[0] + ".png"), 2) == 1}
    library = tmp_path / "library"
    transform = PhysicsRelight(severity=3, seed=0, depth="bench_wall_test", intrinsics="retinex",
                               max_side=32)
    list(relight_files([folder], library, variants=2, transform=transform, progress=False))
    assert _outputs(library) == _outputs(whole)
    other = tmp_path / "other"
    transform = PhysicsRelight(severity=3, seed=0, depth="bench_wall_test", intrinsics="retinex",
                               max_side=512)
    list(relight_files([folder], other, variants=2, transform=transform, progress=False))
    assert _outputs(other) != _outputs(whole)  # the retinex works at the working size


def test_a_rerun_with_other_settings_is_refused_and_special_names_work(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(_photo(0)).save(folder / "a.png")
    not_utf8 = os.fsdecode(b"caf\xe9.png")  # a Latin-1 name, not valid UTF-8
    Image.fromarray(_photo(1)).save(folder / not_utf8)
    out = tmp_path / "out"
    argv = ["relight", str(folder), str(folder / "a.png"), "--out", str(out), "--variants", "1"]
    assert main([*argv, *FAST]) == 0  # a.png named twice (folder and file): relit once each way
    assert {p.name for p in out.rglob("*.png")} == {"a_v0.png", os.fsdecode(b"caf\xe9_v0.png")}
    capsys.readouterr()
    assert main([*argv, "--seed", "1", *FAST]) == 2
    err = capsys.readouterr().err
    assert "holds outputs made with other settings: seed=0 (now 1)" in err
    assert main([*argv, "--severity", "5", *FAST]) == 2
    assert "severity=3 (now 5)" in capsys.readouterr().err
    assert main([*argv[:3], str(folder / "a.png"), *argv[3:], *FAST]) == 0  # duplicate dropped
    assert "0 done, 3 skipped" in capsys.readouterr().out
    (tmp_path / "file").write_text("x")
    assert main(["relight", str(folder), "--out", str(tmp_path / "file"), *FAST]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_device_option_relights_on_that_device(tmp_path: Path) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(_photo(3)).save(folder / "a.png")
    assert main(["relight", str(folder), "--out", str(tmp_path / "default"), "--variants", "1",
                 *FAST]) == 0
    assert main(["relight", str(folder), "--out", str(tmp_path / "cpu"), "--variants", "1",
                 "--device", "cpu", *FAST]) == 0
    assert _outputs(tmp_path / "cpu") == _outputs(tmp_path / "default")
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit):  # refused before any file is read
            main(["relight", str(folder), "--out", str(tmp_path / "cuda"), "--device", "cuda",
                  *FAST])
        return
    assert main(["relight", str(folder), "--out", str(tmp_path / "cuda"), "--variants", "1",
                 "--device", "cuda", *FAST]) == 0
    cuda = np.asarray(Image.open(next((tmp_path / "cuda").glob("*.png"))), dtype=np.int16)
    cpu = np.asarray(Image.open(next((tmp_path / "cpu").glob("*.png"))), dtype=np.int16)
    assert np.abs(cuda - cpu).max() <= 2  # the same draws; float rounding differs by device


def test_an_image_too_large_for_memory_fails_alone_with_a_message(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import physlit_aug.files as files

    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(_photo(1, 24, 28)).save(folder / "small.png")
    Image.fromarray(_photo(2, 96, 96)).save(folder / "large.png")
    # Room for the small image, not for the large one.
    monkeypatch.setattr(files, "available_memory",
                        lambda device: 60 * 60 * files.RELIGHT_BYTES_PER_PIXEL)
    out = tmp_path / "out"
    assert main(["relight", str(folder), "--out", str(out), "--variants", "1", *FAST]) == 1
    err = capsys.readouterr().err
    assert "large.png" in err and "96x96 pixels" in err and "downscale" in err
    assert "Traceback" not in err
    assert sorted(p.name for p in out.glob("*.png")) == ["small_v0.png"]
    monkeypatch.setattr(files, "available_memory", lambda device: None)  # unknown: no guard
    assert main(["relight", str(folder), "--out", str(out), "--variants", "1", *FAST]) == 0


def test_available_memory_reads_this_machine() -> None:
    import physlit_aug.files as files

    available = files.available_memory(torch.device("cpu"))
    assert available is None or available > 2**20
