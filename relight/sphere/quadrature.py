"""Reference integration on the sphere, used as the oracle in tests and benchmarks.

Two families of rules, both returning `(dirs [N, 3], weights [N])`:

- `fibonacci(n)`: equal-weight spiral points, for quick Monte-Carlo-like checks.
- `product_rule(n_theta, n_phi, pole, lam)`: Gauss–Legendre in the polar variable × the
  trapezoid rule in azimuth around `pole` (spectrally accurate for smooth periodic integrands).
  With `lam > 0` the polar nodes follow the distribution of a spherical Gaussian of sharpness
  `lam` around `pole`, so integrands that contain such a lobe are resolved even for λ = 1e7
  (the weights then integrate f·lobe-like integrands; they no longer sum to the area).
  `hemisphere=True` restricts the rule to pole·ω ≥ 0.

`integrate(f, ...)` refines a product rule until two successive estimates agree.
Everything is float64 by default: these are references, not fast paths.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import frame, from_spherical


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (ascending) and weights `[n]` of the n-point Gauss–Legendre rule on [−1, 1], float64.

    numpy's `leggauss` to ~1e-15 (tests, n ≤ 400), without its companion-matrix eigenvalues
    (O(n³): 0.1 s of `fit-light`'s 3 s at n = 256): Newton on P_n by its three-term recurrence
    from Tricomi's estimates `cos(π(k − ¼)/(n + ½))`, which converges quadratically within a
    few steps; weights `2 / ((1 − x²) P_n'(x)²)`, the rule made symmetric.
    """
    if n < 1:
        raise ValueError(f"gauss_legendre needs n ≥ 1 nodes, got {n}")
    x = np.cos(math.pi * (np.arange(1, n + 1) - 0.25) / (n + 0.5))

    def legendre_and_derivative(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p_prev, p = np.ones_like(x), x.copy()
        for degree in range(2, n + 1):
            p_prev, p = p, ((2 * degree - 1) * x * p - (degree - 1) * p_prev) / degree
        return (p, n * (x * p - p_prev) / (x * x - 1.0)) if n > 1 else (p, np.ones_like(x))

    for _ in range(100):
        p, dp = legendre_and_derivative(x)
        step = p / dp
        x = x - step
        if np.abs(step).max() <= 1e-15:
            break
    x = 0.5 * (x - x[::-1])  # exactly symmetric about 0
    _, dp = legendre_and_derivative(x)
    w = 2.0 / ((1.0 - x * x) * dp * dp)
    w = 0.5 * (w + w[::-1])
    return x[::-1].copy(), w[::-1].copy()


def fibonacci(n: int, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """`n` spiral points of equal weight 4π/n (z = 1 − (2i+1)/n, golden-angle azimuth)."""
    i = torch.arange(n, dtype=torch.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    dirs = from_spherical(z, phi)
    return dirs.to(dtype), torch.full((n,), 4.0 * math.pi / n, dtype=dtype)


def product_rule(
    n_theta: int,
    n_phi: int,
    pole: Float[Tensor, "3"] | None = None,
    lam: float = 0.0,
    hemisphere: bool = False,
    dtype: torch.dtype = torch.float64,
) -> tuple[Float[Tensor, "N 3"], Float[Tensor, "N"]]:
    """Gauss–Legendre (polar) × trapezoid (azimuth) rule around `pole` (default +Y).

    With `lam > 0`, the polar variable is t = 1 − pole·ω mapped through the cumulative
    distribution of e^{−λt} on [0, t_max], so each Gauss node carries equal lobe mass;
    the weights include the Jacobian of that map. t_max is 2 (sphere) or 1 (hemisphere).
    """
    pole = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64) if pole is None else pole
    pole = pole.to(torch.float64)
    t_max = 1.0 if hemisphere else 2.0
    x, w = gauss_legendre(n_theta)
    s = torch.from_numpy((x + 1.0) / 2.0)  # Gauss nodes on [0, 1]
    ws = torch.from_numpy(w / 2.0)
    if lam > 0.0:
        # s = (1 − e^{−λt}) / (1 − e^{−λ t_max})  ⇒  t = −log1p(−s·m)/λ, dt/ds = m / (λ e^{−λt})
        m = -math.expm1(-lam * t_max)
        t = -torch.log1p(-s * m) / lam
        dt_ds = m / (lam * (1.0 - s * m))
    else:
        t = s * t_max
        dt_ds = torch.full_like(s, t_max)
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * (2.0 * math.pi / n_phi)
    local = from_spherical((1.0 - t)[:, None].expand(-1, n_phi), phi[None, :].expand(n_theta, -1))
    dirs = (local.reshape(-1, 3) @ frame(pole).T).contiguous()
    weights = (ws * dt_ds)[:, None].expand(-1, n_phi).reshape(-1) * (2.0 * math.pi / n_phi)
    return dirs.to(dtype), weights.to(dtype)


def integrate(
    f: Callable[[Tensor], Tensor],
    pole: Float[Tensor, "3"] | None = None,
    lam: float = 0.0,
    hemisphere: bool = False,
    rtol: float = 1e-10,
    atol: float = 0.0,
    start: int = 32,
    max_nodes: int = 4_000_000,
) -> Tensor:
    """∫ f(ω) dω by product rules of doubling size until two estimates agree to rtol/atol.

    `f` maps directions `[N, 3]` (float64) to values `[N, ...]`. Raises RuntimeError when the
    node budget runs out before convergence, rather than returning an unconverged value.
    """
    n = start
    previous = None
    while 2 * n * n <= max_nodes:
        dirs, w = product_rule(n, 2 * n, pole=pole, lam=lam, hemisphere=hemisphere)
        values = f(dirs)
        estimate = torch.einsum("n,n...->...", w, values)
        if previous is not None:
            err = (estimate - previous).abs()
            if bool((err <= atol + rtol * estimate.abs()).all()):
                return estimate
        previous = estimate
        n *= 2
    raise RuntimeError(f"quadrature did not converge within {max_nodes} nodes")


def sg_hemisphere_reference(lam: float, cos_axis: float, cosine_weighted: bool) -> float:
    """Exact ∫_{n·ω>0} (n·ω)^k e^{λ(ω·ξ − 1)} dω, k = 1 if `cosine_weighted` else 0 (float64).

    With z = n·ω and c = ξ·n the azimuth integrates analytically to a Bessel I0:
    2π ∫_0^1 z^k e^{λ(cz−1)} I0(λ√(1−c²)√(1−z²)) dz, evaluated with scaled `i0e` (no
    overflow at λ = 1e7) by adaptive quadrature with breakpoints around the lobe's peak
    (relative tolerance 1e-12). The oracle for the hemispherical SG approximations.
    """
    from scipy import integrate, special

    s = math.sqrt(max(0.0, 1.0 - cos_axis * cos_axis))

    def f(z: float) -> float:
        x = lam * s * math.sqrt(max(0.0, 1.0 - z * z))
        weight = z if cosine_weighted else 1.0
        return weight * math.exp(lam * (cos_axis * z - 1.0) + x) * special.i0e(x)

    w = s / math.sqrt(lam) if lam > 1.0 else 1.0
    peaks = (cos_axis + k * w for k in (-8, -2, 0, 2, 8))
    points = sorted({p for p in peaks if 0.0 < p < 1.0})
    value, _ = integrate.quad(
        f, 0.0, 1.0, points=points or None, limit=800, epsabs=0.0, epsrel=1e-12
    )
    return 2.0 * math.pi * value
