"""Building relit benchmark sets: layout, manifest, resume, interrupts, shards, relight_corrupt."""

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug import __version__
from physlit_aug.bench import (
    build_relit_set,
    iter_relit_set,
    read_manifests,
    relight_corrupt,
    replay_record,
)
from physlit_aug.bench.build import parse_severities, parse_shard, shard_from_env, shard_of
from physlit_aug.bench.cli import add_bench_parser
from physlit_aug.estimators.base import (
    DepthPrediction,
    register_decomposer,
    register_depth_estimator,
)
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.files import FileFailedError
from physlit_aug.lighting import RelightParams
from physlit_aug.transforms import PhysicsRelight

SOURCES = ("cat/a.png", "cat/b.png", "dog/c.png")
RECORD_KEYS = {"format", "source", "source_sha256", "severity", "seed", "draw_seed", "params",
               "estimator", "shadows", "severity_scale", "version", "output"}


class _TiltedWall:
    identity = "bench_wall_test"
    resolution_free = True

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        rows = torch.linspace(2.0, 4.0, image.shape[-2], dtype=image.dtype)
        return DepthPrediction(depth=rows.view(1, 1, -1, 1).expand_as(image[:, :1]).clone())


def _fast_retinex() -> RetinexDecomposer:
    return RetinexDecomposer(iterations=2, levels=1)


register_depth_estimator("bench_wall_test", _TiltedWall)
register_decomposer("bench_fast_retinex", _fast_retinex)


def _transform(shadows: bool = True) -> PhysicsRelight:
    return PhysicsRelight(seed=0, depth="bench_wall_test", shadows=shadows,
                          intrinsics=RetinexDecomposer(iterations=2, levels=1))


@pytest.fixture
def source(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    for name in SOURCES:
        path = tmp_path / "src" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((rng.random((32, 32, 3)) * 255).astype(np.uint8)).save(path)
    return tmp_path / "src"


def _snapshot(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file()}


def _images(out: Path) -> dict[str, bytes]:
    return {k: v for k, v in _snapshot(out).items() if k.endswith(".png")}


def _canonical(records: list[dict]) -> list[str]:
    return sorted(json.dumps(r, sort_keys=True) for r in records)


def test_layout_manifest_and_rerun_writes_nothing(source: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    summary = build_relit_set(source, out, transform=_transform(), progress=False)
    assert (summary.written, summary.recorded, summary.skipped) == (15, 15, 0)
    expected = {f"severity_{s}/{name}" for s in range(1, 6) for name in SOURCES}
    assert set(_images(out)) == expected
    assert set(_snapshot(out)) == expected | {"manifest.jsonl"}  # no temporary files left
    for name in expected:
        with Image.open(out / name) as image:
            assert (image.mode, image.size) == ("RGB", (32, 32))

    lines = (out / "manifest.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert len(records) == 15 and {r["output"] for r in records} == expected
    for record in records:
        assert set(record) == RECORD_KEYS
        assert record["output"] == f"severity_{record['severity']}/{record['source']}"
        digest = hashlib.sha256((source / record["source"]).read_bytes()).hexdigest()
        assert record["source_sha256"] == digest
        assert record["version"] == __version__ and record["seed"] == 0
        assert "depth=bench_wall_test" in record["estimator"]
        params = RelightParams.from_dict(record["params"])
        assert params.batch_size == 1 and bool(params.applied.item())

    before = _snapshot(out)
    again = build_relit_set(source, out, transform=_transform(), progress=False)
    assert (again.written, again.recorded, again.skipped) == (0, 0, 15)
    assert _snapshot(out) == before


def test_deleted_output_comes_back_byte_identical_without_a_new_line(source: Path,
                                                                    tmp_path: Path) -> None:
    out = tmp_path / "out"
    build_relit_set(source, out, transform=_transform(), progress=False)
    before = _snapshot(out)
    (out / "severity_4" / "dog" / "c.png").unlink()
    summary = build_relit_set(source, out, transform=_transform(), progress=False)
    assert (summary.written, summary.recorded, summary.skipped) == (1, 0, 14)
    assert _snapshot(out) == before


def test_draws_depend_only_on_seed_path_and_severity(source: Path, tmp_path: Path) -> None:
    full, partial, other_seed = tmp_path / "full", tmp_path / "partial", tmp_path / "seed1"
    build_relit_set(source, full, transform=_transform(), progress=False)
    # one severity, one file fewer, done in another order of work: the same bytes
    (source / "cat" / "a.png").rename(tmp_path / "a.png")
    build_relit_set(source, partial, severities=[3], transform=_transform(), progress=False)
    assert set(_images(partial)) == {"severity_3/cat/b.png", "severity_3/dog/c.png"}
    for name, data in _images(partial).items():
        assert data == (full / name).read_bytes()
    build_relit_set(source, other_seed, severities=[3], seed=1, transform=_transform(),
                    progress=False)
    assert (other_seed / "severity_3/cat/b.png").read_bytes() != (
        full / "severity_3/cat/b.png").read_bytes()
    # severities differ from each other and from the source
    pixels = [np.asarray(Image.open(full / f"severity_{s}/cat/b.png")) for s in range(1, 6)]
    clean = np.asarray(Image.open(source / "cat" / "b.png"))
    for i, image in enumerate(pixels):
        assert not np.array_equal(image, clean)
        assert all(not np.array_equal(image, other) for other in pixels[i + 1:])


def test_manifest_parameters_replay_the_outputs_exactly(source: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build_relit_set(source, out, severities=[2, 5], transform=_transform(), progress=False)
    for record in read_manifests(out):
        expected = np.asarray(Image.open(out / record["output"]))
        assert np.array_equal(replay_record(record, source, _transform()), expected)


def test_two_shards_make_exactly_the_single_process_set(source: Path, tmp_path: Path) -> None:
    assert {shard_of(Path(name), 2) for name in SOURCES} == {0, 1}  # both shards have work
    single, sharded = tmp_path / "single", tmp_path / "sharded"
    build_relit_set(source, single, transform=_transform(), progress=False)
    first = build_relit_set(source, sharded, transform=_transform(), shard=(0, 2),
                            progress=False)
    second = build_relit_set(source, sharded, transform=_transform(), shard=(1, 2),
                             progress=False)
    assert first.written + second.written == 15 and min(first.written, second.written) > 0
    assert first.manifest.name == "manifest-0-of-2.jsonl"
    assert second.manifest.name == "manifest-1-of-2.jsonl"
    assert _images(sharded) == _images(single)
    assert _canonical(read_manifests(sharded)) == _canonical(read_manifests(single))
    # a single-process rerun over the sharded build sees every output as done
    rerun = build_relit_set(source, sharded, transform=_transform(), progress=False)
    assert (rerun.written, rerun.recorded, rerun.skipped) == (0, 0, 15)


def test_interrupted_runs_resume_to_the_complete_set(source: Path, tmp_path: Path) -> None:
    reference, out = tmp_path / "reference", tmp_path / "out"
    build_relit_set(source, reference, transform=_transform(), progress=False)
    steps = iter_relit_set(source, out, transform=_transform(), progress=False)
    for _ in range(7):
        next(steps)
    steps.close()  # what an interrupt between two outputs leaves
    manifest = out / "manifest.jsonl"
    lines = manifest.read_text().splitlines(keepends=True)
    assert len(lines) == 7
    # a killed writer: the last output's line is missing, a torn line follows
    manifest.write_text("".join(lines[:-1]) + lines[-1][:25])
    summary = build_relit_set(source, out, transform=_transform(), progress=False)
    assert (summary.written, summary.recorded) == (8, 9)
    assert _images(out) == _images(reference)
    records = read_manifests(out)
    assert len(records) == 15 and len({r["output"] for r in records}) == 15
    assert _canonical(records) == _canonical(read_manifests(reference))


def test_settings_and_layout_errors_are_named(source: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build_relit_set(source, out, severities=[1], transform=_transform(), progress=False)
    with pytest.raises(ValueError, match="seed=0.*seed=1"):
        build_relit_set(source, out, severities=[1], seed=1, transform=_transform(),
                        progress=False)
    with pytest.raises(ValueError, match="shadows"):
        build_relit_set(source, out, severities=[1], transform=_transform(shadows=False),
                        progress=False)
    # A build made at the severity table's version 1 (records without the field) is not
    # extended at another version.
    manifest = out / "manifest.jsonl"
    old = [json.loads(line) for line in manifest.read_text().splitlines()]
    manifest.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "severity_scale"})
                                + "\n" for r in old))
    with pytest.raises(ValueError, match="severity scale 1"):
        build_relit_set(source, out, severities=[1], transform=_transform(), progress=False)
    manifest.write_text("".join(json.dumps(r) + "\n" for r in old))
    with pytest.raises(ValueError, match="inside the input folder"):
        build_relit_set(source, source / "relit", transform=_transform(), progress=False)
    Image.new("RGB", (8, 8)).save(source / "cat" / "a.jpg")
    collision = r"(?s)shared by several inputs.*cat/a.png: .*a.jpg, .*a.png"
    with pytest.raises(ValueError, match=collision):
        build_relit_set(source, tmp_path / "new", transform=_transform(), progress=False)
    with pytest.raises(ValueError, match="severity"):
        build_relit_set(source, tmp_path / "new", severities=[0], transform=_transform())
    with pytest.raises(FileNotFoundError, match="does not exist"):
        build_relit_set(tmp_path / "nope", out, transform=_transform())
    with pytest.raises(ValueError, match="0 <= index < count"):
        build_relit_set(source, out, shard=(2, 2), transform=_transform())


def test_severity_and_shard_parsing() -> None:
    assert parse_severities("1-5") == (1, 2, 3, 4, 5)
    assert parse_severities("5,1,1-2") == (1, 2, 5)
    for bad in ("0-3", "3-1", "x", "1-6"):
        with pytest.raises(ValueError):
            parse_severities(bad)
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4)
    for bad in ("1/1", "-1/2", "1", "a/b"):
        with pytest.raises(ValueError):
            parse_shard(bad)
    assert shard_from_env({"RANK": "1", "WORLD_SIZE": "2"}) == (1, 2)
    assert shard_from_env({"LOCAL_RANK": "1"}) == (0, 1)
    with pytest.raises(ValueError, match="RANK/WORLD_SIZE"):
        shard_from_env({"RANK": "2", "WORLD_SIZE": "2"})


def test_relight_corrupt_keeps_types_and_repeats(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    array = (rng.random((24, 28, 3)) * 255).astype(np.uint8)
    kwargs = {"depth": "bench_wall_test", "intrinsics": "bench_fast_retinex"}
    out = relight_corrupt(array, 4, seed=3, **kwargs)
    assert isinstance(out, np.ndarray) and out.shape == array.shape and out.dtype == np.uint8
    assert not np.array_equal(out, array)
    assert np.array_equal(relight_corrupt(array, 4, seed=3, **kwargs), out)
    assert not np.array_equal(relight_corrupt(array, 4, seed=4, **kwargs), out)
    assert not np.array_equal(relight_corrupt(array, 2, seed=3, **kwargs), out)
    # the same image as a uint8 tensor, a float tensor and a PIL image gives the same result
    chw = torch.from_numpy(array).permute(2, 0, 1)
    as_tensor = relight_corrupt(chw, 4, seed=3, **kwargs)
    assert as_tensor.dtype == torch.uint8 and as_tensor.shape == chw.shape
    assert np.array_equal(as_tensor.permute(1, 2, 0).numpy(), out)
    as_float = relight_corrupt(chw.double() / 255, 4, seed=3, **kwargs)
    assert as_float.dtype == torch.float64 and as_float.shape == chw.shape
    assert np.abs(as_float.permute(1, 2, 0).numpy() * 255 - out).max() <= 1.0
    as_pil = relight_corrupt(Image.fromarray(array), 4, seed=3, **kwargs)
    assert isinstance(as_pil, Image.Image) and np.array_equal(np.asarray(as_pil), out)
    # global RNG state is neither used nor disturbed
    transform = _transform()
    torch.manual_seed(0)
    state = torch.get_rng_state()
    relight_corrupt(array, 4, seed=3, transform=transform)
    assert torch.equal(torch.get_rng_state(), state)
    with pytest.raises(ValueError, match="severity"):
        relight_corrupt(array, 6, **kwargs)
    with pytest.raises(ValueError, match="either transform"):
        relight_corrupt(array, 3, transform=_transform(), shadows=False)


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="physlit-aug")
    add_bench_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.run(args))


def test_cli_build_with_torchrun_environment(source: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    code = _run_cli(["bench", "build", str(source), str(out), "--severities", "1-2",
                     "--depth", "bench_wall_test", "--intrinsics", "bench_fast_retinex",
                     "--quiet"])
    assert code == 0 and "shard 1/2" in capsys.readouterr().out
    owned = sorted(n for n in SOURCES if shard_of(Path(n), 2) == 1)
    assert sorted(_images(out)) == sorted(f"severity_{s}/{n}" for s in (1, 2) for n in owned)
    assert (out / "manifest-1-of-2.jsonl").exists()
    code = _run_cli(["bench", "build", str(source), str(out), "--severities", "1-2",
                     "--depth", "bench_wall_test", "--intrinsics", "bench_fast_retinex",
                     "--quiet", "--shard", "0/2"])
    assert code == 0 and len(_images(out)) == 6
    code = _run_cli(["bench", "build", str(tmp_path / "nope"), str(out), "--quiet"])
    assert code == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run_cli(["bench", "build", str(source), str(out), "--severities", "0-9"])
    with pytest.raises(SystemExit):
        _run_cli(["bench", "build", str(source), str(out), "--shard", "2/2"])


def test_importing_bench_does_not_import_matplotlib() -> None:
    code = ("import sys, physlit_aug.bench, physlit_aug.bench.cli; "
            "sys.exit(1 if 'matplotlib' in sys.modules else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def test_bad_source_files_are_listed_and_the_build_goes_on(source: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    import os
    import stat

    (source / "cat" / "empty.png").write_bytes(b"")
    (source / "dog" / "text.jpg").write_text("not an image")
    data = (source / "cat" / "a.png").read_bytes()
    (source / "dog" / "cut.png").write_bytes(data[: len(data) // 3])
    out = tmp_path / "out"
    argv = ["bench", "build", str(source), str(out), "--severities", "1,3", "--depth",
            "bench_wall_test", "--intrinsics", "bench_fast_retinex", "--quiet"]
    previous = os.umask(0o022)
    try:
        code = _run_cli(argv)
    finally:
        os.umask(previous)
    captured = capsys.readouterr()
    assert code == 1 and "Traceback" not in captured.err
    assert "bench build: 3 done, 0 skipped as already done, 3 failed (6 files written)" in (
        captured.out)
    listed = captured.err.split("3 file(s) failed:\n")[1].splitlines()
    assert [line.split(": ")[0].strip() for line in listed] == [
        str(source / "cat" / "empty.png"), str(source / "dog" / "cut.png"),
        str(source / "dog" / "text.jpg")]
    assert sorted(_images(out)) == sorted(f"severity_{s}/{n}" for s in (1, 3) for n in SOURCES)
    assert len(read_manifests(out)) == 6  # no line for a file that failed
    for path in out.rglob("*"):
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))
    before = _snapshot(out)
    assert _run_cli(argv) == 1  # the bad files are still bad; nothing new is written
    assert "0 done, 3 skipped as already done, 3 failed (0 files written)" in (
        capsys.readouterr().out)
    assert _snapshot(out) == before
    with pytest.raises(FileFailedError, match="cat/empty.png: unreadable: the file is empty"):
        build_relit_set(source, tmp_path / "strict", severities=[1], transform=_transform(),
                        progress=False, strict=True)


def test_a_16bit_grey_source_is_relit_grey_not_white(tmp_path: Path) -> None:
    grey = (np.linspace(0, 1, 32)[None, :] * np.linspace(0.3, 1, 32)[:, None])
    source = tmp_path / "src"
    (source / "sixteen").mkdir(parents=True)
    Image.fromarray((grey * 65535).round().astype(np.uint16)).save(source / "sixteen" / "x.png")
    out = tmp_path / "out"
    build_relit_set(source, out, severities=[2], transform=_transform(), progress=False)
    # outputs are 8-bit sRGB PNG, what ImageFolder loaders read
    relit = np.asarray(Image.open(out / "severity_2" / "sixteen" / "x.png"), np.float64)
    assert relit.shape == (32, 32, 3) and np.array_equal(relit[..., 0], relit[..., 2])  # grey
    assert 20 < relit.mean() < 235  # not the all-white image of convert("RGB")
    assert np.corrcoef(relit[..., 0].ravel(), grey.ravel())[0, 1] > 0.9
