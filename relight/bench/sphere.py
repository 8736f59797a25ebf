"""Stable vs naive spherical-Gaussian triple product: throughput and failures on the stiff grid.

Throughput is measured on a batch of random lobes (float32 inputs, CPU; axes uniform, λ
log-uniform in [0.1, 100], μ in [0.5, 1.5]) for
- `naive`: the textbook 4π Πμ e^{−Λ} sinh(r)/r evaluated in float32,
- `triple_product`: the stable value API (float32 in and out, float64 inside),
- `log_triple_product`: the stable log API (float32 throughout),
and with `--compile` each of them fused by `torch.compile` (compile time not counted).
Failures are counted on the stiff grid (λ ∈ {1e-6 … 1e7} for each of the three lobes × axes
identical / opposite / 1e-4 rad apart / random): a result fails when it is not finite, or is
off by more than 1e-3 relative from the mpmath value where that value is a normal float32
(a zero where the true value underflows is correct).
"""

from __future__ import annotations

import argparse
import itertools
import math
import time

import numpy as np
import torch

from relight.report import machine_line
from relight.sphere import sg

STIFF_LAMBDAS = [1e-6, 1e-3, 0.1, 1.0, 10.0, 88.0, 1e3, 1e5, 1e7]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=2_000_000, help="lobes per timed call")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls (best is kept)")
    parser.add_argument(
        "--compile", action="store_true", help="also time each method under torch.compile"
    )


def naive_triple_product(xi1, lam1, mu1, xi2, lam2, mu2, xi3, lam3, mu3):
    """The textbook formula (Tsai & Shih 2006 as usually written), the peer being compared."""
    v = lam1[..., None] * xi1 + lam2[..., None] * xi2 + lam3[..., None] * xi3
    r = torch.linalg.vector_norm(v, dim=-1)
    return 4 * math.pi * mu1 * mu2 * mu3 * torch.exp(-(lam1 + lam2 + lam3)) * torch.sinh(r) / r


def stiff_grid(dtype=torch.float32) -> tuple[list, list, list]:
    """The 9³ × 4 stiff cases as (axes, sharpness, amplitudes) lists of three tensors."""
    rng = np.random.default_rng(0)
    axes = [[], [], []]
    lams = [[], [], []]
    for lam_triple in itertools.product(STIFF_LAMBDAS, repeat=3):
        for kind in ("identical", "opposite", "close", "random"):
            a = rng.normal(size=3)
            a /= np.linalg.norm(a)
            t = np.cross(a, [0.3, 0.5, 0.8])
            t /= np.linalg.norm(t)
            b = {
                "identical": a,
                "opposite": -a,
                "close": math.cos(1e-4) * a + math.sin(1e-4) * t,
                "random": rng.normal(size=3),
            }[kind]
            c = a if kind != "random" else rng.normal(size=3)
            for k, (axis, lam) in enumerate(zip((a, b, c), lam_triple)):
                axes[k].append(axis / np.linalg.norm(axis))
                lams[k].append(lam)
    xis = [torch.tensor(np.array(x), dtype=dtype) for x in axes]
    lam_t = [torch.tensor(x, dtype=dtype) for x in lams]
    mus = [torch.ones_like(lam_t[0]) for _ in range(3)]
    return xis, lam_t, mus


def _mpmath_log_reference(xis, lams) -> np.ndarray:
    import mpmath as mp

    mp.mp.dps = 40
    out = np.empty(len(lams[0]))
    for i in range(len(out)):
        vs, ls = [], []
        for xi, lam in zip(xis, lams):
            v = [mp.mpf(float(c)) for c in xi[i]]
            n = mp.sqrt(sum(c * c for c in v))
            vs.append([c / n for c in v])
            ls.append(mp.mpf(float(lam[i])))
        s = [sum(lam * v[k] for lam, v in zip(ls, vs)) for k in range(3)]
        r = mp.sqrt(sum(c * c for c in s))
        shape = 2 if r == 0 else (1 - mp.exp(-2 * r)) / r
        out[i] = float(mp.log(2 * mp.pi) + r - sum(ls) + mp.log(shape))
    return out


def _failures(values: torch.Tensor, log_reference: np.ndarray, is_log: bool) -> int:
    got = values.double().numpy()
    finite = np.isfinite(got)
    if is_log:
        ok = finite & (np.abs(got - log_reference) <= 1e-3 * np.maximum(1.0, np.abs(log_reference)))
        return int((~ok).sum())
    tiny = float(torch.finfo(torch.float32).tiny)
    want = np.exp(log_reference)
    normal = want >= tiny
    rel_ok = np.abs(got - want) <= 1e-3 * want
    under_ok = (got >= 0) & (got < 2 * tiny)
    ok = finite & np.where(normal, rel_ok, under_ok)
    return int((~ok).sum())


def _random_batch(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    xis = [torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) for _ in range(3)]
    lams = [torch.exp(torch.empty(n).uniform_(math.log(0.1), math.log(100.0), generator=g)) for _ in range(3)]
    mus = [torch.rand(n, generator=g) + 0.5 for _ in range(3)]
    return xis, lams, mus


def _time(fn, args, repeats: int) -> float:
    fn(*args)  # warm-up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best


def run(args: argparse.Namespace) -> dict:
    from relight.report import machine, write_results

    methods = {
        "naive (float32)": (naive_triple_product, False),
        "triple_product (stable)": (sg.triple_product, False),
        "log_triple_product (stable)": (sg.log_triple_product, True),
    }
    if args.compile:  # fused kernels: what the extra operations of the stable forms cost
        methods.update({f"{name}, compiled": (torch.compile(fn), is_log) for name, (fn, is_log) in methods.items()})
    torch.manual_seed(0)
    from relight.errors import UserError

    for flag, value in (("--batch", args.batch), ("--repeats", args.repeats)):
        if value < 1:
            raise UserError(f"{flag}: must be ≥ 1, got {value}")
    xis, lams, mus = _random_batch(args.batch)
    flat = [t for triple in zip(xis, lams, mus) for t in triple]
    log_flat = [t if i % 3 != 2 else t.log() for i, t in enumerate(flat)]
    reference = sg.triple_product(*[t.double() for t in flat])

    grid_xis, grid_lams, grid_mus = stiff_grid()
    log_ref = _mpmath_log_reference(grid_xis, grid_lams)
    grid_flat = [t for triple in zip(grid_xis, grid_lams, grid_mus) for t in triple]
    grid_log_flat = [t if i % 3 != 2 else t.log() for i, t in enumerate(grid_flat)]

    rows = []
    for name, (fn, is_log) in methods.items():
        inputs = log_flat if is_log else flat
        seconds = _time(fn, inputs, args.repeats)
        typical = fn(*inputs).double()
        if is_log:
            typical = typical.exp()
        finite = torch.isfinite(typical)
        normal = finite & (reference >= torch.finfo(torch.float32).tiny)
        rel = ((typical - reference).abs() / reference)[normal].max().item()
        failures = _failures(fn(*(grid_log_flat if is_log else grid_flat)), log_ref, is_log)
        rows.append(
            {
                "method": name,
                "evals_per_s": args.batch / seconds,
                "seconds": seconds,
                "typical_max_rel_err": rel,
                "typical_non_finite": int((~finite).sum()),
                "stiff_failures": failures,
                "stiff_cases": len(log_ref),
                "stiff_failure_rate": failures / len(log_ref),
            }
        )
    naive = rows[0]["evals_per_s"]
    lines = [
        f"| method | evals/s (float32, batch {args.batch:,}) | × naive | max rel err (finite, normal) |"
        " non-finite (random batch) | stiff-grid failures |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['method']} | {row['evals_per_s']:.3e} | {row['evals_per_s'] / naive:.2f} |"
            f" {row['typical_max_rel_err']:.1e} | {row['typical_non_finite']:,} |"
            f" {row['stiff_failures']}/{row['stiff_cases']}"
            f" ({100 * row['stiff_failure_rate']:.1f} %) |"
        )
    table = "\n".join(lines)
    info = machine()
    markdown = (
        "# SG triple product: stable vs naive\n\n"
        f"{machine_line(info)}.\n\n"
        f"{table}\n\n{__doc__}\n"
    )
    data = {"machine": info, "batch": args.batch, "rows": rows}
    paths = write_results(args.out, "sphere", data, markdown)
    return {"table": table, "files": paths, **data}
