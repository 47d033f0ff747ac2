"""Adapters that put :class:`physlit_aug.transforms.PhysicsRelight` into other libraries' pipelines.

* :mod:`physlit_aug.adapters.torchvision`: ``PhysicsRelight``, a ``torchvision.transforms.v2``
  transform, and ``Depth``, a mask-like ``tv_tensor`` that geometric v2 transforms keep aligned
  with the image.
* :mod:`physlit_aug.adapters.albumentations`: ``PhysicsRelight``, an albumentations
  ``ImageOnlyTransform`` (seeded by ``A.Compose(seed=...)``, exact under ``A.ReplayCompose``,
  with an optional ``depth`` target).

Each adapter module imports its library when it is imported itself; importing this package (or
:mod:`physlit_aug`) imports neither, so neither library is loaded unless it is used.
"""

__all__: list[str] = []
