"""Spherical radial basis functions besides the SG: Poisson and multiquadric kernels.

Every kernel here is zonal: with t = ω·c and q = ‖ω − c‖² = 2(1 − t) ∈ [0, 4] it depends
on ω only through q. The thesis (slide "Spherical Radial Basis Functions") defines, and this
module keeps exactly,

- Poisson(ω; c, λ, μ) = μ (1 − λ²) / (1 − 2λt + λ²)^{3/2}, 0 ≤ λ < 1. λ is a bandwidth,
  not a sharpness: λ = 0 is the constant μ, λ → 1 a spike of height μ(1 + λ)/(1 − λ)² and
  q-width ≈ (1 − λ)²/λ with a heavy q^{−3/2} tail. This is 4π times the unit-mass
  Abel–Poisson kernel Σ (2n+1)/(4π) λⁿ Pₙ(t): its integral is 4πμ for every λ, and two of
  them convolve in closed form (`poisson_inner_product`).
- Multiquadric(ω; c, λ, μ) = μ √(1 + (λt)²), λ ≥ 0, as written on the slide. It is even in
  t: μ on the great circle t = 0, μ√(1 + λ²) at ±c, not localised.

The kernel usually called the spherical multiquadric is Hardy's multiquadric restricted to
the sphere, √(1 + λ² − 2λt) = ‖ω − λc‖ (λ ≥ 0), and its inverse 1/‖ω − λc‖; both are in
`hardy_evaluate(..., inverse=...)`. Hardy's grows away from c (minimum |1 − λ| at c, a cone
point at λ = 1); the inverse one is localised at c, the Legendre generating function
Σ λⁿ Pₙ(t) for λ < 1, singular at ω = c for λ = 1. Spherical Gaussians live in `sg`; here
they are the kind "sg" of `Kernel`.

Closed-form integrals over the sphere (dω = 2π dt; with u = 1 − 2λt + λ², du = −2λ dt),
each tested against mpmath quadrature:
- ∫ Poisson = 2πμ(1 − λ²) · [u^{−1/2}/λ]_{u=(1+λ)²}^{(1−λ)²} = 2πμ(1 − λ²) · 2/(1 − λ²) = 4πμ.
- ∫ Multiquadric = 4πμ ∫₀¹ √(1 + λ²t²) dt = 2πμ (√(1 + λ²) + asinh(λ)/λ)   (4πμ at λ = 0).
- ∫ Hardy = (2πμ/3λ)((1 + λ)³ − |1 − λ|³) = 4πμ (m + n²/(3m)), m = max(λ, 1), n = min(λ, 1).
- ∫ inverse Hardy = (2πμ/λ)((1 + λ) − |1 − λ|) = 4πμ / max(λ, 1) (Newton's shell theorem).

Numerics:
- 1 − 2λt + λ² is formed as (1 − λ)² + λq, a sum of non-negative terms; q comes from the
  difference of normalised vectors, as in `sg.evaluate`. Near the peak of a λ = 0.999
  Poisson kernel the textbook form subtracts O(1) numbers to get ~1e-6: measured 12 %
  error in float32 and 6e-10 in float64, against 2e-8 and 3e-16 here.
- Values are computed in float64 and cast back, saturating (as in `sg`); asinh(λ)/λ uses a
  series below λ = 0.1 and log(λ + √(1 + λ²))/λ above (no asinh/log1p: ONNX, DESIGN.md).
- Both branches of every `torch.where` are finite, so gradients are finite wherever the
  kernel is differentiable (at Hardy's cone point the gradient is taken as 0).

Products of arbitrary kernels (`product_integral`, `inner_product`, `triple_product`) are
references computed by quadrature. A fast, analytic path goes through SG mixtures: `to_sg`
fits Kernel ≈ μ Σₖ wₖ exp(λₖ(±ω·c − 1)) (lobes on the kernel's axis; an even kernel gets
each lobe at +c and −c), so that `sg.triple_product` applies (`triple_product_via_sg`).
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere import quadrature, sg
from relight.sphere.directions import frame, normalize
from relight.sphere.numerics import as_dtype, normalized_dist2, scaled, series_or_direct, working_dtype

__all__ = [
    "KINDS",
    "Kernel",
    "poisson_evaluate",
    "poisson_integral",
    "poisson_inner_product",
    "multiquadric_evaluate",
    "multiquadric_integral",
    "hardy_evaluate",
    "hardy_integral",
    "product_integral",
    "inner_product",
    "triple_product",
    "SGFit",
    "to_sg",
    "inner_product_via_sg",
    "triple_product_via_sg",
    "fit_error_table",
]

KINDS = ("sg", "poisson", "multiquadric", "hardy", "inverse_hardy")


def _profile(kind: str, q: Tensor, lam: Tensor) -> Tensor:
    """Kernel value at unit amplitude as a function of q = ‖ω − c‖² (broadcasting)."""
    if kind == "sg":
        return torch.exp(-0.5 * lam * q)
    if kind == "multiquadric":
        lam_t = lam * (1.0 - 0.5 * q)
        return torch.sqrt(1.0 + lam_t * lam_t)
    one_minus = 1.0 - lam
    dist2 = one_minus * one_minus + lam * q  # ‖ω − λc‖² = 1 − 2λt + λ², without cancellation
    if kind == "poisson":
        return one_minus * (1.0 + lam) / (dist2 * torch.sqrt(dist2))
    if kind == "hardy":  # 0 at the cone point (λ = 1, ω = c), with gradient 0 there
        positive = dist2 > 0
        root = torch.sqrt(torch.where(positive, dist2, torch.ones_like(dist2)))
        return torch.where(positive, root, torch.zeros_like(dist2))
    return torch.rsqrt(dist2)


def _evaluate(kind: str, dirs: Tensor, c: Tensor, lam: Tensor, mu: Tensor) -> Tensor:
    dtype = working_dtype(dirs, c, lam, mu)
    dirs, c, lam, mu = as_dtype(torch.float64, dirs, c, lam, mu)
    value = _profile(kind, normalized_dist2(dirs, c), lam)
    return scaled(None, value, [(c, lam, mu)], dtype)


def poisson_evaluate(
    dirs: Float[Tensor, "*B 3"],
    c: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """μ(1 − λ²)/((1 − λ)² + λ‖ω − c‖²)^{3/2} for 0 ≤ λ < 1 (= the thesis form)."""
    return _evaluate("poisson", dirs, c, lam, mu)


def multiquadric_evaluate(
    dirs: Float[Tensor, "*B 3"],
    c: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """The thesis multiquadric μ√(1 + (λ ω·c)²), even in ω·c (see `hardy_evaluate`)."""
    return _evaluate("multiquadric", dirs, c, lam, mu)


def hardy_evaluate(
    dirs: Float[Tensor, "*B 3"],
    c: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    inverse: bool = False,
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """Hardy's spherical multiquadric μ‖ω − λc‖ = μ√(1 + λ² − 2λ ω·c), λ ≥ 0, or with
    `inverse=True` the inverse multiquadric μ/‖ω − λc‖ (infinite at ω = c when λ = 1)."""
    return _evaluate("inverse_hardy" if inverse else "hardy", dirs, c, lam, mu)


def poisson_integral(
    lam: Float[Tensor, "*B"], mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{S²} Poisson dω = 4πμ for every 0 ≤ λ < 1 (the thesis form is 4π × unit mass)."""
    dtype = working_dtype(lam, mu)
    lam, mu = as_dtype(dtype, lam, mu)
    factor = torch.full_like(lam, 4.0 * math.pi)
    return scaled(None, factor, [(None, lam, mu)], dtype)


# asinh(x)/x = Σₙ (−1)ⁿ (2n)!/(4ⁿ (n!)² (2n+1)) x^{2n}, as a series in y = x²: below x = 0.1
# nine terms leave < 1e-20 relative error; above it log(x + √(1 + x²)) has argument ≥ 1.1
# and loses < 11 ulp.
_ASINH_OVER_X = [
    (-1.0) ** n * math.factorial(2 * n) / (4**n * math.factorial(n) ** 2 * (2 * n + 1))
    for n in range(9)
]


def _asinh_over_x(x: Tensor) -> Tensor:
    """asinh(x)/x for x ≥ 0 (1 at x = 0), export-safe."""

    def direct(y: Tensor) -> Tensor:
        x = torch.sqrt(y)
        return torch.log(x + torch.sqrt(1.0 + y)) / x

    return series_or_direct(x * x, _ASINH_OVER_X, direct, 0.01)


def multiquadric_integral(
    lam: Float[Tensor, "*B"], mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{S²} μ√(1 + (λ ω·c)²) dω = 2πμ (√(1 + λ²) + asinh(λ)/λ), λ ≥ 0."""
    dtype = working_dtype(lam, mu)
    lam, mu = as_dtype(dtype, lam, mu)
    factor = 2.0 * math.pi * (torch.sqrt(1.0 + lam * lam) + _asinh_over_x(lam))
    return scaled(None, factor, [(None, lam, mu)], dtype)


def hardy_integral(
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    inverse: bool = False,
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{S²} μ‖ω − λc‖ dω = 4πμ(m + n²/(3m)), m = max(λ, 1), n = min(λ, 1); with
    `inverse=True` ∫ μ/‖ω − λc‖ dω = 4πμ/m. Both are C⁰ at λ = 1 (Hardy's is C¹)."""
    dtype = working_dtype(lam, mu)
    lam, mu = as_dtype(dtype, lam, mu)
    m, n = lam.clamp_min(1.0), lam.clamp_max(1.0)
    factor = 4.0 * math.pi * (1.0 / m if inverse else m + n * n / (3.0 * m))
    return scaled(None, factor, [(None, lam, mu)], dtype)


def poisson_inner_product(
    c1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    c2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫ Poisson₁ Poisson₂ dω = 4π μ₁μ₂ · Poisson(c₁; c₂, λ₁λ₂, 1) (exact).

    Poisson(t; λ) = Σ (2n+1) λⁿ Pₙ(t) and ∫ Pₙ(ω·c₁) Pₘ(ω·c₂) dω = 4π δₙₘ Pₙ(c₁·c₂)/(2n+1),
    so the bandwidths multiply. 1 − λ₁λ₂ is formed as (1 − λ₁) + λ₁(1 − λ₂).
    """
    args = (c1, lam1, mu1, c2, lam2, mu2)
    dtype = working_dtype(*args)
    c1, lam1, mu1, c2, lam2, mu2 = as_dtype(torch.float64, *args)
    h = lam1 * lam2
    one_minus = (1.0 - lam1) + lam1 * (1.0 - lam2)
    dist2 = one_minus * one_minus + h * normalized_dist2(c1, c2)
    factor = 4.0 * math.pi * one_minus * (1.0 + h) / (dist2 * torch.sqrt(dist2))
    return scaled(None, factor, [(c1, lam1, mu1), (c2, lam2, mu2)], dtype)


_EVALUATE = {
    "sg": sg.evaluate,
    "poisson": poisson_evaluate,
    "multiquadric": multiquadric_evaluate,
    "hardy": hardy_evaluate,
    "inverse_hardy": functools.partial(hardy_evaluate, inverse=True),
}
_INTEGRAL = {
    "sg": sg.integral,
    "poisson": poisson_integral,
    "multiquadric": multiquadric_integral,
    "hardy": hardy_integral,
    "inverse_hardy": functools.partial(hardy_integral, inverse=True),
}


@dataclass(frozen=True, eq=False)
class Kernel:
    """A zonal kernel (or a batch of them) of one kind: `kind` in `KINDS`, axis `c [..., 3]`
    (renormalised where used), parameter `lam [...]` (sharpness for "sg", bandwidth
    otherwise), amplitude `mu [...]` or `[..., C]`. Numbers are turned into tensors."""

    kind: str
    c: Tensor
    lam: Tensor
    mu: Tensor

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown kernel kind {self.kind!r}; expected one of {KINDS}")
        for name in ("c", "lam", "mu"):
            object.__setattr__(self, name, torch.as_tensor(getattr(self, name)))

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.c.shape[:-1], self.lam.shape)

    @property
    def has_channels(self) -> bool:
        """Whether `mu` carries a trailing channel dim (one dim more than the batch)."""
        return self.mu.dim() == len(self.batch_shape) + 1

    def evaluate(self, dirs: Float[Tensor, "*B 3"]) -> Tensor:
        """The kernel at unit directions `dirs` (broadcast against the batch)."""
        return _EVALUATE[self.kind](dirs, self.c, self.lam, self.mu)

    def integral(self) -> Tensor:
        """∫_{S²} kernel dω, closed form."""
        return _INTEGRAL[self.kind](self.lam, self.mu)

    def sg_lobes(self, n_lobes: int = 3) -> tuple[Tensor, Tensor, Tensor]:
        """The `to_sg` mixture as SG lobes (ξ [..., L, 3], λ [..., L], μ [..., L(, C)])."""
        dtype = working_dtype(self.c, self.lam, self.mu)
        fit = to_sg(self.kind, self.lam.to(dtype), n_lobes)
        shape = self.batch_shape
        c = normalize(self.c.to(dtype))
        xi = fit.axis_sign[:, None] * c[..., None, :]
        lam = fit.lam.expand(*shape, -1)
        weight = fit.weight.expand(*shape, -1)
        if self.has_channels:
            mu = self.mu[..., None, :] * weight[..., None]
        else:
            mu = self.mu[..., None] * weight
        return xi.expand(*shape, -1, 3), lam, mu


# -- Quadrature of products of kernels ------------------------------------------------------
# Zonal kernels are resolved by a product rule around their own axis with the polar
# variable q = ‖ω − c‖² on panels that halve towards q = 0 (n Gauss–Legendre nodes each),
# which follows every peak width from q = 4 down to 2⁻⁴⁰ — the heavy Poisson tail included,
# which an exponential node map (`quadrature.product_rule(lam=...)`) cannot follow.
# Several kernels with different axes are split by a partition of unity,
# f = Σᵢ f·ρᵢ/Σⱼρⱼ with ρᵢ = (εᵢ + ‖ω − cᵢ‖²)⁻³ and εᵢ the q-width of kernel i, and term i is
# integrated by the rule around cᵢ: each term is smooth except at its own centre. Products
# of sharp SGs peak at the axis of their product SG, which becomes one more centre.

_Q_MIN_EXP = 40
_PANEL = 0.25


def _graded_panels(both_ends: bool) -> np.ndarray:
    """Panel edges on [0, 4]: halving from 1/4 to 2⁻⁴⁰, uniform 1/4 above (and mirrored)."""
    edges = [0.0] + [2.0**-k for k in range(_Q_MIN_EXP, 2, -1)]
    edges += list(np.arange(_PANEL, (2.0 if both_ends else 4.0) + 1e-12, _PANEL))
    edges = np.array(edges)
    if both_ends:
        edges = np.concatenate([edges, 4.0 - edges[-2::-1]])
    return edges


@functools.lru_cache(maxsize=None)
def _graded_rule(n: int, both_ends: bool) -> tuple[Tensor, Tensor]:
    """Nodes and weights (float64) for ∫₀⁴ g(q) dq on `_graded_panels`."""
    x, w = quadrature.gauss_legendre(n)
    edges = _graded_panels(both_ends)
    lo, width = edges[:-1, None], np.diff(edges)[:, None]
    q = (lo + width * (x + 1.0) / 2.0).reshape(-1)
    weights = (width * w / 2.0).reshape(-1)
    return torch.from_numpy(q), torch.from_numpy(weights)


def _width(kind: str, lam: Tensor) -> Tensor:
    """q-width ε of a kernel's peak at c (4 for kernels not localised at c)."""
    if kind == "sg":
        return 2.0 / (lam + 0.5)
    if kind == "multiquadric":
        return torch.full_like(lam, 4.0)
    e = (1.0 - lam) ** 2  # ‖ω − λc‖² = (1 − λ)² + λq
    return (e / (lam + e / 4.0)).clamp_min(1e-30)


def product_integral(kernels: Sequence[Kernel], n: int = 12) -> Tensor:
    """∫_{S²} Π kernels dω by quadrature (a reference: float64 inside, not a fast path).

    `n` Gauss nodes per polar panel (54 panels) and 16·n azimuth nodes per centre, with one
    centre per kernel (plus one for the product of the SGs when there are two or more):
    memory and time O(batch · centres² · 864 n²), 0.05–0.2 s per triple at n = 12 on one
    core (AMD EPYC). Measured relative errors at n = 12 (n = 8): ~1e-14 (4e-12) for three
    SGs up to λ = 1e6 at axes 2e-3..1 rad apart against `sg.triple_product`, and for Poisson
    pairs up to λ = 0.999 at any angle against `poisson_inner_product`; ≤ 1e-11 for coaxial
    mixes up to Poisson λ = 0.999, SG λ = 1e6 and multiquadric λ = 10 against mpmath; ~2e-9
    with the singular inverse Hardy kernel at λ = 1. The multiquadric's ridge at ω·c = 0
    (width 1/λ) is resolved by the 1/4-wide panels and the azimuth rule up to λ ≈ 10;
    sharper ones need a larger n. The result has the broadcast batch shape (and channel
    dim) of the kernels, in their promoted dtype.
    """
    f64 = torch.float64
    dtype = working_dtype(*[t for k in kernels for t in (k.c, k.lam, k.mu)])
    axes = [normalize(k.c.to(f64)) for k in kernels]
    lams = [k.lam.to(f64) for k in kernels]
    centres = [(a, _width(k.kind, lam)) for a, k, lam in zip(axes, kernels, lams)]
    sgs = [i for i, k in enumerate(kernels) if k.kind == "sg"]
    if len(sgs) > 1:
        v = sum(lams[i][..., None] * axes[i] for i in sgs)
        r = torch.linalg.vector_norm(v, dim=-1)
        axis = torch.where((r > 0)[..., None], normalize(v), axes[sgs[0]])
        centres.append((axis, 2.0 / (r + 0.5)))

    device = axes[0].device
    q, wq = (x.to(device) for x in _graded_rule(n, False))
    n_phi = 16 * n
    phi = (torch.arange(n_phi, dtype=f64, device=device) + 0.5) * (2.0 * math.pi / n_phi)
    sin_theta = torch.sqrt(q * (1.0 - 0.25 * q))  # exact near the pole, unlike √(1 − t²)
    # ω − pole in the local frame, so that ‖ω − cⱼ‖² keeps its precision for nearby cⱼ
    offset = torch.stack(
        [
            sin_theta[:, None] * torch.cos(phi),
            sin_theta[:, None] * torch.sin(phi),
            (-0.5 * q)[:, None].expand(-1, n_phi),
        ],
        -1,
    ).reshape(-1, 3)
    weights = (wq * (math.pi / n_phi))[:, None].expand(-1, n_phi).reshape(-1)  # dω = dq dφ / 2

    q_pole = q[:, None].expand(-1, n_phi).reshape(-1)
    total = 0.0
    for i, (pole, eps) in enumerate(centres):
        local = torch.einsum("...jk,nk->...nj", frame(pole), offset)
        q_to = []
        for j, (axis, _) in enumerate(centres):
            d = local + (pole - axis)[..., None, :]
            q_to.append(q_pole if j == i else (d * d).sum(-1))
        inv_share = sum(
            ((eps[..., None] + q_pole) / (e[..., None] + qj)) ** 3
            for (_, e), qj in zip(centres, q_to)
        )
        values = [_profile(k.kind, qk, lam[..., None]) for k, qk, lam in zip(kernels, q_to, lams)]
        f = math.prod(values)
        total = total + (f / inv_share * weights).sum(-1)
    lobes = [(a, lam, k.mu) for a, lam, k in zip(axes, lams, kernels)]
    return scaled(None, total, lobes, dtype)


def inner_product(a: Kernel, b: Kernel, n: int = 12) -> Tensor:
    """∫ a·b dω by quadrature (see `product_integral`)."""
    return product_integral([a, b], n)


def triple_product(a: Kernel, b: Kernel, c: Kernel, n: int = 12) -> Tensor:
    """∫ a·b·c dω by quadrature (see `product_integral`)."""
    return product_integral([a, b, c], n)


# -- SG mixtures ------------------------------------------------------------------------------
# A zonal kernel K(q) is fitted by Σₖ wₖ gₖ(q), gₖ = e^{−λₖq/2} (+ e^{−λₖ(4−q)/2}, the lobe at
# −c, for even kernels), minimising the relative L2 misfit over the sphere (dω = π dq) plus
# α²Σₖ(wₖ·max gₖ / max K)². For given sharpnesses λₖ the weights are that linear least-squares
# solution, computed per call (QR, float64, differentiable in the kernel's λ). The λₖ are
# interpolated linearly in a variable v of the kernel's parameter from `_SHARPNESS`, optimised
# log λₖ at 17 points uniform in v, made by `_fit_sharpness_table` (variable projection with
# scipy's least_squares: multi-start at the sharp end, then continuation along the grid; about
# 1–35 s per table, which is why they are stored; 4 decimals change no error by more than 4 %).
# The Poisson kernel is completely monotone in q, and its optimal weights come out positive
# (K ≤ 4; for K = 5, 6 they cancel by < 0.3 %; α only guards). The even multiquadric has
# Taylor coefficients in t² of alternating sign, which no positive mixture of cosh-like pairs
# can follow (≥ 14 % error at λ = 10 with any number of lobes): its weights are signed, and
# α = 1e-4 keeps their cancellation Σ|wₖ| max gₖ / max K below 270 over its range
# (unregularised optima reach 1e7, useless in float32), at a cost of at most 1.6× in the
# error (λ = 10, K = 6: 1.4e-2 instead of 8.5e-3).

_TABLE_SIZE = 17
_LOG_SHARP_BOUNDS = (math.log(1e-3), math.log(1e12))
_FIT_NODES = 8


@dataclass(frozen=True)
class _FitSpec:
    lam_range: tuple[float, float]  # fitted parameter range, (broad end, sharp end)
    even: bool  # lobes at +c and −c with equal sharpness and weight
    to_v: Callable[[Tensor], Tensor]  # table variable, increasing towards the sharp end
    from_v: Callable[[float], float]
    log_scale: Callable[[float], float]  # log of the SG sharpness of the kernel's main feature
    alpha: float
    extrapolate: bool  # beyond the sharp end (else the λₖ stay at the end of the table)


def _poisson_from_v(v: float) -> float:
    e = math.exp(v)  # λ/(1 − λ)² = e
    return (2.0 * e + 1.0 - math.sqrt(4.0 * e + 1.0)) / (2.0 * e)


_FIT = {
    # v = log(λ/(1 − λ)²) = −log of the peak's q-width: near λ = 1 the kernel is self-similar
    # in q·e^{v}, so the optimal log λₖ become linear in v and extrapolate.
    "poisson": _FitSpec(
        lam_range=(0.05, 0.99),
        even=False,
        to_v=lambda lam: torch.log(lam) - 2.0 * torch.log(1.0 - lam),
        from_v=_poisson_from_v,
        log_scale=lambda lam: math.log(1.0 + 2.0 * lam / (1.0 - lam) ** 2),
        alpha=1e-6,
        extrapolate=True,
    ),
    "multiquadric": _FitSpec(
        lam_range=(0.1, 10.0),
        even=True,
        to_v=torch.log,
        from_v=math.exp,
        log_scale=lambda lam: math.log(1.0 + lam),
        alpha=1e-4,
        extrapolate=False,
    ),
}


class SGFit(NamedTuple):
    """Kernel(ω; c, λ, 1) ≈ Σₗ weight[l] · exp(lam[l] · (axis_sign[l] ω·c − 1)).

    `lam`, `weight`: `[..., L]`, with L = n_lobes, or 2·n_lobes for even kernels (each
    sharpness along +c and −c); `axis_sign`: `[L]`, +1 for a lobe along c, −1 along −c;
    `rel_error`: `[...]`, the measured ‖K − mixture‖/‖K‖ in L2 over the sphere.
    """

    lam: Tensor
    weight: Tensor
    axis_sign: Tensor
    rel_error: Tensor


def _lobe_weights(kind: str, lam: Tensor, log_sharp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Weights [..., K], relative L2 error [...] and the regularised residual [..., N + K]
    of the best mixture with sharpnesses exp(log_sharp) for the kernel (kind, λ), float64."""
    spec = _FIT[kind]
    q, wq = (x.to(lam.device) for x in _graded_rule(_FIT_NODES, spec.even))
    root_w = torch.sqrt(math.pi * wq)
    f = _profile(kind, q, lam[..., None])
    sharp = torch.exp(log_sharp)[..., None, :]
    g = torch.exp(-0.5 * sharp * q[:, None])
    if spec.even:
        g = g + torch.exp(-0.5 * sharp * (4.0 - q)[:, None])
    norm = torch.sqrt(((root_w * f) ** 2).sum(-1))
    a = root_w[:, None] * g / norm[..., None, None]
    b = root_w * f / norm[..., None]
    reg = spec.alpha * torch.diag_embed(g.amax(-2) / f.amax(-1, keepdim=True))
    qr_q, qr_r = torch.linalg.qr(torch.cat([a, reg], -2))
    rhs = qr_q[..., : q.shape[0], :].transpose(-1, -2) @ b[..., None]
    weight = torch.linalg.solve_triangular(qr_r, rhs, upper=True)[..., 0]
    misfit = (a @ weight[..., None])[..., 0] - b
    penalty = (reg @ weight[..., None])[..., 0]
    return weight, torch.linalg.vector_norm(misfit, dim=-1), torch.cat([misfit, penalty], -1)


def _table_grid(spec: _FitSpec) -> np.ndarray:
    ends = [spec.to_v(torch.tensor(x, dtype=torch.float64)).item() for x in spec.lam_range]
    return np.linspace(ends[0], ends[1], _TABLE_SIZE)


# log λₖ per (kind, n_lobes): `_TABLE_SIZE` rows of n_lobes ascending values, from the broad
# end of the kind's range to the sharp end (`_table_grid`), as made by `_fit_sharpness_table`.
_SHARPNESS = {
    ("poisson", 1): (
        -1.8936, -1.2281, -0.6170, -0.0542, 0.5128, 1.1890, 1.9414, 2.6972, 3.4530, 4.2089, 4.9647,
        5.7206, 6.4764, 7.2322, 7.9881, 8.7439, 9.4998,
    ),
    ("poisson", 2): (
        -2.3860, -0.8927, -1.7268, -0.2274, -1.1358, 0.3827, -0.6272, 0.9389, -0.1909, 1.4692,
        0.2185, 2.0204, 0.6867, 2.6350, 1.3405, 3.3457, 2.0937, 4.1004, 2.8495, 4.8562, 3.6053,
        5.6121, 4.3612, 6.3679, 5.1170, 7.1237, 5.8729, 7.8796, 6.6287, 8.6354, 7.3845, 9.3913,
        8.1404, 10.1471,
    ),
    ("poisson", 3): (
        -3.0558, -1.5147, -0.5131, -2.0530, -0.6135, 0.3144, -1.4636, -0.0159, 0.9281, -0.9668,
        0.5018, 1.4854, -0.5581, 0.9547, 2.0144, -0.2120, 1.3808, 2.5532, 0.1141, 1.8302, 3.1321,
        0.4804, 2.3473, 3.7643, 0.9929, 2.9723, 4.4569, 1.7143, 3.7106, 5.2044, 2.4701, 4.4664,
        5.9603, 3.2259, 5.2222, 6.7161, 3.9817, 5.9781, 7.4719, 4.7376, 6.7339, 8.2278, 5.4934,
        7.4897, 8.9836, 6.2493, 8.2456, 9.7395, 7.0051, 9.0014, 10.4953,
    ),
    ("poisson", 4): (
        -2.9723, -2.0826, -1.1242, -0.2492, -2.3830, -1.3858, -0.4955, 0.3551, -1.7530, -0.3294,
        0.5531, 1.2616, -1.2154, 0.2184, 1.1198, 1.8583, -0.8170, 0.6407, 1.5861, 2.3886, -0.4918,
        1.0090, 2.0297, 2.9252, -0.2082, 1.3642, 2.4915, 3.4937, 0.0688, 1.7499, 3.0015, 4.1048,
        0.3829, 2.2048, 3.5746, 4.7592, 0.8112, 2.7645, 4.2189, 5.4555, 1.4730, 3.4679, 4.9458,
        6.1962, 2.2275, 4.2230, 5.7013, 6.9518, 2.9833, 4.9788, 6.4571, 7.7077, 3.7392, 5.7347,
        7.2130, 8.4635, 4.4950, 6.4905, 7.9688, 9.2193, 5.2508, 7.2463, 8.7246, 9.9752, 6.0067,
        8.0022, 9.4805, 10.7310,
    ),
    ("poisson", 5): (
        -2.6425, -1.2809, -1.0408, -0.2315, 0.5012, -2.6425, -1.2809, -1.0408, -0.2315, 0.5012,
        -1.7909, -0.5003, -0.1899, 0.5677, 1.2664, -1.4690, -0.0507, 0.8188, 1.4898, 2.0964,
        -1.0197, 0.4124, 1.3070, 2.0158, 2.6717, -0.7045, 0.7536, 1.6961, 2.4731, 3.2084, -0.4391,
        1.0614, 2.0783, 2.9470, 3.7729, -0.1960, 1.3714, 2.4891, 3.4605, 4.3744, 0.0512, 1.7183,
        2.9533, 4.0236, 5.0133, 0.3360, 2.1348, 3.4855, 4.6382, 5.6865, 0.7199, 2.6533, 4.0943,
        5.3041, 6.3910, 1.3295, 3.3230, 4.7985, 6.0289, 7.1293, 2.0807, 4.0761, 5.5527, 6.7837,
        7.8846, 2.8365, 4.8319, 6.3086, 7.5396, 8.6405, 3.5923, 5.5877, 7.0644, 8.2954, 9.3963,
        4.3482, 6.3436, 7.8202, 9.0513, 10.1521, 5.1040, 7.0994, 8.5761, 9.8071, 10.9080,
    ),
    ("poisson", 6): (
        -2.6726, -1.8251, -0.8518, 0.0356, 0.9429, 1.5761, -2.4370, -1.1511, -0.7559, 0.0258,
        0.9317, 1.5653, -2.0137, -0.6864, -0.4599, 0.3124, 0.9795, 1.5873, -1.4747, -0.1878,
        0.1796, 0.8837, 1.5342, 2.1298, -1.2044, 0.2133, 1.0805, 1.7434, 2.3193, 2.8812, -0.8776,
        0.5578, 1.4576, 2.1693, 2.8066, 3.4361, -0.6222, 0.8405, 1.7908, 2.5733, 3.2906, 3.9989,
        -0.3959, 1.1091, 2.1326, 3.0046, 3.8094, 4.5953, -0.1783, 1.3912, 2.5112, 3.4811, 4.3703,
        5.2255, 0.0506, 1.7149, 2.9466, 4.0110, 4.9740, 5.8864, 0.3188, 2.1086, 3.4521, 4.5973,
        5.6186, 6.5746, 0.6800, 2.6030, 4.0375, 5.2408, 6.3023, 7.2873, 1.2584, 3.2505, 4.7250,
        5.9524, 7.0299, 8.0264, 2.0059, 4.0012, 5.4777, 6.7062, 7.7845, 8.7815, 2.7617, 4.7571,
        6.2335, 7.4620, 8.5403, 9.5373, 3.5175, 5.5129, 6.9894, 8.2178, 9.2962, 10.2932, 4.2734,
        6.2688, 7.7452, 8.9737, 10.0520, 11.0490,
    ),
    ("multiquadric", 1): (
        -2.3040, -2.0173, -1.7314, -1.4470, -1.1652, -0.8879, -0.6178, -0.3592, -0.1180, 0.0995,
        0.2869, 0.4401, 0.5583, 0.6446, 0.7045, 0.7447, 0.7708,
    ),
    ("multiquadric", 2): (
        -2.3031, 1.8317, -2.0150, 1.5782, -1.7259, 1.3564, -1.4335, 1.1521, -1.1327, 0.9579,
        -0.8114, 0.7727, -0.4527, 0.6199, -0.0711, 0.5677, 0.2738, 0.6401, 0.5577, 0.7795, 0.7870,
        0.9343, 0.9695, 1.0773, 1.1101, 1.1963, 1.2135, 1.2875, 1.2859, 1.3529, 1.3346, 1.3975,
        1.3664, 1.4269,
    ),
    ("multiquadric", 3): (
        -4.7243, -1.9559, 1.6611, -4.7441, -1.6643, 1.4016, -5.2409, -1.3693, 1.1964, -6.4876,
        -1.0666, 1.0053, -6.5119, -0.7461, 0.8274, -6.5120, -0.4102, 0.6854, -6.5120, -0.1879,
        0.6130, -6.5125, -0.1364, 0.5560, -6.5125, -0.1590, 0.4889, -6.5125, -0.2055, 0.4210,
        -6.5125, -0.2535, 0.3611, -6.5125, -0.2943, 0.3132, -6.5125, -0.3257, 0.2771, -6.5125,
        -0.3485, 0.2513, -6.5125, -0.3645, 0.2333, -6.5125, -0.3756, 0.2209, -6.5125, -0.3831,
        0.2125,
    ),
    ("multiquadric", 4): (
        -2.3031, -2.3029, 2.2149, 2.3141, -2.0151, -2.0150, 2.0200, 2.1398, -1.7267, -1.7266,
        1.8457, 1.9915, -1.4369, -1.4366, 1.6822, 1.8596, -1.1432, -1.1432, 1.5251, 1.7451,
        -0.8407, -0.8406, 1.3676, 1.6443, -0.5174, -0.5173, 1.2141, 1.5572, -4.1992, 0.1217,
        1.1556, 1.5268, -4.3416, 0.1772, 1.1008, 1.4785, -4.3416, 0.1657, 1.0415, 1.4206, -4.3348,
        0.1348, 0.9869, 1.3653, -4.3271, 0.1044, 0.9437, 1.3201, -4.3187, 0.0804, 0.9120, 1.2863,
        -4.3104, 0.0631, 0.8897, 1.2620, -4.3033, 0.0510, 0.8743, 1.2451, -4.2945, 0.0427, 0.8637,
        1.2334, -4.2873, 0.0370, 0.8565, 1.2254,
    ),
    ("multiquadric", 5): (
        -2.3291, -2.3287, -2.2548, 1.8419, 3.2567, -2.0153, -2.0152, 2.2403, 2.4784, 2.7272,
        -1.7272, -1.7271, 2.0693, 2.3488, 2.5973, -1.4383, -1.4382, 1.9155, 2.2296, 2.4978,
        -1.1482, -1.1463, 1.7665, 2.1292, 2.4134, -6.1079, -0.4543, 1.5952, 2.0312, 2.3346,
        -6.1080, -0.1128, 1.4645, 1.9681, 2.2823, -6.1081, 0.1700, 1.3827, 1.9288, 2.2457, -6.1083,
        0.2768, 1.3339, 1.8921, 2.2077, -6.1083, 0.2907, 1.2828, 1.8451, 2.1585, -6.1083, 0.2718,
        1.2325, 1.7962, 2.1070, -6.1083, 0.2467, 1.1914, 1.7545, 2.0625, -6.1083, 0.2254, 1.1614,
        1.7230, 2.0284, -6.1083, 0.2099, 1.1405, 1.7004, 2.0038, -6.1083, 0.1991, 1.1263, 1.6846,
        1.9865, -6.1083, 0.1918, 1.1167, 1.6738, 1.9745, -2.9554, 0.1879, 1.1104, 1.6667, 1.9663,
    ),
    ("multiquadric", 6): (
        -2.4102, -2.4098, -2.2698, -2.1642, 1.6144, 4.0156, -2.0154, -2.0152, 2.3094, 2.6532,
        3.0235, 3.2981, -1.7277, -1.7269, 2.1433, 2.4733, 2.8809, 3.1699, -1.4388, -1.4386, 1.9957,
        2.3604, 2.7860, 3.0901, -1.1485, -1.1485, 1.8473, 2.2659, 2.7101, 3.0065, -0.8544, -0.8543,
        1.7039, 2.1831, 2.6457, 2.9448, -5.2596, -0.1195, 1.5489, 2.1120, 2.5905, 2.8919, -5.2610,
        0.1792, 1.4631, 2.0747, 2.5571, 2.8573, -5.2986, 0.3070, 1.4165, 2.0440, 2.5251, 2.8221,
        -5.3076, 0.3327, 1.3706, 2.0045, 2.4833, 2.7764, -5.3076, 0.3205, 1.3241, 1.9614, 2.4375,
        2.7264, -5.3076, 0.2983, 1.2846, 1.9233, 2.3964, 2.6814, -5.3075, 0.2782, 1.2554, 1.8939,
        2.3642, 2.6460, -5.3075, 0.2631, 1.2351, 1.8727, 2.3406, 2.6199, -5.3075, 0.2526, 1.2213,
        1.8579, 2.3239, 2.6015, -2.3675, 0.2489, 1.2131, 1.8479, 2.3125, 2.5890, -2.1100, 0.2466,
        1.2067, 1.8425, 2.3041, 2.5805,
    ),
}  # fmt: skip


@functools.lru_cache(maxsize=None)
def _sharpness_table(kind: str, n_lobes: int) -> Tensor:
    """The stored log λₖ of (kind, n_lobes) as a float64 `[_TABLE_SIZE, n_lobes]` tensor."""
    values = _SHARPNESS[(kind, n_lobes)]
    return torch.tensor(values, dtype=torch.float64).reshape(_TABLE_SIZE, n_lobes)


@contextlib.contextmanager
def _one_thread():
    """Run torch single-threaded: the fit makes thousands of tiny QR calls, which are up to
    50× slower when split over threads on a loaded machine (measured on 2 shared cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _fit_sharpness_table(kind: str, n_lobes: int) -> Tensor:
    """Optimised log λₖ, `[_TABLE_SIZE, n_lobes]` (ascending within a row), on `_table_grid`:
    regenerates `_SHARPNESS` (needs scipy)."""
    spec = _FIT[kind]
    grid = _table_grid(spec)
    rows = [None] * _TABLE_SIZE
    x = None
    with _one_thread():
        for i in reversed(range(_TABLE_SIZE)):  # from the sharp end, where local minima abound
            x = _fit_sharpness(kind, spec.from_v(grid[i]), n_lobes, x)
            rows[i] = x
    return torch.from_numpy(np.stack(rows))


def _fit_sharpness(kind: str, lam: float, n_lobes: int, start: np.ndarray | None) -> np.ndarray:
    """Optimised ascending log λₖ for the kernel (kind, λ), from `start` or multi-start."""
    try:
        from scipy.optimize import least_squares
    except ImportError as error:  # scipy is a dev extra; only fitting needs it
        raise ImportError("fitting SG mixture tables needs scipy: pip install scipy") from error
    lam = torch.tensor(lam, dtype=torch.float64)

    def residual(log_sharp: np.ndarray) -> np.ndarray:
        return _lobe_weights(kind, lam, torch.from_numpy(log_sharp))[2].numpy()

    if start is None:
        scale = _FIT[kind].log_scale(lam.item())
        highs = [scale + d for d in (-1.0, 0.0, 1.0)]
        lows = [scale + d for d in (-8.0, -5.0, -2.0)]
        if n_lobes == 1:
            starts = [np.array([b]) for b in highs]
        else:
            starts = [np.linspace(a, b, n_lobes) for a in lows for b in highs]
    else:
        starts = [start]
    lo, hi = _LOG_SHARP_BOUNDS
    fits = [
        least_squares(residual, np.clip(s, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                      xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=300)
        for s in starts
    ]  # fmt: skip
    return np.sort(min(fits, key=lambda r: r.cost).x)


def to_sg(kind: str, lam: Float[Tensor, "*B"], n_lobes: int = 3) -> SGFit:
    """Zonal SG mixture of a kernel (kind, λ) at unit amplitude, on the kernel's own axis.

    Fitted kinds and ranges: "poisson" λ ∈ [0.05, 0.99], "multiquadric" λ ∈ [0.1, 10]. Beyond
    them the lobe sharpnesses are extrapolated: ∝ λ towards λ = 0 (where both kernels become
    1 + O(λ)), linearly in log(λ/(1 − λ)²) for Poisson λ > 0.99 (it becomes self-similar),
    held at λ = 10 for the multiquadric (which tends to λ|ω·c|); the weights are always the
    optimum for the actual λ. "sg" returns the lobe itself. `n_lobes` is 1..6 (the stored
    sharpness tables). `rel_error` is the error of what is returned (on the fit's graded
    rule, accurate to ~1e-9); measured errors are in `fit_error_table`. Differentiable in λ;
    float64 inside, results in λ's floating dtype (float32 for half precision); memory
    O(batch · 800 · n_lobes).
    """
    lam = torch.as_tensor(lam)
    dtype = working_dtype(lam)
    lam64 = lam.to(torch.float64)
    if kind == "sg":
        one = torch.ones((*lam.shape, 1), dtype=dtype, device=lam.device)
        exact = torch.zeros(lam.shape, dtype=dtype, device=lam.device)
        sign = torch.ones(1, dtype=dtype, device=lam.device)
        return SGFit(lam.to(dtype)[..., None], one, sign, exact)
    if kind not in _FIT:
        raise ValueError(f"no SG mixture for kernel kind {kind!r}; to_sg fits {('sg', *_FIT)}")
    if not isinstance(n_lobes, int) or (kind, n_lobes) not in _SHARPNESS:
        raise ValueError(f"n_lobes must be an int in 1..6 (the stored fits), got {n_lobes!r}")
    spec = _FIT[kind]
    table = _sharpness_table(kind, n_lobes).to(lam.device)
    grid = _table_grid(spec)
    lam_in = lam64.clamp(spec.lam_range[0], None if spec.extrapolate else spec.lam_range[1])
    pos = (spec.to_v(lam_in) - grid[0]) / (grid[1] - grid[0])
    index = pos.detach().floor().clamp(0, _TABLE_SIZE - 2).long()
    frac = (pos - index)[..., None]
    log_sharp = table[index] + frac * (table[index + 1] - table[index])
    # Below the range the kernels tend to 1 + O(λ) (Poisson ≈ 1 + 3λt, multiquadric ≈
    # 1 + λ²t²/2), which lobes of sharpness ∝ λ follow: scale the broad end's lobes with λ.
    lo = spec.lam_range[0]
    log_sharp = log_sharp + (torch.log(lam64.clamp(1e-30, lo)) - math.log(lo))[..., None]
    weight, rel_error, _ = _lobe_weights(kind, lam64, log_sharp)
    sharp = torch.exp(log_sharp)
    sign = torch.ones(n_lobes, dtype=torch.float64, device=lam.device)
    if spec.even:
        sharp, weight, sign = (torch.cat([x, x], -1) for x in (sharp, weight, sign))
        sign[n_lobes:] = -1.0
    return SGFit(sharp.to(dtype), weight.to(dtype), sign.to(dtype), rel_error.to(dtype))


def _via_sg(kernels: Sequence[Kernel], n_lobes: int, op: Callable) -> Tensor:
    """Σ over lobe tuples of `op` (an `sg` product integral) on the kernels' SG mixtures."""
    shape = torch.broadcast_shapes(*[k.batch_shape for k in kernels])
    m = len(kernels)
    args = []
    for i, k in enumerate(kernels):
        xi, lam, mu = k.sg_lobes(n_lobes)
        n = lam.shape[-1]
        lobe_dims = [n if j == i else 1 for j in range(m)]
        channels = list(mu.shape[-1:]) if k.has_channels else []
        args += [
            xi.expand(*shape, n, 3).reshape(*shape, *lobe_dims, 3),
            lam.expand(*shape, n).reshape(*shape, *lobe_dims),
            mu.expand(*shape, n, *channels).reshape(*shape, *lobe_dims, *channels),
        ]
    value = op(*args)
    first = len(shape)
    return value.sum(dim=tuple(range(first, first + m)))


def inner_product_via_sg(a: Kernel, b: Kernel, n_lobes: int = 3) -> Tensor:
    """∫ a·b dω through the kernels' SG mixtures and `sg.inner_product` (analytic)."""
    return _via_sg([a, b], n_lobes, sg.inner_product)


def triple_product_via_sg(a: Kernel, b: Kernel, c: Kernel, n_lobes: int = 3) -> Tensor:
    """∫ a·b·c dω through the kernels' SG mixtures and `sg.triple_product` (analytic).

    Its error is bounded by Σᵢ eᵢ‖kᵢ‖·‖Πⱼ≠ᵢ kⱼ‖ (Cauchy–Schwarz, to first order in the fit
    errors eᵢ = `to_sg(...).rel_error`): small when the kernels overlap, but relative to a
    small triple product of kernels far apart it can be large.
    """
    return _via_sg([a, b, c], n_lobes, sg.triple_product)


def fit_error_table(
    kinds: Sequence[str] = tuple(_FIT), n_lobes: Sequence[int] = range(1, 7), n_lam: int = 97
) -> list[dict]:
    """Measured relative L2 error of `to_sg` over each kind's range, per lobe count.

    λ runs over `n_lam` values uniform in the table variable (97: six per table interval,
    so the interpolated mixtures are measured, not only the fitted nodes). One row per
    (kind, n_lobes): kind, n_lobes, sg_lobes (lobes fed to `sg`), lam_range,
    max_rel_error, lam_at_max, median_rel_error. Measured (float64; the maximum is at the
    sharp end, λ = 0.99 resp. 10, and the Poisson error stays there for λ → 1):

        K   Poisson λ ∈ [0.05, 0.99]       multiquadric λ ∈ [0.1, 10]
            lobes  max      median   at λ=0.5   lobes  max      median   at λ=1
        1   1      1.94e-1  1.9e-1   1.6e-1     2      1.40e-1  6.7e-3   6.7e-3
        2   2      5.53e-2  5.4e-2   1.8e-2     4      7.70e-2  7.5e-4   7.5e-4
        3   3      1.90e-2  1.6e-2   1.6e-3     6      4.50e-2  6.0e-4   6.0e-4
        4   4      7.39e-3  4.1e-3   1.3e-4     8      2.55e-2  1.5e-4   1.5e-4
        5   5      3.13e-3  9.5e-4   1.0e-5     10     1.73e-2  7.2e-5   7.2e-5
        6   6      1.41e-3  2.1e-4   7.9e-7     12     1.36e-2  5.1e-5   5.1e-5
    """
    rows = []
    for kind in kinds:
        spec = _FIT[kind]
        lo, hi = spec.lam_range
        grid = np.linspace(*_table_grid(spec)[[0, -1]], n_lam)
        lam = torch.tensor([spec.from_v(v) for v in grid], dtype=torch.float64).clamp(lo, hi)
        for k in n_lobes:
            err = to_sg(kind, lam, k).rel_error
            worst = int(err.argmax())
            rows.append(
                dict(kind=kind, n_lobes=k, sg_lobes=k * (2 if spec.even else 1),
                     lam_range=(lo, hi), max_rel_error=err.max().item(),
                     lam_at_max=lam[worst].item(), median_rel_error=err.median().item())
            )  # fmt: skip
    return rows
