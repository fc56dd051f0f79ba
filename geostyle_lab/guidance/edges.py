"""Reference silhouettes redrawn with the edges the kit's soft renderer draws.

The optimization renders with outward-soft edges (:class:`geostyle_lab.render.Renderer`,
``mode="opaque"``): a pixel whose centre a face covers is opaque, and a pixel outside the
silhouette, at distance ``d`` pixels from it, has coverage ``2 sigmoid(-d / sigma)``, down to
zero past the blur radius (coverage 1 %). Reference images are hard: photographs, or renders
antialiased by area. Against a hard reference, a soft render covers on average ``2 ln 2 sigma``
pixels more along every silhouette edge (about 0.7 px at the ``cpu`` preset's ``sigma = 0.5``),
so an image loss shrinks the mesh by that much everywhere: a systematic bias that thin parts
(legs a few pixels wide) and small tapers feel most.

:func:`renderer_edges` removes it from the references' side: each reference is redrawn at the
posterior's resolution as the renderer would draw an object with that silhouette: a pixel whose
centre is inside the reference's silhouette (alpha >= 0.5 at the reference's own resolution)
keeps its colour and gets alpha 1; a pixel outside gets the renderer's coverage of its distance
to the silhouette, with the colour of the nearest inside pixel. The silhouette is the 0.5 level
of the reference's alpha, interpolated to a grid of 5 to 9 cells per output pixel, and the
distance is the Euclidean distance transform's on that grid: within about a tenth of a pixel
for an antialiased edge.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from geostyle_lab.errors import ShapeError

__all__ = ["edge_coverage", "renderer_edges"]

#: coverage below which the renderer drops a face's contribution (``render.COVERAGE_CUTOFF``)
_CUTOFF = 1e-2


def edge_coverage(distance: torch.Tensor, sigma: float, cutoff: float = _CUTOFF) -> torch.Tensor:
    """The opaque renderer's coverage of a pixel at ``distance`` (pixels, >= 0) outside a
    silhouette: ``2 sigmoid(-d / sigma)``, 0 beyond ``sigma ln(2 / cutoff - 1)``; 1 at d = 0."""
    cov = 2.0 * torch.sigmoid(-distance.clamp_min(0.0) / sigma)
    return torch.where(distance > sigma * math.log(2.0 / cutoff - 1.0), torch.zeros_like(cov), cov)


def renderer_edges(rgba: torch.Tensor, resolution: int, sigma: float) -> torch.Tensor:
    """Straight RGBA references ``(N, 4, S, S)`` in [0, 1] redrawn at ``(N, 4, R, R)`` (R =
    ``resolution``) with the soft renderer's silhouette edges of width ``sigma`` (pixels of the
    output); see the module docstring. ``sigma <= 0``: the antialiased resize (hard edges)."""
    if rgba.dim() != 4 or rgba.shape[1] != 4 or rgba.shape[-1] != rgba.shape[-2]:
        raise ShapeError(f"references must be square straight RGBA (N, 4, S, S), got {tuple(rgba.shape)}")
    rgba = rgba.float().clamp(0, 1)
    n, _, s, _ = rgba.shape
    r = int(resolution)
    prem = torch.cat([rgba[:, :3] * rgba[:, 3:], rgba[:, 3:]], dim=1)
    if s != r:
        prem = F.interpolate(prem, size=(r, r), mode="bilinear", antialias=True).clamp(0, 1)
    a_aa = prem[:, 3:]
    rgb_aa = torch.where(a_aa > 1e-6, prem[:, :3] / a_aa.clamp_min(1e-6), torch.zeros_like(prem[:, :3]))
    if sigma <= 0:
        return torch.cat([rgb_aa.clamp(0, 1), a_aa], dim=1)

    # The silhouette at sub-pixel precision: the alpha upsampled (bilinear) to a grid of k x k
    # cells per output pixel (k odd, so an output pixel's centre is a grid cell's centre) and
    # cut at 0.5; for an area-antialiased edge the cut lies within a tenth of a pixel of it.
    k = min(max(5, math.ceil(s / r) | 1), 9)
    g = k * r
    alpha_grid = F.interpolate(rgba[:, 3:], size=(g, g), mode="bilinear", align_corners=False)[:, 0]
    centre = k * np.arange(r) + k // 2
    rows, cols = np.ix_(centre, centre)
    to_source = np.minimum(((np.arange(g) + 0.5) * s / g).astype(np.int64), s - 1)
    out = torch.empty(n, 4, r, r)
    for j in range(n):
        inside = alpha_grid[j].numpy() >= 0.5
        if not inside.any():
            out[j] = 0.0
            continue
        dist, (iy, ix) = ndimage.distance_transform_edt(~inside, return_indices=True)
        inside_o = torch.from_numpy(inside[rows, cols])
        # the cut lies about half a grid cell beyond the nearest inside cell's centre
        d = torch.from_numpy(np.maximum(dist[rows, cols] - 0.5, 0.0) / k).float()
        alpha = torch.where(inside_o, torch.ones_like(d), edge_coverage(d, float(sigma)))
        sy, sx = to_source[iy[rows, cols]], to_source[ix[rows, cols]]
        near = rgba[j, :3][:, torch.from_numpy(sy), torch.from_numpy(sx)]
        rgb = torch.where(inside_o[None], rgb_aa[j], near)
        out[j] = torch.cat([rgb.clamp(0, 1), alpha[None]], dim=0)
    return out
