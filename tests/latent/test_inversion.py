"""W+ inversion: it recovers an image the generator can make, and its losses know their values."""

from collections.abc import Iterator
from pathlib import Path

import kornia
import pytest
import torch

from physlit_aug.latent.inversion import (
    LPIPS,
    VGGPerceptualLoss,
    invert,
    multiscale_ssim_loss,
    ssim_map,
)
from physlit_aug.latent.stylegan2 import Generator, estimate_w_avg, to_unit_range

Z_DIM = W_DIM = 32


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    # Hundreds of tiny convolutions: a second intra-op thread only adds synchronisation, and on a
    # busy machine it can slow these tests down tenfold.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _tiny(resolution: int = 16) -> Generator:
    torch.manual_seed(0)
    G = Generator(Z_DIM, 0, W_DIM, resolution, 3, mapping_kwargs={"num_layers": 2},
                  synthesis_kwargs={"channel_base": 32 * resolution, "channel_max": 32})
    G.eval().requires_grad_(False)
    G.mapping.w_avg.copy_(estimate_w_avg(G, num_samples=2000))
    return G


def _target(G: Generator, batch: int = 2) -> torch.Tensor:
    z = torch.randn(batch, Z_DIM, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        return to_unit_range(G(z))


def _psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return 10.0 * torch.log10(1.0 / (a - b).square().mean(dim=(1, 2, 3)))


def test_inversion_recovers_a_generated_image() -> None:
    G = _tiny()
    before = {k: v.clone() for k, v in G.state_dict().items()}
    target = _target(G)
    with torch.no_grad():
        start = to_unit_range(G.synthesis(G.mapping.w_avg.expand(2, G.num_ws, W_DIM)))
    ws = invert(target, G, steps=40, lr=0.1, seed=0)
    assert ws.shape == (2, G.num_ws, W_DIM) and not ws.requires_grad
    with torch.no_grad():
        recovered = to_unit_range(G.synthesis(ws))
    gain = _psnr(recovered, target) - _psnr(start, target)
    assert (gain > 10.0).all(), gain
    assert all(torch.equal(v, before[k]) for k, v in G.state_dict().items())
    assert all(p.grad is None for p in G.parameters())
    first = invert(target, G, steps=5, lr=0.1, seed=3)
    assert torch.equal(invert(target, G, steps=5, lr=0.1, seed=3), first)  # deterministic


def test_inversion_resizes_and_accepts_single_images() -> None:
    G = _tiny(8)
    image = torch.rand(3, 20, 20, generator=torch.Generator().manual_seed(2))
    assert invert(image, G, steps=2).shape == (1, G.num_ws, W_DIM)


def test_ssim_loss_known_values() -> None:
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(3))
    assert multiscale_ssim_loss(x, x).abs().item() < 1e-6
    # Two constant images a, b: SSIM = (2ab + C1) / (a^2 + b^2 + C1), C1 = 0.01^2, at every scale.
    a, b = torch.full((1, 1, 16, 16), 0.2), torch.full((1, 1, 16, 16), 0.6)
    expected = 1.0 - (2 * 0.2 * 0.6 + 1e-4) / (0.2**2 + 0.6**2 + 1e-4)
    assert abs(multiscale_ssim_loss(a, b).item() - expected) < 1e-3
    assert multiscale_ssim_loss(x, x.flip(-1)).item() > 0.1


@pytest.mark.parametrize("window", [3, 7, 11])
def test_ssim_map_matches_kornia(window: int) -> None:
    g = torch.Generator().manual_seed(6)
    x = torch.rand(2, 3, 16, 12, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(2, 3, 16, 12, generator=g, dtype=torch.float64)).clamp(0, 1)
    reference = kornia.metrics.ssim(x, y, window, max_val=1.0, eps=0.0)
    assert torch.allclose(ssim_map(x, y, window), reference, atol=1e-10)


def _vgg_weights(tmp_path: Path) -> Path:
    # A torchvision-layout vgg16 state dict for the first two stages (features.0/2/5/7), random.
    g = torch.Generator().manual_seed(4)
    shapes = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128)}
    state = {}
    for index, (cout, cin) in shapes.items():
        state[f"features.{index}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * 0.1
        state[f"features.{index}.bias"] = torch.zeros(cout)
    state["classifier.0.weight"] = torch.zeros(1)  # ignored
    path = tmp_path / "vgg16.pth"
    torch.save(state, path)
    return path


def test_vgg_perceptual_loss_from_local_weights(tmp_path: Path) -> None:
    loss = VGGPerceptualLoss(_vgg_weights(tmp_path), taps=("relu1_2", "relu2_2"))
    x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(5))
    assert loss(x, x).item() == 0.0
    assert loss(x, 1.0 - x).item() > 0.0
    with pytest.raises(ValueError, match=r"vgg16.pth: not VGG16 weights .*features.10"):
        VGGPerceptualLoss(tmp_path / "vgg16.pth", taps=("relu3_3",))
    G = _tiny(8)
    assert torch.isfinite(invert(_target(G, 1), G, steps=3, perceptual=loss)).all()
    with pytest.raises(ValueError, match=r"vgg16.pth: not VGG16 weights .*relu4_3"):
        invert(_target(G, 1), G, steps=3, perceptual=tmp_path / "vgg16.pth")  # default taps
    calls: list[int] = []

    def custom(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        return (x - y).abs().mean()

    invert(_target(G, 1), G, steps=3, perceptual=custom)
    assert len(calls) == 3


def test_bad_inputs() -> None:
    G = _tiny(8)
    with pytest.raises(ValueError, match=r"image must have shape \(B, 3, H, W\)"):
        invert(torch.rand(1, 4, 8, 8), G)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        invert(torch.rand(1, 3, 8, 8), G, steps=0)
    with pytest.raises(TypeError, match="floating-point"):
        invert(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), G)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_inversion_on_cuda() -> None:
    G = _tiny().cuda()
    target = _target(G.cpu()).cuda()
    G.cuda()
    ws = invert(target, G, steps=20, lr=0.1)
    assert ws.device.type == "cuda" and torch.isfinite(ws).all()


def test_lpips_matches_the_papers_formula_on_torchvisions_vgg16(
        tmp_path: Path, vgg16_features: tuple[Path, torch.nn.Sequential]) -> None:
    vgg_path, features = vgg16_features
    g = torch.Generator().manual_seed(12)
    channels = (64, 128, 256, 512, 512)
    lin = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
           for i, c in enumerate(channels)}
    lin_path = tmp_path / "lpips_vgg.pth"
    torch.save(lin, lin_path)
    x = torch.rand(2, 3, 48, 40, generator=g)
    y = (x + 0.2 * torch.randn(2, 3, 48, 40, generator=g)).clamp(0, 1)

    # Reference: torchvision's modules run one by one, taps after relu1_2 .. relu5_3.
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def taps(image: torch.Tensor) -> list[torch.Tensor]:
        out, found = (image - mean) / std, []
        for index, module in enumerate(features):
            out = module(out)
            if index in (3, 8, 15, 22, 29):
                found.append(out.clone())
        return found

    with torch.no_grad():
        expected = torch.zeros(2)
        for i, (fx, fy) in enumerate(zip(taps(x), taps(y), strict=True)):
            ux = fx / (fx.square().sum(1, keepdim=True).sqrt() + 1e-10)
            uy = fy / (fy.square().sum(1, keepdim=True).sqrt() + 1e-10)
            expected += (lin[f"lin{i}.model.1.weight"] * (ux - uy) ** 2).sum(1).mean((1, 2))
        metric = LPIPS(vgg_path, lin_path)
        got = metric(x, y)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-7)
        assert torch.equal(metric(x, x), torch.zeros(2))
        torch.testing.assert_close(metric(y, x), got)
        # Weights saved without dropout (model.0) load the same; no weights: all ones.
        torch.save({k.replace("model.1", "model.0"): v for k, v in lin.items()},
                   tmp_path / "no_dropout.pth")
        torch.testing.assert_close(LPIPS(vgg_path, tmp_path / "no_dropout.pth")(x, y), got)
        uniform = LPIPS(vgg_path)(x, y)
        torch.save({k: torch.ones_like(v) for k, v in lin.items()}, tmp_path / "ones.pth")
        torch.testing.assert_close(LPIPS(vgg_path, tmp_path / "ones.pth")(x, y), uniform)


def test_lpips_rejects_bad_weights_and_small_images(
        tmp_path: Path, vgg16_features: tuple[Path, torch.nn.Sequential]) -> None:
    vgg_path, _ = vgg16_features
    bad = tmp_path / "bad.pth"
    torch.save({f"lin{i}.model.1.weight": torch.ones(1, 8, 1, 1) for i in range(5)}, bad)
    with pytest.raises(ValueError, match=r"bad.pth: not LPIPS VGG linear weights.*lin0"):
        LPIPS(vgg_path, bad)
    negative = tmp_path / "negative.pth"
    torch.save({f"lin{i}.model.1.weight": -torch.ones(1, c, 1, 1)
                for i, c in enumerate((64, 128, 256, 512, 512))}, negative)
    with pytest.raises(ValueError, match="non-negative"):
        LPIPS(vgg_path, negative)
    with pytest.raises(ValueError, match=r"not VGG16 weights"):
        LPIPS(_vgg_weights(tmp_path))  # two stages only
    metric = LPIPS(vgg_path)
    with pytest.raises(ValueError, match=r"H, W >= 32"):
        metric(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16))
    with pytest.raises(ValueError, match=r"\(B,3,H,W\)"):
        metric(torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32))
    nan = torch.rand(1, 3, 32, 32)
    nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="LPIPS y"):
        metric(torch.rand(1, 3, 32, 32), nan)
