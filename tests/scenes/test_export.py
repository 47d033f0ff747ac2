"""export_scenes: manifest, shard contents, resumability and atomic writes."""

import json

import numpy as np
import pytest

from physlit_aug.scenes import export
from physlit_aug.scenes.dataset import SyntheticRooms


def test_export_writes_valid_manifest_shards_and_previews(tmp_path) -> None:
    manifest_path = export.export_scenes(5, 16, tmp_path, seed=3, shard_size=2, progress=False)
    manifest = json.loads(manifest_path.read_text())
    assert manifest["version"] == export.MANIFEST_VERSION and manifest["complete"]
    assert (manifest["n"], manifest["size"], manifest["seed"]) == (5, 16, 3)
    assert [s["count"] for s in manifest["shards"]] == [2, 2, 1]
    assert manifest["shards"][2]["seeds"] == [7, 7]
    fields = manifest["fields"]
    assert fields["image"] == {"shape": [3, 16, 16], "dtype": "float16"}
    assert fields["depth"]["shape"] == [1, 16, 16] and fields["mask"]["dtype"] == "bool"
    assert fields["K"] == {"shape": [3, 3], "dtype": "float32"}
    reference = SyntheticRooms(5, size=16, seed_offset=3)[4]
    with np.load(tmp_path / manifest["shards"][2]["file"]) as shard:
        assert set(shard.files) == set(fields)
        for name, info in fields.items():
            assert list(shard[name].shape[1:]) == info["shape"] and str(shard[name].dtype) == \
                info["dtype"]
        assert int(shard["seed"][0]) == 7
        np.testing.assert_allclose(shard["depth"][0], reference["depth"].numpy(), rtol=1e-3)
        np.testing.assert_array_equal(shard["object_id"][0], reference["object_id"].numpy())
    previews = sorted(p.name for p in (tmp_path / "previews").iterdir())
    assert previews == [f"{i:06d}.png" for i in range(5)]
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]


def test_export_resumes_and_skips_complete_shards(tmp_path, monkeypatch) -> None:
    export.export_scenes(4, 8, tmp_path, shard_size=2, progress=False)
    first = (tmp_path / "shards" / "shard_00000.npz").stat().st_mtime_ns
    rendered = []
    original = SyntheticRooms.render_batch

    def counting(self, indices):
        rendered.append(list(indices))
        return original(self, indices)

    monkeypatch.setattr(SyntheticRooms, "render_batch", counting)
    export.export_scenes(4, 8, tmp_path, shard_size=2, progress=False)
    assert rendered == []  # everything was already there
    (tmp_path / "shards" / "shard_00001.npz").unlink()
    path = export.export_scenes(4, 8, tmp_path, shard_size=2, progress=False)
    assert rendered == [[2, 3]]
    assert (tmp_path / "shards" / "shard_00000.npz").stat().st_mtime_ns == first
    assert json.loads(path.read_text())["complete"]


def test_export_refuses_a_folder_with_other_settings(tmp_path) -> None:
    export.export_scenes(2, 8, tmp_path, shard_size=2, progress=False)
    with pytest.raises(ValueError, match="settings"):
        export.export_scenes(2, 16, tmp_path, shard_size=2, progress=False)
    with pytest.raises(ValueError, match=">= 1"):
        export.export_scenes(0, 8, tmp_path)
