"""One diffuse bounce of added light among the visible surfaces (screen-space radiosity).

A lamp or sun added to a scene lights the surfaces it reaches, and each of them reflects part of
that light onto the others: a lamp in a room brightens the wall behind the camera's subject even
where it does not reach it directly. The relight's direct terms miss that light.
:class:`Bounce` estimates its first bounce from what the image shows: the visible surfaces,
cut into patches on a coarse grid (:data:`BOUNCE_CELLS` over the longer side), exchange light by
the form factor of two small patches, ``F_xy = cos_x cos_y a_y / (pi r^2)`` (radiosity, Cohen &
Wallace 1993, ch. 4), with no occlusion between them, as screen-space global illumination does
in real-time renderers. Surfaces the camera does not see reflect nothing here, so in open scenes
and close-ups the estimate errs low rather than high.

Checked against an independent path tracer (Mitsuba 3, two bounces): on its evaluation scenes the
relight from the true scene comes 0.8 dB closer to the exact render with the bounce, from the
estimated scene 0.4 dB (``benchmarks/results/estimators_phase7.md``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.fallback import cell_interpolation
from physlit_aug.physics.geometry import depth_to_points, resize_intrinsics
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.physics.vectors import length

BOUNCE_CELLS = 20
"""Patches along the image's longer side (8 pixels per patch at 160): the bounce is smooth."""

MIN_VIEW_COSINE = 0.2
"""A patch seen at a grazing angle counts as seen at this cosine (its area stays bounded)."""

PAIRS_PER_CHUNK = 1 << 22
"""Patch pairs evaluated at once when the form factors are formed per draw."""

FORM_FACTORS_KEPT = 1 << 24
"""Batches with at most this many patch pairs (64 MB in float32: 100 images of 20 x 20
patches) keep their form factors from scene to draw (:class:`PatchGeometry`); larger ones
form them per draw, :data:`PAIRS_PER_CHUNK` at a time."""

WORKING_SIDE = 8 * BOUNCE_CELLS
"""Maps of more than :data:`RESIZE_ABOVE_PIXELS` pixels are area-averaged to this longer side
before the patches are formed (the patches' means then never hold a full-size temporary)."""

RESIZE_ABOVE_PIXELS = 1 << 19
"""Maps with more pixels than this (about 724 x 724) are reduced to :data:`WORKING_SIDE` first."""

STRIP_PIXELS = 1 << 18
"""Pixels per row strip when the bounce is added to a full-resolution image (peak memory)."""


def _sums(x: Tensor, cell: int) -> Tensor:
    """Sums of ``x`` over ``cell x cell`` blocks (partial blocks at the edges)."""
    return F.avg_pool2d(x, cell, cell, ceil_mode=True, divisor_override=1)


def _patch_means(x: Tensor, cell: int, weight: Tensor | None, pixels: Tensor) -> Tensor:
    """Means of ``x`` over each ``cell x cell`` patch's surface pixels (``weight``: the surface
    as 0/1, None: every pixel; ``pixels``: their count per patch)."""
    if weight is None:
        return _sums(x, cell) / pixels
    return _sums(x * weight, cell) / pixels.clamp_min(1e-12)


@dataclass(frozen=True)
class PatchGeometry:
    """What a scene's bounce needs that no draw changes: its visible surfaces as patches on a
    ``cell x cell`` pixel grid (mean points ``(B,3,N)``, unit normals ``(B,3,N)``, albedo
    ``(B,3,h,w)``, the pooling weights of per-pixel maps) and the patches' form factors
    ``(B,N,N)`` (``[x, y]``: the share of patch ``y``'s radiance that reaches patch ``x``, times
    pi), or None for batches above :data:`FORM_FACTORS_KEPT`, whose are formed per draw in
    chunks. Built once per scene (:meth:`of`); :meth:`gather` is the per-draw part."""

    points: Tensor
    normals: Tensor
    albedo: Tensor
    area: Tensor
    weight: Tensor | None
    pixels: Tensor
    cell: int
    form: Tensor | None

    @classmethod
    def of(cls, points: Tensor, normals: Tensor, albedo: Tensor, K: Tensor,
           surface: Tensor | None = None) -> PatchGeometry:
        """The patches of maps ``(B,3,H,W)`` (camera-frame points, unit normals, linear albedo)
        with intrinsics ``K`` ``(B,3,3)``; ``surface``: bool ``(B,1,H,W)``, False where there is
        no surface (it neither reflects nor receives), or None."""
        batch, _, height, width = points.shape
        dtype = points.dtype
        cell = max(1, round(max(height, width) / BOUNCE_CELLS))
        weight = None if surface is None else surface.to(dtype)
        pixels = (_sums(torch.ones_like(points[:1, :1]), cell).expand(batch, 1, -1, -1)
                  if weight is None else _sums(weight, cell))
        p = _patch_means(points, cell, weight, pixels)
        n = _patch_means(normals, cell, weight, pixels)
        n = n / length(n).clamp_min(1e-12)
        # A patch's area: its pixels' footprints, z^2 cos(alpha) / (fx fy cos_view) each (alpha
        # the ray's angle to the optical axis, cos_view the normal's to the ray), at its mean.
        distance = length(p).clamp_min(1e-12)
        cos_view = (-(n * p).sum(1, keepdim=True) / distance).clamp_min(MIN_VIEW_COSINE)
        focal = (K[:, 0, 0] * K[:, 1, 1]).view(-1, 1, 1, 1).to(dtype)
        area = pixels * p[:, 2:3].square() * (p[:, 2:3] / distance) / (focal * cos_view)
        p, n, a = p.flatten(2), n.flatten(2), area.flatten(2)[:, 0]
        count = p.shape[-1]
        form = form_factors(p, n, a) if batch * count * count <= FORM_FACTORS_KEPT else None
        return cls(points=p, normals=n, albedo=_patch_means(albedo, cell, weight, pixels),
                   area=a, weight=weight, pixels=pixels, cell=cell, form=form)

    def mean(self, x: Tensor) -> Tensor:
        """Means of a per-pixel map ``(B,C,H,W)`` over each patch's surface pixels."""
        return _patch_means(x, self.cell, self.weight, self.pixels)

    def gather(self, lights: Lighting, visibility: Tensor | None = None) -> Tensor:
        """The first diffuse bounce of ``lights`` (their point and directional lights; the SH
        environment is ignored: an image's own light already holds its bounces) as shading
        (``E / pi``) on the patches, ``(B,3,h,w)``; ``visibility``: the lights' ``(B,L,H,W)``
        (point lights first), or None."""
        batch, _, count = self.points.shape
        small = self.albedo.shape[-2:]
        vis = None if visibility is None else self.mean(visibility.to(self.points.dtype))
        only = Lighting(sh=torch.zeros(batch, 9, 3, dtype=self.points.dtype,
                                       device=self.points.device),
                        point_lights=lights.point_lights,
                        directional_lights=lights.directional_lights)
        p = self.points.view(batch, 3, *small)
        n = self.normals.view(batch, 3, *small)
        direct = diffuse_shading(n, only, p, vis)  # (B,3,h,w)
        # Radiance leaving each patch (image units: L = rho E / pi = rho S), then gathered.
        leaving = (self.albedo * direct).flatten(2)  # (B,3,N)
        if self.form is not None:
            return torch.bmm(leaving, self.form.transpose(1, 2)).view(batch, 3, *small)
        gathered = torch.empty_like(leaving)
        step = max(1, PAIRS_PER_CHUNK // max(1, count * count))
        for start in range(0, batch, step):
            part = slice(start, start + step)
            form = form_factors(self.points[part], self.normals[part], self.area[part])
            gathered[part] = torch.bmm(leaving[part], form.transpose(1, 2))
        return gathered.view(batch, 3, *small)


def form_factors(p: Tensor, n: Tensor, a: Tensor) -> Tensor:
    """Form factors ``(B,N,N)`` of patches at points ``p`` ``(B,3,N)`` with unit normals ``n``
    and areas ``a`` ``(B,N)``: ``[x, y] = cos_x cos_y a_y / (pi r^2)`` (no patch with itself)."""
    pt, nt = p.transpose(1, 2), n.transpose(1, 2)  # (B,N,3)
    # With d = p_y - p_x: |d|^2, n_x . d and -n_y . d from three (N,3) x (3,N) products.
    p_dot_p = torch.bmm(pt, p)  # [x, y] = p_x . p_y
    square = p_dot_p.diagonal(dim1=1, dim2=2)  # |p|^2
    own = (n * p).sum(1)  # n_x . p_x
    distance2 = square[:, :, None] + square[:, None, :] - 2.0 * p_dot_p
    # No closer than a patch's size (and patches without a surface, of area 0, at 0).
    r2 = torch.maximum(distance2, a[:, None, :]).clamp_min(1e-12)
    cos_x = (torch.bmm(nt, p) - own[:, :, None]).clamp_min(0.0)  # n_x . d
    cos_y = (torch.bmm(pt, n) - own[:, None, :]).clamp_min(0.0)  # -n_y . d
    form = cos_x.mul_(cos_y).mul_(a[:, None, :]).div_(r2.square_().mul_(math.pi))
    form.diagonal(dim1=1, dim2=2).zero_()
    return form


@functools.lru_cache(maxsize=32)
def _resize_weights(size: int, source: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(size, source)`` weights of ``F.interpolate``'s bilinear resampling along one axis
    (``align_corners=False``): the interpolation of an identity matrix."""
    eye = torch.eye(source, dtype=torch.float64)[None, None]
    weights = F.interpolate(eye, size=(size, source), mode="bilinear", align_corners=False)
    return weights[0, 0].to(dtype=dtype, device=device)


@dataclass(frozen=True)
class SceneBounce:
    """The draw-independent part of a scene's bounce: its :class:`PatchGeometry` and the
    interpolation from the patches to the image's rows ``(H,h)`` and columns ``(W,w)``, with
    the albedo and surface the bounce is reflected by (at the image's resolution) and, for maps
    reduced before the patches were formed, the size per-pixel maps are reduced to. Built once
    per scene (:meth:`of`, kept in the transform's context); :meth:`bounce` is a draw's."""

    geometry: PatchGeometry
    rows: Tensor
    columns: Tensor
    albedo: Tensor
    surface: Tensor | None
    reduced: tuple[int, int] | None

    @classmethod
    def of(cls, scene: SceneEstimate, points: Tensor | None = None,
           dtype: torch.dtype | None = None) -> SceneBounce:
        """The bounce setup of ``scene`` (depth, normals, albedo, K, mask at the image's
        resolution); ``points``: its camera points, if at hand; ``dtype``: compute dtype
        (default the depth's). Maps of more than :data:`RESIZE_ABOVE_PIXELS` pixels are
        area-averaged to :data:`WORKING_SIDE` first."""
        height, width = scene.depth.shape[-2:]
        dtype = dtype or scene.depth.dtype
        device = scene.depth.device
        surface = scene.mask
        reduced = None
        if height * width > RESIZE_ABOVE_PIXELS:
            scale = WORKING_SIDE / max(height, width)
            size = reduced = (max(1, round(height * scale)), max(1, round(width * scale)))
            K = resize_intrinsics(scene.K.to(dtype), (height, width), size)
            maps_points = depth_to_points(_area(scene.depth, size, dtype), K)
            normals = _area(scene.normals, size, dtype)
            normals = normals / length(normals).clamp_min(1e-12)
            albedo = _area(scene.albedo, size, dtype)
            small_surface = None if surface is None else _area(surface, size, dtype) > 0.5
        else:
            size, K = (height, width), scene.K.to(dtype)
            maps_points = (points.to(dtype) if points is not None
                           else depth_to_points(scene.depth.to(dtype), K))
            normals, albedo = scene.normals.to(dtype), scene.albedo.to(dtype)
            small_surface = surface
        geometry = PatchGeometry.of(maps_points, normals, albedo, K, small_surface)
        rows = cell_interpolation(size[0], geometry.cell, dtype, device)
        columns = cell_interpolation(size[1], geometry.cell, dtype, device)
        if reduced is not None:  # patches of the reduced maps, then bilinear to full size
            rows = _resize_weights(height, size[0], dtype, device) @ rows
            columns = _resize_weights(width, size[1], dtype, device) @ columns
        return cls(geometry=geometry, rows=rows, columns=columns, albedo=scene.albedo,
                   surface=surface, reduced=reduced)

    def bounce(self, lights: Lighting, visibility: Tensor | None = None) -> Bounce:
        """The bounce of ``lights`` (the added lamp and sun, as shaded), whose visibility is
        ``visibility`` ``(B,L,H,W)`` (point lights first), or None."""
        if visibility is not None and self.reduced is not None:
            visibility = _area(visibility, self.reduced, self.geometry.points.dtype)
        return Bounce(patches=self.geometry.gather(lights, visibility), rows=self.rows,
                      columns=self.columns, albedo=self.albedo, surface=self.surface)


def _area(x: Tensor, size: tuple[int, int], dtype: torch.dtype) -> Tensor:
    """``x`` area-averaged to ``size`` in ``dtype``."""
    return F.interpolate(x.to(dtype), size=size, mode="area")


@dataclass(frozen=True)
class Bounce:
    """The first diffuse bounce of a draw's added lights over an image: the patches' shading
    ``(B,3,h,w)`` and the interpolation from them to the image's rows ``(H,h)`` and columns
    ``(W,w)``, with the albedo and surface it is reflected by. :meth:`radiance` gives the
    linear radiance it adds to a band of rows, so that huge images never hold it whole."""

    patches: Tensor
    rows: Tensor
    columns: Tensor
    albedo: Tensor
    surface: Tensor | None

    @classmethod
    def of(cls, scene: SceneEstimate, lights: Lighting, visibility: Tensor | None = None,
           points: Tensor | None = None, dtype: torch.dtype | None = None) -> Bounce:
        """The bounce of ``lights`` (the added lamp and sun, as shaded) in ``scene``:
        ``SceneBounce.of(scene, points, dtype).bounce(lights, visibility)``
        (:class:`SceneBounce`, which a caller relighting one scene several times keeps)."""
        return SceneBounce.of(scene, points, dtype).bounce(lights, visibility)

    def shading(self, band: slice = slice(None)) -> Tensor:
        """The bounce's shading ``(B,3,rows,W)`` (``E / pi``) on the rows ``band``, interpolated
        linearly between the patches' centres; zero where there is no surface."""
        shading = (self.rows[band] @ self.patches) @ self.columns.T
        if self.surface is not None:
            shading = shading * self.surface[:, :, band].to(shading.dtype)
        return shading

    def radiance(self, band: slice = slice(None)) -> Tensor:
        """The linear radiance ``(B,3,rows,W)`` the bounce adds to the rows ``band``."""
        shading = self.shading(band)
        return self.albedo[:, :, band].to(shading.dtype) * shading

    def add_srgb(self, image: Tensor) -> Tensor:
        """``image`` (sRGB ``(B,3,H,W)``) with the bounce added in linear RGB, clipped; a new
        tensor, written row strip by row strip (peak memory: a few full-size planes)."""
        batch, _, height, width = image.shape
        out = torch.empty_like(image)
        step = max(1, STRIP_PIXELS // max(1, batch * width))
        for start in range(0, height, step):
            band = slice(start, start + step)
            part = image[:, :, band]
            bounced = linear_to_srgb_clipped(srgb_to_linear(part)
                                             + self.radiance(band).to(image.dtype))
            # Pixels without a surface keep their values bit for bit.
            out[:, :, band] = (bounced if self.surface is None
                               else torch.where(self.surface[:, :, band], bounced, part))
        return out

