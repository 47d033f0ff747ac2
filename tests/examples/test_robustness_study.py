"""examples/robustness_study.py: labels the renderer knows, and a --quick run with real outputs."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "robustness_study.py"


def load_study() -> ModuleType:
    name = "robustness_study_under_test"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


study = load_study()


def test_duvet_labels_follow_the_thresholds_and_drop_small_duvets() -> None:
    lightness = torch.tensor([0.05, study.DARK_DUVET_MAX, 0.3, study.LIGHT_DUVET_MIN, 0.9, 0.9])
    fraction = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, study.MIN_DUVET_FRACTION / 2])
    assert study.duvet_labels(lightness, fraction).tolist() == [0, 0, -1, 1, 1, -1]


def test_cached_data_is_keyed_by_the_estimators(monkeypatch: pytest.MonkeyPatch) -> None:
    # The physics arm's variants are relit from estimated scenes: other estimators, other data.
    key = study.QUICK.data_key()
    assert study.QUICK.data_key() == key
    monkeypatch.setattr(study.pa.PhysicsRelight, "estimator_identity",
                        lambda self: "other-estimators")
    assert study.QUICK.data_key() != key


def test_selected_rooms_are_balanced_and_their_labels_match_a_fresh_render() -> None:
    selection = study.select_rooms(5000, per_class=3, size=24)
    assert selection.labels.tolist() == [0, 1] * 3
    assert selection.seeds_drawn >= 6 and selection.dropped >= 0
    from physlit_aug.scenes import trace_rooms

    geometry = trace_rooms(selection.rooms)
    lightness, fraction = study.duvet_lightness(geometry.object_id, geometry.albedo)
    assert torch.equal(study.duvet_labels(lightness, fraction), selection.labels)
    assert bool((lightness[selection.labels == 1] >= study.LIGHT_DUVET_MIN).all())
    assert bool((lightness[selection.labels == 0] <= study.DARK_DUVET_MAX).all())


def test_bad_settings_are_refused_with_the_setting_named() -> None:
    with pytest.raises(ValueError, match="size"):
        study.StudyConfig(size=8)
    with pytest.raises(ValueError, match="arms"):
        study.StudyConfig(arms=("mixup",))
    with pytest.raises(ValueError, match="shift lightings"):
        study.StudyConfig(shift_lightings=("moonlight",))


def test_quick_run_writes_a_well_formed_report_and_reuses_its_cache(tmp_path: Path) -> None:
    committed = ROOT / "benchmarks" / "results" / "robustness_study.json"
    before = committed.stat().st_mtime_ns if committed.exists() else None
    out = tmp_path / "study"
    results = study.main(["--quick", "--out", str(out)])

    for suffix in ("json", "md", "png"):
        assert (out / f"robustness_study.{suffix}").stat().st_size > 0
    assert (out / "robustness_study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = json.loads((out / "robustness_study.json").read_text())
    assert stored["summary"] == results["summary"]
    assert "--quick" in stored["command"]
    config = study.QUICK
    expected = {"clean", *[f"relit s{s}" for s in config.severities], *config.shift_lightings,
                "relit mean", "renderer shift mean"}
    assert set(stored["summary"]) == set(study.ARMS)
    for arm in study.ARMS:
        assert set(stored["summary"][arm]) == expected
        runs = stored["per_seed"][arm]
        assert len(runs) == len(config.training_seeds)
        assert all(0.0 <= value <= 1.0 for run in runs for value in run.values())
    assert stored["data"]["positive_fraction"] == {"train": 0.5, "test": 0.5}
    table = (out / "robustness_study.md").read_text()
    for arm in study.ARMS:
        assert f"| {arm} |" in table
    # the markdown and the plot can be rewritten from the JSON alone
    study.main(["--from-json", str(out / "robustness_study.json"), "--out", str(tmp_path / "re")])
    assert (tmp_path / "re" / "robustness_study.md").read_text() == table
    assert (tmp_path / "re" / "robustness_study.png").stat().st_size > 0
    # a quick run never overwrites the committed results
    after = committed.stat().st_mtime_ns if committed.exists() else None
    assert after == before

    # the rendered and relit sets are cached and reloaded as they were
    data = study.load_or_build_data(config, out / "cache", log=lambda _: None)
    assert data.info["from_cache"] is True
    assert set(data.test_sets) == expected - {"relit mean", "renderer shift mean"}
    clean = data.test_sets["clean"]
    assert clean.dtype == torch.uint8 and clean.shape[1:] == (3, config.size, config.size)
    assert not torch.equal(data.test_sets["relit s5"], clean)
    assert data.physics_variants.shape[:2] == (len(data.train_labels), config.physics_variants)
