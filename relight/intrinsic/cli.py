"""Decompose one image into shape, reflectance and an SRBF light (SIRFS-style priors).

Writes into DIR: reflectance.exr, shading.exr (linear, input size; reflectance × shading = the
image on the mask, 0 off it), normals.exr (camera frame: x right, y up, z towards the viewer),
depth.exr (distance along the view from the nearest object point, input pixels; in all three
channels), light.json (12 SG lobes, the lighting format of `relight fit-light`, camera frame),
PNG previews of reflectance, shading and normals, and the resolved config.yaml. All files
appear together or not at all. Progress goes to stderr; `--json` prints
{"time_s", "iterations", "energy", "terms", "working_size", "out", ...}.

Input encoding: EXR and 16-bit PNG are linear, 8-bit images sRGB, unless --linear/--srgb.

Example: relight intrinsic ../shared/data/intrinsic/mit-Laboratory/apple/diffuse.png \\
             --mask ../shared/data/intrinsic/mit-Laboratory/apple/mask.png --out apple --json
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag
    from relight.config import add_config_arguments

    parser.add_argument("image", help="input image (.png, .jpg, .exr)")
    parser.add_argument("--mask", help="object mask, nonzero = object (default: the whole image)")
    parser.add_argument("--out", required=True, help="output folder")
    encoding = parser.add_mutually_exclusive_group()
    encoding.add_argument("--linear", action="store_const", const="linear", dest="encoding",
                          help="8-bit input is linear")
    encoding.add_argument("--srgb", action="store_const", const="srgb", dest="encoding",
                          help="16-bit input is sRGB-encoded")
    parser.set_defaults(encoding="auto")
    add_config_arguments(parser)
    add_force_flag(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    import json

    import numpy as np
    import yaml

    from relight import config as configs
    from relight.intrinsic import io
    from relight.intrinsic.optimise import IntrinsicConfig, decompose
    from relight.lighting import light as lights

    from relight.files import check_folder, refuse_existing

    config = configs.from_args(IntrinsicConfig, args)
    check_folder(args.out)
    refuse_existing(args.out, args.force)
    image = io.read_image(args.image, args.encoding)
    mask = io.read_mask(args.mask, image.shape[:2]) if args.mask else np.ones(image.shape[:2], bool)
    log.info("intrinsic: %s (%d×%d, %d object pixels)", args.image, image.shape[1], image.shape[0], int(mask.sum()))
    result = decompose(image, mask, config)
    depth = np.repeat(result.depth[..., None], 3, axis=2)
    light = result.light
    light.meta.update({"image": str(args.image), "time_s": result.meta["time_s"]})
    written = io.write_folder(args.out, {
        "reflectance.exr": result.reflectance,
        "shading.exr": result.shading,
        "normals.exr": result.normals,
        "depth.exr": depth,
        "reflectance.png": result.reflectance / max(float(result.reflectance.max()), 1e-12),
        "shading.png": result.shading / max(float(result.shading.max()), 1e-12),
        "normals.png": np.where(mask[..., None], 0.5 * result.normals + 0.5, 0.0),
        "light.json": json.dumps(lights.to_dict(light), allow_nan=False) + "\n",
        "config.yaml": yaml.safe_dump(configs.to_dict(config), sort_keys=False),
    })
    log.info("intrinsic: %.1f s, %d iterations -> %s", result.meta["time_s"], result.meta["iterations"], args.out)
    return {**result.meta, "out": str(args.out), "files": written}


def summarize(result: dict) -> str:
    h, w = result["working_size"]
    return (
        f"{result['iterations']} iterations at {w}×{h} in {result['time_s']:.1f} s, "
        f"energy {result['energy']:.4f} -> {result['out']}"
    )
