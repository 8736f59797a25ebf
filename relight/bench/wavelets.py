"""Sparsity of wavelet binding-coefficient tensors and the cost of the thesis's algorithms.

For every basis triple (homogeneous: each `--basis`; with `--mixed` also Haar × B × B for each
non-Haar B) and resolution r × r (N = r² functions, N³ entries), the tensor
`C_ijk = ∫ ψ_i ψ_j ψ_k` of `relight.wavelets` (discrete, periodic, unit-square scale) is
computed by each algorithm variant:
- `naive+sym`: pixel sums of every triple i ≤ j ≤ k (only where ≤ `--naive-max-ops`),
- `hierarchical`: support culling, all ordered triples,
- `hierarchical+sym`, `sliding+sym`: adding symmetry, then wavelet sliding,
- `sliding+sym+vm`: adding the vanishing-moment / orthonormality skips (the default).
Non-zero counts are of ordered triples (the thesis's convention); every variant must agree.
Time is wall clock of one call (float64, numpy, one process); operations are multiply-adds
(see `relight.wavelets.binding`). Above `--keep-max-res` non-Haar tensors are counted and
dropped rather than kept (a 64 × 64 Daubechies-6 tensor has 1.1e8 stored entries).
For kept tensors the triple product of three random signals through the sparse tensor is
timed (best of 3) and checked against the pixel-domain sum it equals.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from relight.errors import UserError
from relight.report import machine_line

VARIANTS = {
    "naive+sym": ("naive", True, False),
    "hierarchical": ("hierarchical", False, False),
    "hierarchical+sym": ("hierarchical", True, False),
    "sliding+sym": ("sliding", True, False),
    "sliding+sym+vm": ("sliding", True, True),
}

THESIS_NAMES = {"haar": "Haar-2", "db2": "Daub-4", "db3": "Daub-6", "coif1": "Coiflet-5"}

# The thesis's tables (slides): non-zero counts, sparseness in %. The 16 × 16 table repeats
# the 8 × 8 counts (a copy error: 1288 is not 0.0443 % of 16⁶), so there only the percentage
# is used and the count is derived from it.
THESIS = {
    ("haar",) * 3: {8: (1288, 0.4913), 16: (None, 0.0443), 32: (38920, 0.0036), 64: (192520, 0.0003)},
    ("db2",) * 3: {8: (99088, 37.7991), 16: (None, 8.2263), 32: (9720040, 0.9052), 64: (47918464, 0.0697)},
    ("db3",) * 3: {8: (214252, 81.7307), 16: (None, 25.9928), 32: (29582032, 2.7550), 64: (145473456, 0.2117)},
    ("coif1",) * 3: {8: (186706, 71.2227), 16: (None, 20.8433), 32: (16408816, 1.5282), 64: (48918464, 0.0712)},
    ("haar", "db2", "db2"): {8: (31960, 12.1918), 16: (None, 1.6133), 32: (1555120, 0.1448), 64: (7327168, 0.0107)},
    ("haar", "coif1", "coif1"): {8: (59902, 22.8508), 16: (None, 3.7315), 32: (2715112, 0.2529), 64: (8699044, 0.0127)},
}


def _csv(kind, text: str, key: str) -> list:
    try:
        return [kind(x) for x in text.split(",") if x]
    except ValueError:
        raise UserError(f"{key}: expected a comma-separated list, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--basis", default="haar,db2,db3,coif1", help="PyWavelets names (default: %(default)s)")
    parser.add_argument("--res", default="8,16,32,64", help="resolutions, powers of two (default: %(default)s)")
    parser.add_argument("--mixed", action="store_true", help="add Haar × B × B for each non-Haar basis")
    parser.add_argument(
        "--variants", default=",".join(VARIANTS), help="algorithm variants (default: all of them)"
    )
    parser.add_argument(
        "--naive-max-ops", type=float, default=2e9, help="skip naive above this many multiply-adds"
    )
    parser.add_argument(
        "--keep-max-res", type=int, default=32, help="count-only above this resolution (non-Haar)"
    )


def _triples(args) -> list[tuple[str, str, str]]:
    from relight.wavelets.bases import family

    names = _csv(str, args.basis, "--basis")
    for name in names:
        try:
            family(name)
        except ValueError as exc:
            raise UserError(f"--basis: {exc}") from None
    triples = [(n,) * 3 for n in names]
    if args.mixed:
        triples += [("haar", n, n) for n in names if n != "haar"]
    return triples


def _naive_ops(res: int) -> float:
    n = res * res
    return n * (n + 1) * (2 * n + 1) / 6 * res * res  # Σ_i (N − i)² pixel sums of r² terms


def _time_triple_product(tensor) -> dict:
    from relight.wavelets.bases import basis_images
    from relight.wavelets.triple import triple_product

    g = torch.Generator().manual_seed(0)
    n, r = tensor.num_coeffs, tensor.res
    coeffs = [torch.randn(n, generator=g, dtype=torch.float64) for _ in range(3)]
    value = triple_product(tensor, *coeffs).item()  # warm-up
    seconds = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        triple_product(tensor, *coeffs)
        seconds = min(seconds, time.perf_counter() - t0)
    images = [
        torch.as_tensor(basis_images(f, r).reshape(n, -1)).T @ c for f, c in zip(tensor.families, coeffs)
    ]
    pixel = (images[0] * images[1] * images[2]).mean().item()
    return {"seconds": seconds, "rel_err_vs_pixels": abs(value - pixel) / abs(pixel)}


def run(args: argparse.Namespace) -> dict:
    from relight.report import machine, write_results
    from relight.wavelets.binding import binding_tensor

    triples = _triples(args)
    resolutions = _csv(int, args.res, "--res")
    for r in resolutions:
        if r < 2 or r & (r - 1):
            raise UserError(f"--res: {r} is not a power of two ≥ 2")
    variants = _csv(str, args.variants, "--variants")
    for v in variants:
        if v not in VARIANTS:
            raise UserError(f"--variants: unknown {v!r} (expected some of {', '.join(VARIANTS)})")
    rows = []
    for fams in triples:
        for res in resolutions:
            keep = res <= args.keep_max_res or set(fams) == {"haar"}
            counts = set()
            for v in variants:
                algorithm, symmetry, vanishing = VARIANTS[v]
                if algorithm == "naive" and _naive_ops(res) > args.naive_max_ops:
                    continue
                t = binding_tensor(fams, res, algorithm, symmetry, vanishing, materialize=keep)
                counts.add(t.nonzeros)
                thesis = THESIS.get(fams, {}).get(res)
                row = {
                    "bases": list(fams),
                    "res": res,
                    "variant": v,
                    "nonzeros": t.nonzeros,
                    "total": t.total,
                    "sparseness_pct": 100 * t.sparseness,
                    "stored": int(len(t.values)) if keep else None,
                    "seconds": t.seconds,
                    "ops": t.ops,
                    "stats": t.stats,
                    "thesis_nonzeros": None if thesis is None else thesis[0],
                    "thesis_sparseness_pct": None if thesis is None else thesis[1],
                }
                if keep and v == "sliding+sym+vm":
                    row["triple_product"] = _time_triple_product(t)
                rows.append(row)
                print(f"{'×'.join(fams)} {res}: {v} {t.nonzeros} in {t.seconds:.2f} s", file=sys.stderr)
            if len(counts) > 1:
                raise RuntimeError(f"algorithms disagree on {fams} at {res}: {sorted(counts)}")
    table = _tables(rows)
    info = machine()
    markdown = (
        "# Wavelet binding-coefficient tensors\n\n"
        f"{machine_line(info)}; numpy float64, no GPU used.\n\n"
        f"{table}\n\n{__doc__}\n{_NOTES}"
    )
    data = {"machine": info, "args": {k: v for k, v in vars(args).items() if not k.startswith("_")}, "rows": rows}
    paths = write_results(args.out, "wavelets", data, markdown)
    return {"table": table, "files": paths, **data}


def _name(fams) -> str:
    return " × ".join(THESIS_NAMES.get(f, f) for f in fams)


def _tables(rows: list[dict]) -> str:
    best = [r for r in rows if r["variant"] == "sliding+sym+vm"] or rows
    lines = [
        "| Ψi × Ψj × Ψk | res | non-zero | total N³ | sparseness | thesis non-zero | thesis sparseness |"
        " time (s) | ops | triple product (s, rel. err vs pixels) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in best:
        tn = r["thesis_nonzeros"]
        if tn is None and r["thesis_sparseness_pct"] is not None:
            tn_text = f"≈{r['thesis_sparseness_pct'] / 100 * r['total']:,.0f} (from %)"
        else:
            tn_text = "–" if tn is None else f"{tn:,}"
        ts = "–" if r["thesis_sparseness_pct"] is None else f"{r['thesis_sparseness_pct']:.4f} %"
        tp = r.get("triple_product")
        tp_text = "not kept" if tp is None else f"{tp['seconds']:.3f}, {tp['rel_err_vs_pixels']:.1e}"
        lines.append(
            f"| {_name(r['bases'])} | {r['res']}×{r['res']} | {r['nonzeros']:,} | {r['total']:.1e} |"
            f" {r['sparseness_pct']:.4f} % | {tn_text} | {ts} | {r['seconds']:.2f} | {r['ops']:.2e} | {tp_text} |"
        )
    lines += [
        "",
        "Algorithm variants (same counts; time in s / multiply-adds):",
        "",
        "| Ψi × Ψj × Ψk | res | " + " | ".join(dict.fromkeys(r["variant"] for r in rows)) + " |",
        "|---|---|" + "---|" * len(dict.fromkeys(r["variant"] for r in rows)),
    ]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    keys = list(dict.fromkeys((tuple(r["bases"]), r["res"]) for r in rows))
    for fams, res in keys:
        cells = []
        for v in variants:
            hit = [r for r in rows if tuple(r["bases"]) == fams and r["res"] == res and r["variant"] == v]
            cells.append(f"{hit[0]['seconds']:.2f} / {hit[0]['ops']:.1e}" if hit else "not run")
        lines.append(f"| {_name(fams)} | {res}×{res} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_NOTES = """
## Reading the comparison

- Counting convention: ordered triples (i, j, k) ∈ N³ with C_ijk ≠ 0. This reproduces the
  thesis's 2-D Haar counts exactly: 1 + 3(N − 1) + 27 Σ_l l 4^l + 6 Σ_l 4^l (levels
  l = 0 … k − 1): (φ, φ, φ); (ψ, ψ, φ) in 3 orders; (ψ, ψ, coarser ψ' containing it) in 3
  orders; the three types of one square in 6 orders — 1288, 7432, 38920, 192520. The unique
  (i ≤ j ≤ k) counts are 409, 2393, 12633, 62809. The thesis's 16 × 16 table repeats the 8 × 8
  counts; its percentage (0.0443 %) is 7432.
- High-order bases: here the discrete, periodic wavelets of PyWavelets' filters, fully
  decomposed to one scaling function, the functions being pixel images. The thesis's counts
  are lower, by a gap that grows with r (3–50 % at 8 × 8; at 64 × 64 ×3 for Daub-4 up to
  ×14 for the Coiflet), and its Daub-6 and Coiflet counts differ, while here
  db3 and coif1 — both 6-tap filters — give the same count at every r (their supports, hence
  the overlap pattern, coincide and no integral vanishes by accident). Periodic wrapping makes
  coarse supports overlap around the border, which continuous (non-periodised) wavelets on the
  square do not; no single magnitude threshold on our values reproduces the thesis's counts
  at every r (the threshold that would ranges from 2e-4 to 1.5e-3 for Daub-4 and differs per
  family), so the thesis presumably evaluated continuous wavelets with a boundary treatment
  and a zero test that are not given in the slides.
- Vanishing moments in the discrete setting: exact zeros arise where the coarser factors are
  constant on the finest wavelet's support (all of Haar; only the constant scaling function
  for the smooth families, whose discrete functions are nowhere polynomial) and from
  orthonormality; everything else that vanishes is found by the zero test of
  `relight.wavelets.binding` (a gap of nine orders of magnitude between noise and the
  smallest genuine 1-D sum).
"""
