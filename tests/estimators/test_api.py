"""estimate(): end to end on synthetic scenes with known geometry, and its door."""

import math

import pytest
import torch

from physlit_aug.estimators import api, base
from physlit_aug.estimators.api import estimate, working_size
from physlit_aug.estimators.base import DepthPrediction, EstimatorNotAvailableError
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear
from physlit_aug.physics.geometry import fov_from_intrinsics, intrinsics_from_fov, resize_intrinsics
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import sh_irradiance

FAST = RetinexDecomposer(iterations=30)


def rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Camera rays (x/z, y/z, 1) through pixel centres, (1,3,H,W), independent of geometry.py."""
    v, u = torch.meshgrid(torch.arange(height, dtype=K.dtype), torch.arange(width, dtype=K.dtype),
                          indexing="ij")
    x = (u - K[0, 0, 2]) / K[0, 0, 0]
    y = (v - K[0, 1, 2]) / K[0, 1, 1]
    return torch.stack([x, y, torch.ones_like(x)])[None]


def plane_scene(height: int = 48, width: int = 64):
    """A plane n.P = d seen by a 60 degree camera; n faces the camera."""
    K = intrinsics_from_fov(60.0, height, width)
    normal = torch.tensor([0.3, -0.4, -1.0])
    normal = normal / normal.norm()
    d = -3.0  # n.P = d with n_z < 0 and P_z > 0
    r = rays(K, height, width)
    depth = d / (normal.view(1, 3, 1, 1) * r).sum(1, keepdim=True)
    return depth, K, normal


def sphere_scene(height: int = 64, width: int = 64):
    """A sphere of radius 1 at (0, 0, 4) in front of a wall at z = 6; exact depth and normals."""
    K = intrinsics_from_fov(40.0, height, width)
    r = rays(K, height, width)
    centre = torch.tensor([0.0, 0.0, 4.0]).view(1, 3, 1, 1)
    rr = (r * r).sum(1, keepdim=True)
    rc = (r * centre).sum(1, keepdim=True)
    disc = rc ** 2 - rr * ((centre * centre).sum(1, keepdim=True) - 1.0)
    hit = disc > 0
    t_sphere = (rc - disc.clamp_min(0).sqrt()) / rr
    depth = torch.where(hit, t_sphere, torch.full_like(t_sphere, 6.0))
    wall = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    normals = torch.where(hit, r * depth - centre, wall.expand_as(r))
    return depth, K, normals / normals.norm(dim=1, keepdim=True), hit


def render(normals: torch.Tensor, albedo: torch.Tensor) -> torch.Tensor:
    """sRGB image of a Lambertian scene under SH light (ambient + a lobe from the upper left)."""
    sh = torch.zeros(1, 9, 3)
    sh[:, 0] = 0.8  # ambient
    sh[:, 1] = -0.5  # Y_1,-1 ~ y: light from -y, above (y points down)
    sh[:, 3] = -0.4  # Y_1,1 ~ x: from the left
    sh[:, 2] = -0.6  # Y_1,0 ~ z: from the camera side
    shading = sh_irradiance(normals, sh)[:, :1].clamp_min(0.02) / math.pi
    return linear_to_srgb(albedo * shading).clamp(0.0, 1.0)


def checker_albedo(height: int, width: int, cells: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    colours = 0.2 + 0.7 * torch.rand(1, 3, cells, cells, generator=g)
    return torch.nn.functional.interpolate(colours, size=(height, width), mode="nearest")


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.acos((a * b).sum(1).clamp(-1.0, 1.0)))


def test_plane_given_depth_end_to_end() -> None:
    depth, K, normal = plane_scene()
    normals_true = normal.view(1, 3, 1, 1).expand(1, 3, 48, 64)
    image = render(normals_true, checker_albedo(48, 64))
    scene = estimate(image, depth=GivenDepth(depth, K=K), intrinsics=FAST)
    assert isinstance(scene, SceneEstimate) and scene.size == (48, 64)
    torch.testing.assert_close(scene.depth, depth)
    torch.testing.assert_close(scene.K, K)
    assert float(angle_deg(scene.normals, normals_true).max()) < 0.05
    assert scene.mask is not None and bool(scene.mask.all())
    linear = srgb_to_linear(image)
    assert scene.residual is not None
    torch.testing.assert_close(scene.albedo * scene.shading + scene.residual, linear,
                               atol=1e-5, rtol=0)
    # The shading is consistent with the albedo: the residual is tiny wherever A is not clipped.
    unclipped = (scene.albedo < 1.0).all(dim=1)
    assert float(scene.residual.abs().amax(dim=1)[unclipped].max()) < 1e-3


def test_sphere_normals_and_decomposition() -> None:
    depth, K, normals_true, hit = sphere_scene()
    albedo_true = checker_albedo(64, 64)
    image = render(normals_true, albedo_true)
    # Retinex, pinned: a piecewise-constant albedo under smooth shading is its model exactly (the
    # bundled default is trained on rooms and does worse than albedo = image on this sphere).
    scene = estimate(image, depth=depth, K=K, intrinsics="retinex")
    # Interior of the sphere (away from the silhouette) and the wall.
    interior = torch.nn.functional.max_pool2d((~hit).float(), 5, 1, 2)[:, 0] == 0
    errors = angle_deg(scene.normals, normals_true)
    assert float(errors[interior].median()) < 1.0 and float(errors[interior].max()) < 5.0
    wall = torch.nn.functional.max_pool2d(hit.float(), 5, 1, 2)[:, 0] == 0
    assert float(errors[wall].max()) < 1e-2

    def si_mse(x: torch.Tensor, y: torch.Tensor) -> float:
        x, y = x.flatten().double(), y.flatten().double()
        return float((((x @ y) / (x @ x)) * x - y).pow(2).mean())

    trivial = si_mse(srgb_to_linear(image), albedo_true)
    assert si_mse(scene.albedo, albedo_true) < 0.5 * trivial


def test_float16_storage_uint8_and_unbatched_inputs() -> None:
    depth, K, normal = plane_scene(32, 40)
    image = render(normal.view(1, 3, 1, 1).expand(1, 3, 32, 40), checker_albedo(32, 40))
    reference = estimate(image, depth=depth, K=K, intrinsics=FAST)
    half = estimate(image, depth=depth, K=K, intrinsics=FAST, storage_dtype=torch.float16)
    assert all(t.dtype == torch.float16 for n, t in half.tensors().items() if n != "mask")
    torch.testing.assert_close(half.albedo.float(), reference.albedo, atol=2e-3, rtol=1e-2)
    torch.testing.assert_close(half.depth.float(), reference.depth, atol=0, rtol=1e-3)

    as_uint8 = (image * 255).round().to(torch.uint8)
    from_uint8 = estimate(as_uint8, depth=depth, K=K, intrinsics=FAST)
    from_float = estimate(as_uint8.float() / 255, depth=depth, K=K, intrinsics=FAST)
    assert from_uint8.albedo.dtype == torch.float32
    torch.testing.assert_close(from_uint8.albedo, from_float.albedo)

    single = estimate(image[0], depth=depth[0], K=K[0], intrinsics=FAST)
    assert single.batch_size == 1
    torch.testing.assert_close(single.albedo, reference.albedo)

    double = estimate(image, depth=depth, K=K, intrinsics=FAST, dtype=torch.float64)
    assert double.albedo.dtype == torch.float64


def test_batches_are_estimated_per_image() -> None:
    depth, _, normals, _ = sphere_scene(32, 32)
    images = torch.cat([render(normals, checker_albedo(32, 32)),
                        render(normals, torch.full((1, 3, 32, 32), 0.5))])
    both = estimate(images, depth=depth, fov_deg=40.0, intrinsics=FAST)  # batch-1 depth shared
    second = estimate(images[1:], depth=depth, fov_deg=40.0, intrinsics=FAST)
    assert both.batch_size == 2
    torch.testing.assert_close(both.select(1).albedo, second.albedo)
    torch.testing.assert_close(fov_from_intrinsics(both.K, 32), torch.tensor([40.0, 40.0]))


class SpyDepth:
    """A network-like estimator: runs at the working resolution and records what it sees."""

    identity = "spy"

    def __init__(self, with_K: bool = False, normals: torch.Tensor | None = None) -> None:
        self.sizes: list[tuple[int, ...]] = []
        self.with_K = with_K
        self.normals = normals

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        self.sizes.append(tuple(image.shape))
        b, _, h, w = image.shape
        K = intrinsics_from_fov(75.0, h, w, batch_size=b) if self.with_K else None
        normals = None if self.normals is None else self.normals.expand(b, 3, h, w)
        return DepthPrediction(depth=torch.full((b, 1, h, w), 3.0), K=K, normals=normals)


class SpyDecomposer(RetinexDecomposer):
    def __init__(self) -> None:
        super().__init__()
        self.sizes: list[tuple[int, ...]] = []

    def __call__(self, image: torch.Tensor, normals: torch.Tensor | None = None):
        self.sizes.append(tuple(image.shape))
        return super().__call__(image, normals)


def test_large_images_run_at_a_bounded_resolution_and_keep_sharp_albedo() -> None:
    height, width = 256, 512
    albedo_true = torch.full((1, 3, height, width), 0.2)
    albedo_true[..., width // 2 + 3:] = 0.8  # a paint edge between two pixels
    y = torch.linspace(0.4, 1.0, height).view(1, 1, height, 1)
    image = linear_to_srgb(albedo_true * y)
    spy, decomposer = SpyDepth(with_K=True), SpyDecomposer()
    scene = estimate(image, depth=spy, intrinsics=decomposer, max_side=128)
    # Twice (the image and its mirror), both at the working resolution.
    assert spy.sizes == [(1, 3, 64, 128)] * 2 and decomposer.sizes == [(1, 3, 64, 128)]
    assert scene.size == (height, width) and scene.albedo.shape == (1, 3, height, width)
    # The estimator's K (75 degrees at 64x128) is carried to full resolution.
    assert float(fov_from_intrinsics(scene.K, width)) == pytest.approx(75.0, abs=1e-3)
    # The albedo is recomputed at full resolution: the edge is a one-pixel step, not the 4-pixel
    # ramp an upsampled working-resolution albedo would have.
    edge = width // 2 + 3
    log_row = scene.albedo[0, 0, height // 2, edge - 8: edge + 8].log()
    steps = log_row.diff().abs()
    assert int(steps.argmax()) == 7  # between edge - 1 and edge
    assert float(steps.max()) > 0.8 * float((log_row[-1] - log_row[0]).abs())
    far_left = scene.albedo[0, 0, :, : edge - 8]
    assert float(far_left.std() / far_left.mean()) < 0.02  # flat paint stays flat

    given = torch.rand(1, 1, height, width, generator=torch.Generator().manual_seed(1)) + 2.0
    decomposer = SpyDecomposer()
    scene = estimate(image, depth=given, intrinsics=decomposer, max_side=128)
    assert decomposer.sizes == [(1, 3, 64, 128)]
    torch.testing.assert_close(scene.depth, given)  # given depth stays at full resolution


def test_estimator_normals_are_used_and_user_K_wins() -> None:
    tilted = torch.tensor([0.0, 0.6, -0.8]).view(1, 3, 1, 1)
    image = torch.rand(1, 3, 24, 32, generator=torch.Generator().manual_seed(2))
    scene = estimate(image, depth=SpyDepth(with_K=True, normals=tilted), intrinsics=FAST,
                     fov_deg=30.0)
    torch.testing.assert_close(scene.normals, tilted.expand(1, 3, 24, 32))
    assert float(fov_from_intrinsics(scene.K, 32)) == pytest.approx(30.0)
    scene = estimate(image, depth=SpyDepth(), intrinsics=FAST)  # nothing known: the default
    assert float(fov_from_intrinsics(scene.K, 32)) == pytest.approx(60.0)


def test_the_default_depth_names_the_alternatives(monkeypatch: pytest.MonkeyPatch) -> None:
    assert api.DEFAULT_DEPTH_ESTIMATOR == "bundled" and api.DEFAULT_DECOMPOSER == "bundled"
    registry = dict(base._DEPTH_ESTIMATORS)
    registry["unshipped"] = "physlit_aug.estimators.unshipped_module:Net"
    monkeypatch.setattr(base, "_DEPTH_ESTIMATORS", registry)
    monkeypatch.setattr(api, "DEFAULT_DEPTH_ESTIMATOR", "unshipped")
    with pytest.raises(EstimatorNotAvailableError, match=r"depth=.*GivenDepth.*midas:.*hf:"):
        estimate(torch.rand(3, 32, 32))


@pytest.mark.parametrize(
    ("image", "kwargs", "error", "match"),
    [
        (torch.rand(3, 8, 40), {}, ValueError, "at least 16"),
        (torch.rand(1, 4, 32, 32), {}, ValueError, "3 channels"),
        (torch.rand(3, 32, 32) * 2, {}, ValueError, r"must lie in \[0, 1\]"),
        (torch.rand(3, 32, 32), {"dtype": torch.float16}, TypeError, "storage_dtype"),
        (torch.rand(3, 32, 32), {"storage_dtype": torch.int8}, TypeError, "storage_dtype"),
        (torch.rand(3, 32, 32), {"K": torch.eye(3), "fov_deg": 50.0}, ValueError, "not both"),
        (torch.rand(3, 32, 32), {"max_side": 4}, ValueError, "max_side"),
        (torch.rand(3, 32, 32), {"depth": torch.ones(1, 1, 16, 16)}, ValueError, "resize the"),
        (torch.rand(2, 3, 32, 32), {"depth": torch.ones(3, 1, 32, 32)}, ValueError, "batch"),
        (torch.rand(3, 32, 32), {"depth": 3.0}, TypeError, "depth estimator"),
    ],
)
def test_bad_arguments_are_named(image: torch.Tensor, kwargs: dict, error: type,
                                 match: str) -> None:
    kwargs.setdefault("depth", torch.ones(1, 1, *image.shape[-2:]))
    with pytest.raises(error, match=match):
        estimate(image, intrinsics=FAST, **kwargs)


def test_working_size() -> None:
    assert working_size(4000, 3000) == (512, 384)
    assert working_size(100, 80) == (100, 80)
    assert working_size(16, 2048, max_side=512) == (16, 2048)  # the short side is kept >= 16


def test_depth_holes_reach_the_scene_mask() -> None:
    depth, K, normal = plane_scene(32, 32)
    holey = depth.clone()
    holey[..., 10:12, 20:23] = 0.0
    image = render(normal.view(1, 3, 1, 1).expand(1, 3, 32, 32), checker_albedo(32, 32))
    scene = estimate(image, depth=GivenDepth(holey, K=K, holes="fill"), intrinsics=FAST,
                     device="cpu")
    assert scene.mask is not None and int((~scene.mask).sum()) == 6
    assert not bool(scene.mask[..., 10:12, 20:23].any())
    assert scene.device == torch.device("cpu")


def test_named_estimators_are_built_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """estimate() given names builds each estimator once (building reads weights), and
    registering a name again builds the new one."""
    monkeypatch.setattr(base, "_DEPTH_ESTIMATORS", dict(base._DEPTH_ESTIMATORS))
    monkeypatch.setattr(base, "_DECOMPOSERS", dict(base._DECOMPOSERS))
    built = []

    class Flat:
        identity = "flat-count-test"

        def __call__(self, image: torch.Tensor) -> DepthPrediction:
            return DepthPrediction(depth=torch.full_like(image[:, :1], 2.0))

    def depth_factory() -> Flat:
        built.append("depth")
        return Flat()

    def decomposer_factory() -> RetinexDecomposer:
        built.append("intrinsics")
        return FAST

    base.register_depth_estimator("count_test", depth_factory)
    base.register_decomposer("count_test", decomposer_factory)
    image = torch.rand(3, 24, 32)
    for _ in range(3):
        estimate(image, depth="count_test", intrinsics="count_test", mirror=False)
    assert built == ["depth", "intrinsics"]
    base.register_depth_estimator("count_test", depth_factory)
    estimate(image, depth="count_test", intrinsics="count_test", mirror=False)
    assert built == ["depth", "intrinsics", "depth"]


def test_a_known_camera_reaches_an_estimator_that_takes_it() -> None:
    """estimate(K=...) hands the working-resolution intrinsics (and the mirror's) to a depth
    estimator with takes_camera; without a known camera it is called with the image alone."""
    seen: list[torch.Tensor | None] = []

    class Recording:
        identity = "recording-test"
        takes_camera = True

        def __call__(self, image: torch.Tensor, K: torch.Tensor | None = None) -> DepthPrediction:
            seen.append(K)
            return DepthPrediction(depth=torch.full_like(image[:, :1], 2.0))

    image = torch.rand(1, 3, 64, 96)
    K = intrinsics_from_fov(70.0, 64, 96)
    estimate(image, depth=Recording(), intrinsics=FAST, K=K, max_side=48)
    assert len(seen) == 2 and all(k is not None for k in seen)
    work_K = resize_intrinsics(K, (64, 96), working_size(64, 96, 48))
    torch.testing.assert_close(seen[0], work_K)
    width = working_size(64, 96, 48)[1]
    torch.testing.assert_close(seen[1][:, 0, 2], (width - 1) - work_K[:, 0, 2])
    seen.clear()
    estimate(image, depth=Recording(), intrinsics=FAST, max_side=48)
    assert seen == [None, None]
