"""SRBF light fitting over a folder of HDR maps: error against fit time, peaks, SH baseline.

For every map: levels 0..L−1 for L = 1..`--max-levels` (12, 60, 252, 1020 grid lobes; L = 5,
4092 lobes, takes tens of seconds per fit, 21 s on studio_small_05, and is left to
`--max-levels 5`),
with peaks `on` and `off` (and `auto` at L = 4, the default), and real spherical harmonics with
about the same number of coefficients per channel (bands 3, 8, 16, 32, 64 → 9 … 4096),
projected by pixel quadrature. Errors are those of `relight.lighting.fit.errors` on the map
box-filtered to 512 × 256: (a) relative L2, (b) irradiance, (c) GGX-prefiltered α = 0.1, 0.3,
over 256 Fibonacci directions, each the mean over directions of the per-direction relative
error. Fit times are wall-clock seconds per map with the grid caches warm (Gram matrices and
design matrices are built once per process; that setup time is reported separately).

"Sun maps" are the maps where one compact peak (found with `peaks=on` at L = 4) carries at
least `SUN_ENERGY_FRACTION` = 5 % of the map's energy: a source that bright and that small is
what the peak lobes are for. On the 20 maps the largest compact peak holds ≤ 0.8 % of the
energy on 14 maps (drachenfels_cellar's lamp 0.76 %, dancing_hall's 0.42 %) and ≥ 8 % on the
other 6 (blocky_photo_studio 8.1 %, st_peters_square_night 16 %, hilly_terrain_01 25 %,
modern_buildings_2 51 %, noon_grass 54 %, narrow_moonlit_road 65 %), so any threshold in
(0.8 %, 8 %) gives the same split; below ~1 % a peak cannot move irradiance or a glossy
reflection by more than about its own share, so "peaks on beats off by 2×" has no room to
hold. Maps where `peaks=auto` finds a peak but none is that bright are listed as such.

Video coherence: a static sequence made of the first sun map (the first map if none) with 2 %
per-pixel multiplicative noise, `VIDEO_FRAMES` frames, fitted warm-started
(`relight.lighting.video`) and cold; reported: per-frame fit time, the irradiance change
between consecutive frames of the fitted lights (the flicker) against that of the noisy maps
themselves, and the irradiance difference between the warm and the cold fit of each frame.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from relight.errors import UserError
from relight.files import shared_data
from relight.report import machine_line

log = logging.getLogger(__name__)

SH_BANDS = {1: 3, 2: 8, 3: 16, 4: 32, 5: 64, 6: 128}
DIRECTIONS = 256
VIDEO_FRAMES = 8
VIDEO_NOISE = 0.02
SUN_ENERGY_FRACTION = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--maps", default=None, help="folder of .hdr/.exr maps (default: the shared data's hdri/)"
    )
    parser.add_argument("--max-levels", type=int, default=4, help="largest L (levels 0..L−1)")
    parser.add_argument("--limit", type=int, default=0, help="only the first N maps (0: all)")
    parser.add_argument("--no-sh", action="store_true", help="skip the SH baseline")
    add_pareto_arguments(parser)


def _sh_light_map(image: torch.Tensor, bands: int, h: int, w: int) -> tuple[torch.Tensor, float]:
    """Project onto SH on a grid with ≥ max(8·bands, 256) rows, reconstruct on h × w; returns
    (map, s). A coarser projection grid costs the baseline accuracy it should have: SH32
    projected on 64 rows had GGX α = 0.1 errors 2.5× those on 256 rows (christmas_photo_
    studio_07: 0.33 % against 0.13 %; 512 rows: 0.14 %). The time is that of this direct sum
    over pixels; a fast transform (FFT in φ, Legendre in θ) would be far quicker."""
    from relight.lighting import envmap
    from relight.sphere import sh

    start = time.perf_counter()
    factor = 1
    while image.shape[0] // (2 * factor) >= max(8 * bands, 256) and image.shape[0] % (2 * factor) == 0:
        factor *= 2
    grid = envmap.downsample(image.to(torch.float64), factor)
    gh, gw = grid.shape[:2]
    # in chunks of directions: the whole basis at 256 × 512 and 32 bands is 1 GB
    dirs, omega = envmap.directions(gh, gw).reshape(-1, 3), envmap.solid_angles(gh, gw).reshape(-1)
    coeffs = sum(
        sh.project_samples(d, o, v, bands)
        for d, o, v in zip(dirs.split(8192), omega.split(8192), grid.reshape(-1, 3).split(8192))
    )
    seconds = time.perf_counter() - start
    dirs = envmap.directions(h, w).reshape(-1, 3)
    out = torch.cat([sh.synthesize(coeffs, d, bands) for d in dirs.split(8192)])
    return out.reshape(h, w, 3), seconds


def _video_coherence(image: torch.Tensor, levels: int) -> dict:
    """Static noisy sequence of `image`: warm vs cold per-frame time, flicker (module notes)."""
    from relight.lighting import fit, video

    generator = torch.Generator().manual_seed(0)
    maps = [
        (image.double() * (1.0 + VIDEO_NOISE * torch.randn(image.shape, generator=generator, dtype=torch.float64)))
        .clamp_min(0.0)
        for _ in range(VIDEO_FRAMES)
    ]
    warm, cold, previous = [], [], None
    for frame in maps:
        cold.append(fit.fit(frame, levels=levels))
        previous = fit.fit(frame, levels=levels, warm_start=previous)
        warm.append(previous)
    grids = [fit.metric_grid(frame) for frame in maps]

    def changes(items, measure):
        return [measure(a, b) for a, b in itertools.pairwise(items)]

    data = changes(grids, lambda a, b: fit.errors(a, b, alphas=())["irradiance_rel_err"])
    return {
        "frames": VIDEO_FRAMES, "noise": VIDEO_NOISE,
        "frame_time_s_warm": float(np.mean([l.meta["time_s"] for l in warm[1:]])),
        "frame_time_s_cold": float(np.mean([l.meta["time_s"] for l in cold[1:]])),
        "flicker_warm_mean": float(np.mean(changes(warm, video.irradiance_change))),
        "flicker_cold_mean": float(np.mean(changes(cold, video.irradiance_change))),
        "flicker_maps_mean": float(np.mean(data)),
        "warm_vs_cold_max": max(video.irradiance_change(c, w) for c, w in zip(cold, warm)),
    }


def run(args: argparse.Namespace) -> dict:
    if args.pareto:
        return run_pareto(args)
    from relight.report import machine, plot_panels, write_results
    from relight.lighting import envmap, fit

    folder = Path(args.maps) if args.maps else shared_data("hdri")
    files = envmap.list_maps(folder, args.limit)
    levels_list = list(range(1, args.max_levels + 1))
    main_levels = min(4, args.max_levels)  # the per-map table: 1020 lobes, the thesis budget

    # Build the grid caches once, outside the timings (a video or a batch pays this once).
    setup = {}
    probe = torch.from_numpy(envmap.read(files[0]))
    for levels in levels_list:
        start = time.perf_counter()
        fit.fit(probe, levels=levels, peaks="off")
        setup[levels] = time.perf_counter() - start

    load_start = os.getloadavg()
    rows = []
    for path in files:
        image = torch.from_numpy(envmap.read(path))
        reference = fit.metric_grid(image)
        mh, mw = reference.shape[:2]
        total = float((reference.sum(-1) * envmap.solid_angles(mh, mw)).sum())
        configs = [(levels, peaks) for levels in levels_list for peaks in ("on", "off")]
        configs.append((main_levels, "auto"))
        for levels, peaks in configs:
            light = fit.fit(image, levels=levels, peaks=peaks)
            errs = fit.errors(reference, fit.render_map(light, mh, mw), n_directions=DIRECTIONS)
            rows.append({
                "map": path.stem, "method": f"srbf peaks={peaks}", "levels": levels,
                "coefficients": len(light), "peaks": len(light.meta["peaks"]),
                "peak_fraction": max((sum(p["energy"]) / total for p in light.meta["peaks"]), default=0.0),
                "time_s": light.meta["time_s"], **errs,
            })
        if not args.no_sh:
            for levels in levels_list:
                bands = SH_BANDS[levels]
                approx, seconds = _sh_light_map(image, bands, mh, mw)
                errs = fit.errors(reference, approx, n_directions=DIRECTIONS)
                rows.append({
                    "map": path.stem, "method": "sh", "levels": levels,
                    "coefficients": bands * bands, "peaks": 0, "time_s": seconds, **errs,
                })
        log.info("%s: done", path.stem)

    def pick(name, method, levels=main_levels):
        return next(r for r in rows if r["map"] == name and r["method"] == method and r["levels"] == levels)

    names = [p.stem for p in files]
    sun = [n for n in names if pick(n, "srbf peaks=on")["peak_fraction"] >= SUN_ENERGY_FRACTION]
    dim_peaks = [n for n in names if n not in sun and pick(n, "srbf peaks=auto")["peaks"] > 0]
    lines = [
        "| map | peaks (auto) | top peak energy | fit s | irr. err (auto) | GGX 0.1 | GGX 0.3 | GGX 0.3 off |"
        " GGX 0.1 off | SH32 GGX 0.3 | SH32 GGX 0.1 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        a, off = pick(n, "srbf peaks=auto"), pick(n, "srbf peaks=off")
        sh_row = pick(n, "sh") if not args.no_sh else None
        sh_cells = (
            f"{100 * sh_row['glossy_rel_err_0.3']:.2f} % | {100 * sh_row['glossy_rel_err_0.1']:.2f} %"
            if sh_row else "– | –"
        )
        lines.append(
            f"| {n}{' (sun)' if n in sun else ''} | {a['peaks']} | {100 * pick(n, 'srbf peaks=on')['peak_fraction']:.2f} % |"
            f" {a['time_s']:.2f} | {100 * a['irradiance_rel_err']:.2f} % |"
            f" {100 * a['glossy_rel_err_0.1']:.2f} % | {100 * a['glossy_rel_err_0.3']:.2f} % |"
            f" {100 * off['glossy_rel_err_0.3']:.2f} % | {100 * off['glossy_rel_err_0.1']:.2f} % | {sh_cells} |"
        )
    table = "\n".join(lines)

    sweep = ["| method | L | coefficients | mean fit s | mean irr. err | mean GGX 0.1 | mean GGX 0.3 | mean rel L2 |",
             "|---|---|---|---|---|---|---|---|"]
    series: dict[str, list[tuple[float, float]]] = {}
    for method in ["srbf peaks=on", "srbf peaks=off"] + ([] if args.no_sh else ["sh"]):
        for levels in levels_list:
            sel = [r for r in rows if r["method"] == method and r["levels"] == levels]
            mean = {k: float(np.mean([r[k] for r in sel])) for k in
                    ("time_s", "irradiance_rel_err", "glossy_rel_err_0.1", "glossy_rel_err_0.3", "rel_l2", "coefficients")}
            sweep.append(
                f"| {method} | {levels} | {mean['coefficients']:.0f} | {mean['time_s']:.3f} |"
                f" {100 * mean['irradiance_rel_err']:.2f} % | {100 * mean['glossy_rel_err_0.1']:.2f} % |"
                f" {100 * mean['glossy_rel_err_0.3']:.2f} % | {mean['rel_l2']:.3f} |"
            )
            series.setdefault(method, []).append((mean["time_s"], mean["glossy_rel_err_0.3"]))
    sweep_table = "\n".join(sweep)

    auto = [pick(n, "srbf peaks=auto") for n in names]

    def ratio(n):  # peaks off / on, the worse of GGX α = 0.1 and 0.3
        return min(
            pick(n, "srbf peaks=off")[f"glossy_rel_err_{a}"] / max(pick(n, "srbf peaks=on")[f"glossy_rel_err_{a}"], 1e-12)
            for a in ("0.1", "0.3")
        )

    targets = {
        "max_fit_s_L4": max(r["time_s"] for r in auto),
        "mean_irradiance_err_L4": float(np.mean([r["irradiance_rel_err"] for r in auto])),
        "worst_map_irradiance_err_L4": max(r["irradiance_rel_err"] for r in auto),
        "sun_maps": sun,
        "maps_with_dim_peaks_only": dim_peaks,
        "worst_sun_ggx03_err_L4": max((pick(n, "srbf peaks=auto")["glossy_rel_err_0.3"] for n in sun), default=None),
        "peaks_on_beats_off_irradiance": all(
            pick(n, "srbf peaks=on")["irradiance_rel_err"] < pick(n, "srbf peaks=off")["irradiance_rel_err"] for n in sun),
        "min_on_off_ratio_ggx": min((ratio(n) for n in sun), default=None),
        "on_off_ratio_ggx_dim_peaks": {n: ratio(n) for n in dim_peaks},
    }
    if not args.no_sh:
        targets["beats_sh_ggx03_every_map_L4"] = all(
            pick(n, "srbf peaks=auto")["glossy_rel_err_0.3"] < pick(n, "sh")["glossy_rel_err_0.3"] for n in names)
        targets["beats_sh_ggx01_every_map_L4"] = all(
            pick(n, "srbf peaks=auto")["glossy_rel_err_0.1"] < pick(n, "sh")["glossy_rel_err_0.1"] for n in names)

    first = next((p for p in files if p.stem in sun), files[0])
    coherence = {"map": first.stem, **_video_coherence(torch.from_numpy(envmap.read(first)), main_levels)}
    log.info("video coherence: %s", coherence)
    coherence_line = (
        f"Video (static `{first.stem}`, {VIDEO_FRAMES} frames, {100 * VIDEO_NOISE:g} % pixel noise):"
        f" fit per frame {coherence['frame_time_s_warm']:.2f} s warm-started,"
        f" {coherence['frame_time_s_cold']:.2f} s cold; irradiance change between frames"
        f" {100 * coherence['flicker_warm_mean']:.3f} % (warm), {100 * coherence['flicker_cold_mean']:.3f} %"
        f" (cold), {100 * coherence['flicker_maps_mean']:.3f} % for the noisy maps themselves;"
        f" warm vs cold fit of a frame ≤ {100 * coherence['warm_vs_cold_max']:.4f} %."
    )
    info = {**machine(), "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg())}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot_panels(
        out / "light.png",
        [(
            "fit time per map [s]",
            "mean GGX a=0.3 rel. error",
            {f"{m} (mean over maps)": [(t, e, "") for t, e in pts] for m, pts in series.items()},
        )],
    )
    setup_line = ", ".join(f"L={k}: {v:.2f} s" for k, v in setup.items())
    markdown = (
        "# SRBF lighting fit: error against time\n\n"
        f"{machine_line(info, info['loadavg_end'], load_start)} (shared cores: timings are noisy)."
        f" Maps: {len(files)} from `{folder}`.\n\n"
        f"Per map at L = 4 (levels 0–3, 1020 grid lobes + peaks; SH32 = 1024 coefficients):\n\n{table}\n\n"
        f"Sweep (means over maps):\n\n{sweep_table}\n\n"
        f"Targets: `{targets}`\n\n{coherence_line}\n\nOne-time grid setup (first fit in a process): {setup_line}.\n\n"
        f"![error vs time](light.png)\n\n{__doc__}\n"
    )
    data = {"machine": info, "setup_s": setup, "targets": targets, "video": coherence, "rows": rows}
    paths = write_results(out, "light", data, markdown)
    return {"table": table + "\n\n" + sweep_table, "targets": targets, "video": coherence, "files": paths + [str(out / "light.png")]}


# --- the Pareto against SH (issue: adaptive SRBF) -------------------------------------------------

PARETO_BUDGETS = (64, 256, 1024, 4096)


def add_pareto_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--pareto", action="store_true",
        help="instead: SH vs adaptive / free SRBF lights at equal stored floats, time and error "
        "(experiments/results/light_pareto.{md,json,png})",
    )
    parser.add_argument(
        "--budgets", default=",".join(map(str, PARETO_BUDGETS)),
        help="--pareto: budgets B in grid lobes (3B floats = SH with √B bands); the largest runs "
        "in a second pass over the maps",
    )
    parser.add_argument(
        "--free-budgets", default="1024",
        help="--pareto: budgets at which free lobes are fitted too (B/2 free lobes, 6 floats each)",
    )
    parser.add_argument("--free-steps", type=int, default=10, help="--pareto: free-lobe steps")
    parser.add_argument(
        "--resume", action="store_true",
        help="--pareto: keep the rows of an earlier light_pareto.json and skip the maps and budgets done",
    )
    parser.add_argument(
        "--free-limit", type=int, default=0, help="--pareto: free lobes on the first N maps only (0: all)"
    )


def _sh_pareto(image: torch.Tensor, bands: int, mh: int, mw: int) -> tuple[torch.Tensor, float]:
    """SH projection (pixel quadrature on ≥ max(8·bands, 256) rows, `_sh_light_map`'s grid) by
    the separable transform, rendered at mh × mw; returns (map, fit + render seconds)."""
    from relight.lighting import envmap, fit

    start = time.perf_counter()
    factor = 1
    while image.shape[0] // (2 * factor) >= max(8 * bands, 256) and image.shape[0] % (2 * factor) == 0:
        factor *= 2
    coeffs = fit.sh_transform(envmap.downsample(image.to(torch.float64), factor), bands)
    out = fit.sh_synthesis(coeffs, mh, mw)
    return out, time.perf_counter() - start


def _log_interp_floats(points: list[tuple[float, float]], target: float) -> float | None:
    """Floats at which the error curve [(floats, error)] crosses `target` (log-log), or None."""
    points = sorted(points)
    for (f0, e0), (f1, e1) in itertools.pairwise(points):
        if e0 >= target >= e1 and e0 > 0 and e1 > 0 and e0 != e1:
            t = (np.log(e0) - np.log(target)) / (np.log(e0) - np.log(e1))
            return float(np.exp(np.log(f0) + t * (np.log(f1) - np.log(f0))))
    if points and points[0][1] <= target:
        return float(points[0][0])
    return None


def run_pareto(args: argparse.Namespace) -> dict:
    from relight.lighting import adaptive, envmap, fit
    from relight.report import machine, write_results

    folder = Path(args.maps) if args.maps else shared_data("hdri")
    files = envmap.list_maps(folder, args.limit)
    budgets = sorted(int(b) for b in args.budgets.split(","))
    free_budgets = {int(b) for b in args.free_budgets.split(",") if b}
    for b in budgets:
        if math.isqrt(b) ** 2 != b:
            raise UserError(f"--budgets: {b} is not a square (SH with √B bands)")
    passes = [budgets[:-1], budgets[-1:]] if len(budgets) > 1 else [budgets]
    load_start = os.getloadavg()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    previous = out / "light_pareto.json"
    if args.resume and previous.exists():
        rows = json.loads(previous.read_text())["rows"]
    images: dict[str, torch.Tensor] = {}

    def measure(name, method, budget, light_or_map, seconds, reference, extra=None):
        mh, mw = reference.shape[:2]
        if isinstance(light_or_map, torch.Tensor):
            approx, floats, lobes = light_or_map, 3 * budget, None
        else:
            start = time.perf_counter()
            approx = fit.render_map(light_or_map, mh, mw)
            seconds += time.perf_counter() - start
            floats, lobes = adaptive.stored_floats(light_or_map), len(light_or_map)
        errs = fit.errors(reference, approx, n_directions=DIRECTIONS)
        row = {"map": name, "method": method, "budget": budget, "floats": floats, "lobes": lobes,
               "time_s": seconds, "load": os.getloadavg()[0], **errs, **(extra or {})}
        rows.append(row)
        log.info("%s %s B=%d: %d floats, %.2f s, GGX 0.1 %.3f %%, 0.3 %.3f %%", name, method, budget,
                 floats, seconds, 100 * errs["glossy_rel_err_0.1"], 100 * errs["glossy_rel_err_0.3"])

    def timed(fn):
        start = time.perf_counter()
        value = fn()
        return value, time.perf_counter() - start

    for pass_budgets in passes:
        for index, path in enumerate(files):
            if all(any(r["map"] == path.stem and r["budget"] == b and r["method"] == "sh" for r in rows)
                   for b in pass_budgets):
                continue
            image = images.get(path.stem)
            if image is None:
                image = images.setdefault(path.stem, torch.from_numpy(envmap.read(path)))
            reference = fit.metric_grid(image)
            mh, mw = reference.shape[:2]
            for budget in pass_budgets:
                bands = math.isqrt(budget)
                approx, seconds = _sh_pareto(image, bands, mh, mw)
                measure(path.stem, "sh", budget, approx, seconds, reference, {"bands": bands})
                light, seconds = timed(lambda: adaptive.fit_adaptive(image, budget=budget))
                measure(path.stem, "adaptive", budget, light, seconds, reference, {
                    "lobes_per_level": light.meta["lobes_per_level"], "peaks": len(light.meta["peaks"]),
                    "stopped": light.meta["stopped"]})
                if budget == 1024:
                    off, seconds = timed(lambda: adaptive.fit_adaptive(image, budget=budget, peaks="off"))
                    measure(path.stem, "adaptive peaks=off", budget, off, seconds, reference)
                    found, _ = fit.detect_peaks(image, "on")
                    rows[-2]["peak_fraction"] = _peak_fraction(found, reference)
                    grid, seconds = timed(lambda: fit.fit(image, levels=4))
                    measure(path.stem, "grid L=4", budget, grid, seconds, reference)
                if budget in free_budgets and (not args.free_limit or index < args.free_limit):
                    def free():
                        base = adaptive.fit_adaptive(image, budget=budget)
                        return adaptive.refine_free(base, image, steps=args.free_steps, keep=budget // 2)
                    light, seconds = timed(free)
                    measure(path.stem, "free", budget, light, seconds, reference, {"objective": light.meta["objective"]})
            data = _pareto_report(rows, files, budgets, load_start, machine())
            write_results(out, "light_pareto", data["json"], data["markdown"])
    _pareto_plot(out / "light_pareto.png", rows)
    data = _pareto_report(rows, files, budgets, load_start, machine())
    paths = write_results(out, "light_pareto", data["json"], data["markdown"])
    return {"table": data["table"], "targets": data["json"]["targets"], "files": paths + [str(out / "light_pareto.png")]}


def _peak_fraction(found, reference) -> float:
    """The largest share of the map's energy one compact peak (`detect_peaks(…, "on")`) holds."""
    from relight.lighting import envmap

    mh, mw = reference.shape[:2]
    total = float((reference.sum(-1) * envmap.solid_angles(mh, mw)).sum())
    return max((float(p.energy.sum()) / total for p in found), default=0.0)


def _pareto_plot(path: Path, rows: list[dict]) -> None:
    from relight.report import plot_panels

    methods = sorted({r["method"] for r in rows})
    panels = []
    for key, label in (("glossy_rel_err_0.1", "GGX a=0.1"), ("glossy_rel_err_0.3", "GGX a=0.3")):
        for xkey, xlabel in (("floats", "stored floats per light"), ("time_s", "fit + render time per map [s]")):
            series = {}
            for method in methods:
                pts = []
                for budget in sorted({r["budget"] for r in rows if r["method"] == method}):
                    sel = [r for r in rows if r["method"] == method and r["budget"] == budget]
                    pts.append((float(np.mean([r[xkey] for r in sel])), float(np.mean([r[key] for r in sel])), ""))
                series[f"{method} (mean of {len({r['map'] for r in rows if r['method'] == method})} maps)"] = pts
            panels.append((xlabel, f"mean {label} prefiltered rel. error", series))
    plot_panels(path, panels, legend="all")


def _pareto_report(rows, files, budgets, load_start, info) -> dict:
    names = [p.stem for p in files]
    done = sorted({r["map"] for r in rows}, key=names.index)

    def pick(name, method, budget):
        return next((r for r in rows if r["map"] == name and r["method"] == method and r["budget"] == budget), None)

    sweep = ["| method | B | maps | mean floats | mean fit+render s | mean irr. | mean GGX 0.1 | mean GGX 0.3 | worst irr. |",
             "|---|---|---|---|---|---|---|---|---|"]
    for method in ("sh", "adaptive", "free", "grid L=4", "adaptive peaks=off"):
        for budget in budgets:
            sel = [r for r in rows if r["method"] == method and r["budget"] == budget]
            if not sel:
                continue
            m = {k: float(np.mean([r[k] for r in sel])) for k in
                 ("floats", "time_s", "irradiance_rel_err", "glossy_rel_err_0.1", "glossy_rel_err_0.3")}
            sweep.append(
                f"| {method} | {budget} | {len(sel)} | {m['floats']:.0f} | {m['time_s']:.2f} |"
                f" {100 * m['irradiance_rel_err']:.3f} % | {100 * m['glossy_rel_err_0.1']:.3f} % |"
                f" {100 * m['glossy_rel_err_0.3']:.3f} % | {100 * max(r['irradiance_rel_err'] for r in sel):.3f} % |"
            )
    per_map = ["| map | sun | lobes per level (B=1024) | adaptive GGX 0.1 / 0.3 | free GGX 0.1 / 0.3 | SH32 GGX 0.1 / 0.3 |"
               " peaks on/off ratio α 0.1 | floats to SH32's α 0.1 / 0.3 error |",
               "|---|---|---|---|---|---|---|---|"]
    targets: dict = {"maps": len(done)}
    wins = {"0.1": [], "0.3": []}
    free_wins = {"0.1": [], "0.3": []}
    sun_ratios, on_off, floats_needed = {}, {}, {}
    for n in done:
        a, s, fr = pick(n, "adaptive", 1024), pick(n, "sh", 1024), pick(n, "free", 1024)
        off = pick(n, "adaptive peaks=off", 1024)
        if a is None or s is None:
            continue
        sun = a.get("peak_fraction", 0.0) >= SUN_ENERGY_FRACTION
        for alpha in ("0.1", "0.3"):
            wins[alpha].append(a[f"glossy_rel_err_{alpha}"] < s[f"glossy_rel_err_{alpha}"])
            if fr is not None:
                free_wins[alpha].append(fr[f"glossy_rel_err_{alpha}"] < s[f"glossy_rel_err_{alpha}"])
        if sun:
            sun_ratios[n] = min(s[f"glossy_rel_err_{al}"] / max(a[f"glossy_rel_err_{al}"], 1e-12) for al in ("0.1", "0.3"))
            on_off[n] = off["glossy_rel_err_0.1"] / max(a["glossy_rel_err_0.1"], 1e-12)
        curve = {al: [(r["floats"], r[f"glossy_rel_err_{al}"]) for r in rows if r["map"] == n and r["method"] == "adaptive"]
                 for al in ("0.1", "0.3")}
        need = {al: _log_interp_floats(curve[al], s[f"glossy_rel_err_{al}"]) for al in ("0.1", "0.3")}
        floats_needed[n] = need
        fmt = lambda r: "–" if r is None else f"{100 * r['glossy_rel_err_0.1']:.3f} / {100 * r['glossy_rel_err_0.3']:.3f} %"
        nf = lambda v: "> max" if v is None else f"{v:.0f}"
        per_map.append(
            f"| {n} | {'yes' if sun else ''} | {a.get('lobes_per_level')} | {fmt(a)} | {fmt(fr)} | {fmt(s)} |"
            f" {'' if n not in on_off else f'{on_off[n]:.2f}'} | {nf(need['0.1'])} / {nf(need['0.3'])} |"
        )
    targets.update({
        "sun_maps": sorted(on_off),
        "adaptive_beats_sh32_ggx01": f"{sum(wins['0.1'])}/{len(wins['0.1'])}",
        "adaptive_beats_sh32_ggx03": f"{sum(wins['0.3'])}/{len(wins['0.3'])}",
        "free_beats_sh32_ggx01": f"{sum(free_wins['0.1'])}/{len(free_wins['0.1'])}",
        "free_beats_sh32_ggx03": f"{sum(free_wins['0.3'])}/{len(free_wins['0.3'])}",
        "sun_maps_sh32_over_adaptive_min_ratio": sun_ratios,
        "peaks_on_over_off_ggx01_sun": on_off,
    })
    auto = [pick(n, "adaptive", 1024) for n in done if pick(n, "adaptive", 1024)]
    if auto:
        targets["adaptive_mean_irradiance_err"] = float(np.mean([r["irradiance_rel_err"] for r in auto]))
        targets["adaptive_worst_irradiance_err"] = max(r["irradiance_rel_err"] for r in auto)
    sweep_table, map_table = "\n".join(sweep), "\n".join(per_map)
    info = {**info, "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg())}
    markdown = (
        "# Adaptive and free SRBF lights against SH: equal floats, equal time, equal error\n\n"
        f"{machine_line(info, info['loadavg_end'], load_start)} (shared cores: timings are noisy;"
        f" each row's 1-minute load is in the JSON). Maps done: {len(done)} of {len(names)}.\n\n"
        "Budget B: SH with √B bands (3B floats) against the adaptive grid light with B lobes (3 floats"
        " per grid lobe, 6 per peak lobe; `fit_adaptive`'s defaults: the complete base level of"
        " `adaptive.base_level(B)`, refined one level finer where the residual is) and B/2 free lobes"
        " (6 floats each, freed from that light); `grid L=4` is the fixed"
        " 1020-lobe fit of `relight fit-light`. Errors: `relight.lighting.fit.errors` on the 512 × 256"
        " metric grid, 256 directions (bench light's (b), (c)); time: fit + render at the metric grid.\n\n"
        f"Sweep (means over maps):\n\n{sweep_table}\n\nPer map at B = 1024 (3072 floats):\n\n{map_table}\n\n"
        f"Targets: `{targets}`\n\n![error vs floats and time](light_pareto.png)\n"
    )
    data = {"machine": info, "budgets": budgets, "targets": targets, "floats_to_sh32_error": floats_needed, "rows": rows}
    return {"json": data, "markdown": markdown, "table": sweep_table + "\n\n" + map_table}
