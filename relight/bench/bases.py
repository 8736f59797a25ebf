"""Basis comparison at equal coefficient budgets: SH, Haar, Daubechies-4 and SRBF lights.

For every map and budget B ∈ `--budgets` (default 256, 1024, 4096; RGB counts as one
coefficient per basis function, as in the thesis) the map is approximated by
- `sh`: real spherical harmonics with √B bands (16, 32, 64), projected by pixel quadrature on
  the metric grid (the map box-filtered, energy-preserving, to 256 × 128: ≥ 2 rows per band);
- `haar lin`, `db2 lin`: the first B coefficients (levels 0 .. log₄B − 1 complete) of the
  `--wavelet-res` (128) × 128 transform on the octahedral equal-area square
  (`relight.wavelets.sphere_map`) — linear approximation. For Haar this is exactly the
  √B × √B box image; keeping all r² coefficients of an r × r transform would be that box image
  for every family, so it is not a separate row;
- `haar nonlin`, `db2 nonlin`: the B largest coefficients (RGB norm) of the same 128 × 128
  transform — the non-linear approximation of Ng et al. 2003, L2-optimal for that budget
  because the basis is orthonormal on the sphere (up to 4π). Indices are stored on top of the
  B RGB triples; that storage is not counted;
  the periodic boundary of `relight.wavelets.bases` joins opposite edges of the square, which
  are not neighbours on the sphere (in the octahedral map each edge folds onto itself, mirrored),
  so a D4 function whose support crosses an edge mixes distant directions; Haar supports never
  cross an edge;
- `srbf`: the lighting issue's fit (`relight.lighting.fit.fit`, peaks `auto`) with HEALPix
  levels 0 .. log₄B − 2: 4^{log₄B} − 4 grid lobes (252, 1020, 4092) plus the detected peaks
  (≤ 8). Each lobe has an axis and a sharpness too, but both are fixed by the grid except for
  peaks. Budgets above `--srbf-full-max` lobes (default 1024: the 4092-lobe fit takes about a
  minute per map on 2 busy cores) run only on the maps of `--srbf-subset`.

Errors are those of `relight.lighting.fit.errors` (the lighting bench's definitions), on the
metric grid, against the map itself and quadrature over its pixels: (a) solid-angle-weighted
relative L2 of the map, (b) diffuse irradiance, (c) GGX-prefiltered α = 0.1 and 0.3, each the
mean over 256 Fibonacci directions of the per-direction relative error (and the worst
direction, in the JSON). Reconstructions are measured as they are — SH and D4 ringing may be
negative; nothing is clamped. Every approximation is brought onto the metric grid as pixel
averages: SH at the pixel centres (band-limited, smooth at this resolution), wavelets by
`unproject` at 4 × the grid and box filtering, SRBFs by `fit.render` at 2 × and box filtering
(at 1 ×, the 4092-lobe light would go through `render`'s per-lobe path for lobes sharper than a
pixel — the same result, 50 × slower).

Times (wall clock, per map, warm caches; the one-time setup is reported separately):
`project_s` is the projection or fit from the 1024 × 512 map (SH: box filter + one matrix
product with the basis tabulated once on the grid; wavelets: the equal-area resampling with
`samples = ⌈W / res⌉` (≥ 4) bilinear lookups per pixel side — about two per map pixel, so a sun
of a few pixels is integrated, not hit or missed — plus the fast transform and the selection;
SRBF: `fit.fit`'s own time). `eval_s` is the evaluation of the approximation at the metric
grid's pixel centres (32768 directions: SH one matrix product with the tabulated basis, wavelets
`unproject` (inverse transform + lookup), SRBFs `fit.radiance`); the supersampled pixel averages
used for the errors are computed separately, untimed.

Meshes: a rendered error on `../shared/data/mesh` needs the triple-product renderer, which does
not exist yet; the per-direction errors (b), (c) are what rendering a convex, unoccluded object
with those BRDFs amounts to. Mesh renders wait for the renderer issue.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from relight.bench.light import DIRECTIONS

log = logging.getLogger(__name__)

METRICS = ("rel_l2", "irradiance_rel_err", "glossy_rel_err_0.1", "glossy_rel_err_0.3")
METRIC_NAMES = {
    "rel_l2": "rel. L2 of the map",
    "irradiance_rel_err": "irradiance",
    "glossy_rel_err_0.1": "GGX a=0.1",
    "glossy_rel_err_0.3": "GGX a=0.3",
}
WAVELET_NAMES = {"haar": "haar", "db2": "db2 (D4)", "db3": "db3 (D6)", "coif1": "coif1"}
DEFAULT_SUBSET = (
    "noon_grass_1k,hilly_terrain_01_1k,st_peters_square_night_1k,"
    "brown_photostudio_01_1k,dancing_hall_1k"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--maps", default="../shared/data/hdri", help="folder of .hdr/.exr maps (%(default)s)"
    )
    parser.add_argument("--limit", type=int, default=0, help="only the first N maps (0: all)")
    parser.add_argument(
        "--budgets", default="256,1024,4096", help="coefficient budgets, powers of 4 ≥ 16 (%(default)s)"
    )
    parser.add_argument(
        "--methods", default="sh,wavelets,srbf", help="which of sh, wavelets, srbf to run (%(default)s)"
    )
    parser.add_argument(
        "--families", default="haar,db2", help="wavelet families, PyWavelets names (%(default)s)"
    )
    parser.add_argument(
        "--wavelet-res", type=int, default=128, help="side of the wavelet transform (%(default)s)"
    )
    parser.add_argument(
        "--metric-width", type=int, default=256, help="metric grid width, height = width/2 (%(default)s)"
    )
    parser.add_argument(
        "--srbf-full-max", type=int, default=1024,
        help="largest SRBF budget run on every map; larger ones only on --srbf-subset (%(default)s)",
    )
    parser.add_argument(
        "--srbf-subset", default=DEFAULT_SUBSET,
        help="comma-separated map stems for the large SRBF budgets ('all': every map; default: %(default)s)",
    )


def _budgets(text: str) -> list[int]:
    from relight.errors import UserError

    try:
        budgets = sorted({int(b) for b in text.split(",") if b.strip()})
    except ValueError:
        raise UserError(f"--budgets: expected comma-separated integers, got {text!r}") from None
    for b in budgets:
        k = round(math.log(b, 4)) if b > 0 else 0
        if b < 16 or 4**k != b:
            raise UserError(f"--budgets: {b} is not a power of 4 ≥ 16 (16, 64, 256, 1024, 4096, …)")
    if not budgets:
        raise UserError("--budgets: empty")
    return budgets


@functools.lru_cache(maxsize=1)
def _sh_basis(h: int, w: int, bands: int) -> tuple[torch.Tensor, torch.Tensor]:
    """SH basis `[h·w, bands²]` at the grid's pixel centres and its solid-angle-weighted copy.

    Evaluated in float64 in chunks of directions, stored in float32 (0.5 GB each at 64 bands on
    256 × 128): its rounding, 1e-7 relative, is far below every error measured here.
    """
    from relight.lighting import envmap
    from relight.sphere import sh

    dirs = envmap.directions(h, w).reshape(-1, 3)
    basis = torch.cat([sh.evaluate(d, bands).float() for d in dirs.split(4096)])
    return basis, basis * envmap.solid_angles(h, w).reshape(-1, 1).float()


def _sh(image: torch.Tensor, grid_factor: int, basis, weighted, budget: int):
    """SH with √budget bands on the metric grid: (approximation, project_s, eval_s)."""
    from relight.lighting import envmap

    k = budget  # bands² columns: the basis tabulated for the largest budget holds the rest
    start = time.perf_counter()
    grid = envmap.downsample(image.to(torch.float64), grid_factor)
    # sh.project_samples and sh.reconstruct, with the basis tabulated once
    coeffs = weighted[:, :k].T @ grid.reshape(-1, 3).float()
    project_s = time.perf_counter() - start
    start = time.perf_counter()
    approx = (basis[:, :k] @ coeffs).double()
    eval_s = time.perf_counter() - start
    return approx.reshape(grid.shape), project_s, eval_s


def _wavelet_project(image: torch.Tensor, name: str, res: int):
    """Coefficients `[res², 3]` on the equal-area square and the projection time."""
    from relight.wavelets import sphere_map

    samples = max(4, math.ceil(image.shape[1] / res))
    start = time.perf_counter()
    coeffs = sphere_map.project(image, name, res, samples=samples)
    return coeffs, time.perf_counter() - start


def _wavelet_truncate(coeffs: torch.Tensor, budget: int, nonlinear: bool) -> torch.Tensor:
    """Keep the first `budget` coefficients (linear) or the `budget` largest (RGB norm)."""
    kept = torch.zeros_like(coeffs)
    if nonlinear:
        idx = torch.topk(torch.linalg.vector_norm(coeffs, dim=-1), budget).indices
        kept[idx] = coeffs[idx]
    else:
        kept[:budget] = coeffs[:budget]
    return kept


def _wavelet_eval(coeffs: torch.Tensor, name: str, mh: int):
    """(pixel averages on the metric grid for the errors, time to evaluate at its centres)."""
    from relight.lighting import envmap
    from relight.wavelets import sphere_map

    start = time.perf_counter()
    sphere_map.unproject(coeffs, name, mh)
    eval_s = time.perf_counter() - start
    return envmap.downsample(sphere_map.unproject(coeffs, name, 4 * mh), 4), eval_s


def _srbf_eval(light, mh: int, mw: int):
    """(pixel averages on the metric grid for the errors, time to evaluate at its centres)."""
    from relight.lighting import envmap, fit

    start = time.perf_counter()
    fit.radiance(light, envmap.directions(mh, mw))
    eval_s = time.perf_counter() - start
    return envmap.downsample(fit.render(light, 2 * mh, 2 * mw), 2), eval_s


def _srbf_levels(budget: int) -> int:
    """Levels 0..L−1 hold 4^{L+1} − 4 lobes: L = log₄(budget) − 1."""
    return round(math.log(budget, 4)) - 1


def _mean_worst(rows: list[dict], key: str) -> tuple[float, float]:
    values = [r[key] for r in rows]
    return float(np.mean(values)), float(np.max(values))


def _summary(rows: list[dict], methods: list[str], budgets: list[int], maps: list[str] | None = None) -> list[dict]:
    out = []
    for method in methods:
        for budget in budgets:
            sel = [r for r in rows if r["method"] == method and r["budget"] == budget
                   and (maps is None or r["map"] in maps)]
            if not sel:
                continue
            entry = {"method": method, "budget": budget, "maps": len(sel),
                     "coefficients": float(np.mean([r["coefficients"] for r in sel]))}
            for key in METRICS + ("project_s", "eval_s"):
                entry[f"{key}_mean"], entry[f"{key}_worst"] = _mean_worst(sel, key)
            out.append(entry)
    return out


def _table(summary: list[dict]) -> str:
    lines = [
        "| method | B | maps | coeffs | rel L2 mean / worst | irradiance mean / worst |"
        + " GGX 0.1 mean / worst | GGX 0.3 mean / worst | project s mean / max | eval s mean |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in summary:
        cells = [f"{e['rel_l2_mean']:.3f} / {e['rel_l2_worst']:.3f}"]
        cells += [f"{100 * e[f'{k}_mean']:.2f} / {100 * e[f'{k}_worst']:.1f} %" for k in METRICS[1:]]
        lines.append(
            f"| {e['method']} | {e['budget']} | {e['maps']} | {e['coefficients']:.0f} | " + " | ".join(cells)
            + f" | {e['project_s_mean']:.3f} / {e['project_s_worst']:.2f} | {e['eval_s_mean']:.3f} |"
        )
    return "\n".join(lines)


def _winners(rows: list[dict], methods: list[str], budgets: list[int], names: list[str]) -> dict:
    """Per metric and budget: how many maps each method is best on (among those that ran)."""
    result = {}
    for key in METRICS:
        for budget in budgets:
            counts: dict[str, int] = {}
            for name in names:
                sel = [r for r in rows if r["map"] == name and r["budget"] == budget and r["method"] in methods]
                if not sel or len({r["method"] for r in sel}) < len(methods):
                    continue
                best = min(sel, key=lambda r: r[key])["method"]
                counts[best] = counts.get(best, 0) + 1
            result[f"{key}@{budget}"] = counts
    return result


def run(args: argparse.Namespace) -> dict:
    from relight.bench.report import machine
    from relight.errors import UserError
    from relight.lighting import envmap, fit
    from relight.wavelets import bases as wavelet_bases

    folder = Path(args.maps)
    files = envmap.list_maps(folder, args.limit)
    budgets = _budgets(args.budgets)
    families = [f.strip() for f in args.families.split(",") if f.strip()]
    for name in families:
        try:
            wavelet_bases.family(name)
        except ValueError as error:
            raise UserError(f"--families: unknown wavelet {name!r} ({error})") from None
    res = args.wavelet_res
    if res < 2 or res & (res - 1) or res * res < max(budgets):
        raise UserError(f"--wavelet-res: {res} must be a power of two with res² ≥ the largest budget")
    methods = {m.strip() for m in args.methods.split(",") if m.strip()}
    if not methods or methods - {"sh", "wavelets", "srbf"}:
        raise UserError(f"--methods: expected a subset of sh,wavelets,srbf, got {args.methods!r}")
    families = families if "wavelets" in methods else []
    names = [p.stem for p in files]
    subset = names if args.srbf_subset.strip() == "all" else [s.strip() for s in args.srbf_subset.split(",")]

    probe = torch.from_numpy(envmap.read(files[0]))
    reference = fit.metric_grid(probe, args.metric_width)
    mh, mw = reference.shape[:2]
    grid_factor = probe.shape[1] // mw
    bands = max(round(math.sqrt(b)) for b in budgets)
    if mh < 2 * bands:
        raise UserError(f"--metric-width: {mw} leaves {mh} rows, fewer than 2 per SH band ({bands})")

    # One-time setup outside the per-map timings, as a batch or a video pays it once: the SH
    # basis on the grid, the SRBF grid caches (Gram and design matrices), the error kernels.
    setup = {}
    if "sh" in methods:
        start = time.perf_counter()
        basis, weighted = _sh_basis(mh, mw, bands)
        setup["sh_basis"] = time.perf_counter() - start
    for budget in budgets if "srbf" in methods else []:
        levels = _srbf_levels(budget)
        start = time.perf_counter()
        if budget <= args.srbf_full_max:
            fit.fit(probe, levels=levels, peaks="off")
        else:  # the map's own design rows are not cached at this size: warm only the Gram
            fit.fit(torch.ones(32, 64, 3), levels=levels, peaks="off")
        setup[f"srbf_L{levels}"] = time.perf_counter() - start
    start = time.perf_counter()
    fit.errors(reference, reference, n_directions=DIRECTIONS)
    setup["error_kernels"] = time.perf_counter() - start
    log.info("setup: %s", {k: round(v, 2) for k, v in setup.items()})

    rows = []
    for path in files:
        image = torch.from_numpy(envmap.read(path))
        if image.shape[1] // grid_factor != mw or image.shape[0] // grid_factor != mh:
            raise UserError(f"{path}: size {image.shape[1]}×{image.shape[0]} differs from the first map's")
        reference = fit.metric_grid(image, args.metric_width)

        def record(method, budget, coefficients, approx, project_s, eval_s, reference=reference, path=path, **extra):
            errs = fit.errors(reference, approx, n_directions=DIRECTIONS)
            rows.append({"map": path.stem, "method": method, "budget": budget, "coefficients": coefficients,
                         "project_s": project_s, "eval_s": eval_s, **extra, **errs})

        for budget in budgets if "sh" in methods else []:
            approx, project_s, eval_s = _sh(image, grid_factor, basis, weighted, budget)
            record("sh", budget, budget, approx, project_s, eval_s, bands=round(math.sqrt(budget)))
        for name in families:
            coeffs, project_s = _wavelet_project(image, name, res)
            for nonlinear in (False, True):
                for budget in budgets:
                    start = time.perf_counter()
                    kept = _wavelet_truncate(coeffs, budget, nonlinear)
                    select_s = time.perf_counter() - start
                    approx, eval_s = _wavelet_eval(kept, name, mh)
                    method = f"{WAVELET_NAMES.get(name, name)} {'nonlin' if nonlinear else 'lin'}"
                    record(method, budget, budget, approx, project_s + select_s, eval_s, res=res)
        for budget in budgets if "srbf" in methods else []:
            if budget > args.srbf_full_max and path.stem not in subset:
                continue
            light = fit.fit(image, levels=_srbf_levels(budget), peaks="auto")
            approx, eval_s = _srbf_eval(light, mh, mw)
            record("srbf", budget, len(light), approx, light.meta["time_s"], eval_s,
                   levels=light.meta["levels"], peaks=len(light.meta["peaks"]))
        log.info("%s: done", path.stem)

    data = {"machine": machine(), "load_average": [round(x, 2) for x in os.getloadavg()],
            "maps_folder": str(folder), "maps": names, "budgets": budgets, "srbf_full_max": args.srbf_full_max,
            "srbf_subset": [n for n in names if n in subset], "setup_s": setup, "metric_grid": [mh, mw],
            "directions": DIRECTIONS, "rows": rows}
    return write_report(Path(args.out), data)


def write_report(out: Path, data: dict) -> dict:
    """Summaries, tables, plot and result files from the measured rows (`run`'s `data`).

    Separate from the measurement so a report can be redrawn from a saved `bases.json`.
    """
    from relight.bench.report import plot_panels, write_results

    rows, names, budgets = data["rows"], data["maps"], data["budgets"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    summary = _summary(rows, methods, budgets)
    table = _table(summary)
    large = [b for b in budgets if b > data["srbf_full_max"]]
    subset = data["srbf_subset"]
    subset_summary = _summary(rows, methods, large, subset) if large and subset else []
    subset_table = _table(subset_summary) if subset_summary else ""
    winners = _winners(rows, methods, [b for b in budgets if b <= data["srbf_full_max"]], names)
    if subset_summary:
        winners.update(_winners(rows, methods, large, subset))

    def series(key_x, key_y):
        curves = {}
        for e in summary:
            label = {256: "256", 1024: "1k", 4096: "4k"}.get(e["budget"], str(e["budget"]))
            if e["maps"] < len(names):
                label += f" ({e['maps']} maps)"
            x = e["coefficients"] if key_x == "coefficients" else e["project_s_mean"] + e["eval_s_mean"]
            y = e[f"{key_y}_mean"] if key_y in METRICS else e["project_s_mean"] + e["eval_s_mean"]
            curves.setdefault(e["method"], []).append((x, y, label))
        return curves

    out.mkdir(parents=True, exist_ok=True)
    panels = [("coefficients (log)", f"mean error: {METRIC_NAMES[m]} (log)", series("coefficients", m))
              for m in METRICS]
    panels += [
        ("project + eval s per map (log)", "mean error: GGX a=0.3 (log)", series("time", "glossy_rel_err_0.3")),
        ("coefficients (log)", "project + eval s per map (log)", series("coefficients", "time")),
    ]
    plot_panels(out / "bases.png", panels)
    info = data["machine"]
    setup_line = ", ".join(f"{k}: {v:.2f} s" for k, v in data["setup_s"].items())
    mh, mw = data["metric_grid"]
    markdown = (
        "# Basis comparison at equal coefficient budgets\n\n"
        f"Machine: {info['cpu']}, {info['cores']} cores ({info['torch_threads']} torch threads),"
        f" GPU: {info['gpu'] or 'none'}; torch {info['torch']}; load average at the end"
        f" {data['load_average']} (the cores were shared with another benchmark)."
        f" Maps: {len(names)} from `{data['maps_folder']}`; metric grid {mw} × {mh};"
        f" {data['directions']} directions.\n\n"
        "Means and worst over maps (rel L2 as a fraction; the others in %, each the mean over"
        " directions of the per-direction relative error):\n\n"
        f"{table}\n\n"
        + (f"The same on the {len(subset)} maps of the large SRBF budgets ({', '.join(subset)}):\n\n"
           f"{subset_table}\n\n" if subset_table else "")
        + f"Best method per metric@budget (maps won): `{winners}`\n\n"
        f"One-time setup (outside the timings): {setup_line}.\n\n"
        f"![error vs coefficients and time](bases.png)\n\n{__doc__}\n"
    )
    data = {**data, "summary": summary, "subset_summary": subset_summary, "winners": winners}
    paths = write_results(out, "bases", data, markdown)
    return {"table": table + ("\n\n" + subset_table if subset_table else ""), "summary": summary,
            "subset_summary": subset_summary, "winners": winners,
            "files": paths + [str(out / "bases.png")]}
