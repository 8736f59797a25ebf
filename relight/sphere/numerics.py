"""Numerical building blocks shared by the spherical bases (`sg`, `srbf`, `sh`).

- `exp_neg`: e^{−x} without exp's slow underflow path.
- `series_or_direct`: a Taylor series near 0 and a direct form elsewhere, with both branches
  fed safe arguments so `torch.where` leaks no NaN into gradients; export-safe (no `expm1`).
- `working_dtype` / `as_dtype`: the dtype policy — float16/bfloat16 are computed in float32.
- `normalized_dist2`: ‖ξ̂a − ξ̂b‖² between raw axes at full relative precision.
- `scaled` / `log_summed`: kernel × amplitudes (formed in float64, saturating on the way back)
  or kernel + log-amplitudes, with the trailing-channel-dim convention of `aligned_amplitudes`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# e^{−x} is taken as e^{−EXP_NEG_MAX} ≈ 1.8e-35 beyond x = EXP_NEG_MAX: exp's underflow path
# (results below float32's normal range, or 0) runs 10–25× slower than the normal one on CPU.
EXP_NEG_MAX = 80.0


def exp_neg(x: Tensor) -> Tensor:
    """e^{−x} for x ≥ 0, floored at e^{−80} ≈ 1.8e-35 (`EXP_NEG_MAX`): for terms that are
    added to, or multiply, quantities of order ≤ 1e30, where the floor is 0 in effect."""
    return torch.exp(-x.clamp_max(EXP_NEG_MAX))


def series_or_direct(x: Tensor, coeffs: list[float], direct, threshold: float) -> Tensor:
    """Σ coeffs[k]·x^k below `threshold`, `direct(x)` above; both branches get safe inputs.

    The direct forms used here cancel catastrophically near 0; the series take over there.
    The branch not taken is evaluated at a harmless argument, so `torch.where` leaks no NaN
    or Inf into gradients.
    """
    small = x < threshold
    xs = torch.where(small, x, torch.zeros_like(x))
    series = torch.full_like(x, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        series = series * xs + c
    return torch.where(small, series, direct(torch.where(small, torch.full_like(x, threshold), x)))


# (1 − e^{−x})/x = Σ_k (−x)^k/(k+1)!. Below x = 0.1 ten terms leave < 1e-19 relative error;
# above it the direct form loses < 2·eps/x, i.e. ≤ 1.2e-6 in float32 and 4e-15 in float64.
_PHI1 = [(-1.0) ** k / math.factorial(k + 1) for k in range(10)]
SERIES_MAX_X = 0.1


def one_minus_exp_neg_over_x(x: Tensor) -> Tensor:
    """(1 − e^{−x})/x for x ≥ 0, 1 at x = 0. Export-safe: no `expm1` (see module notes)."""
    return series_or_direct(x, _PHI1, lambda x: (1.0 - exp_neg(x)) / x, SERIES_MAX_X)


def working_dtype(*values) -> torch.dtype:
    """Promoted floating dtype of the tensor arguments (Python numbers do not promote);
    float16/bfloat16 and integer inputs give float32."""
    dtypes = [v.dtype for v in values if isinstance(v, Tensor)]
    dtype = dtypes[0] if dtypes else torch.get_default_dtype()
    for d in dtypes[1:]:
        dtype = torch.promote_types(dtype, d)
    if not dtype.is_floating_point or torch.finfo(dtype).bits < 32:
        dtype = torch.float32
    return dtype


def as_dtype(dtype: torch.dtype, *tensors) -> list[Tensor]:
    return [torch.as_tensor(t).to(dtype) for t in tensors]


def inv_norm(xi: Tensor) -> Tensor:
    """1/‖ξ‖ with a trailing unit dim (zero axes give a large finite value, not Inf)."""
    return torch.rsqrt((xi * xi).sum(-1, keepdim=True).clamp_min(torch.finfo(xi.dtype).tiny))


def normalized_dist2(
    xi_a: Tensor, xi_b: Tensor, s_a: Tensor | None = None, s_b: Tensor | None = None
) -> Tensor:
    """‖ξ̂a − ξ̂b‖² for raw axes, without rounding the normalised axes first.

    ξ̂a − ξ̂b = s_a(ξa − ξb) + (s_a − s_b)ξb with s = 1/‖ξ‖ (pass them if known): the first
    term carries the tangent difference at full relative precision; the second is nearly
    radial and only enters the square at second order.
    """
    s_a = inv_norm(xi_a) if s_a is None else s_a
    s_b = inv_norm(xi_b) if s_b is None else s_b
    w = s_a * (xi_a - xi_b) + (s_a - s_b) * xi_b
    return (w * w).sum(-1)


def aligned_amplitudes(lobes: list[tuple]) -> tuple[list[Tensor], bool]:
    """Amplitudes of `lobes` [(xi or None, lam, mu)], aligned for broadcasting.

    An amplitude carries a trailing channel dim when it has one dim more than its own lobe
    (the broadcast shape of its axis and sharpness, not counting query directions). When any
    amplitude has channels, the others get a unit channel dim, and so must the kernel.
    """
    flags = []
    for xi, lam, mu in lobes:
        lobe_ndim = lam.dim() if xi is None else max(xi.dim() - 1, lam.dim())
        flags.append(mu.dim() == lobe_ndim + 1)
    channels = any(flags)
    mus = [mu if flag or not channels else mu[..., None] for (_, _, mu), flag in zip(lobes, flags)]
    return mus, channels


def scaled(
    exponent: Tensor | None, factor: Tensor, lobes: list[tuple], dtype: torch.dtype
) -> Tensor:
    """factor · e^{exponent} · Π μ formed in float64, cast to `dtype` (saturating);
    `exponent=None` means no exponential factor."""
    mus, channels = aligned_amplitudes(lobes)
    wide = torch.float64
    value = factor.to(wide)
    if exponent is not None:
        value = value * torch.exp(exponent.to(wide))
    if channels:
        value = value[..., None]
    for mu in mus:
        value = value * mu.to(wide)
    if dtype != wide:  # saturate what the narrow dtype cannot hold instead of returning ±inf
        big = torch.finfo(dtype).max
        value = value.clamp(-big, big)
    return value.to(dtype)


def log_summed(log_kernel: Tensor, lobes: list[tuple]) -> Tensor:
    """log_kernel + Σ log μ, with the channel alignment of `aligned_amplitudes`."""
    log_mus, channels = aligned_amplitudes(lobes)
    return sum(log_mus, log_kernel[..., None] if channels else log_kernel)
