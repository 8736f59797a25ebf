"""Voxel cone tracing (Crassin et al. 2011) through the occupancy pyramid, and the SG → cone map.

A cone from origin o along unit d with half-angle θ is marched front to back: at distance t its
footprint is D = max(2 t tan θ, voxel); the density α is looked up at o + t·d on the fractional
mip level log2(D / voxel) (quadrilinear), corrected for the step Δt = STEP·D as
α' = 1 − (1 − α)^{Δt/D}, and composited A ← A + (1 − A)·α'. The march stops when A > 0.999 or the
cone leaves the grid; the cone's visibility is 1 − A.

Lobe → cone. On the Lambert azimuthal equal-area projection around its axis (r = 2 sin(θ/2)) a
spherical Gaussian of sharpness λ is exactly the planar Gaussian exp(−λr²/2), σ = 1/√λ, and a cone
is a disc. A lobe maps to the cone of Lambert radius c·σ, c = `APERTURE_SIGMAS`:
θ = 2 asin(c / (2√λ)). The error of that model, for a straight horizon cutting the lobe at a
signed offset s (the lobe's visible fraction Φ(s/σ), the cone's the visible part of the disc),
as the largest / mean absolute difference over s (`tests/visibility/test_cones.py` checks it):
c = √2 (equal solid angle, the cone holding 1 − 1/e of the mass; the default): 0.083 / 0.025;
c = 1.8: 0.037 / 0.011; c = 1.9: 0.030 / 0.012 (the smallest largest error). A traced cone is not
an ideal disc: its mip lookups blur the occluder and its front-to-back compositing treats the
density along the cone as independent layers, so a cone grazing a surface over-occludes; traced
against 4096 rays on the bunny (96 points × 252 lobes of levels 0–2, 128³), single cones of
c = 1.9 gave MAE 0.073 and c = √2 0.070, hence the default. Wide lobes are subsampled by
narrower cones (`relight.visibility.subsample`), which shrinks both errors with the sub-cone size.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from relight.visibility.voxels import Pyramid

# Step along the cone in units of its footprint, and the opacity at which a cone stops.
STEP = 0.5
OPAQUE = 0.999
SKIP_LEVELS = 4
SKIP_JUMP = 2.0 ** (SKIP_LEVELS - 2) - 1.0  # footprints: ½ coarse voxel − 1 footprint
MAX_APERTURE = math.pi / 2 - 1e-3
APERTURE_SIGMAS = math.sqrt(2.0)


def lambert_radius(theta: Float[Tensor, "*B"]) -> Float[Tensor, "*B"]:
    """Radius 2 sin(θ/2) of the Lambert equal-area projection of the angle θ."""
    return 2.0 * torch.sin(0.5 * theta)


def lobe_aperture(lam: Float[Tensor, "*B"], sigmas: float = APERTURE_SIGMAS) -> Float[Tensor, "*B"]:
    """Half-angle θ = 2 asin(c / (2√λ)) of the cone of a lobe (module notes), capped below π/2."""
    half = (0.5 * sigmas * torch.rsqrt(lam.clamp_min(1e-30))).clamp_max(1.0)
    return (2.0 * torch.asin(half)).clamp_max(MAX_APERTURE)


def _box_interval(pyramid: Pyramid, origins: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor]:
    """[t_in, t_out] of the rays inside the grid's box (slab method; t_in > t_out: a miss)."""
    grid = pyramid.grid
    lower = torch.tensor(grid.origin, dtype=origins.dtype, device=origins.device)
    upper = lower + grid.voxel_size * grid.resolution
    inv = 1.0 / torch.where(dirs.abs() > 1e-12, dirs, torch.full_like(dirs, 1e-12))
    t0, t1 = (lower - origins) * inv, (upper - origins) * inv
    return torch.minimum(t0, t1).amax(dim=1), torch.maximum(t0, t1).amin(dim=1)


def trace(
    pyramid: Pyramid,
    origins: Float[Tensor, "N 3"],
    dirs: Float[Tensor, "N 3"],
    apertures: Float[Tensor, "N"],
    start: float = 0.0,
    step: float = STEP,
) -> Float[Tensor, "N"]:
    """Visibility in [0, 1] of N cones (unit `dirs`, half-angles `apertures` in radians).

    Marching starts at distance `start` from each origin. Empty space is skipped: where the
    density SKIP_LEVELS mip levels above the cone's is exactly zero, the 8 coarse voxels around
    the sample, ≥ 2^{SKIP_LEVELS−1} footprints wide each, are empty, and the cone jumps half a
    coarse voxel less its own footprint. float32 on the pyramid's device.
    """
    n = origins.shape[0]
    voxel = pyramid.grid.voxel_size
    t_in, t_out = _box_interval(pyramid, origins, dirs)
    t = t_in.clamp_min(start)
    tan2 = 2.0 * torch.tan(apertures.clamp(0.0, MAX_APERTURE))
    opacity = torch.zeros(n, dtype=origins.dtype, device=origins.device)
    # State of the cones still marching, compacted as they finish.
    idx = torch.nonzero(t < t_out).squeeze(1)
    o, d, k, te, t = origins[idx], dirs[idx], tan2[idx], t_out[idx], t[idx]
    a = torch.zeros_like(t)
    while idx.numel():
        footprint = (k * t).clamp_min(voxel)
        level = torch.log2(footprint / voxel)
        x = o + t[:, None] * d
        alpha = pyramid.sample(torch.cat([x, x]), torch.cat([level, level + SKIP_LEVELS]))
        alpha, coarse = alpha.chunk(2)
        alpha = 1.0 - (1.0 - alpha.clamp(0.0, 1.0)) ** step
        a = a + (1.0 - a) * alpha
        jump = torch.where(coarse <= 0.0, SKIP_JUMP * footprint, step * footprint)
        t = t + jump
        done = (t >= te) | (a >= OPAQUE)
        if bool(done.any()):
            opacity[idx[done]] = a[done]
            live = ~done
            idx, o, d, k, te, t, a = idx[live], o[live], d[live], k[live], te[live], t[live], a[live]
    return 1.0 - opacity
