"""Relight a trained run: render its object (mesh, per-texel materials) under new lights for
the cameras of a COLMAP model.

RUN is a run directory (`relight train`, DESIGN.md's contract). Each `--light` is an HDR map
(.hdr/.exr/.png, fitted on the fly with `fit-light`'s defaults: 4 HEALPix levels and peaks) or
a light.json. Writes `DIR/NAME.exr` per image of the model (linear RGBA, alpha = coverage),
`DIR/<light stem>/NAME.exr` with several lights, and with `--aov` also `DIR/<aov>/NAME.exr`
(linear: albedo, specular weight, effective GGX alpha, shading normal). A run trained with
`data.exposure` on is rendered with the neutral gain 1 (the object under the light, not a
training camera's exposure or white balance; the recovered gains are in RUN/run.json).

Example: relight relight runs/obj --light ../shared/data/hdri/noon_grass_1k.hdr --cameras sparse/ --out relit/
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from relight.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag

    parser.add_argument("run", help="run directory of relight train")
    parser.add_argument("--light", required=True, action="append", help="HDR map or light.json; repeat for several")
    parser.add_argument("--cameras", required=True, help="COLMAP model folder (text or binary, pinhole)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--aov", default="", help="comma-separated: albedo,specular,alpha,normal")
    parser.add_argument("--quality", choices=("draft", "default", "high"), default="default",
                        help="SG tolerances (default: %(default)s)")
    add_force_flag(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from relight.geometry.cameras import read_colmap
    from relight.inverse.relighting import AOVS, render_run
    from relight.inverse.rundir import Run
    from relight.lighting import envmap
    from relight.render.lights import load_light

    start = time.perf_counter()
    aovs = [a for a in args.aov.split(",") if a]
    for a in aovs:
        if a not in AOVS:
            raise UserError(f"--aov: unknown output {a!r} (expected some of {','.join(AOVS)})")
    stems = [Path(p).stem for p in args.light]
    if len(set(stems)) != len(stems):
        raise UserError(f"--light: light names must differ (output folders), got {stems}")
    if set(stems) & set(aovs):
        raise UserError(f"--light: a light may not be named like an AOV ({sorted(set(stems) & set(aovs))})")
    from relight.files import check_folder, refuse_existing

    check_folder(args.out)
    refuse_existing(args.out, args.force)
    trained = Run.load(args.run)
    cameras = read_colmap(args.cameras)
    lights = [load_light(p)[0] for p in args.light]
    out = Path(args.out)
    rendered = render_run(trained, cameras, lights, aovs, args.quality)
    images = []
    for camera, r in zip(cameras, rendered, strict=True):
        name = Path(camera.name).with_suffix(".exr")
        for k, image in enumerate(r.images):
            path = out / name if len(lights) == 1 else out / stems[k] / name
            envmap.write(path, np.concatenate([image, r.alpha[..., None]], -1))
            images.append(str(path))
        for aov, image in r.aovs.items():
            envmap.write(out / aov / name, np.concatenate([image, r.alpha[..., None]], -1))
    times = [t for r in rendered for t in r.relight_s]
    return {
        "images": images, "views": len(cameras), "lights": len(lights), "aovs": aovs,
        "plan_s_per_view": float(np.mean([r.plan_s for r in rendered])),
        "relight_s_per_light": float(np.mean(times)) if times else None,
        "time_s": time.perf_counter() - start,
    }


def summarize(result: dict) -> str:
    return (f"{len(result['images'])} images: plan {result['plan_s_per_view']:.2f} s/view, relight "
            f"{result['relight_s_per_light']:.4f} s/light, {result['time_s']:.1f} s in all")
