"""Real spherical harmonics (SH): the Sloan et al. 2002 baseline for comparisons.

Conventions.
- `bands` L means the degrees l = 0 .. L−1: L² functions, index `i = l(l+1) + m`, m = −l .. l.
  Coefficient vectors put that index first: `[L², ...]` (trailing dims, e.g. RGB, broadcast).
- Pole and azimuth: the textbook z-pole harmonics written in the local frame
  `F = directions.frame(+Y)`, the frame of `quadrature.product_rule`'s default pole and of the
  HEALPix axis mapping (`healpix.HEALPIX_TO_WORLD`). For a world direction d the local axes are
  `(x, y, z) = (d.x, −d.z, d.y)`, so `θ = acos(d.y)` and `φ = atan2(−d.z, d.x)`; on the lat-long
  map of DESIGN.md, `v = θ/π` and `u = (1/4 − φ/2π) mod 1`.
- Orthonormal over the sphere, with no Condon–Shortley phase in the real functions:
  `Y_l0 = N_l0 P_l(cos θ)`, `Y_lm = √2 N_lm P_l^m(cos θ) cos mφ` and
  `Y_l,−m = √2 N_lm P_l^m(cos θ) sin mφ` for m > 0, with `P_l^m = sin^m θ · d^m P_l / dz^m`
  and `N_lm = sqrt((2l+1)/(4π) · (l−m)!/(l+m)!)`. Hence `Y_1,−1 = c·y`, `Y_10 = c·z`,
  `Y_11 = c·x` (c = sqrt(3/4π)) in local axes, i.e. ∝ −d.z, d.y and d.x in world axes. Against
  the complex, Condon–Shortley-phased `Y_l^m` (scipy's `sph_harm_y`):
  `Y_lm = √2 (−1)^m Re Y_l^m` and `Y_l,−m = √2 (−1)^m Im Y_l^m`.

Numerics.
- Evaluation is polynomial in the unit vector, so no angle is ever formed: `sin^m θ · e^{imφ}`
  is `(x + iy)^m`, built by complex multiplication, and the orthonormalised `P_l^m / sin^m θ` is
  a polynomial in z from the standard recurrence `Q_mm = Q_{m−1,m−1} sqrt((2m+1)/(2m))`,
  `Q_lm = a_lm (z Q_{l−1,m} − b_lm Q_{l−2,m})`, `a_lm = sqrt((4l²−1)/(l²−m²))`,
  `b_lm = sqrt(((l−1)²−m²)/(4(l−1)²−1))`. No factorial appears (coefficients are square roots
  of ratios of O(l²) integers), nothing divides by sin θ and there is no atan2, so values and
  gradients are finite and accurate at and next to the poles (tested to l = 20, at ±Y and
  1e-12 rad from it, against 50-digit mpmath). The recurrence in l is forward-stable.
- float32 and float64 are evaluated in their own dtype; float16/bfloat16 are promoted to float32.
- Triple products use the real Gaunt tensor `C_ijk = ∫ Y_i Y_j Y_k dω`, see `gaunt`.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import frame, normalize
from relight.sphere.quadrature import product_rule
from relight.sphere.numerics import working_dtype

__all__ = [
    "num_coeffs",
    "evaluate",
    "project",
    "project_samples",
    "synthesize",
    "gaunt",
    "triple_product",
    "product_matrix",
]

# Quadrature values below this are rounding noise (≤ 1e-15) of an integral that the selection
# rules allow but that vanishes (an accidental zero of a Wigner 3j symbol, or cancelling
# complex terms); the smallest genuine real Gaunt coefficients are 2.5e-5 (bands 16) and
# 9.6e-7 (bands 21).
_GAUNT_ZERO = 1e-12


def _check_bands(bands: int) -> int:
    if isinstance(bands, bool) or not isinstance(bands, int) or bands < 1:
        raise ValueError(f"bands must be a positive integer (degrees l < bands), got {bands!r}")
    return bands


def num_coeffs(bands: int) -> int:
    """Number of SH coefficients with degrees l = 0 .. bands−1: bands²."""
    return _check_bands(bands) ** 2


def _bands_of(coeffs: Tensor, bands: int | None = None) -> int:
    """Band count of a coefficient tensor `[bands², ...]`, checked against `bands` if given."""
    n = coeffs.shape[0] if coeffs.dim() else 0
    root = math.isqrt(n)
    if root * root != n or n == 0 or (bands is not None and n != num_coeffs(bands)):
        expected = f"{num_coeffs(bands)} (bands = {bands})" if bands is not None else "a square"
        shape = tuple(coeffs.shape)
        raise ValueError(f"SH coefficients need a leading dim of {expected}, got shape {shape}")
    return root


def evaluate(dirs: Float[Tensor, "*B 3"], bands: int) -> Float[Tensor, "*B K"]:
    """All real SH of degree l < bands at `dirs`: `[*B, bands²]`, index l(l+1) + m.

    `dirs` is renormalised first. Output dtype is that of `dirs` (float32 for half
    precisions), on its device; differentiable, with finite gradients everywhere.
    """
    _check_bands(bands)
    dtype = working_dtype(dirs)
    d = normalize(dirs.to(dtype))
    pole = torch.tensor([0.0, 1.0, 0.0], dtype=dtype, device=d.device)
    x, y, z = (d @ frame(pole)).unbind(-1)  # local axes (d.x, −d.z, d.y)
    out: list[Tensor | None] = [None] * (bands * bands)
    re, im = torch.ones_like(z), torch.zeros_like(z)  # (x + iy)^m = sin^m θ e^{imφ}
    q_mm = 1.0 / math.sqrt(4.0 * math.pi)
    for m in range(bands):
        if m > 0:
            re, im = x * re - y * im, x * im + y * re
            q_mm *= math.sqrt((2 * m + 1) / (2 * m))
        q_prev2 = torch.zeros_like(z)
        q_prev = torch.full_like(z, q_mm)
        for l in range(m, bands):
            if l > m:
                a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
                b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
                q_prev, q_prev2 = a * (z * q_prev - b * q_prev2), q_prev
            centre = l * (l + 1)
            if m == 0:
                out[centre] = q_prev
            else:
                out[centre + m] = math.sqrt(2.0) * q_prev * re
                out[centre - m] = math.sqrt(2.0) * q_prev * im
    return torch.stack(out, dim=-1)


def project_samples(
    dirs: Float[Tensor, "N 3"],
    weights: Float[Tensor, "N"],
    values: Float[Tensor, "N *C"],
    bands: int,
) -> Float[Tensor, "K *C"]:
    """SH coefficients `[bands², *C]` of sampled data: `c_i = Σ_n w_n Y_i(ω_n) f(ω_n)`.

    `weights` are the samples' solid angles (a quadrature rule, or lat-long pixel solid angles
    `sin θ Δθ Δφ`); the result has the promoted dtype of the inputs (at least float32).
    """
    dtype = working_dtype(dirs, weights, values)
    basis = evaluate(dirs.to(dtype), bands) * weights.to(dtype)[:, None]
    flat = values.to(dtype).reshape(values.shape[0], -1)
    return (basis.T @ flat).reshape(basis.shape[1], *values.shape[1:])


def project(
    f: Callable[[Tensor], Tensor], bands: int, n: int | None = None
) -> Float[Tensor, "K *C"]:
    """SH coefficients `[bands², *C]` of a spherical function by a product quadrature rule.

    `f` maps float64 directions `[N, 3]` to values `[N, *C]`. The rule has `n` Gauss–Legendre
    nodes in cos θ and `2n` in azimuth (default n = 2·bands) and integrates spherical
    polynomials of degree ≤ 2n − 1 exactly, so the projection is exact when f is band-limited
    to degree 2n − bands (3·bands by default).
    """
    n = 2 * _check_bands(bands) if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n (polar quadrature nodes) must be a positive integer, got {n!r}")
    dirs, weights = product_rule(n, 2 * n)
    return project_samples(dirs, weights, f(dirs), bands)


def synthesize(
    coeffs: Float[Tensor, "K *C"], dirs: Float[Tensor, "*B 3"], bands: int
) -> Float[Tensor, "*B *C"]:
    """Σ_i c_i Y_i(ω) at `dirs`: `[*B, *C]` for coefficients `[bands², *C]`."""
    _bands_of(coeffs, bands)
    dtype = working_dtype(coeffs, dirs)
    return torch.tensordot(evaluate(dirs.to(dtype), bands), coeffs.to(dtype), dims=1)


@functools.lru_cache(maxsize=None)
def _gaunt_entries(bands: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices `[3, nnz]` (all permutations, sorted) and float64 values of the real Gaunt tensor."""
    n = bands * bands
    l = np.repeat(np.arange(bands), 2 * np.arange(bands) + 1)
    m = np.arange(n) - l * (l + 1)
    am, neg = np.abs(m), (m < 0).astype(np.int64)
    # Exact for the degree-3(L−1) integrands: Gauss in cos θ, trapezoid in φ.
    degree = 3 * (bands - 1)
    dirs, w = product_rule(degree // 2 + 1, degree + 1)
    basis = evaluate(dirs, bands).numpy().T.copy()  # [n, nodes], rows contiguous for gathers
    weighted = basis * w.numpy()
    j_all, k_all = np.triu_indices(n)
    triples, values = [], []
    for i in range(n):
        # Selection rules of real Gaunt coefficients, over triples i ≤ j ≤ k: triangle and even
        # parity in l; |m_k| = |m_i| ± |m_j| (the azimuthal integral of three cos/sin); an even
        # number of sin-type (m < 0) factors (the integrand must be even in φ).
        j, k = j_all[j_all >= i], k_all[j_all >= i]
        lj, lk, amj, amk = l[j], l[k], am[j], am[k]
        ok = (lk >= np.abs(l[i] - lj)) & (lk <= l[i] + lj) & ((l[i] + lj + lk) % 2 == 0)
        ok &= (amk == am[i] + amj) | (amk == np.abs(am[i] - amj))
        ok &= (neg[i] + neg[j] + neg[k]) % 2 == 0
        j, k = j[ok], k[ok]
        v = (basis[j] * basis[k]) @ weighted[i]
        keep = np.abs(v) > _GAUNT_ZERO
        triples.append(np.stack([np.full(int(keep.sum()), i), j[keep], k[keep]]))
        values.append(v[keep])
    ijk, v = np.concatenate(triples, axis=1), np.concatenate(values)
    perms = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))
    all_ijk = np.concatenate([ijk[list(p)] for p in perms], axis=1)
    flat, first = np.unique(np.ravel_multi_index(all_ijk, (n, n, n)), return_index=True)
    indices = np.stack(np.unravel_index(flat, (n, n, n)))
    values_all = np.tile(v, len(perms))[first]
    indices.flags.writeable = values_all.flags.writeable = False
    return indices, values_all


def gaunt(
    bands: int, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> Tensor:
    """Real Gaunt tensor `C[i, j, k] = ∫ Y_i Y_j Y_k dω`, sparse COO `[bands², bands², bands²]`.

    Symmetric in (i, j, k), coalesced, stored with all permutations. Each entry is computed in
    float64 by a Gauss × trapezoid rule exact for the degree-3(bands−1) integrand (error ~1e-16),
    only on the index triples allowed by the selection rules (`_gaunt_entries`); the float64
    result is cached per `bands` (≈2 s to build for bands 16 on 2 CPU cores, 0.1 s for 8) and
    cast on each call. Non-zeros, counting all permutations: bands 4: 353 of 4 096 (8.6 %);
    8: 12 868 of 262 144 (4.9 %); 16: 442 232 of 16 777 216 (2.6 %).
    """
    indices, values = _gaunt_entries(_check_bands(bands))
    n = bands * bands
    return torch.sparse_coo_tensor(
        torch.from_numpy(indices.copy()).to(device),
        torch.from_numpy(values.copy()).to(device=device, dtype=dtype),
        (n, n, n),
        is_coalesced=True,
        check_invariants=False,  # indices are sorted and unique by construction
    )


def _gaunt_parts(
    C: Tensor | None, bands: int, dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    if C is None:
        C = gaunt(bands, dtype=dtype, device=device)
    n = bands * bands
    if tuple(C.shape) != (n, n, n):
        raise ValueError(f"Gaunt tensor must have shape {(n, n, n)}, got {tuple(C.shape)}")
    C = C.coalesce()
    i, j, k = C.indices().to(device)
    return i, j, k, C.values().to(device=device, dtype=dtype)


def triple_product(
    a: Float[Tensor, "K *C"],
    b: Float[Tensor, "K *C"],
    c: Float[Tensor, "K *C"],
    C: Tensor | None = None,
) -> Float[Tensor, "*C"]:
    """`∫ (Σ a_i Y_i)(Σ b_j Y_j)(Σ c_k Y_k) dω = Σ_ijk C_ijk a_i b_j c_k`.

    Coefficients `[bands², *C]` with broadcasting trailing dims; `C` is `gaunt(bands)` (built and
    cached when omitted). Costs and holds O(nnz · prod(*C)); differentiable in a, b and c.
    """
    bands = _bands_of(a)
    _bands_of(b, bands)
    _bands_of(c, bands)
    dtype = working_dtype(a, b, c)
    i, j, k, v = _gaunt_parts(C, bands, dtype, a.device)
    ndim = len(torch.broadcast_shapes(a.shape[1:], b.shape[1:], c.shape[1:]))

    def gathered(x: Tensor, index: Tensor) -> Tensor:
        # Trailing dims broadcast right-aligned, as if the coefficient dim were not there.
        x = x.to(dtype)[index]
        return x.reshape(x.shape[0], *([1] * (ndim + 1 - x.dim())), *x.shape[1:])

    v = v.reshape(-1, *([1] * ndim))
    return (v * gathered(a, i) * gathered(b, j) * gathered(c, k)).sum(0)


def product_matrix(a: Float[Tensor, "K *C"], C: Tensor | None = None) -> Float[Tensor, "K K *C"]:
    """Ng et al.'s product matrix `M_jk = Σ_i a_i C_ijk`, dense `[bands², bands², *C]`.

    `M @ b` projects the product (Σ a_i Y_i)(Σ b_j Y_j) back onto the first bands² SH, and
    `c · M b` is `triple_product(a, b, c)`. M is symmetric. Differentiable in a.
    """
    bands = _bands_of(a)
    dtype = working_dtype(a)
    i, j, k, v = _gaunt_parts(C, bands, dtype, a.device)
    a = a.to(dtype)
    n = bands * bands
    contrib = v.reshape(-1, *([1] * (a.dim() - 1))) * a[i]
    matrix = torch.zeros((n * n, *a.shape[1:]), dtype=dtype, device=a.device)
    return matrix.index_add(0, j * n + k, contrib).reshape(n, n, *a.shape[1:])
