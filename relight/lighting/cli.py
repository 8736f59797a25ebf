"""Fit an SRBF light (spherical Gaussians on HEALPix levels, plus peak lobes) to an HDR map.

INPUT is one map, or a sequence — a folder of frames or a video file — fitted frame by frame
into lights.jsonl (`relight.lighting.video`: warm-started, resumable, per-frame time and
irradiance change from the previous frame on stderr; `--json` prints the summary).

For one map it writes light.json (`{"lobes": [{"axis", "sharpness", "amplitude"}],
"meta"}`, world axes +Y up, radiance in the map's units) and optionally a preview map of the
fitted light. `--json`
prints lobe count, levels, peaks, fit time and the errors against the map: relative L2 of the
map, diffuse irradiance and GGX-prefiltered (α = 0.1, 0.3) relative errors over 256 directions.

By default the light is the fixed HEALPix grid of `--levels` (1020 lobes) plus peak lobes, a
fit of about a second. `--budget B` (and/or `--tolerance`) fits an adaptive light instead
(`relight.lighting.adaptive`: one complete HEALPix level chosen from B, its lobes refined one
level finer where the residual is, up to B lobes; the JSON reports the lobes per level), and `--free-lobes STEPS` then optimises the kept
lobes' axes and sharpness too; both take seconds to tens of seconds. The reported errors are
measured on a grid of `--error-grid` columns (256; `relight bench light` uses 512).

Examples: relight fit-light ../shared/data/hdri/noon_grass_1k.hdr --out light.json --json
          relight fit-light studio.hdr --budget 1024 --free-lobes 10 --json
          relight fit-light frames/ --out lights.jsonl
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag

    parser.add_argument(
        "input",
        help="lat-long map (.exr, .hdr, .png, .jpg), or a folder of them or a video file (a sequence)",
    )
    parser.add_argument(
        "--levels", type=int, default=4, help="HEALPix levels 0..L−1 (default 4: 1020 lobes)"
    )
    parser.add_argument(
        "--peaks", choices=("auto", "on", "off"), default="auto",
        help="peak lobes for compact bright sources: auto = only where the map has one",
    )
    parser.add_argument("--no-refine", action="store_true", help="skip the joint refinement")
    parser.add_argument(
        "--out", help="output light (default light.json; lights.jsonl for a sequence)"
    )
    parser.add_argument(
        "--preview", help="also write the fitted light as a map (.exr/.hdr/.png); one map only"
    )
    parser.add_argument(
        "--no-warm-start", action="store_true",
        help="sequence: fit every frame from scratch instead of from the previous frame",
    )
    parser.add_argument(
        "--nonfinite", choices=("error", "zero"), default="error",
        help="NaN/Inf pixels: refuse the file (default) or replace them with 0",
    )
    parser.add_argument(
        "--budget", type=int, default=None,
        help="adaptive light: refine the HEALPix grid where the residual is, up to this many "
        "lobes (peaks included; relight.lighting.adaptive); default: the fixed grid of --levels",
    )
    parser.add_argument(
        "--tolerance", type=float, default=None,
        help="adaptive light: stop refining once the relative residual is below this (with or "
        "without --budget; alone, the budget is 4096 and the fit starts from levels 0–1, so a "
        "smooth map stops early)",
    )
    parser.add_argument(
        "--max-level", type=int, default=None,
        help="adaptive light: finest HEALPix level (default: one below the budget's base level; "
        "4 with --tolerance alone)",
    )
    parser.add_argument(
        "--free-lobes", type=int, default=0, metavar="STEPS",
        help="then free the lobes' axes and sharpness for STEPS optimisation steps (0: off)",
    )
    parser.add_argument(
        "--error-grid", type=int, default=256, metavar="W",
        help="width of the grid the reported errors are measured on (default 256, a quarter of "
        "the cost of bench light's 512; any power-of-two fraction of the map's width)",
    )
    parser.add_argument(
        "--resume", action="store_true",
        help="sequence: keep the frames an existing --out holds and fit only those the input gained since",
    )
    add_force_flag(parser, "write over an existing --out (and --preview); a sequence is fitted again from frame 0")
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    import torch

    from relight.errors import UserError
    from relight.files import refuse_existing
    from relight.lighting import envmap, fit, video

    if args.error_grid < 8:
        raise UserError(f"--error-grid: must be ≥ 8 columns, got {args.error_grid}")
    if not 1 <= args.levels <= 6:
        raise UserError(f"--levels: must be in 1..6, got {args.levels}")
    if video.is_sequence(args.input):
        if args.preview:
            raise UserError("--preview: only for a single map, not a sequence")
        if args.budget is not None or args.tolerance is not None or args.free_lobes:
            raise UserError("--budget/--tolerance/--free-lobes: only for a single map, not a sequence")
        out = Path(args.out or "lights.jsonl")
        if not args.resume:
            refuse_existing(out, args.force, also="--resume to fit only the new frames")
        return video.fit_sequence(
            args.input, out, fresh=args.force and not args.resume, levels=args.levels, peaks=args.peaks,
            refine=not args.no_refine, nonfinite=args.nonfinite, warm=not args.no_warm_start,
        )
    adaptive_fit = args.budget is not None or args.tolerance is not None
    if args.budget is not None and args.budget < 60:
        raise UserError(f"--budget: must be ≥ 60 lobes (levels 0–1), got {args.budget}")
    if args.tolerance is not None and not args.tolerance > 0:
        raise UserError(f"--tolerance: must be > 0, got {args.tolerance}")
    if args.max_level is not None and not 1 <= args.max_level <= 6:
        raise UserError(f"--max-level: must be in 1..6, got {args.max_level}")
    if args.free_lobes < 0:
        raise UserError(f"--free-lobes: must be ≥ 0 steps, got {args.free_lobes}")
    if args.resume:
        raise UserError("--resume: only for a sequence (a folder of maps or a video)")
    args.out = args.out or "light.json"
    refuse_existing(args.out, args.force)
    if args.preview:
        refuse_existing(args.preview, args.force, flag="--preview")
    if args.preview and Path(args.preview).suffix.lower() not in envmap.HDR_SUFFIXES + envmap.LDR_SUFFIXES:
        raise UserError(f"{args.preview}: unsupported preview type (use .exr, .hdr, .png, .jpg)")
    image = torch.from_numpy(envmap.read(args.input, nonfinite=args.nonfinite))
    if adaptive_fit:
        from relight.lighting import adaptive

        try:
            # --tolerance alone: coarse to fine from levels 0–1, so a smooth map stops early;
            # with --budget: from the budget's base level (relight.lighting.adaptive)
            coarse = args.budget is None
            light = adaptive.fit_adaptive(
                image, budget=args.budget or 4096, tolerance=args.tolerance, peaks=args.peaks,
                start_level=1 if coarse else None, coarse=coarse,
                max_level=args.max_level if args.max_level is not None or not coarse else 4,
            )
        except ValueError as error:
            raise UserError(f"--budget: {error}") from None
    else:
        light = fit.fit(image, levels=args.levels, peaks=args.peaks, refine=not args.no_refine)
    if args.free_lobes:
        from relight.lighting import adaptive

        light = adaptive.refine_free(light, image, steps=args.free_lobes)
    light.meta["source"] = str(args.input)
    fit.save(args.out, light)
    reference = fit.metric_grid(image, max_width=args.error_grid)
    errors = fit.errors(reference, fit.render_map(light, *reference.shape[:2]))
    if args.preview:
        envmap.write(args.preview, fit.render_map(light, *image.shape[:2]).float())
    log.info("%s: %d lobes in %.2f s -> %s", args.input, len(light), light.meta["time_s"], args.out)
    return {
        "lobes": len(light),
        "levels": args.levels,
        **({"lobes_per_level": light.meta["lobes_per_level"], "stopped": light.meta["stopped"]}
           if adaptive_fit else {}),
        "free_lobes": light.meta.get("free_lobes", 0),
        "peaks": len(light.meta["peaks"]),
        "peaks_mode": args.peaks,
        "left_out": light.meta["left_out"],
        "time_s": light.meta["time_s"],
        **errors,
        "glossy_rel_err": errors["glossy_rel_err_0.3"],
        "out": str(args.out),
        "preview": args.preview,
    }


def summarize(result: dict) -> str:
    if "frames" in result:
        change = result["irradiance_change_mean"]
        return (
            f"{result['frames']} frames ({result['skipped']} already done) -> {result['out']}"
            + ("" if result["frame_time_s_mean"] is None else f"; {result['frame_time_s_mean']:.2f} s per frame")
            + ("" if change is None else f", mean irradiance change {100 * change:.3f} %")
        )
    return (
        f"{result['lobes']} lobes ({result['peaks']} peaks) in {result['time_s']:.2f} s -> "
        f"{result['out']}; rel L2 {result['rel_l2']:.3f}, irradiance "
        f"{100 * result['irradiance_rel_err']:.2f} %, glossy α=0.3 "
        f"{100 * result['glossy_rel_err_0.3']:.2f} %"
    )
