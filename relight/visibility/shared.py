"""Every lobe of a point from one set of shadow rays ("shared" in `lobe_visibility`).

Rays. Each point casts one ray per pixel of HEALPix `ray_nside` (NESTED order) above its
horizon: the pixel centre jittered by a random tangent offset of up to ±½ the pixel spacing along
each axis of a frame at the centre (stratified: one ray per equal-area cell; the jitter turns
the grid's aliasing into noise that averages out between points). The jittered grids come from
a fixed pool of `JITTER_POOL`, one drawn per point (so generating directions costs a gather).
A ray counts as "above" when its jittered direction has n·ω > 0; a point with a zero normal uses
the whole sphere. Origins move off the surface along the normal
(`relight.geometry.rays.offset_origins`), once per point.

Grid. Per point the rays give two counts per pixel: rays above the horizon `a` and rays above it
that escape `v`. NESTED order makes a pyramid of them free: the counts of a pixel at nside/2 are
the sums over its 4 children. Lobe k is read at the coarsest level whose pixel spacing is at
most `FOOTPRINT_RESOLUTION` σ_k (σ = 1/√λ), not finer than `ray_nside`:

    V_k = Σ_s W_ks v_s / Σ_s W_ks a_s,    W_ks = Σ_{r ∈ s} exp(λ_k(c_r·ξ_k − m_k))

with c_r the ray-grid centres in pixel s (a quadrature of the lobe's integral over the pixel;
m_k = the largest c_r·ξ_k, so the nearest pixel weighs 1 and no lobe underflows to an empty
footprint). Weights below `FOOTPRINT_CUT` are dropped; the footprints of a lobe basis are
built once (`Footprints`, cached per basis) and applied as one sparse product per level for a
chunk of points (SciPy CSR). The denominator restricts the lobe to the hemisphere with the same
rays as the numerator (a ratio estimator, as `reference`).

Sharp lobes. A lobe with σ_k < `SHARP_LIMIT` × the ray spacing (the sun, peak lobes, a finest
level finer than the rays) is sharper than the grid can resolve: with `sharp_rays` > 0 it gets
its own rays drawn from the lobe (`reference.ray_visibility`), with 0 (the default) it is read at
the ray grid, where its footprint is the one or few pixels nearest its axis.

BRDF lobes. With a BRDF lobe per point, every lobe is read at the ray grid with the per-point
weight W_ks·G_B(c_s) (the product lobe light × BRDF, evaluated at the pixel centres); a pair whose
product lobe is sharp gets its own rays of the product lobe (max(`sharp_rays`, 16) of them).

Culled pairs (`relight.visibility.culling`'s hemisphere test, applied as one threshold on n·ξ per
lobe, `cull_cosines`) and pairs with no ray of their footprint above the horizon hold 1, as in
`lobes.lobe_visibility`. Accuracy against the per-lobe ray reference and run time are measured
by `relight bench visibility`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere import healpix
from relight.sphere.directions import frame, normalize

DEFAULT_RAY_NSIDE = 8
FOOTPRINT_RESOLUTION = 0.75
FOOTPRINT_CUT = 1e-4
SHARP_LIMIT = 1.0
DEFAULT_SHARP_RAYS = 0
RAYS_PER_CHUNK = 1 << 22


def ray_spacing(ray_nside: int) -> float:
    return healpix.angular_spacing(ray_nside)


def lobe_nside(lam: Tensor, ray_nside: int) -> Tensor:
    """The nside each lobe is read at (int64 [K]): the coarsest with spacing ≤ 0.75 σ, ≤ ray_nside."""
    sigma = torch.rsqrt(lam.double().clamp_min(1e-30))
    levels = int(math.log2(ray_nside))
    out = torch.full(lam.shape, ray_nside, dtype=torch.int64)
    for ell in range(levels, -1, -1):
        out = torch.where(FOOTPRINT_RESOLUTION * sigma >= healpix.angular_spacing(2**ell), 2**ell, out)
    return out


def is_sharp(lam: Tensor, ray_nside: int) -> Tensor:
    """bool: σ < SHARP_LIMIT × the ray spacing."""
    return torch.rsqrt(lam.double().clamp_min(1e-30)) < SHARP_LIMIT * ray_spacing(ray_nside)


@dataclass
class Level:
    nside: int
    lobes: Tensor  # int64 [K_l]: which lobes of the basis are read at this level
    weights: "scipy.sparse.csr_matrix"  # float32 [K_l, S_l]


@dataclass
class Footprints:
    """The lobes' footprints on the pyramid of a ray grid (one basis; see the module notes)."""

    ray_nside: int
    levels: list[Level]
    nnz: int

    @classmethod
    def build(
        cls, xi: Tensor, lam: Tensor, ray_nside: int, lobes: Tensor | None = None, finest: bool = False
    ) -> "Footprints":
        """Footprints of lobes `lobes` (default all) of (xi [K, 3] unit, lam [K]), on the CPU;
        `finest`: every lobe on the ray grid itself."""
        xi, lam = xi.detach().cpu().double(), lam.detach().cpu().double()
        if lobes is None:
            lobes = torch.arange(len(lam))
        centres = healpix.centers(ray_nside, nest=True)  # float64 [S, 3]
        nsides = lobe_nside(lam[lobes], ray_nside)
        if finest:
            nsides = torch.full_like(nsides, ray_nside)
        levels, nnz = [], 0
        for nside in sorted(set(nsides.tolist())):
            members = lobes[nsides == nside]
            group = (ray_nside // nside) ** 2
            rows = []
            for start in range(0, len(members), 256):
                k = members[start : start + 256]
                cos = (xi[k] @ centres.T).clamp(-1.0, 1.0)  # [k, S]
                w = torch.exp(lam[k, None] * (cos - cos.max(-1, keepdim=True).values))
                w = w.reshape(len(k), -1, group).sum(-1)
                w = w / w.max(-1, keepdim=True).values  # the heaviest pixel weighs 1
                w = torch.where(w >= FOOTPRINT_CUT, w, 0.0)
                rows.append(w.float())
            w = torch.cat(rows)
            count = int((w > 0).sum())
            nnz += count
            # SciPy's CSR @ dense product: 4× torch's dense and 2.4× its CSR product on the
            # finest level of a 1020-lobe basis (the footprints are ~2 % full).
            levels.append(Level(nside, members, scipy.sparse.csr_matrix(w.numpy())))
        return cls(ray_nside, levels, nnz)


_CACHE: dict[tuple, Footprints] = {}


def footprints(xi: Tensor, lam: Tensor, ray_nside: int, lobes: Tensor, finest: bool = False) -> Footprints:
    """`Footprints.build`, memoised on the basis (a few bases per process at most)."""
    key = (ray_nside, finest, xi.detach().cpu().float().numpy().tobytes(),
           lam.detach().cpu().float().numpy().tobytes(), lobes.numpy().tobytes())  # fmt: skip
    if key not in _CACHE:
        if len(_CACHE) > 8:
            _CACHE.clear()
        _CACHE[key] = Footprints.build(xi, lam, ray_nside, lobes, finest)
    return _CACHE[key]


def _tangents(centres: Tensor) -> tuple[Tensor, Tensor]:
    f = frame(centres)
    return f[..., 0], f[..., 1]


_CULL: dict[bytes, Tensor] = {}


def cull_cosines(lam: Tensor) -> Tensor:
    """`_cull_cosines`, memoised on the sharpness (a few bases per process at most)."""
    key = lam.detach().cpu().double().numpy().tobytes()
    if key not in _CULL:
        if len(_CULL) > 8:
            _CULL.clear()
        _CULL[key] = _cull_cosines(lam)
    return _CULL[key]


def _cull_cosines(lam: Tensor) -> Tensor:
    """Per lobe, the smallest n·ξ at which `culling.hemisphere_mask` keeps it (float64 [K]):
    the kept fraction of the lobe above the horizon grows with n·ξ, so a bisection on it turns
    the [P, K] mask into one comparison with n @ ξᵀ (−2 when every n·ξ is kept)."""
    from relight.sphere import sg
    from relight.visibility.culling import HEMISPHERE_CULL

    lam = lam.detach().cpu().double()
    one = torch.ones((), dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)

    def fraction(c):
        normal = torch.stack([torch.sqrt((1 - c * c).clamp_min(0.0)), torch.zeros_like(c), c], -1)
        return sg.hemisphere_integral(up.expand(len(c), 3), lam, one, normal) / sg.integral(lam, one)

    lo, hi = torch.full_like(lam, -1.0), torch.ones_like(lam)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        keep = fraction(mid) >= HEMISPHERE_CULL
        lo, hi = torch.where(keep, lo, mid), torch.where(keep, mid, hi)
    return torch.where(fraction(lo) >= HEMISPHERE_CULL, -2.0, hi)


def hemisphere_keep(normals: Tensor, xi: Tensor, cull: Tensor) -> Tensor:
    """bool [P, K]: `culling.hemisphere_mask` from the thresholds of `cull_cosines`."""
    degenerate = (normals * normals).sum(-1) == 0
    return (normals.double() @ xi.double().T >= cull[None]) | degenerate[:, None]


def _apply(weights, counts: Tensor) -> Tensor:
    """A level's weights [K_l, S_l] @ counts [S_l, M] (C-contiguous) → [K_l, M]."""
    return torch.from_numpy(weights @ counts.contiguous().numpy()).to(torch.float32)


JITTER_POOL = 64


_POOLS: dict[int, Tensor] = {}


def jittered_grids(ray_nside: int) -> Float[Tensor, "J S 3"]:
    """`JITTER_POOL` jittered copies of the ray grid (module notes), float32, fixed seed."""
    if ray_nside not in _POOLS:
        centres = healpix.centers(ray_nside, nest=True)  # float64
        t1, t2 = _tangents(centres)
        generator = torch.Generator().manual_seed(ray_nside)
        jitter = (torch.rand(JITTER_POOL, len(centres), 2, dtype=torch.float64, generator=generator) - 0.5)
        jitter = jitter * ray_spacing(ray_nside)
        _POOLS[ray_nside] = normalize(centres + jitter[..., :1] * t1 + jitter[..., 1:] * t2).float()
    return _POOLS[ray_nside]


def trace_counts(caster, points: Tensor, normals: Tensor, ray_nside: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Rays above the horizon `a` and escaping rays `v` per ray-grid pixel: float32 [S, P] each
    (S = 12·ray_nside², NESTED; pixel-major, the layout the sparse products read). points [P, 3]; normals unit or zero [P, 3]. Each point draws
    one of `JITTER_POOL` jittered grids at random."""
    from relight.geometry.rays import offset_origins

    pool = jittered_grids(ray_nside)
    p = points.detach().cpu().double()
    n = normals.detach().cpu().float()
    pick = torch.randint(len(pool), (len(p),), generator=generator)
    degenerate = (n * n).sum(-1) == 0
    above = (torch.einsum("psc,pc->ps", pool[pick], n) > 0) | degenerate[:, None]
    pair, ray = torch.nonzero(above, as_tuple=True)
    d = pool[pick[pair], ray].numpy()
    scale = float(getattr(caster, "scale", 1.0))
    # Off the surface along the normal, once per point (every ray leaves on the normal's side).
    lifted = offset_origins(p.numpy(), n.double().numpy(), n.double().numpy(), scale).astype(np.float32)
    origins = lifted[pair.numpy()]
    bad = degenerate[pair].numpy()
    if bad.any():
        origins[bad] = offset_origins(p.numpy()[pair.numpy()[bad]], np.zeros((int(bad.sum()), 3)), d[bad], scale)
    blocked = torch.from_numpy(caster.occluded(origins, d, unit=True))
    a = above.T.to(torch.float32).contiguous()
    v = torch.zeros_like(a)
    v[ray, pair] = (~blocked).to(torch.float32)
    return a, v


def grid_visibility(
    a: Tensor, v: Tensor, prints: Footprints, n_lobes: int, brdf: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Visible fraction [P, K] (float32) and a mask [P, K] of pairs with a footprint above the
    horizon, from counts a, v [S, P] (NESTED at prints.ray_nside). `brdf` [S, P]: per-point
    weights on the ray grid (then every level must be the ray grid's)."""
    s, n_points = a.shape
    out = torch.ones(n_points, n_lobes, dtype=torch.float32)
    ok = torch.zeros(n_points, n_lobes, dtype=torch.bool)
    both = torch.cat([v, a], 1) if brdf is None else torch.cat([v * brdf, a * brdf], 1)  # [S, 2P]
    for level in prints.levels:
        group = s // (12 * level.nside**2)
        x = both.reshape(-1, group, 2 * n_points).sum(1) if group > 1 else both
        r = _apply(level.weights, x)  # [K_l, 2P]
        num, den = r[:, :n_points].T, r[:, n_points:].T
        has = den > 0
        out[:, level.lobes] = torch.where(has, (num / den.clamp_min(1e-30)).clamp(0.0, 1.0), 1.0)
        ok[:, level.lobes] = has
    return out, ok


def shared_visibility(
    caster,
    points: Float[Tensor, "P 3"],
    normals: Float[Tensor, "P 3"],
    xi: Float[Tensor, "K 3"],
    lam: Float[Tensor, "K"],
    keep_fn,
    brdf_xi: Tensor | None,
    brdf_lam: Tensor | None,
    ray_nside: int,
    sharp_rays: int,
    generator: torch.Generator,
) -> Float[Tensor, "P K"]:
    """`lobe_visibility(method="shared")` on the CPU (module notes): float32 [P, K].

    points float32 [P, 3], normals unit or zero, xi unit, lam > 0, all on the CPU; `keep_fn(sl)`
    gives (keep [p, K] bool, axes, sharpness) for the points `sl`: the pairs to trace and the
    weighting lobes ([K] shared, or [p, K] products with the BRDF lobe).
    """
    from relight.visibility.reference import ray_visibility

    n_points, n_lobes = len(points), len(xi)
    out = torch.ones(n_points, n_lobes, dtype=torch.float32)
    sharp = is_sharp(lam, ray_nside) if brdf_xi is None else torch.zeros(n_lobes, dtype=torch.bool)
    if sharp_rays <= 0 and brdf_xi is None:
        sharp[:] = False
    grid_lobes = torch.nonzero(~sharp).squeeze(1)
    prints = footprints(xi, lam, ray_nside, grid_lobes, finest=brdf_xi is not None) if len(grid_lobes) else None
    centres = healpix.centers(ray_nside, nest=True).float() if brdf_xi is not None else None
    chunk = max(1, RAYS_PER_CHUNK // (12 * ray_nside**2))
    for begin in range(0, n_points, chunk):
        sl = slice(begin, min(begin + chunk, n_points))
        keep, axes, sharpness = keep_fn(sl)
        if not bool(keep.any()):
            continue
        p, n = points[sl], normals[sl]
        values = torch.ones(len(p), n_lobes, dtype=torch.float32)
        own = keep & sharp[None]
        if brdf_xi is not None:
            own = keep & is_sharp(sharpness, ray_nside)
        if prints is not None and bool((keep & ~own).any()):
            a, v = trace_counts(caster, p, n, ray_nside, generator)
            weight = None
            if brdf_xi is not None:
                cos = brdf_xi[sl] @ centres.T  # [p, S]
                lb = brdf_lam[sl, None]
                weight = torch.exp(lb * (cos - cos.max(-1, keepdim=True).values)).T
            grid, _ = grid_visibility(a, v, prints, n_lobes, weight)
            values = torch.where(keep & ~own, grid, values)
        pair_p, pair_k = torch.nonzero(own, as_tuple=True)
        if len(pair_p):
            count = max(sharp_rays, 16) if brdf_xi is not None else sharp_rays
            ax = axes[pair_k] if axes.dim() == 2 else axes[pair_p, pair_k]
            sh = sharpness[pair_k] if sharpness.dim() == 1 else sharpness[pair_p, pair_k]
            values[pair_p, pair_k] = ray_visibility(caster, p[pair_p], n[pair_p], ax, sh, count, generator).float()
        out[sl] = torch.where(keep, values, 1.0)
    return out
