"""MiDaSDepth through the real torch.hub local path, with a tiny random-weight hub repository."""

import textwrap
from pathlib import Path

import pytest
import torch

from physlit_aug.estimators import get_depth_estimator
from physlit_aug.estimators.midas import (
    IMAGENET_MEAN,
    MIDAS_MODELS,
    MiDaSDepth,
    midas_input_size,
)

HUBCONF = textwrap.dedent('''
    dependencies = ["torch"]

    import torch
    from torch import nn


    class TinyMidas(nn.Module):
        """Predicts positive inverse depth at its input size, (B, H, W) like MiDaS; remembers
        what it was given."""

        def __init__(self):
            super().__init__()
            self.encode = nn.Conv2d(3, 8, 3, stride=2, padding=1)
            self.decode = nn.Conv2d(8, 1, 3, padding=1)
            self.inputs = []

        def forward(self, x):
            self.inputs.append(x.detach().clone())
            y = self.decode(torch.relu(self.encode(x)))
            y = nn.functional.interpolate(y, size=x.shape[-2:], mode="bilinear")
            return nn.functional.softplus(y).squeeze(1)


    def MiDaS_small(pretrained=True, **kwargs):
        if pretrained:
            raise RuntimeError("the test repository has no download")
        return TinyMidas()


    def DPT_Hybrid(pretrained=True, **kwargs):
        return MiDaS_small(pretrained=pretrained)
''')


@pytest.fixture()
def hub_repo(tmp_path: Path) -> tuple[Path, Path, dict]:
    """A local hub repository and a checkpoint at the MiDaS default location."""
    repo = tmp_path / "MiDaS"
    (repo / "weights").mkdir(parents=True)
    (repo / "hubconf.py").write_text(HUBCONF)
    torch.manual_seed(0)
    model = torch.hub.load(str(repo), "MiDaS_small", source="local", pretrained=False)
    state = model.state_dict()
    checkpoint = repo / "weights" / MIDAS_MODELS["MiDaS_small"].checkpoint
    torch.save(state, checkpoint)
    return repo, checkpoint, state


def test_loads_the_checkpoint_and_predicts_depth(hub_repo: tuple[Path, Path, dict]) -> None:
    repo, checkpoint, state = hub_repo
    torch.manual_seed(123)  # a different init: the weights must come from the checkpoint
    estimator = MiDaSDepth(repo, "MiDaS_small", near=1.0, far=10.0)
    for name, value in estimator.model.state_dict().items():
        torch.testing.assert_close(value, state[name])
    assert not any(p.requires_grad for p in estimator.model.parameters())
    image = torch.rand(2, 3, 48, 80, generator=torch.Generator().manual_seed(1))
    prediction = estimator(image)
    depth = prediction.depth
    assert depth.shape == (2, 1, 48, 80) and not prediction.is_metric
    assert bool(torch.isfinite(depth).all()) and float(depth.min()) >= 1.0 - 1e-5
    assert float(depth.max()) <= 10.0 + 1e-4 and float(depth.std()) > 0.0
    # MiDaS_small: 256, upper bound, multiple of 32 -> 48x80 becomes 128x256.
    assert estimator.model.inputs[-1].shape == (2, 3, 128, 256)
    assert estimator.identity.startswith("midas/MiDaS_small@v1:")
    assert MiDaSDepth(repo, "MiDaS_small", checkpoint=checkpoint).identity == estimator.identity


def test_preprocessing_normalises_with_the_model_statistics(
        hub_repo: tuple[Path, Path, dict]) -> None:
    repo, _, _ = hub_repo
    estimator = MiDaSDepth(repo, "MiDaS_small")
    mean_image = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1).expand(1, 3, 40, 40)
    estimator(mean_image)
    assert float(estimator.model.inputs[-1].abs().max()) < 1e-5
    grey = torch.full((1, 3, 40, 40), 0.5)
    dpt = MiDaSDepth(repo, "DPT_Hybrid", checkpoint=repo / "weights/midas_v21_small_256.pt")
    dpt(grey)  # DPT models normalise with mean = std = 0.5
    assert float(dpt.model.inputs[-1].abs().max()) < 1e-5
    assert dpt.model.inputs[-1].shape[-2:] == (384, 384)  # "minimal" keeps the closer scale


def test_input_size_rules() -> None:
    assert midas_input_size(480, 640, 384, "upper_bound") == (288, 384)
    assert midas_input_size(480, 640, 384, "lower_bound") == (384, 512)
    assert midas_input_size(480, 640, 384, "minimal") == (384, 512)
    assert midas_input_size(480, 640, 384, "minimal", keep_aspect_ratio=False) == (384, 384)
    assert midas_input_size(10, 2000, 256, "upper_bound") == (32, 256)  # never below a multiple


def test_registry_spec_builds_from_a_path(hub_repo: tuple[Path, Path, dict]) -> None:
    repo, _, _ = hub_repo
    estimator = get_depth_estimator(f"midas:{repo}", model_type="MiDaS_small")
    assert isinstance(estimator, MiDaSDepth)


def test_missing_or_bad_files_say_which_and_how(hub_repo: tuple[Path, Path, dict],
                                                tmp_path: Path) -> None:
    repo, checkpoint, state = hub_repo
    with pytest.raises(FileNotFoundError, match="hubconf.py is missing; clone it"):
        MiDaSDepth(tmp_path / "nowhere", "MiDaS_small")
    with pytest.raises(FileNotFoundError, match=r"dpt_hybrid_384\.pt.*releases"):
        MiDaSDepth(repo, "DPT_Hybrid")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="corrupt.pt"):
        MiDaSDepth(repo, "MiDaS_small", checkpoint=corrupt)
    wrong = tmp_path / "wrong.pt"
    torch.save({"other.weight": torch.zeros(1)}, wrong)
    with pytest.raises(RuntimeError, match="does not fit"):
        MiDaSDepth(repo, "MiDaS_small", checkpoint=wrong)
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"model": state, "optimizer": {"lr": torch.tensor(0.1)}}, wrapped)
    MiDaSDepth(repo, "MiDaS_small", checkpoint=wrapped)  # training checkpoints unwrap
    with pytest.raises(RuntimeError, match="no_such_entry"):
        MiDaSDepth(repo, "no_such_entry", checkpoint=checkpoint, net_size=64,
                   mean=(0.5,) * 3, std=(0.5,) * 3)
    with pytest.raises(ValueError, match="pass net_size, mean"):
        MiDaSDepth(repo, "no_such_entry", checkpoint=checkpoint)
    with pytest.raises(ValueError, match="near < far"):
        MiDaSDepth(repo, "MiDaS_small", near=5.0, far=2.0)


def test_checkpoints_that_would_run_code_are_refused(hub_repo: tuple[Path, Path, dict],
                                                     tmp_path: Path) -> None:
    repo, _, _ = hub_repo
    pickled = tmp_path / "pickled.pt"
    torch.save({"weights": Path("/etc/passwd")}, pickled)  # an arbitrary object, not tensors
    with pytest.raises(RuntimeError, match="pickled.pt"):
        MiDaSDepth(repo, "MiDaS_small", checkpoint=pickled)
