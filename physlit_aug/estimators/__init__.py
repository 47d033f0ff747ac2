"""Scene estimation from images: depth, normals and intrinsic decomposition.

``estimate(image, depth=..., intrinsics=...)`` returns a :class:`~physlit_aug.SceneEstimate`.
Depth comes from a :class:`DepthEstimator` (``GivenDepth``, ``MiDaSDepth``, ``HFDepth``, the
bundled network once it ships), albedo and shading from an :class:`IntrinsicDecomposer`
(``RetinexDecomposer``). Optional dependencies (``transformers``) are imported only when used.
"""

from physlit_aug.estimators.api import (
    DEFAULT_DECOMPOSER,
    DEFAULT_DEPTH_ESTIMATOR,
    DEFAULT_MAX_SIDE,
    MIN_IMAGE_SIDE,
    estimate,
)
from physlit_aug.estimators.base import (
    DepthEstimator,
    DepthPrediction,
    EstimatorNotAvailableError,
    IntrinsicDecomposer,
    available_decomposers,
    available_depth_estimators,
    get_decomposer,
    get_depth_estimator,
    register_decomposer,
    register_depth_estimator,
)
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.estimators.hf import HFDepth
from physlit_aug.estimators.midas import MiDaSDepth
from physlit_aug.estimators.retinex import RetinexDecomposer

__all__ = [
    "DEFAULT_DECOMPOSER",
    "DEFAULT_DEPTH_ESTIMATOR",
    "DEFAULT_MAX_SIDE",
    "MIN_IMAGE_SIDE",
    "DepthEstimator",
    "DepthPrediction",
    "EstimatorNotAvailableError",
    "GivenDepth",
    "HFDepth",
    "IntrinsicDecomposer",
    "MiDaSDepth",
    "RetinexDecomposer",
    "available_decomposers",
    "available_depth_estimators",
    "estimate",
    "get_decomposer",
    "get_depth_estimator",
    "register_decomposer",
    "register_depth_estimator",
]
