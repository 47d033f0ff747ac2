"""Order-2 real spherical harmonics for diffuse lighting: basis, irradiance, projection, rotation.

Basis and ordering (DESIGN.md): real SH without the Condon-Shortley phase, Sloan's constants,
coefficients ordered ``(0,0),(1,-1),(1,0),(1,1),(2,-2),(2,-1),(2,0),(2,1),(2,2)``::

    Y00  = 0.282095
    Y1-1 = 0.488603 y        Y10  = 0.488603 z        Y11 = 0.488603 x
    Y2-2 = 1.092548 x y      Y2-1 = 1.092548 y z      Y20 = 0.315392 (3 z^2 - 1)
    Y21  = 1.092548 x z      Y22  = 0.546274 (x^2 - y^2)

for unit directions ``(x, y, z)`` in the camera frame (OpenCV: x right, y down, z forward). An
environment is stored as the projection ``L_lm = integral L(w) Y_lm(w) dw`` of incident radiance,
``(B,9,C)``; the irradiance of a surface with normal ``n`` is
``E(n) = sum_l A_l sum_m L_lm Y_lm(n)`` with ``A = (pi, 2 pi/3, pi/4)``, the (scaled) SH
coefficients of the clamped cosine ``max(0, n.w)``; exact for band-limited environments
(Ramamoorthi & Hanrahan 2001).

References:
    R. Ramamoorthi and P. Hanrahan, "An efficient representation for irradiance environment maps",
    SIGGRAPH 2001.
    P.-P. Sloan, "Stupid spherical harmonics (SH) tricks", Game Developers Conference 2008.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from physlit_aug.physics.compiling import constant

SH_COEFFICIENTS = 9

# Normalisation constants of the real SH basis (the exact values behind Sloan's 6-digit ones).
SH_C00 = 0.5 * math.sqrt(1.0 / math.pi)  # 0.282095
SH_C1 = math.sqrt(3.0 / (4.0 * math.pi))  # 0.488603
SH_C2 = 0.5 * math.sqrt(15.0 / math.pi)  # 1.092548, for xy, yz, xz
SH_C20 = 0.25 * math.sqrt(5.0 / math.pi)  # 0.315392, for 3 z^2 - 1
SH_C22 = 0.25 * math.sqrt(15.0 / math.pi)  # 0.546274, for x^2 - y^2

# SH coefficients of the clamped cosine per band, divided by sqrt(4 pi / (2l + 1)): E = A_l L_lm.
SH_ZONAL_A = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)

# Band l of each of the 9 coefficients.
SH_BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)

# The band-1 functions are (y, z, x): this permutation maps a direction onto them.
_BAND1_AXES = (1, 2, 0)

# The golden ratio; the 12 vertices of the icosahedron (0, +-1, +-phi) and cyclic permutations
# form a spherical 5-design: averaging any polynomial of degree <= 5 over them equals its mean over
# the sphere (Delsarte, Goethals & Seidel 1977). Products of two band-2 functions have degree 4.
_GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
_ICOSAHEDRON = tuple(
    tuple(v[(i + k) % 3] for i in range(3))
    for k in range(3)
    for v in ((0.0, s1, s2 * _GOLDEN) for s1 in (1.0, -1.0) for s2 in (1.0, -1.0))
)


def _per_coefficient(values: tuple[float, ...], like: Tensor) -> Tensor:
    """``(9,)`` tensor of a per-band constant, in the dtype and device of ``like``."""
    return torch.tensor([values[band] for band in SH_BAND], dtype=like.dtype, device=like.device)


def sh_basis(directions: Tensor, dim: int = -1) -> Tensor:
    """Evaluate the 9 real SH basis functions of bands 0-2 at unit directions.

    Args:
        directions: ``(..., 3)`` unit vectors ``(x, y, z)`` (the components along ``dim``).
        dim: the dimension holding the components; the 9 values replace it.

    Returns:
        ``(..., 9)`` basis values in the DESIGN order, dtype and device of ``directions``.

    Shape:
        ``(..., 3) -> (..., 9)`` (``dim=1``: ``(B,3,N) -> (B,9,N)``, channel-first maps).

    Reference:
        P.-P. Sloan, "Stupid spherical harmonics (SH) tricks", GDC 2008.

    Example:
        >>> [round(v, 6) for v in sh_basis(torch.tensor([0.0, 0.0, 1.0])).tolist()[:3]]
        [0.282095, 0.0, 0.488603]
    """
    return torch.stack(sh_basis_terms(*directions.unbind(dim=dim)), dim=dim)


def sh_basis_terms(x: Tensor, y: Tensor, z: Tensor) -> list[Tensor]:
    """The 9 basis values of :func:`sh_basis` as separate tensors, from the components.

    For code that consumes the terms one by one (``torch.compile`` then never materialises the
    stacked basis).
    """
    return [
        torch.full_like(x, SH_C00),
        SH_C1 * y,
        SH_C1 * z,
        SH_C1 * x,
        SH_C2 * x * y,
        SH_C2 * y * z,
        SH_C20 * (3.0 * z * z - 1.0),
        SH_C2 * x * z,
        SH_C22 * (x * x - y * y),
    ]


def sh_irradiance(normals: Tensor, sh: Tensor) -> Tensor:
    """Irradiance ``E(n) = sum_l A_l sum_m L_lm Y_lm(n)`` of an SH radiance environment.

    Exact for environments limited to bands 0-2; for general ones it is the order-2 approximation
    of Ramamoorthi & Hanrahan (2001), whose worst case, a single distant light, is off by at most
    3/32 of its irradiance (see :func:`sh_project_directional`). Diffuse radiance is
    ``albedo * E / pi``.

    Args:
        normals: ``(B,3,H,W)`` unit surface normals.
        sh: ``(B,9,C)`` radiance coefficients (a batch of 1 broadcasts).

    Returns:
        ``(B,C,H,W)`` irradiance.

    Shape:
        ``(B,3,H,W), (B,9,C) -> (B,C,H,W)``.

    Reference:
        R. Ramamoorthi and P. Hanrahan, "An efficient representation for irradiance environment
        maps", SIGGRAPH 2001.

    Example:
        >>> normals = torch.zeros(1, 3, 2, 2); normals[:, 2] = -1
        >>> sh = torch.zeros(1, 9, 3); sh[:, 0] = 2 * math.pi ** 0.5  # constant radiance 1
        >>> (sh_irradiance(normals, sh)[0, :, 0, 0] / math.pi).round(decimals=5)
        tensor([1., 1., 1.])
    """
    batch, _, height, width = normals.shape
    basis = sh_basis(normals.movedim(1, -1)).reshape(batch, height * width, SH_COEFFICIENTS)
    weighted = sh * _per_coefficient(SH_ZONAL_A, sh)[:, None]
    irradiance = torch.matmul(basis, weighted)  # (B, H*W, C)
    return irradiance.transpose(1, 2).reshape(irradiance.shape[0], -1, height, width)


def sh_project_directional(direction: Tensor, irradiance: Tensor) -> Tensor:
    """SH of a distant (delta) light: ``L_lm = irradiance * Y_lm(d)``.

    The light ``L(w) = irradiance * delta(w - d)`` delivers ``irradiance * max(0, n.d)``; its
    band-limited irradiance through :func:`sh_irradiance` is the order-2 clamped cosine
    ``irradiance * (1/4 + t/2 + 5/16 (3 t^2 - 1)/2)``, ``t = n.d``, which is off by at most
    ``3/32 * irradiance`` (at ``t = 0``) and by ``1/16 * irradiance`` facing the light.

    Args:
        direction: ``(B,3)`` unit vectors from the surface toward the light.
        irradiance: ``(B,C)`` irradiance on a surface facing the light.

    Returns:
        ``(B,9,C)`` radiance coefficients.

    Shape:
        ``(B,3), (B,C) -> (B,9,C)``.

    Reference:
        P.-P. Sloan, "Stupid spherical harmonics (SH) tricks", GDC 2008, section "Directional
        lights" (projection of a delta function).

    Example:
        >>> sh = sh_project_directional(torch.tensor([[0.0, -1.0, 0.0]]), torch.ones(1, 3))
        >>> sh.shape
        torch.Size([1, 9, 3])
    """
    return sh_basis(direction)[..., :, None] * irradiance[..., None, :]


def sh_project_disk(direction: Tensor, half_angle_rad: Tensor, radiance: Tensor) -> Tensor:
    """SH of a uniform disk (cone) light: radiance inside a cone of half angle ``alpha``.

    By the Funk-Hecke theorem a function of ``w.d`` only has coefficients
    ``L_lm = 2 pi integral_{cos alpha}^1 P_l(t) dt * Y_lm(d)``, with the Legendre integrals
    ``1 - c``, ``(1 - c^2)/2`` and ``c (1 - c^2)/2`` for ``l = 0, 1, 2`` and ``c = cos alpha``.
    For a small cone this tends to :func:`sh_project_directional` with
    ``irradiance = radiance * solid_angle``, ``solid_angle = 2 pi (1 - c)``.

    Args:
        direction: ``(B,3)`` unit vectors toward the centre of the disk.
        half_angle_rad: ``(B,)`` half angle of the cone in radians, in ``[0, pi]``.
        radiance: ``(B,C)`` radiance inside the cone.

    Returns:
        ``(B,9,C)`` radiance coefficients.

    Shape:
        ``(B,3), (B,), (B,C) -> (B,9,C)``.

    Reference:
        R. Ramamoorthi and P. Hanrahan, "A signal-processing framework for inverse rendering",
        SIGGRAPH 2001 (Funk-Hecke for zonal functions); Sloan 2008 (zonal harmonics rotation).

    Example:
        >>> sh = sh_project_disk(torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([math.pi]),
        ...                      torch.ones(1, 1))  # the whole sphere: L00 = 4 pi Y00
        >>> round(float(sh[0, 0, 0]), 6), round(4 * math.pi * SH_C00, 6)
        (3.544908, 3.544908)
    """
    c = torch.cos(half_angle_rad)
    legendre_integrals = torch.stack([1.0 - c, 0.5 * (1.0 - c * c), 0.5 * c * (1.0 - c * c)], -1)
    zonal = 2.0 * math.pi * legendre_integrals[..., list(SH_BAND)]
    return (zonal * sh_basis(direction))[..., :, None] * radiance[..., None, :]


def equirect_directions(height: int, width: int, device: torch.device | str | None = None,
                        dtype: torch.dtype | None = None) -> Tensor:
    """Unit directions of the pixel centres of an equirectangular map, camera frame.

    Row ``r`` is at polar angle ``theta = (r + 0.5) / height * pi`` from UP, which is ``-y`` in the
    camera frame (row 0 is the zenith); column ``c`` is at azimuth
    ``phi = (c + 0.5) / width * 2 pi`` measured from ``+z`` (forward) toward ``+x`` (right); the
    direction is ``(sin theta sin phi, -cos theta, sin theta cos phi)``.

    Args:
        height: rows ``He``.
        width: columns ``We``.
        device: device of the result.
        dtype: dtype of the result (default dtype when None).

    Returns:
        ``(He, We, 3)`` unit directions.

    Shape:
        ``-> (He, We, 3)``.

    Example:
        >>> equirect_directions(4, 8).shape
        torch.Size([4, 8, 3])
    """
    dtype = torch.get_default_dtype() if dtype is None else dtype
    theta = (torch.arange(height, device=device, dtype=dtype) + 0.5) * (math.pi / height)
    phi = (torch.arange(width, device=device, dtype=dtype) + 0.5) * (2.0 * math.pi / width)
    theta, phi = torch.meshgrid(theta, phi, indexing="ij")
    return torch.stack(
        [torch.sin(theta) * torch.sin(phi), -torch.cos(theta), torch.sin(theta) * torch.cos(phi)],
        dim=-1,
    )


def equirect_solid_angles(height: int, width: int, device: torch.device | str | None = None,
                          dtype: torch.dtype | None = None) -> Tensor:
    """Exact solid angle of the pixels of each row of an equirectangular map.

    A pixel of row ``r`` spans ``theta`` in ``[r, r + 1] * pi / height`` and ``2 pi / width`` in
    azimuth, so its solid angle is ``(cos theta_r - cos theta_{r+1}) * 2 pi / width``; the rows sum
    to ``4 pi`` exactly.

    Args:
        height: rows ``He``.
        width: columns ``We``.
        device: device of the result.
        dtype: dtype of the result (default dtype when None).

    Returns:
        ``(He,)`` solid angle of one pixel in each row, steradians.

    Shape:
        ``-> (He,)``.

    Example:
        >>> round(float(equirect_solid_angles(6, 12).sum() * 12 / math.pi), 6)
        4.0
    """
    dtype = torch.get_default_dtype() if dtype is None else dtype
    edges = torch.arange(height + 1, device=device, dtype=dtype) * (math.pi / height)
    cos_edges = torch.cos(edges)
    return (cos_edges[:-1] - cos_edges[1:]) * (2.0 * math.pi / width)


def sh_project_equirect(env: Tensor) -> Tensor:
    """Project an equirectangular radiance map onto the SH basis.

    ``L_lm = sum_pixels L(w_p) Y_lm(w_p) dOmega_p`` with the exact solid angle of each pixel
    (:func:`equirect_solid_angles`) and the directions of :func:`equirect_directions` (row 0 at the
    zenith ``-y``, column 0 just right of forward ``+z``). The azimuthal sum is exact for
    band-limited maps; the polar one has an ``O((pi / He)^2)`` error.

    Args:
        env: ``(B,C,He,We)`` radiance in linear RGB.

    Returns:
        ``(B,9,C)`` radiance coefficients.

    Shape:
        ``(B,C,He,We) -> (B,9,C)``.

    Reference:
        R. Ramamoorthi and P. Hanrahan, "An efficient representation for irradiance environment
        maps", SIGGRAPH 2001 (projection of a latitude-longitude map).

    Example:
        >>> sh = sh_project_equirect(torch.ones(1, 3, 16, 32))  # constant radiance 1
        >>> round(float(sh[0, 0, 0]), 5), round(2 * math.sqrt(math.pi), 5)
        (3.54491, 3.54491)
    """
    batch, channels, height, width = env.shape
    basis = sh_basis(equirect_directions(height, width, env.device, env.dtype))
    solid_angle = equirect_solid_angles(height, width, env.device, env.dtype)
    weighted = (env * solid_angle[:, None]).reshape(batch, channels, height * width)
    return torch.matmul(weighted, basis.reshape(height * width, SH_COEFFICIENTS)).transpose(1, 2)


def sh_fit_regulariser(ridge: float, smoothness: float, like: Tensor) -> Tensor:
    """The ``(9,9)`` diagonal penalty of :func:`sh_fit` on the shading coefficients ``c``:
    ``ridge ||c||^2 + smoothness * mean_sphere |grad S|^2``.

    For ``S = sum_k c_k Y_k`` with orthonormal ``Y_k`` the spherical Laplacian gives
    ``int_sphere |grad S|^2 = sum_k l_k (l_k + 1) c_k^2`` (Green's identity, ``Y_lm`` are its
    eigenfunctions with eigenvalue ``-l(l+1)``), so the mean over the sphere is that sum over
    ``4 pi``: band 0 is free, band 2 costs three times band 1.
    """
    if ridge < 0.0 or smoothness < 0.0:
        raise ValueError(f"ridge and smoothness must be >= 0, got {ridge} and {smoothness}")
    dirichlet = constant(_DIRICHLET_MEAN, like.dtype, like.device)
    return torch.diag(ridge + smoothness * dirichlet)


_DIRICHLET_MEAN = tuple(band * (band + 1) / (4.0 * math.pi) for band in SH_BAND)


def sh_fit(normals: Tensor, shading: Tensor, mask: Tensor | None = None,
           ridge: float = 1e-3, smoothness: float = 0.0) -> Tensor:
    """Least-squares SH environment explaining a diffuse shading map.

    The shading model is ``S(n) = sh_irradiance(n, L) / pi = sum_k c_k Y_k(n)`` with the shading
    coefficients ``c_k = A_l L_k / pi``. Per batch element and channel this solves

        ``min_c 1/n sum_{i in mask} (sum_k c_k Y_k(n_i) - s_i)^2 + ridge ||c||^2
        + smoothness * mean_sphere |grad S|^2``

    by the normal equations (Tikhonov regularisation) and returns ``L_k = pi c_k / A_l``. The data
    term is a mean over the ``n`` selected pixels, so ``ridge`` does not depend on the image size,
    and it is weighed against ``1 / (4 pi) = 0.08``, the mean square of every ``Y_k`` on the
    sphere: with normals covering the sphere uniformly the fit shrinks by ``1 / (1 + 4 pi ridge)``
    (1.2% for the default), in every band alike. Where the normals cover only part of the sphere
    (a camera sees one hemisphere) the ridge keeps the poorly observed combinations small. With
    ``ridge > 0`` the system is solvable even when the mask selects fewer than 9 pixels; an empty
    mask gives ``L = 0``. ``smoothness`` (:func:`sh_fit_regulariser`) penalises the shading's
    gradient over all orientations, leaving the ambient term free: where a view shows few
    orientations (a room's walls, floor and ceiling) it keeps the unseen ones from ringing.

    Args:
        normals: ``(B,3,H,W)`` unit normals.
        shading: ``(B,C,H,W)`` diffuse shading ``E / pi`` (linear).
        mask: optional ``(B,1,H,W)`` bool, pixels to use (others may hold anything, NaN included).
        ridge: Tikhonov weight (``>= 0``; 0 needs at least 9 well-spread normals).
        smoothness: weight of the mean squared gradient of the shading over the sphere (``>= 0``).

    Returns:
        ``(B,9,C)`` radiance coefficients ``L``.

    Shape:
        ``(B,3,H,W), (B,C,H,W), (B,1,H,W) -> (B,9,C)``.

    Reference:
        A. N. Tikhonov, "Solution of incorrectly formulated problems and the regularization
        method", Soviet Math. Dokl. 4 (1963); irradiance model of Ramamoorthi & Hanrahan 2001.

    Example:
        >>> normals = torch.nn.functional.normalize(torch.randn(1, 3, 8, 8), dim=1)
        >>> sh_fit(normals, torch.ones(1, 3, 8, 8)).shape
        torch.Size([1, 9, 3])
    """
    batch, channels = shading.shape[:2]
    design = sh_basis(normals.movedim(1, -1)).reshape(batch, -1, SH_COEFFICIENTS)
    target = shading.reshape(batch, channels, -1).transpose(1, 2)  # (B, N, C)
    if mask is None:
        weights = torch.ones_like(design[..., 0])
    else:
        selected = mask.reshape(batch, -1)
        weights = selected.to(design.dtype)
        # Unselected pixels may hold NaN (sky, void): zero them instead of multiplying.
        design = torch.where(selected[..., None], design, 0.0)
        target = torch.where(selected[..., None], target, 0.0)
    count = weights.sum(dim=1).clamp_min(1.0)[:, None, None]
    design_t = (design * weights[..., None]).transpose(1, 2)  # (B, 9, N)
    gram = torch.matmul(design_t, design) / count
    rhs = torch.matmul(design_t, target) / count
    penalty = sh_fit_regulariser(ridge, smoothness, design)
    shading_coefficients = torch.linalg.solve(gram + penalty, rhs)
    return shading_coefficients * (math.pi / _per_coefficient(SH_ZONAL_A, design))[:, None]


@functools.lru_cache(maxsize=8)
def _icosahedron_band2(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """The 12 unit icosahedron vertices ``(12,3)`` and the band-2 basis at them ``(12,5)``,
    constants of :func:`sh_rotation_matrix` built once per dtype and device (as normal tensors
    even when first asked for under ``torch.inference_mode``, so autograd can use them later;
    the pattern of :func:`physlit_aug.physics.color._cmf_quadrature`)."""
    with torch.inference_mode(False), torch.no_grad():
        vertices = torch.tensor(_ICOSAHEDRON, dtype=dtype, device=device)
        vertices = vertices / vertices.norm(dim=-1, keepdim=True)
        return vertices, sh_basis(vertices)[:, 4:]


def sh_rotation_matrix(rotation: Tensor) -> Tensor:
    """The ``9x9`` block-diagonal matrix ``M(R)`` with ``Y(R w) = M(R) Y(w)`` for all ``w``.

    Band 0 is 1. Band 1 is ``R`` itself in the ``(y, z, x)`` order of the band-1 functions. Band 2
    is exact by quadrature: ``Y2(R u)`` is a band-2 function of ``u``, so its coefficients are
    ``M2_ab = 4 pi / 12 sum_i Y2_a(R u_i) Y2_b(u_i)`` over the 12 icosahedron vertices ``u_i``,
    a spherical 5-design on which the degree-4 products integrate exactly. Batched and
    differentiable in ``R``; orthogonal for orthogonal ``R``.

    Args:
        rotation: ``(B,3,3)`` rotation matrices (any leading dims).

    Returns:
        ``(B,9,9)`` SH rotation matrices.

    Shape:
        ``(B,3,3) -> (B,9,9)``.

    Reference:
        J. Ivanic and K. Ruedenberg, "Rotation matrices for real spherical harmonics", J. Phys.
        Chem. 100 (1996) (block structure); P. Delsarte, J. M. Goethals and J. J. Seidel,
        "Spherical codes and designs", Geometriae Dedicata 6 (1977) (exact quadrature).

    Example:
        >>> sh_rotation_matrix(torch.eye(3)[None]).squeeze(0).diagonal().round(decimals=6)
        tensor([1., 1., 1., 1., 1., 1., 1., 1., 1.])
    """
    axes = list(_BAND1_AXES)
    band1 = rotation[..., axes, :][..., :, axes]
    vertices, band2_at_vertices = _icosahedron_band2(rotation.dtype, rotation.device)
    rotated_vertices = torch.matmul(vertices, rotation.transpose(-1, -2))  # rows R u_i
    band2_rotated = sh_basis(rotated_vertices)[..., 4:]  # (..., 12, 5)
    band2 = torch.matmul(band2_rotated.transpose(-1, -2), band2_at_vertices)
    band2 = band2 * (4.0 * math.pi / vertices.shape[0])
    matrix = rotation.new_zeros(*rotation.shape[:-2], SH_COEFFICIENTS, SH_COEFFICIENTS)
    matrix[..., 0, 0] = 1.0
    matrix[..., 1:4, 1:4] = band1
    matrix[..., 4:, 4:] = band2
    return matrix


def sh_rotate(sh: Tensor, rotation: Tensor) -> Tensor:
    """Rotate an SH environment: the result ``L'`` satisfies ``L'(R w) = L(w)``.

    Hence ``sh_irradiance(R n, sh_rotate(L, R)) == sh_irradiance(n, L)``, and a directional light
    toward ``d`` moves to ``R d``.

    Args:
        sh: ``(B,9,C)`` radiance coefficients.
        rotation: ``(B,3,3)`` rotation matrices (a batch of 1 broadcasts).

    Returns:
        ``(B,9,C)`` rotated coefficients ``M(R) L`` (see :func:`sh_rotation_matrix`).

    Shape:
        ``(B,9,C), (B,3,3) -> (B,9,C)``.

    Reference:
        J. Ivanic and K. Ruedenberg, "Rotation matrices for real spherical harmonics", J. Phys.
        Chem. 100 (1996).

    Example:
        >>> sh = torch.zeros(1, 9, 1); sh[0, 0] = 1.0
        >>> sh_rotate(sh, torch.eye(3)[None]).flatten().tolist()[:2]
        [1.0, 0.0]
    """
    return torch.matmul(sh_rotation_matrix(rotation), sh)
