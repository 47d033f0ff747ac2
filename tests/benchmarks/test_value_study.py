"""benchmarks/value_study: the harness on tiny synthetic data, and one tiny Mitsuba render."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.value_study.arms import make_augment
from benchmarks.value_study.data import Split, StudyData, brightness_sets
from benchmarks.value_study.run import (
    Config,
    markdown,
    pooled_correlations,
    pooled_markdown,
    run_study,
    spearman,
)
from benchmarks.value_study.scenes import FAMILIES, TEST_FAMILIES, TRAIN_FAMILY


def synthetic_split(count: int, size: int, seed: int) -> Split:
    """Each family's images are one grey level per family (family k: 40 + 40 k), plus noise."""
    generator = torch.Generator().manual_seed(seed)
    images = {}
    for k, family in enumerate(FAMILIES):
        noise = torch.randint(0, 10, (count, 3, size, size), generator=generator)
        images[family] = (40 + 40 * k + noise).to(torch.uint8)
    return Split(images=images, albedo_class=torch.arange(count) % 4,
                 segmentation=torch.randint(0, 4, (count, size, size), generator=generator),
                 seeds=list(range(count)))


def synthetic_data(count: int = 8, size: int = 16) -> StudyData:
    train, test = synthetic_split(count, size, 0), synthetic_split(count, size, 1)
    clean = test.images[TRAIN_FAMILY]
    variants = {arm: train.images[TRAIN_FAMILY][:, None].repeat(1, 2, 1, 1, 1)
                for arm in ("physics", "physics_true_scene")}
    test_sets = {"relit s1": clean, "relit s2": clean, "albumentations": clean,
                 **brightness_sets(clean)}
    return StudyData(train=train, test=test, true_scene={}, variants=variants,
                     test_sets=test_sets, info={"train_scenes": count, "test_scenes": count})


def test_upper_bound_sees_the_test_families_and_the_others_do_not() -> None:
    data = synthetic_data()
    indices = torch.arange(8).repeat(20)
    levels = {}
    for arm in ("none", "upper_bound"):
        batch = make_augment(arm, data.train.images, data.variants, 0)(
            indices, torch.Generator().manual_seed(0))
        levels[arm] = {int(v) // 40 - 1 for v in (batch * 255).round().flatten().tolist()}
    assert levels["none"] == {0}
    assert levels["upper_bound"] == set(range(len(FAMILIES)))


def test_harness_table_structure() -> None:
    config = Config(epochs=2, short_epochs=1, seeds=(0, 1), arms=("none", "upper_bound"))
    results = run_study(config, root=None, data=synthetic_data(), log=lambda _: None)
    for task in ("colour", "segmentation"):
        summary = results["summary"][task]
        assert set(summary) == {"none", "upper_bound"}
        row = summary["none"]
        for name in ("clean", *TEST_FAMILIES, "shift mean", "relit mean", "brightness mean"):
            assert 0.0 <= row[name]["mean"] <= 1.0 and row[name]["std"] >= 0.0
        # arms x seeds after the full training, the first seed's runs after the short one too
        assert len(results["models"][task]) == 2 * 2 + 2
        assert results["correlation"][task]["all models"]["models"] == 6
        assert sorted(m["epochs"] for m in results["models"][task]) == [1, 1, 2, 2, 2, 2]
    text = markdown(results)
    assert "| upper_bound |" in text and "shift mean" in text and "Spearman" in text
    # Two studies on the same test scenes pool their models; other test scenes are refused.
    pooled = pooled_correlations([results, results])
    assert pooled["correlation"]["colour"]["all models"]["models"] == 12
    assert "drops from clean" in pooled_markdown(pooled)
    other = {**results, "data": {**results["data"], "test_scenes": 99}}
    with pytest.raises(ValueError, match="test scenes"):
        pooled_correlations([results, other])


def test_interrupted_study_resumes_from_its_journal(tmp_path: Path) -> None:
    config = Config(epochs=1, short_epochs=1, seeds=(0,), arms=("none", "colorjitter"),
                    tasks=("colour",))
    data = synthetic_data()
    first = run_study(config, root=tmp_path, data=data, log=lambda _: None)
    journals = list(tmp_path.glob("journal-*.jsonl"))
    assert len(journals) == 1 and len(journals[0].read_text().splitlines()) == 2
    # A torn last line (a kill mid-write) is ignored, the finished runs are not trained again.
    with journals[0].open("a") as handle:
        handle.write('{"task": "colour", "arm"')
    again = run_study(config, root=tmp_path, data=data, log=lambda _: None)
    assert again["resumed_runs"] == 2
    assert again["summary"] == first["summary"]
    # Other training settings are another journal.
    longer = Config(epochs=2, short_epochs=1, seeds=(0,), arms=("none",), tasks=("colour",))
    assert run_study(longer, root=tmp_path, data=data, log=lambda _: None)["resumed_runs"] == 0


def test_physics_arm_mixes_cached_variants_and_originals() -> None:
    data = synthetic_data()
    # Variant images one grey level above their originals.
    data.variants["physics"] = data.train.images[TRAIN_FAMILY][:, None].repeat(1, 2, 1, 1, 1) + 1
    batch = make_augment("physics", data.train.images, data.variants, 0)(
        torch.arange(8).repeat(50), torch.Generator().manual_seed(0))
    relit = (batch * 255).round().to(torch.uint8) != torch.cat(
        [data.train.images[TRAIN_FAMILY]] * 50)
    share = relit.flatten(1).all(1).float().mean()
    assert 0.65 < float(share) < 0.95  # PHYSICS_P = 0.8


def test_spearman() -> None:
    assert spearman([1, 2, 3, 4], [10, 20, 30, 45]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))


def test_brightness_is_monotone() -> None:
    images = torch.full((1, 3, 4, 4), 100, dtype=torch.uint8)
    sets = brightness_sets(images)
    means = [float(sets[f"brightness s{s}"].float().mean()) for s in range(1, 6)]
    assert means == sorted(means) and means[0] > 100


def test_mitsuba_render_maps() -> None:
    pytest.importorskip("mitsuba")
    from benchmarks.value_study import scenes

    scene = scenes.sample_scene(3, "train")
    render = scenes.render(scene, scenes.sample_lighting(scene, "lamps"), size=16, spp=4)
    assert render.image.shape == (16, 16, 3) and render.image.dtype == np.uint8
    # The central object is in the middle of the view, with its own shape class.
    assert render.segmentation[7:9, 7:9].max() == scene["central"]["shape"] + 1
    assert (render.depth > 0).all()
    assert np.allclose(np.linalg.norm(render.normals, axis=-1), 1.0, atol=1e-3)
    # Normals face the camera (OpenCV frame: z forward, so mostly negative z).
    assert (render.normals[..., 2] < 0).mean() > 0.9
    # The floor (bottom rows) faces up, which is -y in the camera frame (y down).
    assert render.normals[-1, :, 1].mean() < -0.3


def test_both_architectures_give_each_task_its_output() -> None:
    from benchmarks.value_study.run import ALBEDO_CLASSES, SEG_CLASSES, Config, make_model

    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    for architecture in ("small", "wide"):
        assert make_model("colour", architecture)(x).shape == (2, len(ALBEDO_CLASSES))
        assert make_model("segmentation", architecture)(x).shape == (2, SEG_CLASSES, 64, 64)
    small, wide = make_model("colour"), make_model("colour", "wide")
    assert any(isinstance(m, torch.nn.GroupNorm) for m in wide.modules())
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in small.modules())
    with pytest.raises(ValueError, match="architecture"):
        Config(architecture="huge")


def test_kept_models_score_new_test_sets_without_training(tmp_path: Path) -> None:
    """A study with a root keeps every evaluated model; rescore scores them on a new set and
    ranks it against the true shift; the clean set passed again as a new name scores as the
    clean set did."""
    from benchmarks.value_study.run import rescore

    config = Config(epochs=2, short_epochs=1, seeds=(0,), arms=("none", "colorjitter"),
                    tasks=("colour", "segmentation"))
    data = synthetic_data()
    results = run_study(config, root=tmp_path, data=data, log=lambda _: None)
    kept = sorted(p.name for p in tmp_path.glob("models-*/*.safetensors"))
    assert len(kept) == 2 * 2 * 2  # tasks x arms x (short, full)
    clean = data.test.images[TRAIN_FAMILY]
    again = rescore(results, tmp_path, {"same s1": clean, "same s2": clean}, data)
    for task, models in again["models"].items():
        for model in models:
            for name in ("same s1", "same s2"):
                assert model["scores"][name] == pytest.approx(model["scores"]["clean"])
        corr = again["correlation"][task]["all models"]
        assert {"same s1", "same s1 drop", "same s2", "same s2 drop"} <= set(corr)
    with pytest.raises(FileNotFoundError, match="no kept model"):
        rescore(results, tmp_path / "elsewhere", {"same s1": clean}, data)


def test_harsher_relit_copies_go_further_and_leave_the_product_alone() -> None:
    """The experiment's levels past 5 move the images further from the originals than level 1
    (mean absolute change), and the product's severity check is back in force afterwards."""
    from benchmarks.value_study.harsher import relit_copies
    from physlit_aug.lighting import sampling

    images = (torch.rand(4, 3, 32, 32) * 255).to(torch.uint8)
    copies = relit_copies(images, (1, 8), chunk=2)
    assert set(copies) == {"harsh s1", "harsh s8"} and copies["harsh s8"].shape == images.shape
    change = {k: float((v.float() - images.float()).abs().mean()) for k, v in copies.items()}
    assert change["harsh s8"] > change["harsh s1"]
    with pytest.raises(ValueError, match="severity"):
        sampling.severity_level(8)
