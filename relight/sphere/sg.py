"""Spherical Gaussians: `G(ω; ξ, λ, μ) = μ · exp(λ(ω·ξ − 1))` (DESIGN.md).

Shapes: axes `xi` are `[..., 3]` (renormalised here, so unnormalised axes are accepted),
sharpness `lam` is `[...]` with λ ≥ 0, amplitude `mu` is `[...]` or `[..., C]`. All inputs
broadcast over the leading dims. An amplitude with one more dim than the broadcast lobe shape
carries a trailing channel dim (RGB), and so does the result.

Numerics (the stiff cases are tested against mpmath, λ from 1e-6 to 1e7):
- Every exponent is formed without cancellation. ω·ξ − 1 is written −‖ω − ξ‖²/2, and the
  exponent of a product, inner or triple product, r − Λ with r = ‖Σ λᵢξᵢ‖ and Λ = Σ λᵢ, is
  `d = −Σ_{i<j} λᵢλⱼ‖ξᵢ − ξⱼ‖² / (r + Λ)` (never positive, never NaN).
- ‖ξ̂ᵢ − ξ̂ⱼ‖² between normalised axes is formed from the raw difference ξᵢ − ξⱼ (exact for
  close floats), so axes 1e-4 rad apart keep full relative precision at λ = 1e7 in float32.
- (1 − e^{−x})/x uses a series below x = 0.1 and the plain form above; both branches of every
  `torch.where` are finite, so gradients stay finite, and no `expm1`/`log1p`/`erfc` is used
  (ONNX lowers them to forms that lose up to 100 % in float32, DESIGN.md).
- Value results multiply the amplitudes and the exponential in float64 when the inputs are
  float32, so amplitudes spanning 1e-30..1e30 neither overflow nor underflow on the way; the
  result is cast back. float16/bfloat16 inputs are computed and returned in float32 (their
  range cannot hold an HDR triple product). The `log_` APIs never leave log space.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import normalize

__all__ = [
    "evaluate",
    "log_evaluate",
    "product",
    "log_product",
    "integral",
    "log_integral",
    "inner_product",
    "log_inner_product",
    "triple_product",
    "log_triple_product",
    "rotate",
    "one_minus_exp_neg_over_x",
]

LOG_2PI = math.log(2.0 * math.pi)

# Taylor coefficients of (1 − e^{−x})/x = Σ_k (−x)^k / (k+1)!, k = 0..8: below x = 0.1 the
# truncation error is < 3e-17 relative, above it the plain form loses < eps/x ≤ 1e-15 (float64).
_SERIES = [(-1.0) ** k / math.factorial(k + 1) for k in range(9)]
_SERIES_MAX_X = 0.1


def one_minus_exp_neg_over_x(x: Tensor) -> Tensor:
    """(1 − e^{−x}) / x for x ≥ 0, accurate to a few ulp everywhere, 1 at x = 0.

    Export-safe (no expm1): Horner series for x < 0.1, the direct form elsewhere; the branch
    not taken is fed a safe argument so no NaN reaches the gradient.
    """
    small = x < _SERIES_MAX_X
    xs = torch.where(small, x, torch.zeros_like(x))
    series = torch.full_like(x, _SERIES[-1])
    for c in reversed(_SERIES[:-1]):
        series = series * (-xs) + c
    xl = torch.where(small, torch.ones_like(x), x)
    direct = (1.0 - torch.exp(-xl)) / xl
    return torch.where(small, series, direct)


def _working_dtype(*tensors: Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    if not dtype.is_floating_point or torch.finfo(dtype).bits < 32:
        dtype = torch.float32
    return dtype


def _as(dtype: torch.dtype, *tensors) -> list[Tensor]:
    return [torch.as_tensor(t).to(dtype) for t in tensors]


def _normalized_dist2(xi_a: Tensor, xi_b: Tensor) -> Tensor:
    """‖ξ̂a − ξ̂b‖² for raw axes, without rounding the normalised axes first.

    ξ̂a − ξ̂b = s_a(ξa − ξb) + (s_a − s_b)ξb with s = 1/‖ξ‖: the first term carries the tangent
    difference at full relative precision; the second is nearly radial and only enters the
    square at second order.
    """
    tiny = torch.finfo(xi_a.dtype).tiny
    s_a = torch.rsqrt((xi_a * xi_a).sum(-1, keepdim=True).clamp_min(tiny))
    s_b = torch.rsqrt((xi_b * xi_b).sum(-1, keepdim=True).clamp_min(tiny))
    w = s_a * (xi_a - xi_b) + (s_a - s_b) * xi_b
    return (w * w).sum(-1)


def _log_kernel(xis: list[Tensor], lams: list[Tensor]) -> tuple[Tensor, Tensor]:
    """(d, r) for ∫ Π_i exp(λᵢ(ω·ξᵢ − 1)) dω = 2π e^{d} (1 − e^{−2r})/r, d = r − Λ ≤ 0."""
    v = sum(lam[..., None] * normalize(xi) for xi, lam in zip(xis, lams))
    tiny = torch.finfo(v.dtype).tiny
    r = torch.sqrt((v * v).sum(-1).clamp_min(tiny))
    big_lambda = sum(lams)
    pair_sum = 0.0
    for i in range(len(xis)):
        for j in range(i + 1, len(xis)):
            pair_sum = pair_sum + lams[i] * lams[j] * _normalized_dist2(xis[i], xis[j])
    d = -pair_sum / (r + big_lambda).clamp_min(tiny)
    return d, r


def _channel_aligned(batch_ndim: int, values: list[Tensor]) -> list[Tensor]:
    """Append a unit channel dim to the non-channel values when any value has one."""
    if not any(v.dim() > batch_ndim for v in values):
        return values
    return [v if v.dim() > batch_ndim else v[..., None] for v in values]


def _scaled(exponent: Tensor, factor: Tensor, mus: list[Tensor], dtype: torch.dtype) -> Tensor:
    """factor · e^{exponent} · Π μ, the product formed in float64 for lower precisions."""
    wide = torch.float64 if dtype != torch.float64 else dtype
    batch_ndim = max(exponent.dim(), factor.dim())
    parts = _channel_aligned(batch_ndim, [exponent, factor, *mus])
    value = parts[1].to(wide) * torch.exp(parts[0].to(wide))
    for mu in parts[2:]:
        value = value * mu.to(wide)
    return value.to(dtype)


def _log_summed(log_kernel: Tensor, log_mus: list[Tensor]) -> Tensor:
    parts = _channel_aligned(log_kernel.dim(), [log_kernel, *log_mus])
    return sum(parts)


def evaluate(
    dirs: Float[Tensor, "*B 3"],
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """G(ω) = μ exp(−λ‖ω − ξ‖²/2) for unit `dirs` (renormalised, as are the axes)."""
    dtype = _working_dtype(dirs, xi, lam, mu)
    dirs, xi, lam, mu = _as(dtype, dirs, xi, lam, mu)
    diff = normalize(dirs) - normalize(xi)
    exponent = -0.5 * lam * (diff * diff).sum(-1)
    return _scaled(exponent, torch.ones_like(exponent), [mu], dtype)


def log_evaluate(
    dirs: Float[Tensor, "*B 3"],
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    log_mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log G(ω) = log μ − λ‖ω − ξ‖²/2."""
    dtype = _working_dtype(dirs, xi, lam, log_mu)
    dirs, xi, lam, log_mu = _as(dtype, dirs, xi, lam, log_mu)
    diff = normalize(dirs) - normalize(xi)
    return _log_summed(-0.5 * lam * (diff * diff).sum(-1), [log_mu])


def _product_lobe(xi1, lam1, xi2, lam2):
    """Axis, sharpness and log-amplitude factor of G(ξ1, λ1, 1) · G(ξ2, λ2, 1)."""
    v = lam1[..., None] * normalize(xi1) + lam2[..., None] * normalize(xi2)
    tiny = torch.finfo(v.dtype).tiny
    lam = torch.sqrt((v * v).sum(-1).clamp_min(tiny))
    # d = λ − λ1 − λ2 written without cancellation; λ = 0 (equal, opposite lobes) is a constant.
    d = -lam1 * lam2 * _normalized_dist2(xi1, xi2) / (lam + lam1 + lam2).clamp_min(tiny)
    return normalize(v), torch.where(lam > tiny, lam, torch.zeros_like(lam)), d


def product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"], Tensor]:
    """The product of two SGs is an SG: returns its (ξ, λ, μ).

    ξ = v/‖v‖, λ = ‖v‖ with v = λ1ξ1 + λ2ξ2, μ = μ1μ2 exp(−λ1λ2‖ξ1 − ξ2‖² / (λ + λ1 + λ2)).
    Equal sharpness with opposite axes gives λ = 0 and a zero axis (a constant function).
    """
    dtype = _working_dtype(xi1, lam1, mu1, xi2, lam2, mu2)
    xi1, lam1, mu1, xi2, lam2, mu2 = _as(dtype, xi1, lam1, mu1, xi2, lam2, mu2)
    xi, lam, d = _product_lobe(xi1, lam1, xi2, lam2)
    return xi, lam, _scaled(d, torch.ones_like(d), [mu1, mu2], dtype)


def log_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    log_mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    log_mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"], Tensor]:
    """`product` with log-amplitudes in and out: (ξ, λ, log μ)."""
    dtype = _working_dtype(xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    xi1, lam1, log_mu1, xi2, lam2, log_mu2 = _as(dtype, xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    xi, lam, d = _product_lobe(xi1, lam1, xi2, lam2)
    return xi, lam, _log_summed(d, [log_mu1, log_mu2])


def integral(
    lam: Float[Tensor, "*B"], mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{S²} G dω = 2πμ (1 − e^{−2λ}) / λ (4πμ at λ = 0)."""
    dtype = _working_dtype(lam, mu)
    lam, mu = _as(dtype, lam, mu)
    factor = 4.0 * math.pi * one_minus_exp_neg_over_x(2.0 * lam)
    return _scaled(torch.zeros_like(lam), factor, [mu], dtype)


def log_integral(
    lam: Float[Tensor, "*B"], log_mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log ∫_{S²} G dω = log μ + log 4π + log((1 − e^{−2λ}) / (2λ))."""
    dtype = _working_dtype(lam, log_mu)
    lam, log_mu = _as(dtype, lam, log_mu)
    log_kernel = LOG_2PI + math.log(2.0) + torch.log(one_minus_exp_neg_over_x(2.0 * lam))
    return _log_summed(log_kernel, [log_mu])


def _multi_integral(xis, lams, mus, dtype):
    d, r = _log_kernel(xis, lams)
    return _scaled(d, 4.0 * math.pi * one_minus_exp_neg_over_x(2.0 * r), mus, dtype)


def _log_multi_integral(xis, lams, log_mus):
    d, r = _log_kernel(xis, lams)
    log_kernel = LOG_2PI + math.log(2.0) + d + torch.log(one_minus_exp_neg_over_x(2.0 * r))
    return _log_summed(log_kernel, log_mus)


def inner_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫ G1 G2 dω = 2π μ1μ2 e^{d} (1 − e^{−2r}) / r, r = ‖λ1ξ1 + λ2ξ2‖, d = r − λ1 − λ2."""
    dtype = _working_dtype(xi1, lam1, mu1, xi2, lam2, mu2)
    xi1, lam1, mu1, xi2, lam2, mu2 = _as(dtype, xi1, lam1, mu1, xi2, lam2, mu2)
    return _multi_integral([xi1, xi2], [lam1, lam2], [mu1, mu2], dtype)


def log_inner_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    log_mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    log_mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log of `inner_product`, taking log-amplitudes."""
    dtype = _working_dtype(xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    xi1, lam1, log_mu1, xi2, lam2, log_mu2 = _as(dtype, xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    return _log_multi_integral([xi1, xi2], [lam1, lam2], [log_mu1, log_mu2])


def triple_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi3: Float[Tensor, "*B 3"],
    lam3: Float[Tensor, "*B"],
    mu3: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫ G1 G2 G3 dω (Tsai & Shih 2006) = 2π Πμᵢ e^{d} (1 − e^{−2r}) / r.

    r = ‖Σ λᵢξᵢ‖, d = r − Σλᵢ = −Σ_{i<j} λᵢλⱼ‖ξᵢ − ξⱼ‖² / (r + Σλᵢ). The textbook form
    4π Πμᵢ e^{−Λ} sinh(r)/r overflows to NaN for Λ ≳ 88 in float32; this one cannot.
    """
    dtype = _working_dtype(xi1, lam1, mu1, xi2, lam2, mu2, xi3, lam3, mu3)
    args = _as(dtype, xi1, lam1, mu1, xi2, lam2, mu2, xi3, lam3, mu3)
    return _multi_integral(list(args[0::3]), list(args[1::3]), list(args[2::3]), dtype)


def log_triple_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    log_mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    log_mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi3: Float[Tensor, "*B 3"],
    lam3: Float[Tensor, "*B"],
    log_mu3: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log of `triple_product`, taking log-amplitudes."""
    dtype = _working_dtype(xi1, lam1, log_mu1, xi2, lam2, log_mu2, xi3, lam3, log_mu3)
    args = _as(dtype, xi1, lam1, log_mu1, xi2, lam2, log_mu2, xi3, lam3, log_mu3)
    return _log_multi_integral(list(args[0::3]), list(args[1::3]), list(args[2::3]))


def rotate(xi: Float[Tensor, "*B 3"], R: Float[Tensor, "*B 3 3"]) -> Float[Tensor, "*B 3"]:
    """Rotated axes R·ξ (an SG rotates by rotating its axis; λ and μ are unchanged)."""
    return (R @ xi[..., None])[..., 0]
