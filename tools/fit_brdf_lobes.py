"""Fit the SG lobe tables of relight.brdf.lobes and rewrite relight/brdf/_sg_tables.py.

    .venv/bin/python tools/fit_brdf_lobes.py [--only profiles|slices]

Profiles (`fit_tables`): K co-axial SGs per grid point of `lobes.PROFILES`, in the scaled
variable x = λ_ref (1 − t), fitted by L-BFGS along each grid with warm starts (so that
neighbouring entries describe the same lobes and interpolate sensibly). The loss is the
relative L2 error over the sphere (the peak), for K ≥ 2 the mean squared log error where the
profile exceeds LOG_FIT_FLOOR of its peak (the tail, which dominates the render when the bright
light is off the lobe) and the squared relative error of the integral (the lobe energy, which
dominates under broad light).

GGX slices (`fit_slice_table`): K lobes with free axes in the plane of incidence, free
sharpness and amplitude, fitted in float64 on SLICE_ALPHAS × SLICE_VIEWS. The loss is what a
render measures (`SliceProblem.loss`): the relative error under a point light anywhere above
the horizon on a uniform sky of SLICE_SKY of its power per steradian (so deep in the tail,
where the sky dominates, only the absolute error counts), pooled by a SLICE_NORM-norm (near the
worst direction), plus the energy error under uniform light (counting the leak below the
horizon, which the true slice does not have) and the relative L2 error.

The targets are the exact profiles and BRDFs (relight.brdf.microfacet, relight.brdf.models).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from relight.brdf.lobes import MAX_LOBES, PROFILES, SLICE_ALPHAS, SLICE_NDFS, SLICE_VIEWS, reference_scales, slice_entries
from relight.brdf.microfacet import profile
from relight.brdf.models import CookTorrance

TABLES_FILE = Path(__file__).resolve().parents[1] / "relight" / "brdf" / "_sg_tables.py"

# The fit also minimises the mean squared log error where the profile exceeds this fraction of
# its peak: bright lights in a heavy (GGX) tail dominate some renders, and an L2 fit alone
# underestimates the tail there by 2×.
LOG_FIT_FLOOR = 1e-3


def _fit_one(name: str, param: float, lobes: int, init: Tensor | None) -> Tensor:
    """Fit `lobes` co-axial SGs to one profile: returns [2, K] (log λ/λ_ref, log μ/μ_ref)."""
    p = torch.tensor(param, dtype=torch.float64)
    lam_ref, mu_ref = reference_scales(name, p)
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



# Loss (see `SliceProblem.loss`): a point light of power P in any direction above the horizon plus a
# uniform sky of radiance κP, for κ ≥ SLICE_SKY (1/sr); the worst case over κ is κ = SLICE_SKY
# or κ = ∞ (the relative error is monotone in κ), i.e. a floored pointwise relative error and
# the energy. The point-light errors are pooled by a SLICE_NORM-norm (close to the maximum).
SLICE_SKY = 0.1
SLICE_NORM = 4.0
SLICE_SMOOTH = 1e-2  # weight of the grid-neighbour differences in the joint refit
_SLICE_NODES = (64, 16)  # polar × azimuthal (half circle: the slice is symmetric) quadrature nodes


def _slice_axes(angle: Tensor) -> Tensor:
    """Unit vectors in the local plane of incidence (n = +z, mirror direction at +x)."""
    return torch.stack([torch.sin(angle), torch.zeros_like(angle), torch.cos(angle)], -1)


def _slice_nodes(alpha: Tensor, theta_o: Tensor) -> tuple[Tensor, Tensor]:
    """Quadrature of the whole sphere around the mirror direction, graded towards it:
    dirs [B, N, 3] (local frame), weights [B, N] (half the azimuths, doubled weights)."""
    n_t, n_p = _SLICE_NODES
    x, w = np.polynomial.legendre.leggauss(n_t)
    s = torch.from_numpy((x + 1.0) / 2.0)
    ws = torch.from_numpy(w / 2.0)
    c = 0.3 * alpha[:, None]  # the polar step grows geometrically beyond ~α
    a = torch.asinh(math.pi / c)
    t = c * torch.sinh(a * s)  # [B, n_t] polar angle around r, 0..π
    dt = c * a * torch.cosh(a * s) * ws
    phi = (torch.arange(n_p, dtype=torch.float64) + 0.5) * (math.pi / n_p)
    r = _slice_axes(theta_o)[:, None, None, :]
    e1 = _slice_axes(theta_o + 0.5 * math.pi)[:, None, None, :]
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    st, ct = torch.sin(t)[..., None, None], torch.cos(t)[..., None, None]
    dirs = ct * r + st * (torch.cos(phi)[:, None] * e1 + torch.sin(phi)[:, None] * e2)
    weights = (torch.sin(t) * dt)[..., None] * (2.0 * math.pi / n_p) * torch.ones(n_p, dtype=torch.float64)
    return dirs.reshape(len(alpha), -1, 3), weights.reshape(len(alpha), -1)




class SliceProblem:
    """The exact slices at a batch of (α, θo) on their quadrature nodes, and the fit loss."""

    def __init__(self, ndf: str, alpha: Tensor, theta_o: Tensor):
        self.alpha, self.theta_o = alpha, theta_o
        self.dirs, self.w = _slice_nodes(alpha, theta_o)
        n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        wo = _slice_axes(-theta_o)[:, None, :]
        params = {"specular": torch.ones(len(alpha), 1, 1, dtype=torch.float64), "alpha": alpha[:, None]}
        self.exact = CookTorrance(ndf).evaluate(n, self.dirs, wo, params)[..., 0] * self.dirs[..., 2].clamp_min(0.0)
        self.energy = (self.w * self.exact).sum(-1)
        self.norm2 = (self.w * self.exact.square()).sum(-1)
        upper = torch.where(self.dirs[..., 2] > 0, self.w, torch.zeros_like(self.w))
        self.upper = upper / upper.sum(-1, keepdim=True)

    def loss(self, theta: Tensor) -> Tensor:
        """Per problem [B]: the SLICE_NORM-norm over point-light directions above the horizon
        of (e(ω) + κE)/(F(ω) + κ∫F), κ = SLICE_SKY, plus (E/∫F)² and the relative L2 error,
        where e = SG − F and E = ∫e over the whole sphere (the leak below the horizon counts)."""
        # clamped (the bounds penalty pulls the entries back): an L-BFGS line search may try
        # entries whose exponentials overflow
        d, ell, m = theta.unbind(-2)
        clamped = torch.stack([d.clamp(-20.0, 20.0), ell.clamp(-15.0, 6.0), m.clamp(-30.0, 6.0)], -2)
        angle, lam, mu = slice_entries(clamped, self.alpha, self.theta_o)
        xi = _slice_axes(angle)  # [B, K, 3]
        dist2 = (self.dirs[:, :, None, :] - xi[:, None, :, :]).square().sum(-1)
        approx = (mu[:, None, :] * torch.exp(-0.5 * lam[:, None, :] * dist2)).sum(-1)
        e = approx - self.exact
        energy_err = (self.w * e).sum(-1)
        rel = (e + SLICE_SKY * energy_err[:, None]) / (self.exact + SLICE_SKY * self.energy[:, None])
        point = (self.upper * rel.square().pow(0.5 * SLICE_NORM)).sum(-1).pow(2.0 / SLICE_NORM)
        l2 = (self.w * e.square()).sum(-1) / self.norm2
        return point + (energy_err / self.energy).square() + l2 + _bounds_penalty(theta, self.alpha)


def _bounds_penalty(theta: Tensor, alpha: Tensor) -> Tensor:
    """Keeps entries in a sane box (a lobe that dies has no gradient and would drift, which
    ruins the interpolation): |offset| ≤ min(8, (π/2)/α), log λα² ∈ [−9, 3], log μα² ≥ −14."""
    d, lam, mu = theta[:, 0], theta[:, 1], theta[:, 2]
    limit = (0.5 * math.pi / alpha).clamp_max(8.0)[:, None]
    excess = [d.abs() - limit, lam - 3.0, -9.0 - lam, -14.0 - mu]
    return sum(torch.relu(x).square().sum(-1) for x in excess)


def _fit_slices(problem: SliceProblem, init: Tensor, pinned: bool) -> tuple[Tensor, Tensor]:
    """L-BFGS on the summed losses of a batch (independent problems); `pinned` keeps the axis
    offsets at 0 (normal view: a symmetric slice). Returns (entries [B, 3, K], losses [B])."""
    mask = torch.ones_like(init)
    if pinned:
        mask[:, 0] = 0.0
    theta = (init * mask).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=300, tolerance_grad=1e-10,
                            tolerance_change=1e-13, history_size=50, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        value = problem.loss(theta * mask).sum()
        value.backward()
        return value

    opt.step(closure)
    theta = (theta * mask).detach()
    with torch.no_grad():
        loss, start = problem.loss(theta), problem.loss(init * mask)
        bad = ~torch.isfinite(loss) | (loss > start)
        return torch.where(bad[:, None, None], init * mask, theta), torch.where(bad, start, loss)


def _initial_slices(count: int, lobes: int, spread: float) -> Tensor:
    """Co-axial lobes at normal view: λ ladder λα² = ½·spread^{−k}, amplitudes falling by e²."""
    k = torch.arange(lobes, dtype=torch.float64)
    row = torch.stack([torch.zeros(lobes, dtype=torch.float64), math.log(0.5) - k * math.log(spread),
                       math.log(0.08) - 2.0 * k])
    return row.expand(count, 3, lobes).clone()


def fit_slice_table(ndf: str, lobes: int, verbose: bool = False) -> np.ndarray:
    """The [A, V, 3, K] table of K fitted slice lobes over SLICE_ALPHAS × SLICE_VIEWS (float64).

    1. View by view, all α at once (independent problems, one batched L-BFGS), each problem
       warm-started from its own lobes at the previous view (so lobes keep their identity along
       θo); the normal view takes the best of several initial λ ladders.
    2. All grid points jointly, with SLICE_SMOOTH × the squared differences between grid
       neighbours added: the per-point optimum is not unique (lobes die, merge or swap), and
       the interpolation needs neighbouring entries that describe the same lobes.
    Lobes are sorted by decreasing sharpness at the normal view."""
    alpha = torch.tensor(SLICE_ALPHAS, dtype=torch.float64)
    ladders = [_initial_slices(len(alpha), lobes, s) for s in (3.0, 6.0, 12.0)]
    problems, columns, prev = [], [], None
    for j, view in enumerate(SLICE_VIEWS):
        problem = SliceProblem(ndf, alpha, torch.full_like(alpha, float(view)))
        problems.append(problem)
        best, best_loss = None, None
        for init in ladders if prev is None else [prev]:
            theta, loss = _fit_slices(problem, init, pinned=j == 0)
            if best is None:
                best, best_loss = theta, loss
            else:
                better = loss < best_loss
                best = torch.where(better[:, None, None], theta, best)
                best_loss = torch.minimum(loss, best_loss)
        if prev is None:
            order = torch.argsort(best[:, 1], dim=-1, descending=True)
            best = torch.gather(best, 2, order[:, None, :].expand_as(best))
        prev = best
        columns.append(best)
        if verbose:
            print(f"{ndf} K={lobes} view {math.degrees(view):.0f}°: loss median {float(best_loss.median()):.3g}"
                  f" max {float(best_loss.max()):.3g}", file=sys.stderr, flush=True)
    start = torch.stack(columns, 1)
    table = start.clone().requires_grad_(True)  # [A, V, 3, K]
    pin = torch.ones_like(table)
    pin[:, 0, 0] = 0.0
    opt = torch.optim.LBFGS([table], lr=1.0, max_iter=300, tolerance_grad=1e-10,
                            tolerance_change=1e-13, history_size=50, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        t = table * pin
        value = sum(p.loss(t[:, j]).sum() for j, p in enumerate(problems))
        value = value + SLICE_SMOOTH * (t.diff(dim=0).square().sum() + t.diff(dim=1).square().sum())
        value.backward()
        return value

    opt.step(closure)
    table = (table * pin).detach()
    with torch.no_grad():
        losses = torch.stack([p.loss(table[:, j]) for j, p in enumerate(problems)], 1)
    if not bool(torch.isfinite(losses).all()):
        table = start
    if verbose:
        print(f"{ndf} K={lobes} joint: loss median {float(losses.median()):.3g} max {float(losses.max()):.3g}",
              file=sys.stderr, flush=True)
    return table.numpy()


def _fit_worker(ndf: str, lobes: int, verbose: bool) -> np.ndarray:
    torch.set_num_threads(1)
    return fit_slice_table(ndf, lobes, verbose)


def fit_slice_tables(ndf: str = "ggx", verbose: bool = False, workers: int = 2) -> dict[int, np.ndarray]:
    """K -> fitted slice table for K = 1..MAX_LOBES, one process per K (`workers` at a time)."""

    order = list(range(MAX_LOBES, 0, -1))  # the slowest first
    with ProcessPoolExecutor(workers) as pool:
        tables = pool.map(_fit_worker, [ndf] * len(order), order, [verbose] * len(order))
        return dict(sorted(zip(order, tables)))


def _table_lines(name: str, tables: dict) -> list[str]:
    lines = [f"{name} = {{"]
    for key, per_k in tables.items():
        lines.append(f"    {key!r}: {{")
        for lobes, table in per_k.items():
            lines.append(f"        {lobes}: {_nested(np.asarray(table))},")
        lines.append("    },")
    lines.append("}")
    return lines


def _nested(array: np.ndarray) -> str:
    if array.ndim == 1:
        return "[" + ", ".join(f"{v:.7g}" for v in array) + "]"
    return "[" + ", ".join(_nested(a) for a in array) + "]"


def _write_tables(path: Path, profiles: bool, slices: bool, verbose: bool = False) -> None:
    """Refit the profile tables and/or the slice tables; keep the other kind as it is."""
    from relight.brdf import _sg_tables

    tables = fit_tables() if profiles else _sg_tables.TABLES
    slice_tables = {ndf: fit_slice_tables(ndf, verbose) for ndf in SLICE_NDFS} if slices else _sg_tables.SLICE_TABLES
    lines = [
        '"""Fitted SG lobe tables (generated by `tools/fit_brdf_lobes.py`; do not edit).',
        "",
        "TABLES[profile][K] is a [P, 2, K] nested list over the grid `lobes.PROFILES[profile]`:",
        "row 0 log(λ_k/λ_ref), row 1 log(μ_k/μ_ref), lobes by decreasing sharpness.",
        "SLICE_TABLES[ndf][K] is a [A, V, 3, K] nested list over `lobes.SLICE_ALPHAS` ×",
        "`lobes.SLICE_VIEWS`: row 0 the axis offset from the mirror direction towards n in units",
        "of α, row 1 log(λ_k α²), row 2 log(μ_k α²) (specular = 1, Fresnel = 1).",
        '"""',
        "",
        *_table_lines("TABLES", tables),
        "",
        *_table_lines("SLICE_TABLES", slice_tables),
    ]
    text = "\n".join(lines) + "\n"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(path)



def main() -> None:
    parser = argparse.ArgumentParser(description="refit the SG tables into relight/brdf/_sg_tables.py")
    parser.add_argument("--only", choices=("profiles", "slices"), help="refit one kind, keep the other")
    args = parser.parse_args()
    torch.set_num_threads(min(2, torch.get_num_threads()))
    _write_tables(TABLES_FILE, args.only != "slices", args.only != "profiles", verbose=True)


if __name__ == "__main__":
    main()
