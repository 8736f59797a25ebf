"""Ray-traced lobe visibility (Embree): the Monte Carlo reference, also a production option.

For each (point, lobe) pair, `rays` directions are drawn from the lobe's own distribution
G(ω)/∫G, exactly: with t = 1 − ξ·ω, t = −log(1 − u·(1 − e^{−2λ}))/λ (the inverse CDF, formed with
log1p/expm1 so that λ from 1e-6 to 1e7 keeps full precision), and azimuth φ = 2πv. The (u, v) are
a rank-1 lattice (i/n, frac(i·φ_golden)) shifted by a random offset per pair (Cranley–Patterson),
so every pair's estimate is unbiased and the set is stratified. Directions below the point's
horizon (n·ω ≤ 0) are dropped; the rest are cast as shadow rays and
V = (unoccluded rays) / (rays above the horizon), the ratio estimator of ∫_H V G / ∫_H G. A pair
with no ray above the horizon gets 1, like a culled pair (`relight.visibility.lobes`).
Origins are moved off the surface with `RayCaster.offset_origins` (along the normal, towards the
ray's side); a point with a degenerate normal is moved along the ray instead.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import frame

GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
RAYS_PER_CALL = 1 << 22  # bounds the float64 temporaries (~250 B per ray)


def sample_lobe(
    axes: Float[Tensor, "M 3"], lam: Float[Tensor, "M"], u: Float[Tensor, "M R"], v: Float[Tensor, "M R"]
) -> Float[Tensor, "M R 3"]:
    """Directions distributed as the SG lobes (axes unit, λ > 0) at uniform variates u, v, float64."""
    lam = lam.to(torch.float64)[:, None]
    mass = -torch.expm1(-2.0 * lam)
    t = -torch.log1p(-u * mass) / lam
    cos_theta = 1.0 - t
    sin_theta = torch.sqrt((t * (2.0 - t)).clamp_min(0.0))
    phi = 2.0 * math.pi * v
    local = torch.stack([sin_theta * torch.cos(phi), sin_theta * torch.sin(phi), cos_theta], -1)
    return torch.einsum("mij,mrj->mri", frame(axes.to(torch.float64)), local)


def lattice(pairs: int, rays: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Randomly shifted rank-1 lattice: u, v float64 [pairs, rays] in [0, 1)."""
    i = torch.arange(rays, dtype=torch.float64)
    shift = torch.rand(pairs, 2, dtype=torch.float64, generator=generator)
    u = torch.frac((i + 0.5) / rays + shift[:, :1])
    v = torch.frac(i * GOLDEN + shift[:, 1:])
    return u, v


def ray_visibility(
    caster,
    points: Float[Tensor, "M 3"],
    normals: Float[Tensor, "M 3"],
    axes: Float[Tensor, "M 3"],
    lam: Float[Tensor, "M"],
    rays: int,
    generator: torch.Generator,
) -> Float[Tensor, "M"]:
    """Visible fraction of each of M (point, lobe) pairs above its horizon, float64 on the CPU.

    `normals` are unit or zero (zero: no horizon, the whole lobe counts).
    """
    m = points.shape[0]
    out = torch.ones(m, dtype=torch.float64)
    per_call = max(1, RAYS_PER_CALL // rays)
    for start in range(0, m, per_call):
        sl = slice(start, min(start + per_call, m))
        k = sl.stop - sl.start
        u, v = lattice(k, rays, generator)
        dirs = sample_lobe(axes[sl], lam[sl], u, v)  # [k, R, 3]
        n = normals[sl].to(torch.float64)
        degenerate = (n * n).sum(-1) == 0
        above = ((dirs * n[:, None]).sum(-1) > 0) | degenerate[:, None]
        pair, ray = torch.nonzero(above, as_tuple=True)
        d = dirs[pair, ray].numpy()
        p = points[sl].to(torch.float64)[pair].numpy()
        origins = caster.offset_origins(p, n[pair].numpy(), d)
        blocked = torch.from_numpy(caster.occluded(origins, d).astype(np.float64))
        counted = above.sum(1).to(torch.float64)
        hidden = torch.zeros(k, dtype=torch.float64).index_add_(0, pair, blocked)
        out[sl] = torch.where(counted > 0, 1.0 - hidden / counted.clamp_min(1.0), 1.0)
    return out
