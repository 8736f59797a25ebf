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
- Value results that carry an exponent (`evaluate`, `product`, `inner_product`,
  `triple_product`) are computed in float64 and cast back to the input dtype, saturating at
  its largest finite value: in float32 an exponent near −80 alone carries 80·eps ≈ 1e-5
  relative error, and amplitudes spanning 1e-30..1e30 would overflow on the way. The
  `log_` APIs stay in the input dtype and never leave log space (their error scales with
  the magnitude of the logs); `integral` and the hemispherical approximations have no
  exponent to lose and also stay in the input dtype.
- float16/bfloat16 inputs are computed and returned in float32 (their range cannot hold an
  HDR triple product).
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import normalize
from relight.sphere.numerics import (
    as_dtype,
    exp_neg,
    inv_norm,
    log_summed,
    normalized_dist2,
    one_minus_exp_neg_over_x,
    scaled,
    SERIES_MAX_X,
    series_or_direct,
    working_dtype,
)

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
    "hemisphere_integral",
    "clamped_cosine_integral",
    "rotate",
    "one_minus_exp_neg_over_x",
]

LOG_2PI = math.log(2.0 * math.pi)

# (e^{−x} − 1 + x)/x² = Σ_k (−x)^k/(k+2)!.
_PHI2 = [(-1.0) ** k / math.factorial(k + 2) for k in range(10)]
# (1 − (1 + x)e^{−x})/x² = Σ_k (−1)^k (k+1) x^k/(k+2)!.
_PSI2 = [(-1.0) ** k * (k + 1) / math.factorial(k + 2) for k in range(10)]


def _exp_neg_minus_one_plus_x_over_x2(x: Tensor) -> Tensor:
    """(e^{−x} − 1 + x)/x² for x ≥ 0 (½ at 0)."""
    return series_or_direct(
        x, _PHI2, lambda x: (1.0 - one_minus_exp_neg_over_x(x)) / x, SERIES_MAX_X
    )


def _one_minus_one_plus_x_exp_neg_over_x2(x: Tensor) -> Tensor:
    """(1 − (1 + x)e^{−x})/x² for x ≥ 0 (½ at 0)."""
    return series_or_direct(
        x, _PSI2, lambda x: (one_minus_exp_neg_over_x(x) - exp_neg(x)) / x, SERIES_MAX_X
    )


def _log_kernel(xis: list[Tensor], lams: list[Tensor]) -> tuple[Tensor, Tensor]:
    """(d, r) for ∫ Π_i exp(λᵢ(ω·ξᵢ − 1)) dω = 2π e^{d} (1 − e^{−2r})/r, d = r − Λ ≤ 0."""
    inv = [inv_norm(xi) for xi in xis]
    v = sum(lam[..., None] * s * xi for xi, lam, s in zip(xis, lams, inv))
    tiny = torch.finfo(v.dtype).tiny
    r = torch.sqrt((v * v).sum(-1).clamp_min(tiny))
    pair_sum = 0.0
    for i in range(len(xis)):
        for j in range(i + 1, len(xis)):
            dist2 = normalized_dist2(xis[i], xis[j], inv[i], inv[j])
            pair_sum = pair_sum + lams[i] * lams[j] * dist2
    d = -pair_sum / (r + sum(lams)).clamp_min(tiny)
    return d, r


def evaluate(
    dirs: Float[Tensor, "*B 3"],
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """G(ω) = μ exp(−λ‖ω − ξ‖²/2) for unit `dirs` (renormalised, as are the axes)."""
    dtype = working_dtype(dirs, xi, lam, mu)
    dirs, xi, lam, mu = as_dtype(torch.float64, dirs, xi, lam, mu)
    exponent = -0.5 * lam * normalized_dist2(dirs, xi)
    return scaled(exponent, torch.ones_like(exponent), [(xi, lam, mu)], dtype)


def log_evaluate(
    dirs: Float[Tensor, "*B 3"],
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    log_mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log G(ω) = log μ − λ‖ω − ξ‖²/2."""
    dtype = working_dtype(dirs, xi, lam, log_mu)
    dirs, xi, lam, log_mu = as_dtype(dtype, dirs, xi, lam, log_mu)
    return log_summed(-0.5 * lam * normalized_dist2(dirs, xi), [(xi, lam, log_mu)])


def _product_lobe(xi1, lam1, xi2, lam2):
    """Axis, sharpness and log-amplitude factor of G(ξ1, λ1, 1) · G(ξ2, λ2, 1)."""
    v = lam1[..., None] * normalize(xi1) + lam2[..., None] * normalize(xi2)
    tiny = torch.finfo(v.dtype).tiny
    v2 = (v * v).sum(-1)
    # λ = 0 (equal sharpness, opposite axes) is a constant function: exact zero, zero axis.
    lam = torch.where(v2 > tiny, torch.sqrt(v2.clamp_min(tiny)), torch.zeros_like(v2))
    # d = λ − λ1 − λ2 written without cancellation.
    d = -lam1 * lam2 * normalized_dist2(xi1, xi2) / (lam + lam1 + lam2).clamp_min(tiny)
    return normalize(v), lam, d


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
    dtype = working_dtype(xi1, lam1, mu1, xi2, lam2, mu2)
    xi1, lam1, mu1, xi2, lam2, mu2 = as_dtype(torch.float64, xi1, lam1, mu1, xi2, lam2, mu2)
    xi, lam, d = _product_lobe(xi1, lam1, xi2, lam2)
    mu = scaled(d, torch.ones_like(d), [(xi1, lam1, mu1), (xi2, lam2, mu2)], dtype)
    return xi.to(dtype), lam.to(dtype), mu


def log_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    log_mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    log_mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"], Tensor]:
    """`product` with log-amplitudes in and out: (ξ, λ, log μ)."""
    dtype = working_dtype(xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    xi1, lam1, log_mu1, xi2, lam2, log_mu2 = as_dtype(dtype, xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    xi, lam, d = _product_lobe(xi1, lam1, xi2, lam2)
    return xi, lam, log_summed(d, [(xi1, lam1, log_mu1), (xi2, lam2, log_mu2)])


def integral(
    lam: Float[Tensor, "*B"], mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{S²} G dω = 2πμ (1 − e^{−2λ}) / λ (4πμ at λ = 0)."""
    dtype = working_dtype(lam, mu)
    lam, mu = as_dtype(dtype, lam, mu)
    factor = 4.0 * math.pi * one_minus_exp_neg_over_x(2.0 * lam)
    return scaled(None, factor, [(None, lam, mu)], dtype)


def log_integral(
    lam: Float[Tensor, "*B"], log_mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"]
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log ∫_{S²} G dω = log μ + log 4π + log((1 − e^{−2λ}) / (2λ))."""
    dtype = working_dtype(lam, log_mu)
    lam, log_mu = as_dtype(dtype, lam, log_mu)
    log_kernel = LOG_2PI + math.log(2.0) + torch.log(one_minus_exp_neg_over_x(2.0 * lam))
    return log_summed(log_kernel, [(None, lam, log_mu)])


def _multi_integral(lobes: list[tuple], dtype: torch.dtype) -> Tensor:
    d, r = _log_kernel([xi for xi, _, _ in lobes], [lam for _, lam, _ in lobes])
    return scaled(d, 4.0 * math.pi * one_minus_exp_neg_over_x(2.0 * r), lobes, dtype)


def _log_multi_integral(lobes: list[tuple]) -> Tensor:
    d, r = _log_kernel([xi for xi, _, _ in lobes], [lam for _, lam, _ in lobes])
    log_kernel = LOG_2PI + math.log(2.0) + d + torch.log(one_minus_exp_neg_over_x(2.0 * r))
    return log_summed(log_kernel, lobes)


def _lobes(dtype: torch.dtype, *args) -> list[tuple]:
    """(xi, lam, mu) triples of the flat argument list, converted to `dtype`."""
    args = as_dtype(dtype, *args)
    return [tuple(args[i : i + 3]) for i in range(0, len(args), 3)]


def inner_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫ G1 G2 dω = 2π μ1μ2 e^{d} (1 − e^{−2r}) / r, r = ‖λ1ξ1 + λ2ξ2‖, d = r − λ1 − λ2."""
    args = (xi1, lam1, mu1, xi2, lam2, mu2)
    return _multi_integral(_lobes(torch.float64, *args), working_dtype(*args))


def log_inner_product(
    xi1: Float[Tensor, "*B 3"],
    lam1: Float[Tensor, "*B"],
    log_mu1: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    xi2: Float[Tensor, "*B 3"],
    lam2: Float[Tensor, "*B"],
    log_mu2: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """log of `inner_product`, taking log-amplitudes."""
    args = (xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    return _log_multi_integral(_lobes(working_dtype(*args), *args))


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
    args = (xi1, lam1, mu1, xi2, lam2, mu2, xi3, lam3, mu3)
    return _multi_integral(_lobes(torch.float64, *args), working_dtype(*args))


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
    args = (xi1, lam1, log_mu1, xi2, lam2, log_mu2, xi3, lam3, log_mu3)
    return _log_multi_integral(_lobes(working_dtype(*args), *args))


# -- Hemispherical and clamped-cosine integrals ------------------------------------------
# Neither has a closed form; both interpolate between the exact values for an axis at the
# pole (c = 1) and at the antipode (c = −1) with a factor that is exact in the limits λ → 0
# and λ → ∞ (a Gaussian cut by the horizon), with fitted λ-dependent steepness:
# hemisphere — Tokuyoshi 2022 ("Accurate diffuse lighting from spherical Gaussian lights");
# clamped cosine — Tokuyoshi et al. 2024 ("Hierarchical light sampling with accurate spherical
# Gaussian lighting"), with t(λ) refitted here. Errors measured against the exact 1-D integral (azimuth done
# analytically with a Bessel I0) over λ ∈ [0.01, 1e4] and all angles are in the docstrings;
# `experiments/sg_hemisphere_error.py` reproduces them.

_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
# Chebyshev fit of erfcx(y) = e^{y²} erfc(y) for y ≥ 0 (Numerical Recipes `erfcc`),
# relative error < 1.2e-7: written with exp only, so it survives ONNX export.
_ERFCX = [-1.26551223, 1.00002368, 0.37409196, 0.09678418, -0.18628806,
          0.27886807, -1.13520398, 1.48851587, -0.82215223, 0.17087277]  # fmt: skip


def _erfcx(y: Tensor) -> Tensor:
    """e^{y²} erfc(y) for y ≥ 0 (relative error < 1.2e-7)."""
    t = 1.0 / (1.0 + 0.5 * y)
    poly = torch.full_like(y, _ERFCX[-1])
    for c in reversed(_ERFCX[:-1]):
        poly = poly * t + c
    return t * torch.exp(poly)


def _gaussian_tail(y: Tensor) -> Tensor:
    """h(y) = e^{−y²}/√π − y·erfc(y) ≥ 0 for y ≥ 0, without cancellation (h' = −erfc).

    Written e^{−y²}·q(y) with q = 1/√π − y·erfcx(y); q cancels for large y, where its
    asymptotic series (1/√π)Σ (−1)^{k+1} (2k−1)!!/(2y²)^k takes over (y ≥ 6: < 6e-6 relative).
    """
    large = y >= 6.0
    yd = torch.where(large, torch.zeros_like(y), y)
    q_direct = _INV_SQRT_PI - yd * _erfcx(yd)
    ya = torch.where(large, y, torch.full_like(y, 6.0))
    w = 0.5 / (ya * ya)
    q_asym = torch.zeros_like(y)
    for c in (-10395.0, 945.0, -105.0, 15.0, -3.0, 1.0):  # Σ (−1)^{k+1} (2k−1)!! w^k
        q_asym = (q_asym + c) * w
    q_asym = _INV_SQRT_PI * q_asym
    return exp_neg(y * y) * torch.where(large, q_asym, q_direct)


def _rational_sqrt(lam: Tensor, num: list[float], den: list[float], scale: float) -> Tensor:
    """λ·sqrt(scale · P(λ)/Q(λ)), P and Q monic with coefficients `num`, `den` (highest
    first), evaluated in powers of 1/λ above λ = 1 so that λ up to 1e30 does not overflow."""

    def horner(x: Tensor, coeffs: list[float], reverse: bool) -> Tensor:
        cs = [1.0, *coeffs]
        if reverse:
            cs = cs[::-1]
        acc = torch.full_like(x, cs[0])
        for c in cs[1:]:
            acc = acc * x + c
        return acc

    big = lam > 1.0
    lo = torch.where(big, torch.ones_like(lam), lam)
    hi_inv = 1.0 / torch.where(big, lam, torch.ones_like(lam))
    ratio_lo = horner(lo, num, False) / horner(lo, den, False)
    # P(λ)/Q(λ) = λ^{deg P − deg Q} · P̃(1/λ)/Q̃(1/λ) with reversed coefficients.
    degree_gap = len(num) - len(den)
    ratio_hi = horner(hi_inv, num, True) / horner(hi_inv, den, True) * hi_inv ** (-degree_gap)
    return lam * torch.sqrt(scale * torch.where(big, ratio_hi, ratio_lo))


def _cosine_to_normal(xi: Tensor, normal: Tensor) -> Tensor:
    return (normalize(xi) * normalize(normal)).sum(-1).clamp(-1.0, 1.0)


def hemisphere_integral(
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    normal: Float[Tensor, "*B 3"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫_{n·ω > 0} G dω, approximated (Tokuyoshi 2022).

    `∫G · (e + f·(1 − e)) / (1 + e)` with e = e^{−λ} and f = ½ + ½ erf(s·c)/erf(s),
    c = ξ·n, s(λ) a fitted rational: exact at λ → 0, λ → ∞ and c = ±1. Measured error
    (λ ∈ [0.01, 1e4] × 91 angles): ≤ 0.51 % relative for lobes above the horizon (c ≥ 0),
    ≤ 0.49 % of the lobe's total integral for any c; in relative terms it degrades for lobes
    far below the horizon, where the value itself is < 1e-3 of the total.
    """
    dtype = working_dtype(xi, lam, mu, normal)
    xi, lam, mu, normal = as_dtype(dtype, xi, lam, mu, normal)
    c = _cosine_to_normal(xi, normal)
    s = _rational_sqrt(lam, [2 * 0.6517328826907056], [1.3418280033141288, 7.221668779895671], 0.5)
    tiny = s < 1e-12  # erf(s·c)/erf(s) → c as s → 0
    s_safe = torch.where(tiny, torch.ones_like(s), s)
    f = torch.where(tiny, c, torch.erf(s_safe * c) / torch.erf(s_safe))
    f = (0.5 + 0.5 * f).clamp(0.0, 1.0)
    e = exp_neg(lam)
    factor = 4.0 * math.pi * one_minus_exp_neg_over_x(2.0 * lam) * (e + f * (1.0 - e)) / (1.0 + e)
    return scaled(None, factor, [(xi, lam, mu)], dtype)


def clamped_cosine_integral(
    xi: Float[Tensor, "*B 3"],
    lam: Float[Tensor, "*B"],
    mu: Float[Tensor, "*B"] | Float[Tensor, "*B C"],
    normal: Float[Tensor, "*B 3"],
) -> Float[Tensor, "*B"] | Float[Tensor, "*B C"]:
    """∫ G(ω) max(0, n·ω) dω, approximated (Tokuyoshi et al. 2024).

    `2π (L + f·(U − L))` with the exact values U = (λ − 1 + e^{−λ})/λ² (c = 1) and
    L = e^{−λ}(1 − (1 + λ)e^{−λ})/λ² (c = −1), and f = max(c, 0) + (h(t|c|) − h(t))/(2t),
    h(y) = e^{−y²}/√π − y·erfc(y), t(λ) a fitted rational — the clamped mean of a Gaussian of
    mean c, written so that no term cancels (a series in t below t = 0.5).
    Measured error (λ ∈ [0.01, 1e4] × 91 angles): ≤ 0.30 % relative for c ≥ 0 (worst near
    λ ≈ 7; ≤ 0.03 % for λ ≤ 1 and λ ≥ 300), ≤ 0.15 % of the lobe's total integral for any
    c; like every such fit it is not relatively accurate far below the horizon. With the
    published t(λ) the same measurement gives 0.64 %; the classic single-SG cosine lobe
    (λ = 2.133, μ = 1.17) is off by up to 17 % of the lobe integral.
    """
    dtype = working_dtype(xi, lam, mu, normal)
    xi, lam, mu, normal = as_dtype(dtype, xi, lam, mu, normal)
    c = _cosine_to_normal(xi, normal)
    # t(λ) in the published form, coefficients refitted for the smallest worst-case error
    # against the exact integral (tools/fit_clamped_cosine.py): 0.29 % instead of 0.64 %.
    t = _rational_sqrt(
        lam,
        [2.754684878975884, 17.13209484305243],
        [4.198903940472726, 14.714954449817098, 77.39831044042295],
        0.5,
    )
    a = c.abs()
    # (h(t|c|) − h(t)) / (2t): direct for t ≥ 0.5, else its series
    # (1 − |c|)/2 + (1/√π) Σ_n (−1)^n t^{2n+1} (|c|^{2n+2} − 1) / (n! (2n+1)(2n+2)).
    small = t < 0.5
    ts = torch.where(small, t, torch.zeros_like(t))
    series = 0.5 * (1.0 - a)
    power_t, power_a = ts, a * a
    for n in range(9):
        coef = (-1.0) ** n / (math.factorial(n) * (2 * n + 1) * (2 * n + 2))
        series = series + _INV_SQRT_PI * coef * power_t * (power_a - 1.0)
        power_t, power_a = power_t * ts * ts, power_a * a * a
    tl = torch.where(small, torch.ones_like(t), t)
    direct = (_gaussian_tail(tl * a) - _gaussian_tail(tl)) / (2.0 * tl)
    f = (c.clamp_min(0.0) + torch.where(small, series, direct)).clamp(0.0, 1.0)
    upper = _exp_neg_minus_one_plus_x_over_x2(lam)
    lower = exp_neg(lam) * _one_minus_one_plus_x_exp_neg_over_x2(lam)
    factor = 2.0 * math.pi * (lower + f * (upper - lower))
    return scaled(None, factor, [(xi, lam, mu)], dtype)


def rotate(xi: Float[Tensor, "*B 3"], R: Float[Tensor, "*B 3 3"]) -> Float[Tensor, "*B 3"]:
    """Rotated axes R·ξ (an SG rotates by rotating its axis; λ and μ are unchanged)."""
    return (R @ xi[..., None])[..., 0]
