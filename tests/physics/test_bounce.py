"""The first diffuse bounce of added light (physlit_aug.physics.bounce) against a quadrature of
the radiosity integral over the same surfaces, and where it must add nothing."""

import dataclasses
import math

import torch

import physlit_aug as pa
from physlit_aug.physics.bounce import RESIZE_ABOVE_PIXELS, WORKING_SIDE, Bounce
from physlit_aug.physics.geometry import depth_to_points, intrinsics_from_fov
from physlit_aug.physics.lights import DirectionalLights, Lighting
from physlit_aug.physics.scene import SceneEstimate

SIZE = 64
WALL_Z, FLOOR_Y = 3.0, 1.0  # camera frame: x right, y down, z forward


def corner(size: int = SIZE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A wall at z = 3 facing the camera and a floor at y = 1 (below the camera) meeting it:
    depth, normals, K."""
    K = intrinsics_from_fov(60.0, size, size, dtype=torch.float64)
    v, _ = torch.meshgrid(torch.arange(size, dtype=torch.float64),
                          torch.arange(size, dtype=torch.float64), indexing="ij")
    ry = (v - K[0, 1, 2]) / K[0, 1, 1]
    floor = (ry > 0) & (FLOOR_Y / ry.clamp_min(1e-9) < WALL_Z)
    depth = torch.where(floor, FLOOR_Y / ry.clamp_min(1e-9), torch.full_like(ry, WALL_Z))
    normals = torch.zeros(1, 3, size, size, dtype=torch.float64)
    normals[0, 1][floor] = -1.0
    normals[0, 2][~floor] = -1.0
    return depth[None, None], normals, K


def corner_scene(size: int = SIZE, mask: torch.Tensor | None = None) -> SceneEstimate:
    """The corner as a scene of albedo 0.5."""
    depth, normals, K = corner(size)
    return SceneEstimate(depth=depth, normals=normals,
                         albedo=torch.full((1, 3, size, size), 0.5, dtype=torch.float64),
                         shading=torch.ones(1, 1, size, size, dtype=torch.float64), K=K,
                         mask=mask)


def wall_lamp() -> Lighting:
    """A sun behind the camera, shining along +z: it lights the wall (irradiance pi: shading 1)
    and grazes the floor (none)."""
    return Lighting(sh=torch.zeros(1, 9, 3, dtype=torch.float64),
                    directional_lights=DirectionalLights(
                        torch.tensor([[[0.0, 0.0, -1.0]]], dtype=torch.float64),
                        torch.full((1, 1, 3), math.pi, dtype=torch.float64)))


def quadrature(point: torch.Tensor, K: torch.Tensor, radiance: float, steps: int = 1500) -> float:
    """Bounce shading at a floor point from the visible part of the wall (uniform radiance):
    ``(1 / pi) * integral of L cos_x cos_y / r^2 dA``, midpoint rule over the wall rectangle the
    camera sees."""
    half = (SIZE / 2) / K[0, 0, 0].item() * WALL_Z  # the frame's edges on the wall
    top = (-0.5 - K[0, 1, 2].item()) / K[0, 1, 1].item() * WALL_Z
    xs = -half + (torch.arange(steps, dtype=torch.float64) + 0.5) * (2 * half / steps)
    ys = top + (torch.arange(steps, dtype=torch.float64) + 0.5) * ((FLOOR_Y - top) / steps)
    x, y = torch.meshgrid(xs, ys, indexing="ij")
    dx, dy, dz = x - point[0], y - point[1], WALL_Z - point[2]
    r2 = dx * dx + dy * dy + dz * dz
    cos_floor = -dy / r2.sqrt()  # floor normal (0, -1, 0)
    cos_wall = dz / r2.sqrt()  # wall normal (0, 0, -1), toward the point
    cell = (2 * half / steps) * ((FLOOR_Y - top) / steps)
    integral = (radiance * cos_floor * cos_wall / r2).sum() * cell
    return float(integral) / math.pi


def test_the_bounce_from_a_lit_wall_onto_the_floor_matches_the_radiosity_integral() -> None:
    scene = corner_scene()
    points, normals, K = depth_to_points(scene.depth, scene.K), scene.normals, scene.K
    shading = Bounce.of(scene, wall_lamp()).shading()
    floor_rows = [int(r) for r in torch.nonzero(normals[0, 1, :, SIZE // 2] < 0)[:, 0]]
    checked = 0
    for row in floor_rows[2:-2]:  # away from the corner and the frame's edge
        point = points[0, :, row, SIZE // 2]
        expected = quadrature(point, K, radiance=0.5 * 1.0)  # albedo x the wall's shading
        assert abs(float(shading[0, 0, row, SIZE // 2]) / expected - 1.0) < 0.06, row
        checked += 1
    assert checked >= 5
    # The wall far from the corner receives next to nothing (the floor is not lit; only the
    # patches that straddle the corner are), and no channel differs.
    top = float(shading[0, 0, :20].abs().max())
    assert top < 0.01 * float(shading[0, 0, floor_rows].max())
    torch.testing.assert_close(shading[:, 0], shading[:, 2])


def test_no_light_no_surface_no_bounce() -> None:
    scene = corner_scene()
    dark = Lighting(sh=torch.ones(1, 9, 3, dtype=torch.float64))  # SH only: already bounced
    assert float(Bounce.of(scene, dark).shading().abs().max()) == 0.0
    surface = torch.ones(1, 1, SIZE, SIZE, dtype=torch.bool)
    surface[:, :, : SIZE // 2] = False  # the upper wall is sky: it reflects nothing
    lit = Bounce.of(scene, wall_lamp()).shading()
    masked = Bounce.of(corner_scene(mask=surface), wall_lamp()).shading()
    assert float(masked[:, :, : SIZE // 2].abs().max()) == 0.0
    floor = scene.normals[0, 1] < 0
    assert bool((masked[0, 0][floor] < lit[0, 0][floor]).all())


def test_a_large_image_gets_the_bounce_of_its_reduced_maps() -> None:
    """Bounce area-averages maps above RESIZE_ABOVE_PIXELS to its working side: a 5x larger
    rendering of the same corner gets the added light of the working-size one, up to the
    resampling."""
    results = []
    for size in (WORKING_SIDE, 5 * WORKING_SIDE):
        scene = corner_scene(size)
        image = torch.full((1, 3, size, size), 0.2, dtype=torch.float64)
        out = Bounce.of(scene, wall_lamp()).add_srgb(image)
        change = pa.physics.color.srgb_to_linear(out) - pa.physics.color.srgb_to_linear(image)
        results.append(torch.nn.functional.interpolate(change, size=(16, 16), mode="area"))
    assert (5 * WORKING_SIDE) ** 2 > RESIZE_ABOVE_PIXELS >= WORKING_SIDE ** 2
    assert float(results[0].max()) > 0.01
    torch.testing.assert_close(results[1], results[0], atol=0.004, rtol=0.1)


def test_physics_relight_adds_the_bounce_last_and_keeps_the_sky() -> None:
    """PhysicsRelight eager and compiled: a lamp's relight is brighter with the bounce than
    without, by the Bounce of the same draw added to the fallback's output; the sky rows keep
    the input bit for bit."""
    from physlit_aug import transforms
    from physlit_aug.estimators.base import DepthPrediction
    from physlit_aug.estimators.retinex import RetinexDecomposer

    class CornerWithSky:
        """The wall-and-floor corner, its top rows sky (normals from the depth)."""

        identity = "corner-with-sky-test"

        def __call__(self, image: torch.Tensor) -> DepthPrediction:
            b, _, h, w = image.shape
            mask = torch.ones(b, 1, h, w, dtype=torch.bool)
            mask[:, :, :6] = False
            depth = corner(h)[0].float().expand(b, 1, h, w)
            return DepthPrediction(depth=depth, mask=mask)

    image = torch.full((2, 3, SIZE, SIZE), 0.3)
    scene = pa.estimate(image, depth=CornerWithSky(), fov_deg=60.0,
                        intrinsics=RetinexDecomposer(iterations=10), mirror=False)
    for compiled in (False, True):
        transform = pa.PhysicsRelight(severity=5, seed=3, auto_exposure=False, compiled=compiled)
        params = transform.make_params(scene)
        params = dataclasses.replace(params, lamp_on=torch.ones(2, dtype=torch.bool),
                                     applied=torch.ones(2, dtype=torch.bool))
        out = transform.transform(image, scene, params)
        assert torch.equal(out[:, :, :6], image[:, :, :6]), compiled
        original = transforms.add_bounce
        try:
            transforms.add_bounce = lambda context, relit, lighting, vis: relit
            without = transform.transform(image, scene, params)
        finally:
            transforms.add_bounce = original
        assert bool((out[:, :, 6:] >= without[:, :, 6:] - 1e-6).all()), compiled
        assert float((out - without).mean()) > 1e-4, compiled


def test_a_scene_bounce_serves_every_draw_and_large_batches_form_factors_per_draw(
        monkeypatch) -> None:
    """SceneBounce (patches and form factors, once per scene) gives each draw's Bounce.of; a
    batch above FORM_FACTORS_KEPT forms them per draw in chunks, to the same shading; the
    transform's context builds it at the first lit draw and keeps it."""
    from physlit_aug.physics import bounce as module

    scene = corner_scene()
    setup = module.SceneBounce.of(scene)
    assert setup.geometry.form is not None
    dimmer = wall_lamp()
    dimmer = dataclasses.replace(dimmer, directional_lights=DirectionalLights(
        dimmer.directional_lights.direction, dimmer.directional_lights.irradiance * 0.25))
    for lights in (wall_lamp(), dimmer):
        torch.testing.assert_close(setup.bounce(lights).shading(),
                                   Bounce.of(scene, lights).shading())
    monkeypatch.setattr(module, "FORM_FACTORS_KEPT", 0)
    monkeypatch.setattr(module, "PAIRS_PER_CHUNK", 1)  # one image per chunk
    batch = dataclasses.replace(scene, **{k: v.expand(2, *v.shape[1:]) for k, v in
                                          scene.tensors().items() if v is not None})
    chunked = module.SceneBounce.of(batch)
    assert chunked.geometry.form is None
    lights = Lighting(sh=torch.zeros(2, 9, 3, dtype=torch.float64),
                      directional_lights=DirectionalLights(
                          wall_lamp().directional_lights.direction.expand(2, 1, 3),
                          wall_lamp().directional_lights.irradiance.expand(2, 1, 3)))
    torch.testing.assert_close(chunked.bounce(lights).shading()[1],
                               setup.bounce(wall_lamp()).shading()[0])

    image = torch.full((1, 3, SIZE, SIZE), 0.3)
    transform = pa.PhysicsRelight(severity=5, seed=0)
    scene32 = pa.estimate(image, depth=corner(SIZE)[0].float(), fov_deg=60.0, mirror=False)
    context = transform.prepare(image, scene32)
    params = transform.make_params(scene32, context=context)
    params = dataclasses.replace(params, lamp_on=torch.ones(1, dtype=torch.bool),
                                 applied=torch.ones(1, dtype=torch.bool))
    transform.transform(image, scene32, params, context=context)
    kept = context.scene_bounce(torch.float32)
    transform.transform(image, scene32, params, context=context)
    assert context.scene_bounce(torch.float32) is kept
