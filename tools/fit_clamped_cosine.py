"""Refit the steepness t(λ) of the SG clamped-cosine approximation (relight.sphere.sg).

The approximation (Tokuyoshi et al. 2024) interpolates between the exact values at c = ±1
with the clamped mean of a Gaussian, f(c) = ½(c·erfc(−tc) + erfc(t)) − e^{−t²c²}(e^{t²(c²−1)} − 1)
/(2t√π), and t(λ) = λ·sqrt(½((λ + A)λ + B) / (((λ + C)λ + D)λ + E)). The published A..E
are a least-squares fit; this script refits them for the smallest worst-case error — the larger
of the relative error for axes above the horizon and the absolute error over the lobe integral —
against the exact integral on λ ∈ [0.3, 1000] (outside, every t is within 1e-4), 91 angles.

    .venv/bin/python tools/fit_clamped_cosine.py
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special

from relight.sphere.quadrature import sg_hemisphere_reference

PUBLISHED = [2.7360831611272558, 17.021297781741875, 4.010082672851042, 15.21915626314721, 76.08789627236074]


def approximation(lam: float, c: np.ndarray, t: float) -> np.ndarray:
    tz = t * c
    f = 0.5 * (c * special.erfc(-tz) + special.erfc(t))
    f -= np.exp(-tz * tz) * np.expm1(t * t * (c * c - 1.0)) / (2.0 * t * math.sqrt(math.pi))
    lower = math.exp(-lam) * (-math.expm1(-lam) - lam * math.exp(-lam)) / lam**2
    upper = (math.expm1(-lam) + lam) / lam**2
    return 2.0 * math.pi * (lower + f * (upper - lower))


def steepness(p, lam: float) -> float:
    a, b, c, d, e = p
    return lam * math.sqrt(0.5 * ((lam + a) * lam + b) / (((lam + c) * lam + d) * lam + e))


def main() -> None:
    cs = np.cos(np.radians(np.linspace(0.0, 180.0, 91)))
    above = cs >= 0
    cases = []
    for lam in np.logspace(math.log10(0.3), 3.0, 40):
        exact = np.array([sg_hemisphere_reference(lam, c, True) for c in cs])
        cases.append((lam, exact, 2 * math.pi * -math.expm1(-2 * lam) / lam))

    def worst(p) -> float:
        errors = []
        for lam, exact, total in cases:
            err = np.abs(approximation(lam, cs, steepness(p, lam)) - exact)
            errors.append(max(np.max(err[above] / exact[above]), np.max(err) / total))
        return max(errors)

    fit = optimize.minimize(
        lambda q: worst(np.exp(q)), np.log(PUBLISHED), method="Nelder-Mead",
        options={"maxiter": 3000, "xatol": 1e-6, "fatol": 1e-7},
    )
    print(f"worst error: published {worst(PUBLISHED):.3e}, refit {worst(np.exp(fit.x)):.3e}")
    print("coefficients A..E:", [float(v) for v in np.exp(fit.x)])


if __name__ == "__main__":
    main()
