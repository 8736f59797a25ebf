"""Which (point, lighting lobe) pairs need visibility at all, and the thesis's binning table.

Hemisphere. A pair is traced only when the lobe puts at least `HEMISPHERE_CULL` of its energy
above the point's horizon (`sg.hemisphere_integral / sg.integral`, Tokuyoshi's approximation,
≤ 0.5 % of the lobe's integral off); the rest get 1 (see `lobes.lobe_visibility`: the renderer
multiplies by the lobe's clamped-cosine integral, which is then < 1e-3 of the lobe's energy).

BRDF lobe. With a BRDF lobe (ξ_B, λ_B) the weighting lobe is the product light × BRDF, an SG of
amplitude e^{d}, d = −λ_Lλ_B‖ξ_L − ξ_B‖²/(λ + λ_L + λ_B) ≤ 0 (`sg.product`): its peak relative to
the product of the two peaks. A pair with e^{d} < `BRDF_CULL` does not overlap the BRDF lobe.

Binning (thesis slides, "bin level / BRDF λ / # bins / mean # overlapping SRBFs / max level"). The
BRDF lobe's axis is quantised to bins, and for each bin the lighting SRBFs that can overlap a lobe
centred anywhere in it are listed once; lighting levels finer than the BRDF lobe can resolve are
dropped. On our hierarchy: bins are the HEALPix pixels of the coarsest nside whose spacing is at
most the BRDF lobe's σ_B = 1/√λ_B; lighting level ℓ has λ_ℓ = 8/spacing_ℓ² (`lighting.fit`); the
finest level kept is the last with λ_ℓ ≤ `LEVEL_KAPPA`·λ_B (its lobes at most √32 ≈ 5.7× narrower
than the BRDF's); a lighting lobe overlaps a bin when e^{d} ≥ `BRDF_CULL` at the angle between the
axes reduced by the bin's radius (conservative for any axis in the bin). Dropping levels is exact
for a multi-scale *residual* light, whose finer levels average to zero under a broad lobe; our
NNLS fit keeps every level non-negative, so the renderer must fold a dropped level's energy into
the coarser ones rather than discard it.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from relight.sphere import sg

HEMISPHERE_CULL = 1e-3
BRDF_CULL = 1e-2
LEVEL_KAPPA = 32.0
THESIS_BRDF_LAMBDAS = (2.0, 4.0, 16.0, 32.0, 128.0, 256.0, 512.0)
# The thesis's table, for side-by-side reporting: λ_B -> (# bins, mean # overlapping, max level).
THESIS_TABLE = {2.0: (45, 60, 1), 4.0: (153, 252, 2), 16.0: (561, 312, 3), 32.0: (2145, 608, 4),
                128.0: (2145, 182, 5), 256.0: (8320, 109, 5), 512.0: (33153, 70, 5)}  # fmt: skip


def hemisphere_mask(
    normals: Float[Tensor, "P 3"], xi: Float[Tensor, "K 3"] | Float[Tensor, "P K 3"],
    lam: Float[Tensor, "K"] | Float[Tensor, "P K"],
) -> Bool[Tensor, "P K"]:
    """True where lobe k puts ≥ HEMISPHERE_CULL of its energy above point p's horizon.

    Lobes are shared by all points ([K]) or per point ([P, K]). Zero normals keep every lobe.
    """
    if xi.dim() == 2:
        xi, lam = xi[None], lam[None]
    one = torch.ones((), dtype=lam.dtype, device=lam.device)
    upper = sg.hemisphere_integral(xi, lam, one, normals[:, None])
    fraction = upper / sg.integral(lam, one)
    degenerate = (normals * normals).sum(-1) == 0
    return (fraction >= HEMISPHERE_CULL) | degenerate[:, None]


def overlap_exponent(
    xi_a: Float[Tensor, "*B 3"], lam_a: Float[Tensor, "*B"], xi_b: Float[Tensor, "*B 3"],
    lam_b: Float[Tensor, "*B"], angle_slack: float | Tensor = 0.0,
) -> Float[Tensor, "*B"]:
    """d of the product of two unit SGs, with the angle between the axes reduced by `angle_slack`."""
    cos = (xi_a * xi_b).sum(-1).clamp(-1.0, 1.0)
    angle = (torch.acos(cos) - angle_slack).clamp_min(0.0)
    dist2 = (2.0 * torch.sin(0.5 * angle)) ** 2  # ‖ξ_a − ξ_b‖² at that angle
    r = torch.sqrt((lam_a**2 + lam_b**2 + 2.0 * lam_a * lam_b * torch.cos(angle)).clamp_min(0.0))
    return -lam_a * lam_b * dist2 / (r + lam_a + lam_b).clamp_min(1e-30)


def max_level(brdf_lam: float, levels: int = 6) -> int:
    """Finest lighting level ℓ < `levels` with λ_ℓ ≤ LEVEL_KAPPA·λ_B (at least level 0)."""
    from relight.lighting.fit import level_lobes

    kept = [ell for ell in range(levels) if float(level_lobes(ell)[1][0]) <= LEVEL_KAPPA * brdf_lam]
    return max(kept, default=0)


def bin_nside(brdf_lam: float) -> int:
    """Coarsest HEALPix nside whose spacing is at most σ_B = 1/√λ_B."""
    from relight.sphere import healpix

    nside = 1
    while healpix.angular_spacing(nside) > 1.0 / math.sqrt(brdf_lam):
        nside *= 2
    return nside


def overlap_angle(lam_a: float, lam_b: float, threshold: float = BRDF_CULL) -> float:
    """Largest angle between the axes at which e^{d} ≥ `threshold` (d falls with the angle)."""
    def d(angle: float) -> float:
        one = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        other = torch.tensor([math.cos(angle), math.sin(angle), 0.0], dtype=torch.float64)
        a, b = torch.tensor(lam_a, dtype=torch.float64), torch.tensor(lam_b, dtype=torch.float64)
        return float(overlap_exponent(one, a, other, b))

    if d(math.pi) >= math.log(threshold):
        return math.pi
    lo, hi = 0.0, math.pi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d(mid) >= math.log(threshold) else (lo, mid)
    return lo


def binning_table(brdf_lams=THESIS_BRDF_LAMBDAS, levels: int = 6, chunk: int = 1024) -> list[dict]:
    """One row per BRDF λ: bins, mean number of overlapping lighting SRBFs, max level (notes)."""
    from relight.lighting.fit import level_lobes
    from relight.sphere import healpix

    rows = []
    for brdf_lam in brdf_lams:
        top = max_level(brdf_lam, levels)
        nside = bin_nside(brdf_lam)
        bins = healpix.centers(nside, dtype=torch.float32)
        # A bin's radius: the largest angle from its centre to a point in it, ≤ ~0.6 spacings.
        slack = 0.6 * healpix.angular_spacing(nside)
        total, lighting = 0, 0
        for ell in range(top + 1):
            xi_l, lam_l = level_lobes(ell)
            lighting += len(xi_l)
            # Overlap ⟺ angle − slack ≤ θ*, i.e. ξ_B·ξ_L ≥ cos(θ* + slack).
            reach = overlap_angle(float(lam_l[0]), brdf_lam) + slack
            if reach >= math.pi:
                total += len(bins) * len(xi_l)
                continue
            xi_l = xi_l.to(torch.float32)
            for start in range(0, len(bins), chunk):
                total += int((bins[start : start + chunk] @ xi_l.T >= math.cos(reach)).sum())
        thesis = THESIS_TABLE.get(float(brdf_lam))
        rows.append({
            "brdf_lambda": float(brdf_lam),
            "bin_nside": nside,
            "bins": len(bins),
            "mean_overlapping": total / len(bins),
            "lighting_lobes": lighting,
            "max_level": top,
            "thesis": None if thesis is None else dict(zip(("bins", "mean_overlapping", "max_level"), thesis)),
        })  # fmt: skip
    return rows
