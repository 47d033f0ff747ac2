"""Our StyleGAN2: the ada-pytorch G_ema layout; each operation against an independent reference."""

import json
import math

import pytest
import torch
import torch.nn.functional as F

from physlit_aug.latent.stylegan2 import (
    Generator,
    estimate_w_avg,
    from_unit_range,
    modulated_conv2d,
    setup_filter,
    to_unit_range,
    upsample_2d,
)


def _tiny(resolution: int = 16, c_dim: int = 0, seed: int = 0, **synthesis: object) -> Generator:
    torch.manual_seed(seed)
    kwargs = {"channel_base": 32 * resolution, "channel_max": 32, **synthesis}
    return Generator(16, c_dim, 16, resolution, 3, mapping_kwargs={"num_layers": 2},
                     synthesis_kwargs=kwargs).eval()


def test_state_dict_follows_ada_pytorch_g_ema_layout() -> None:
    # Written from stylegan2-ada-pytorch's networks.py: every parameter and persistent buffer of
    # G_ema for z_dim=8, w_dim=12, 8x8, channels {4: 16, 8: 8}, two mapping layers, 2 labels.
    torch.manual_seed(0)
    G = Generator(8, 2, 12, 8, 3, mapping_kwargs={"num_layers": 2},
                  synthesis_kwargs={"channel_base": 64, "channel_max": 16})

    def layer(prefix: str, cin: int, cout: int, res: int) -> dict[str, tuple[int, ...]]:
        return {f"{prefix}.resample_filter": (4, 4), f"{prefix}.affine.weight": (cin, 12),
                f"{prefix}.affine.bias": (cin,), f"{prefix}.weight": (cout, cin, 3, 3),
                f"{prefix}.noise_const": (res, res), f"{prefix}.noise_strength": (),
                f"{prefix}.bias": (cout,)}

    def torgb(prefix: str, cin: int) -> dict[str, tuple[int, ...]]:
        return {f"{prefix}.affine.weight": (cin, 12), f"{prefix}.affine.bias": (cin,),
                f"{prefix}.weight": (3, cin, 1, 1), f"{prefix}.bias": (3,)}

    expected = {
        "mapping.embed.weight": (12, 2), "mapping.embed.bias": (12,),
        "mapping.fc0.weight": (12, 8 + 12), "mapping.fc0.bias": (12,),
        "mapping.fc1.weight": (12, 12), "mapping.fc1.bias": (12,), "mapping.w_avg": (12,),
        "synthesis.b4.const": (16, 4, 4), "synthesis.b4.resample_filter": (4, 4),
        **layer("synthesis.b4.conv1", 16, 16, 4), **torgb("synthesis.b4.torgb", 16),
        "synthesis.b8.resample_filter": (4, 4),
        **layer("synthesis.b8.conv0", 16, 8, 8), **layer("synthesis.b8.conv1", 8, 8, 8),
        **torgb("synthesis.b8.torgb", 8),
    }
    assert {k: tuple(v.shape) for k, v in G.state_dict().items()} == expected
    assert (G.z_dim, G.c_dim, G.w_dim, G.num_ws, G.img_resolution, G.img_channels) == (
        8, 2, 12, 4, 8, 3)
    # Initial values as in ada-pytorch: affine biases 1, noise strengths 0, unit-sum filter.
    assert torch.equal(G.synthesis.b8.conv0.affine.bias, torch.ones(16))
    assert G.synthesis.b8.conv0.noise_strength.detach().item() == 0.0
    assert torch.allclose(G.synthesis.b4.resample_filter,
                          torch.outer(torch.tensor([1.0, 3, 3, 1]), torch.tensor([1.0, 3, 3, 1]))
                          / 64)


@pytest.mark.parametrize("resolution", [4, 8, 16, 32])
def test_num_ws_and_output_shape(resolution: int) -> None:
    G = _tiny(resolution)
    assert G.num_ws == 2 * int(math.log2(resolution)) - 2
    with torch.no_grad():
        images = G(torch.randn(2, 16))
    assert images.shape == (2, 3, resolution, resolution) and torch.isfinite(images).all()


def _naive_modulated_conv(x: torch.Tensor, weight: torch.Tensor, styles: torch.Tensor,
                          demodulate: bool, up: int) -> torch.Tensor:
    """Per-sample loop; upsampling as "zero-insert, pad, FIR (gain 4), convolve" (no fusing)."""
    outs = []
    f = torch.outer(torch.tensor([1.0, 3, 3, 1]), torch.tensor([1.0, 3, 3, 1])).to(x) / 64
    for b in range(x.shape[0]):
        w = weight * styles[b].reshape(1, -1, 1, 1)
        if demodulate:
            w = w / (w.square().sum(dim=(1, 2, 3), keepdim=True) + 1e-8).sqrt()
        xb = x[b:b + 1]
        if up == 1:
            outs.append(F.conv2d(xb, w, padding=1))
            continue
        channels, height, width = xb.shape[1:]
        zero_inserted = torch.zeros(1, channels, 2 * height, 2 * width, dtype=x.dtype)
        zero_inserted[..., ::2, ::2] = xb
        padded = F.pad(zero_inserted, (3, 2, 3, 2))  # conv padding 1 + filter padding (2, 1)
        filtered = F.conv2d(padded, (4 * f).expand(channels, 1, 4, 4), groups=channels)
        outs.append(F.conv2d(filtered, w.flip(2, 3)))  # a true convolution, as ada's up layers
    return torch.cat(outs)


@pytest.mark.parametrize(("demodulate", "up"), [(True, 1), (False, 1), (True, 2)])
def test_modulated_conv2d_matches_naive_reference(demodulate: bool, up: int) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 5, 5, generator=g, dtype=torch.float64)
    weight = torch.randn(6, 4, 3, 3, generator=g, dtype=torch.float64)
    styles = torch.randn(3, 4, generator=g, dtype=torch.float64)
    fast = modulated_conv2d(x, weight, styles, demodulate=demodulate, up=up, padding=1,
                            resample_filter=setup_filter([1, 3, 3, 1]).double())
    reference = _naive_modulated_conv(x, weight, styles, demodulate, up)
    assert fast.shape == (3, 6, 5 * up, 5 * up)
    assert torch.allclose(fast, reference, atol=1e-12)


def test_demodulation_removes_style_scale() -> None:
    g = torch.Generator().manual_seed(1)
    x, weight = torch.randn(2, 4, 6, 6, generator=g), torch.randn(5, 4, 3, 3, generator=g)
    styles = torch.rand(2, 4, generator=g) + 0.5
    base = modulated_conv2d(x, weight, styles, padding=1)
    assert torch.allclose(modulated_conv2d(x, weight, 7.0 * styles, padding=1), base, atol=1e-5)
    plain = modulated_conv2d(x, weight, styles, demodulate=False, padding=1)
    assert torch.allclose(modulated_conv2d(x, weight, 7.0 * styles, demodulate=False, padding=1),
                          7.0 * plain, rtol=1e-5, atol=1e-5)


def test_upsample_filter_interpolates_a_ramp_at_quarter_pixels() -> None:
    # [1,3,3,1] upsampling of x_j = j gives j - 1/4 and j + 1/4 (sample centres at (2j+.5)/2 - .25).
    ramp = torch.arange(8.0).reshape(1, 1, 1, 8).expand(1, 1, 8, 8)
    up = upsample_2d(ramp, setup_filter([1, 3, 3, 1]))
    expected = torch.arange(8.0).repeat_interleave(2) + torch.tensor([-0.25, 0.25]).repeat(8)
    assert torch.allclose(up[0, 0, 8, 2:-2], expected[2:-2])
    assert torch.allclose(upsample_2d(torch.ones(1, 2, 4, 4), setup_filter([1, 3, 3, 1]))
                          [..., 2:-2, 2:-2], torch.ones(1, 2, 4, 4))


def test_mapping_equalized_learning_rate_closed_form() -> None:
    G = _tiny(8)
    fc0 = G.mapping.fc0
    with torch.no_grad():
        fc0.weight.fill_(1.0)
        fc0.bias.fill_(50.0)
    z = torch.full((1, 16), 3.0)  # normalised to ones by the second-moment norm
    hidden = G.mapping.fc0(torch.ones(1, 16))
    # lrelu(sum_i 1 * 0.01 / sqrt(16) + 50 * 0.01) * sqrt(2)
    assert torch.allclose(hidden, torch.full((1, 16), (16 * 0.01 / 4 + 0.5) * math.sqrt(2)))
    ws = G.mapping(z)
    assert ws.shape == (1, G.num_ws, 16) and torch.equal(ws[:, 0], ws[:, -1])
    assert torch.allclose(ws, G.mapping(torch.ones(1, 16)))


def test_truncation_toward_w_avg() -> None:
    G = _tiny(16)
    G.mapping.w_avg.copy_(torch.linspace(-1, 1, 16))
    z = torch.randn(2, 16, generator=torch.Generator().manual_seed(3))
    ws = G.mapping(z)
    assert torch.allclose(G.mapping(z, truncation_psi=0.0), G.mapping.w_avg.expand_as(ws))
    half = G.mapping(z, truncation_psi=0.5, truncation_cutoff=2)
    assert torch.allclose(half[:, :2], 0.5 * (ws[:, :2] + G.mapping.w_avg))
    assert torch.equal(half[:, 2:], ws[:, 2:])


def test_w_avg_moves_toward_the_batch_mean_in_training_mode() -> None:
    G = _tiny(8)
    z = torch.randn(5, 16, generator=torch.Generator().manual_seed(4))
    before = G.mapping.w_avg.clone()
    batch_mean = G.mapping(z)[:, 0].mean(dim=0)  # eval: no update
    assert torch.equal(G.mapping.w_avg, before)
    G.mapping.train()
    G.mapping(z)
    assert torch.allclose(G.mapping.w_avg, batch_mean + 0.995 * (before - batch_mean), atol=1e-7)


def test_noise_modes() -> None:
    G = _tiny(16)
    ws = G.mapping(torch.randn(2, 16, generator=torch.Generator().manual_seed(5)))
    with torch.no_grad():
        quiet = {mode: G.synthesis(ws, noise_mode=mode) for mode in ("const", "none", "random")}
        assert torch.equal(quiet["const"], quiet["none"]) and torch.equal(quiet["const"],
                                                                          quiet["random"])
        for module in G.modules():
            if hasattr(module, "noise_strength"):
                module.noise_strength.fill_(0.5)
        const = G.synthesis(ws, noise_mode="const")
        assert torch.equal(const, G.synthesis(ws))  # 'const' is the default, deterministic
        assert not torch.allclose(const, G.synthesis(ws, noise_mode="none"))

        def random(seed: int) -> torch.Tensor:
            return G.synthesis(ws, noise_mode="random",
                               noise_generator=torch.Generator().manual_seed(seed))

        assert torch.equal(random(1), random(1)) and not torch.allclose(random(1), random(2))


def test_unit_range_helpers() -> None:
    x = torch.linspace(-1, 1, 11)
    assert torch.allclose(from_unit_range(to_unit_range(x)), x, atol=1e-6)
    assert to_unit_range(torch.tensor([-3.0, 3.0])).tolist() == [0.0, 1.0]


def test_float64_and_gradients_to_ws() -> None:
    G = _tiny(8)
    ws = G.mapping(torch.randn(2, 16, generator=torch.Generator().manual_seed(6))).detach()
    G64 = _tiny(8).double()
    out64 = G64.synthesis(ws.double())
    assert out64.dtype == torch.float64
    assert torch.allclose(out64.float(), G.synthesis(ws), atol=1e-5)
    ws_var = ws.double().requires_grad_(True)
    (grad,) = torch.autograd.grad(G64.synthesis(ws_var).square().sum(), [ws_var])
    assert torch.isfinite(grad).all() and grad.abs().sum(dim=2).gt(0).all()


def test_gradcheck_modulated_conv_and_upsample() -> None:
    g = torch.Generator().manual_seed(7)
    x = torch.randn(2, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    s = torch.randn(2, 2, generator=g, dtype=torch.float64, requires_grad=True)
    f = setup_filter([1, 3, 3, 1]).double()
    assert torch.autograd.gradcheck(
        lambda x, w, s: modulated_conv2d(x, w, s, up=2, padding=1, resample_filter=f), (x, w, s),
        fast_mode=True)
    assert torch.autograd.gradcheck(lambda x: upsample_2d(x, f), (x,), fast_mode=True)


def test_config_rebuilds_the_generator_and_is_json() -> None:
    G = _tiny(16, channels={4: 8, 8: 12, 16: 4}, conv_clamp=256)
    config = json.loads(json.dumps(G.config))
    H = Generator(**config)
    assert {k: v.shape for k, v in H.state_dict().items()} == {
        k: v.shape for k, v in G.state_dict().items()}
    assert H.synthesis.channels == {4: 8, 8: 12, 16: 4}


def test_accepts_the_options_stylegan2_ada_pytorch_records() -> None:
    mapping = {"num_layers": 2, "embed_features": None, "layer_features": 24,
               "activation": "lrelu", "lr_multiplier": 0.01, "w_avg_beta": 0.995}
    synthesis = {"channel_base": 128, "channel_max": 16, "num_fp16_res": 4, "conv_clamp": 256,
                 "architecture": "skip", "resample_filter": [1, 3, 3, 1], "use_noise": True,
                 "activation": "lrelu", "fp16_channels_last": False}
    G = Generator(8, 0, 12, 8, 3, mapping_kwargs=mapping, synthesis_kwargs=synthesis)
    assert G.mapping.fc0.weight.shape == (24, 8) and G.num_ws == 4


def test_estimate_w_avg_does_not_depend_on_batching() -> None:
    G = _tiny(8)
    a = estimate_w_avg(G, num_samples=300, seed=1, batch_size=300)
    b = estimate_w_avg(G, num_samples=300, seed=1, batch_size=64)
    assert torch.allclose(a, b, atol=1e-6) and not G.mapping.training
    assert not torch.allclose(a, estimate_w_avg(G, num_samples=300, seed=2))


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: _tiny(12), "power of two"),
        (lambda: _tiny(16, architecture="resnet"), "'skip'"),
        (lambda: Generator(0, 0, 8, 8, 3), "z_dim > 0 or c_dim > 0"),
        (lambda: _tiny(8, channels={4: 8}), "each resolution"),
    ],
)
def test_bad_configurations(build: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()  # type: ignore[operator]


def test_bad_inputs_are_named() -> None:
    G = _tiny(8)
    with pytest.raises(ValueError, match=r"ws must have shape \(B, 4, 16\)"):
        G.synthesis(torch.zeros(1, 5, 16))
    with pytest.raises(ValueError, match="noise_mode"):
        G.synthesis(torch.zeros(1, 4, 16), noise_mode="fresh")
    with pytest.raises(ValueError, match=r"z must have shape \(B, 16\)"):
        G(torch.zeros(1, 15))
    with pytest.raises(TypeError, match="c must be a torch.Tensor"):
        _tiny(8, c_dim=3).mapping(torch.zeros(1, 16))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    G = _tiny(16)
    z = torch.randn(2, 16, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        cpu = G(z)
        gpu = G.cuda()(z.cuda(), noise_mode="const")
        rnd = G.synthesis(G.mapping(z.cuda()), noise_mode="random",
                          noise_generator=torch.Generator(device="cuda").manual_seed(0))
    assert gpu.device.type == "cuda" and torch.allclose(gpu.cpu(), cpu, atol=1e-4)
    assert rnd.device.type == "cuda"
