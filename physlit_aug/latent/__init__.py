"""The latent path: a StyleGAN2 generator, safe checkpoint loaders, direction banks, inversion.

``G = load_generator(path)`` reads stylegan2-ada-pytorch ``.pkl`` snapshots (without executing
pickled code), rosinality ``.pt`` checkpoints and our ``.safetensors`` + ``.json``; with no path
it loads the embedded generator. ``DirectionBank`` edits ``ws = G.mapping(z)`` by a lighting
(``bank.apply(ws, bank.condition_of(target, own, centre), alpha)``: the target SH, the change of
the whole lighting for a ``"change"`` bank, or that change and where a physics relighting changes
the image for a ``"shading"`` bank, ``condition_of(..., image=, relit=)``) and
``invert(image, G)`` brings in-domain photos to W+.
"""

from physlit_aug.latent.directions import (
    DirectionBank,
    generator_identity,
    lighting_change,
    scene_centre,
    shading_change,
)
from physlit_aug.latent.inversion import LPIPS, VGGPerceptualLoss, invert, multiscale_ssim_loss
from physlit_aug.latent.loaders import (
    CheckpointError,
    UnsafeCheckpointError,
    load_generator,
    save_generator,
)
from physlit_aug.latent.stylegan2 import (
    Generator,
    MappingNetwork,
    SynthesisNetwork,
    from_unit_range,
    to_unit_range,
)

__all__ = [
    "LPIPS",
    "CheckpointError",
    "DirectionBank",
    "Generator",
    "MappingNetwork",
    "SynthesisNetwork",
    "UnsafeCheckpointError",
    "VGGPerceptualLoss",
    "from_unit_range",
    "generator_identity",
    "invert",
    "lighting_change",
    "load_generator",
    "multiscale_ssim_loss",
    "save_generator",
    "scene_centre",
    "shading_change",
    "to_unit_range",
]
