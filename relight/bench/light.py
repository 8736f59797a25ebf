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
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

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
    out = torch.cat([sh.reconstruct(coeffs, d, bands) for d in dirs.split(8192)])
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
            errs = fit.errors(reference, fit.render(light, mh, mw), n_directions=DIRECTIONS)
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
