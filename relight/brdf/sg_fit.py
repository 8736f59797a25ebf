"""Spherical-Gaussian approximations of BRDF slices: fitted lobe profiles, the spherical warp.

Every model's cosine-weighted slice `ωi ↦ f(ωi, ωo)·(n·ωi)⁺` is built from an isotropic
*profile* around one axis, fitted once by K ∈ 1..4 co-axial SGs, then placed and scaled:

- The profile is a function of t = cos(angle to its axis): the Phong lobe `max(0, t)^p`
  (around the mirror direction; p = 1 is Lambert's clamped cosine around n), or a
  normal distribution in the half vector h (t = n·h): GGX `D`, Beckmann `D`, Ward's
  `exp(−tan²θh/α²)`, Blinn-Phong's `(n·h)^p` (= the Phong profile).
- It is approximated as `Σ_k μ_k exp(λ_k (t − 1))`. With `x = λ_ref (1 − t)` (λ_ref = p for
  Phong, 2/α² for the NDFs) the profiles tend to fixed shapes as p → ∞ or α → 0, so the table
  stores λ_k/λ_ref and μ_k/μ_ref (μ_ref = the profile's peak) on a grid of log p or log α and
  interpolates linearly in between (constant outside: the shapes have converged there).
  The fit minimises the sum of the relative L2 error over the sphere (the peak), for K ≥ 2
  the mean squared log error where the profile exceeds LOG_FIT_FLOOR of its peak (the tail, which
  dominates the render when the bright light is off the lobe) and the squared relative error
  of the integral (the lobe energy, which dominates under broad light).
- Half-vector profiles are moved to the ωi domain by the spherical warp of Wang et al. 2009:
  axis → the mirror direction r of ωo, λ → λ/(4 n·ωo) (the Jacobian dωh/dωi = 1/(4 h·ωo) at
  the lobe centre), and the slowly varying factors (G, F, 1/(4 n·ωi n·ωo), constants) are
  evaluated at the centre ωi = r.
- A cosine power `(n·ωi)^q` left in the slice (Phong, Blinn-Phong: q = 1; Ward: q = ½) is
  not taken at the centre but folded in exactly to first order: `(n·ω)^q ≈ c^q e^{β(n·ω − c)}`
  with c = n·r and β = q/c matches value and slope at r, is an SG in ω, and its product with
  each lobe (`sg.log_product`) shifts the lobe towards n (the off-specular tilt). β is capped
  at q/COS_FLOOR: the exponential tangent overshoots away from r (by c·e^{q(1−c)/c} at n),
  which uncapped made a p = 10 Phong slice 100× too bright at 85° view.

Grazing view (n·ωo → 0): the warped lobe sits on the horizon and half of it leaks below; its
isotropic shape misses the true stretch (2 × in the plane of incidence, 2 cos θo across it),
which is the main error above ~70°. Microfacet amplitudes carry G1(ωo)² and go to 0 at
grazing; n·ωo is clamped at `GRAZING_EPS` before dividing. A view at or below the horizon gives
zero-amplitude lobes. See `relight bench brdf` for the measured errors.

`python -m relight.brdf.sg_fit` refits the tables and rewrites `relight/brdf/_sg_tables.py`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere import sg
from relight.sphere.directions import normalize

__all__ = [
    "PROFILES",
    "MAX_LOBES",
    "GRAZING_EPS",
    "COS_FLOOR",
    "profile",
    "profile_lobes",
    "warp",
    "times_cosine_power",
    "fit_tables",
]

MAX_LOBES = 4
GRAZING_EPS = 1e-6
COS_FLOOR = 0.5
# The fit also minimises the mean squared log error where the profile exceeds this fraction of
# its peak: bright lights in a heavy (GGX) tail dominate some renders, and an L2 fit alone
# underestimates the tail there by 2×.
LOG_FIT_FLOOR = 1e-3
# profile name -> (parameter name, grid of the parameter)
PROFILES = {
    "phong": ("exponent", np.geomspace(1.0, 1e6, 37)),
    "ggx": ("alpha", np.geomspace(1e-4, 1.0, 33)),
    "beckmann": ("alpha", np.geomspace(1e-4, 1.0, 33)),
    "ward": ("alpha", np.geomspace(1e-4, 1.0, 33)),
}


def _reference_scales(name: str, param: Tensor) -> tuple[Tensor, Tensor]:
    """(λ_ref, μ_ref) of a profile: the sharpness scale and the peak value."""
    if name == "phong":
        return param, torch.ones_like(param)
    a2 = param * param
    peak = torch.ones_like(param) if name == "ward" else 1.0 / (math.pi * a2)
    return 2.0 / a2, peak


def profile(name: str, param: Tensor, one_minus_t: Tensor) -> Tensor:
    """The profile (unnormalised, as in the BRDF) at 1 − t, t = cos(angle to the axis).

    Phong `max(0, t)^p`; GGX and Beckmann `D(t)`; Ward `exp(−tan²θ/α²)`; all 0 for t ≤ 0.
    `one_minus_t` is taken as given so that sharp profiles keep their precision."""
    u = one_minus_t
    t = 1.0 - u
    up = t > 0
    ts = torch.where(up, t, torch.ones_like(t))
    if name == "phong":
        value = torch.exp(param * torch.log1p(-torch.where(up, u, torch.zeros_like(u))))
    else:
        a2 = param * param
        s2 = u * (1.0 + t)  # 1 − t², without cancellation
        if name == "ggx":
            denom = a2 * ts * ts + s2
            value = a2 / (math.pi * denom * denom)
        else:
            value = torch.exp(-s2 / (a2 * ts * ts))
            if name == "beckmann":
                value = value / (math.pi * a2 * ts**4)
    return torch.where(up, value, torch.zeros_like(value))


# -- fitting ----------------------------------------------------------------------------------


def _fit_one(name: str, param: float, lobes: int, init: Tensor | None) -> Tensor:
    """Fit `lobes` co-axial SGs to one profile: returns [2, K] (log λ/λ_ref, log μ/μ_ref)."""
    p = torch.tensor(param, dtype=torch.float64)
    lam_ref, mu_ref = _reference_scales(name, p)
    # x = λ_ref (1 − t) on a log grid from 1e-7 to 2λ_ref (the antipode); trapezoid in log x.
    log_x = torch.linspace(math.log(1e-7), math.log(2.0 * float(lam_ref)), 3000, dtype=torch.float64)
    x = torch.exp(log_x)
    w = x * (log_x[1] - log_x[0])
    w[0] *= 0.5
    w[-1] *= 0.5
    target = profile(name, p, x / lam_ref) / mu_ref
    norm2 = (w * target * target).sum()
    energy = (w * target).sum()
    significant = target > LOG_FIT_FLOOR * target.max()
    if init is None:
        ladder = torch.tensor([1.0, 0.25, 4.0, 0.05][:lobes], dtype=torch.float64)
        init = torch.stack([ladder.log(), torch.full((lobes,), -math.log(lobes), dtype=torch.float64)])
    theta = init.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=200, tolerance_grad=1e-12,
                            tolerance_change=1e-14, history_size=50, line_search_fn="strong_wolfe")

    def loss():
        opt.zero_grad()
        lam = theta[0].exp()
        mu = theta[1].exp()
        approx = (mu * torch.exp(-lam * x[:, None])).sum(-1)
        l2 = (w * (approx - target) ** 2).sum() / norm2
        # one lobe cannot follow a tail: fitting it there would ruin the peak
        log_err = (approx[significant].log() - target[significant].log()).square().mean() if lobes > 1 else 0.0
        integral = (mu * (1.0 - torch.exp(-2.0 * lam_ref * lam)) / lam).sum()
        value = l2 + log_err + ((integral - energy) / energy) ** 2
        value.backward()
        return value

    for _ in range(2):
        opt.step(loss)
    result = theta.detach()
    order = torch.argsort(result[0], descending=True)
    return result[:, order]


def fit_tables() -> dict[str, dict[int, np.ndarray]]:
    """All tables: name -> K -> [P, 2, K] array, fitted along each grid with warm starts
    (so neighbouring entries describe the same lobes and interpolate sensibly)."""
    tables = {}
    for name, (_, grid) in PROFILES.items():
        tables[name] = {}
        for lobes in range(1, MAX_LOBES + 1):
            rows, init = [None] * len(grid), None
            # start where the shape has converged (sharp end) and walk towards broad lobes
            order = range(len(grid) - 1, -1, -1) if name == "phong" else range(len(grid))
            for i in order:
                init = _fit_one(name, float(grid[i]), lobes, init)
                rows[i] = init.numpy()
            tables[name][lobes] = np.stack(rows)
    return tables


def _write_tables(path: Path) -> None:
    tables = fit_tables()
    lines = [
        '"""Fitted SG lobe tables (generated by `python -m relight.brdf.sg_fit`; do not edit).',
        "",
        "TABLES[profile][K] is a [P, 2, K] nested list over the grid `sg_fit.PROFILES[profile]`:",
        "row 0 log(λ_k/λ_ref), row 1 log(μ_k/μ_ref), lobes by decreasing sharpness.",
        '"""',
        "",
        "TABLES = {",
    ]
    for name, per_k in tables.items():
        lines.append(f"    {name!r}: {{")
        for lobes, table in per_k.items():
            lines.append(f"        {lobes}: [")
            for row in table:
                cells = ", ".join("[" + ", ".join(f"{v:.9g}" for v in r) + "]" for r in row)
                lines.append(f"            [{cells}],")
            lines.append("        ],")
        lines.append("    },")
    lines.append("}")
    path.write_text("\n".join(lines) + "\n")


# -- evaluation -------------------------------------------------------------------------------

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
    log_p = torch.log(param).clamp(float(grid[0]), float(grid[-1]))
    i = torch.searchsorted(grid, log_p.detach().contiguous()).clamp(1, len(grid) - 1)
    g0, g1 = grid[i - 1], grid[i]
    s = ((log_p - g0) / (g1 - g0))[..., None, None]
    entry = table[i - 1] * (1.0 - s) + table[i] * s  # [*B, 2, K]
    lam_ref, mu_ref = _reference_scales(name, param)
    return entry[..., 0, :].exp() * lam_ref[..., None], entry[..., 1, :].exp() * mu_ref[..., None]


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


if __name__ == "__main__":
    _write_tables(Path(__file__).with_name("_sg_tables.py"))
