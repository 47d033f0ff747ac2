"""The exact ground truth of a relighting draw: procedural rooms rendered under their own
lighting changed by a :class:`~physlit_aug.lighting.RelightParams`.

This composes the ground-truth renderer (:mod:`physlit_aug.scenes`) with the augmentation's
prior (:mod:`physlit_aug.lighting`), which stay independent of each other; benchmarks and
figures compare :class:`~physlit_aug.PhysicsRelight` against it.
"""

from __future__ import annotations

from physlit_aug.lighting import RelightParams, auto_expose, mean_sh_basis, relit_lighting
from physlit_aug.physics.exposure import MeterGrid
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes.layout import RoomBatch
from physlit_aug.scenes.lighting import scale_lighting
from physlit_aug.scenes.render import RoomRender, lights_on, render_room


def render_relit(rooms: RoomBatch, original: RoomRender, params: RelightParams) -> RoomRender:
    """The exact render of ``rooms`` under their rendered lighting changed by ``params``: the
    ground truth of a :class:`~physlit_aug.PhysicsRelight` draw applied to ``original``.

    The draw's rotation, exposure, colour temperature and ambient act on the rendered SH
    environment and its lamp and sun are added (:func:`~physlit_aug.lighting.relit_lighting`,
    re-metered over the true normals); the camera re-exposes as the transform's does, metering
    the true materials (:func:`~physlit_aug.lighting.auto_expose`); shadows are the renderer's
    ray-traced ones (a sun only enters through the window).

    Raises:
        ValueError: ``original`` has a lamp or the sun on. The transform's new lighting keeps only
            the environment of an image's own lighting, so the draw is defined for renders lit
            by their environment alone (the ``overcast`` preset).
    """
    if bool(lights_on(original.lighting).any()):
        raise ValueError("render_relit needs a render lit by its environment alone (lamps and "
                         "sun off, e.g. the 'overcast' preset)")
    scene, exposure = original.image_scene, original.exposure
    light = Lighting(sh=original.lighting.sh * exposure[:, None, None])  # in image units
    meter = MeterGrid(normals=scene.normals, albedo=scene.albedo,
                      points=depth_to_points(scene.depth, scene.K))
    new = auto_expose(relit_lighting(light, params, mean_sh_basis(scene)), light, params, meter)
    return render_room(rooms, scale_lighting(new, 1.0 / exposure), exposure=exposure,
                       geometry=original.geometry)
