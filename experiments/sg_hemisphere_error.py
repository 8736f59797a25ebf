"""Error of the SG hemisphere and clamped-cosine approximations (relight.sphere.sg).

Reference: the exact 1-D integral with the azimuth done analytically,
∫_{z>0} z^k G dω = 2π ∫_0^1 z^k e^{λ(cz−1)} I0(λ√(1−c²)√(1−z²)) dz (k = 0, 1), by adaptive
quadrature (scipy, relative tolerance 1e-12, breakpoints around the lobe's peak). Also the
classic single-SG cosine lobe (λ = 2.133, μ = 1.17, inner product with the light lobe) as the
baseline. Grid: λ log-spaced in [0.01, 1e4] (49 values) × angle between axis and normal in
[0°, 180°] (91 values). Writes experiments/results/sg_hemisphere.{md,json}.

    .venv/bin/python experiments/sg_hemisphere_error.py
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import torch
from relight.report import machine, machine_line, write_results
from relight.sphere import sg
from relight.sphere.quadrature import sg_hemisphere_reference


def main() -> None:
    lams = np.logspace(-2, 4, 49)
    angles = np.linspace(0.0, 180.0, 91)
    theta = np.radians(angles)
    axes = torch.tensor(np.stack([np.sin(theta), np.cos(theta), np.zeros_like(theta)], -1))
    normal = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    cos_lobe = (torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), 2.133, 1.17)
    results = {}
    for name, fn, cosine in [
        ("clamped_cosine_integral", sg.clamped_cosine_integral, True),
        ("hemisphere_integral", sg.hemisphere_integral, False),
        ("single-SG cosine lobe (λ=2.133, μ=1.17)", None, True),
    ]:
        worst_rel_up, worst_abs, per_lam = 0.0, 0.0, []
        t0 = time.perf_counter()
        for lam in lams:
            lam_t = torch.full((len(angles),), float(lam), dtype=torch.float64)
            if fn is None:
                approx = sg.inner_product(axes, lam_t, 1.0, *cos_lobe).numpy()
            else:
                approx = fn(axes, lam_t, 1.0, normal).numpy()
            want = np.array([sg_hemisphere_reference(float(lam), math.cos(t), cosine) for t in theta])
            total = 2 * math.pi * -math.expm1(-2 * lam) / lam
            up = np.cos(theta) >= 0
            rel_up = float(np.max(np.abs(approx - want)[up] / want[up]))
            abs_err = float(np.max(np.abs(approx - want)) / total)
            worst_rel_up, worst_abs = max(worst_rel_up, rel_up), max(worst_abs, abs_err)
            per_lam.append({"lambda": float(lam), "max_rel_err_above_horizon": rel_up, "max_abs_err_over_total": abs_err})
        results[name] = {
            "max_rel_err_above_horizon": worst_rel_up,
            "max_abs_err_over_total": worst_abs,
            "per_lambda": per_lam,
            "seconds": time.perf_counter() - t0,
        }
        print(f"{name}: max rel err (c ≥ 0) {worst_rel_up:.3e}, max |err| / ∫G {worst_abs:.3e}", file=sys.stderr)
    info = machine()
    lines = ["| approximation | max relative error, axis above horizon | max abs error / lobe integral, any axis |", "|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {100 * r['max_rel_err_above_horizon']:.3f} % | {100 * r['max_abs_err_over_total']:.3f} % |")
    lines += ["", "Per λ (clamped cosine):", "", "| λ | max rel err (c ≥ 0) | max abs err / ∫G |", "|---|---|---|"]
    for row in results["clamped_cosine_integral"]["per_lambda"][::4]:
        lines.append(f"| {row['lambda']:.3g} | {row['max_rel_err_above_horizon']:.2e} | {row['max_abs_err_over_total']:.2e} |")
    markdown = "# SG hemisphere and clamped-cosine approximations: measured error\n\n" + f"{machine_line(info)}.\n\n" + "\n".join(lines) + "\n\n" + __doc__
    write_results("experiments/results", "sg_hemisphere", {"machine": info, "results": results}, markdown)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
