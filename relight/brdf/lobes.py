"""Spherical-Gaussian lobes of BRDF slices at run time: fitted tables, the spherical warp.

Every model's cosine-weighted slice `ωi ↦ f(ωi, ωo)·(n·ωi)⁺` is built from an isotropic
*profile* around one axis (`relight.brdf.microfacet.profile`: the Phong lobe `max(0, t)^p`,
GGX or Beckmann `D`, Ward's `exp(−tan²θh/α²)`, t = cos of the angle to the axis), fitted once
offline by K ∈ 1..MAX_LOBES co-axial SGs, then placed and scaled:

- `profile_lobes`: `Σ_k μ_k exp(λ_k (t − 1))` from the stored table (`_sg_tables.TABLES`).
  With λ_ref = p (Phong) or 2/α² (the NDFs) and μ_ref = the profile's peak
  (`reference_scales`), the table holds log λ_k/λ_ref and log μ_k/μ_ref on the grid
  PROFILES[name] of the parameter, interpolated linearly in its log and held constant outside
  (the shapes have converged there).
- `warp`: half-vector lobes are moved to the ωi domain by the spherical warp of Wang et al.
  2009: axis → the mirror direction r of ωo, λ → λ/(4 n·ωo); callers evaluate the slowly
  varying factors (G, F, 1/(4 n·ωi n·ωo)) at the centre ωi = r.
- `times_cosine_power`: a cosine power `(n·ωi)^q` left in the slice is folded in to first
  order, `(n·ω)^q ≈ c^q e^{β(n·ω − c)}` (c = n·r, β = q/c capped at q/COS_FLOOR), an SG in
  ω whose product with each lobe shifts it towards n (the off-specular tilt).
- `slice_lobes`: GGX (SLICE_NDFS) is not warped: its slice with Fresnel 1, specular 1 depends
  on (α, θo) only and is tabulated directly in the ωi domain (`_sg_tables.SLICE_TABLES`): K
  lobes with axes in the plane of incidence, interpolated by Catmull-Rom over
  (log α, θo) ∈ SLICE_ALPHAS × SLICE_VIEWS (C¹, so gradients in α are continuous).

Where it breaks down: at grazing view (n·ωo → 0) a warped lobe sits on the horizon and half of
it leaks below, and its isotropic shape misses the true stretch; n·ωo is clamped at
GRAZING_EPS before dividing and a view at or below the horizon gives zero-amplitude lobes.
Isotropic lobes cannot follow GGX's power-law tail, cut off at the horizon, or the stretched
lobe at oblique views; beyond the last tabulated view (84°) the slice amplitudes fade ∝ cos θo
to 0 at 90°. The errors are measured by `relight bench brdf` (experiments/results/brdf.md).

The tables are fitted by `tools/fit_brdf_lobes.py`, which rewrites `relight/brdf/_sg_tables.py`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.brdf.microfacet import ALPHA_RANGE
from relight.sphere import sg
from relight.sphere.directions import normalize

__all__ = [
    "PROFILES",
    "MAX_LOBES",
    "GRAZING_EPS",
    "COS_FLOOR",
    "reference_scales",
    "profile_lobes",
    "warp",
    "times_cosine_power",
    "SLICE_NDFS",
    "SLICE_ALPHAS",
    "SLICE_VIEWS",
    "slice_entries",
    "slice_lobes",
]

MAX_LOBES = 4
GRAZING_EPS = 1e-6
COS_FLOOR = 0.5
# profile name -> (parameter name, grid of the parameter)
PROFILES = {
    "phong": ("exponent", np.geomspace(1.0, 1e6, 37)),
    "ggx": ("alpha", np.geomspace(*ALPHA_RANGE, 33)),
    "beckmann": ("alpha", np.geomspace(*ALPHA_RANGE, 33)),
    "ward": ("alpha", np.geomspace(*ALPHA_RANGE, 33)),
}


def reference_scales(name: str, param: Tensor) -> tuple[Tensor, Tensor]:
    """(λ_ref, μ_ref) of a profile: the sharpness scale and the peak value."""
    if name == "phong":
        return param, torch.ones_like(param)
    a2 = param * param
    peak = torch.ones_like(param) if name == "ward" else 1.0 / (math.pi * a2)
    return 2.0 / a2, peak


# SLICE_TABLES[ndf][K] holds K lobes per grid point: axes in the plane of incidence at polar
# angle θo − α·d_k (d_k > 0: towards n), sharpness e^{ℓ_k}/α², amplitude e^{m_k}/α² (these
# scalings make the entries converge as α → 0).
SLICE_NDFS = ("ggx",)
SLICE_ALPHAS = np.geomspace(0.01, 1.0, 11)  # log-uniform; below 0.01 the scaled shape has converged
SLICE_VIEWS = np.radians(np.arange(0.0, 84.1, 6.0))  # uniform in θo


def slice_entries(theta: Tensor, alpha: Tensor, theta_o: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Table entries [*B, 3, K] → (polar angles of the axes, λ, μ) [*B, K]."""
    a = alpha[..., None]
    return theta_o[..., None] - a * theta[..., 0, :], theta[..., 1, :].exp() / (a * a), theta[..., 2, :].exp() / (a * a)


_TORCH_TABLES: dict = {}


def _table(name: str, lobes: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    key = (name, lobes, dtype, device)
    if key not in _TORCH_TABLES:
        from relight.brdf._sg_tables import TABLES

        grid = torch.tensor(np.log(PROFILES[name][1]), dtype=dtype, device=device)
        table = torch.tensor(TABLES[name][lobes], dtype=dtype, device=device)
        _TORCH_TABLES[key] = (grid, table)
    return _TORCH_TABLES[key]


def profile_lobes(
    name: str, param: Float[Tensor, "*B"], lobes: int
) -> tuple[Float[Tensor, "*B K"], Float[Tensor, "*B K"]]:
    """(λ_k, μ_k) of the K-lobe fit `Σ μ_k exp(λ_k (t − 1))` to profile `name` at `param`.

    Linear interpolation in log(param) of the fitted log λ/λ_ref and log μ/μ_ref
    (differentiable in `param`); constant extrapolation outside the grid."""
    if not 1 <= lobes <= MAX_LOBES:
        raise ValueError(f"lobes must be in 1..{MAX_LOBES}, got {lobes}")
    grid, table = _table(name, lobes, param.dtype, param.device)
    # the grid's ends from the host table, not read back from `grid` (no device sync per call)
    nodes = PROFILES[name][1]
    log_p = torch.log(param).clamp(math.log(nodes[0]), math.log(nodes[-1]))
    i = torch.searchsorted(grid, log_p.detach().contiguous()).clamp(1, len(grid) - 1)
    g0, g1 = grid[i - 1], grid[i]
    s = ((log_p - g0) / (g1 - g0))[..., None, None]
    entry = table[i - 1] * (1.0 - s) + table[i] * s  # [*B, 2, K]
    lam_ref, mu_ref = reference_scales(name, param)
    return entry[..., 0, :].exp() * lam_ref[..., None], entry[..., 1, :].exp() * mu_ref[..., None]


def _catmull_rom(u: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Taps [*B, 4] (clamped to 0..size−1) and weights [*B, 4] of uniform Catmull-Rom
    interpolation at grid coordinate u (clamped to [0, size − 1]: constant outside).
    C¹ in u, so gradients in α and θo are continuous."""
    u = u.clamp(0.0, size - 1.0)
    i = u.detach().floor().clamp(0, size - 2)
    f = u - i
    f2, f3 = f * f, f * f * f
    weights = torch.stack([0.5 * (-f3 + 2 * f2 - f), 0.5 * (3 * f3 - 5 * f2 + 2),
                           0.5 * (-3 * f3 + 4 * f2 + f), 0.5 * (f3 - f2)], -1)
    taps = (i.long()[..., None] + torch.arange(-1, 3, device=u.device)).clamp(0, size - 1)
    return taps, weights


def _slice_table(ndf: str, lobes: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    key = ("slice", ndf, lobes, dtype, device)
    if key not in _TORCH_TABLES:
        from relight.brdf._sg_tables import SLICE_TABLES

        table = torch.tensor(SLICE_TABLES[ndf][lobes], dtype=dtype, device=device)
        _TORCH_TABLES[key] = table.reshape(len(SLICE_ALPHAS) * len(SLICE_VIEWS), 3 * lobes)
    return _TORCH_TABLES[key]


def slice_lobes(
    ndf: str, alpha: Float[Tensor, "*B"], theta_o: Float[Tensor, "*B"], lobes: int
) -> tuple[Float[Tensor, "*B K"], Float[Tensor, "*B K"], Float[Tensor, "*B K"]]:
    """(polar angles of the axes from n, in the plane of incidence, positive towards the mirror
    direction; λ_k; μ_k) of the K-lobe fit to the cosine-weighted slice (specular 1, Fresnel 1).

    Catmull-Rom interpolation over (log α, θo) of the fitted entries (differentiable in α and
    θo); outside the grid the entries are held constant (α < 0.01: the scaled shape has
    converged), and beyond the last view (84°) the amplitudes fade ∝ cos θo to 0 at 90°."""
    if not 1 <= lobes <= MAX_LOBES:
        raise ValueError(f"lobes must be in 1..{MAX_LOBES}, got {lobes}")
    table = _slice_table(ndf, lobes, alpha.dtype, alpha.device)
    n_a, n_v = len(SLICE_ALPHAS), len(SLICE_VIEWS)
    log_a = np.log(SLICE_ALPHAS)
    ta, wa = _catmull_rom((torch.log(alpha) - log_a[0]) / (log_a[1] - log_a[0]), n_a)
    tv, wv = _catmull_rom(theta_o / float(SLICE_VIEWS[1]), n_v)
    entry = 0.0
    for i in range(4):
        for j in range(4):
            weight = (wa[..., i] * wv[..., j])[..., None]
            entry = entry + weight * table[ta[..., i] * n_v + tv[..., j]]
    entry = entry.reshape(*alpha.shape, 3, lobes)
    angle, lam, mu = slice_entries(entry, alpha, theta_o)
    fade = (torch.cos(theta_o) / math.cos(SLICE_VIEWS[-1])).clamp(0.0, 1.0)
    return angle, lam, mu * fade[..., None]


def warp(
    n: Float[Tensor, "*B 3"], wo: Float[Tensor, "*B 3"], lam_h: Float[Tensor, "*B K"]
) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"], Float[Tensor, "*B K"]]:
    """Spherical warp of half-vector lobes around unit n to the ωi domain (Wang et al. 2009).

    Returns (mirror direction r, clamped n·ωo, warped sharpness λ/(4 max(n·ωo, GRAZING_EPS)))."""
    c_o = (n * wo).sum(-1)
    c = c_o.clamp_min(GRAZING_EPS)
    r = normalize(2.0 * c_o[..., None] * n - wo)
    return r, c, lam_h / (4.0 * c[..., None])


def times_cosine_power(
    xi: Float[Tensor, "*B K 3"],
    lam: Float[Tensor, "*B K"],
    n: Float[Tensor, "*B 3"],
    power: float,
) -> tuple[Float[Tensor, "*B K 3"], Float[Tensor, "*B K"], Float[Tensor, "*B K"]]:
    """Unit-amplitude lobes times `(n·ω)^power`, linearised in the exponent at the lobe axes.

    `(n·ω)^q ≈ c^q exp(β(n·ω − c))`, c = n·ξ (clamped at COS_FLOOR for β only), β = q/c:
    exact value and slope at ω = ξ. Returns (ξ', λ', factor) with factor = the product lobe's
    amplitude (≤ 1 for c ≤ 1, 0 for lobes at or below the horizon)."""
    nn = n[..., None, :].expand_as(xi)
    c = (xi * nn).sum(-1)
    up = c > 0
    cs = torch.where(up, c, torch.ones_like(c))
    beta = power / cs.clamp_min(COS_FLOOR)
    log_amp = power * torch.log(cs) + beta * (1.0 - cs)
    xi2, lam2, log_mu = sg.log_product(xi, lam, torch.zeros_like(lam), nn, beta, log_amp)
    return xi2, lam2, torch.where(up, log_mu.exp(), torch.zeros_like(log_mu))


