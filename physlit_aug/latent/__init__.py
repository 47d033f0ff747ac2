"""The latent path: a StyleGAN2 generator, safe checkpoint loaders, direction banks, inversion.

``G = load_generator(path)`` reads stylegan2-ada-pytorch ``.pkl`` snapshots (without executing
pickled code), rosinality ``.pt`` checkpoints and our ``.safetensors`` + ``.json``; with no path
it loads the embedded generator. ``DirectionBank`` edits ``ws = G.mapping(z)`` toward a lighting
(``bank.apply(ws, lighting, alpha)``) and ``invert(image, G)`` brings in-domain photos to W+.
"""

from physlit_aug.latent.directions import DirectionBank, generator_identity
from physlit_aug.latent.inversion import VGGPerceptualLoss, invert, multiscale_ssim_loss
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
    "load_generator",
    "multiscale_ssim_loss",
    "save_generator",
    "to_unit_range",
]
