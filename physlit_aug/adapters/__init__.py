"""Adapters that put :class:`physlit_aug.transforms.PhysicsRelight` into other libraries' pipelines.

* :mod:`physlit_aug.adapters.torchvision`: ``PhysicsRelight``, a ``torchvision.transforms.v2``
  transform, and ``Depth``, a mask-like ``tv_tensor`` that geometric v2 transforms keep aligned
  with the image.
* :mod:`physlit_aug.adapters.albumentations`: ``PhysicsRelight``, an albumentations
  ``ImageOnlyTransform`` (seeded by ``A.Compose(seed=...)``, exact under ``A.ReplayCompose``,
  with an optional ``depth`` target).
* :mod:`physlit_aug.adapters.kornia`: ``PhysicsRelight``, a kornia ``AugmentationBase2D`` for
  batches on the device (inside ``AugmentationSequential``; masks, boxes and keypoints pass
  untouched; replayable parameters).

All of them, and the core transform, validate their arguments with one
:class:`~physlit_aug.config.RelightConfig` (the same errors everywhere).

Each adapter module imports its library when it is imported itself; importing this package (or
:mod:`physlit_aug`) imports none of them, so no library is loaded unless it is used.
"""

__all__: list[str] = []
