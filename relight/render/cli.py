"""Render a mesh under HDR lights for the cameras of a COLMAP model, with SG triple products
(`--method sg`, precompute once per view, relight per light) or the Monte Carlo reference
(`--method mc`, environment + BRDF sampling with MIS, ray-traced shadows), of a mesh (`--mesh`)
or of a reconstructed scene folder (`--scene`, `relight reconstruct`).

LIGHT is an `.hdr`/`.exr` map (fitted on the fly: 4 HEALPix levels and peaks) or a light.json
(`relight fit-light`); for `--method mc` a light.json is rendered to a 256 × 512 map first.
Writes one linear RGBA EXR per image of the model, `DIR/<image>.exr` (`DIR/<light stem>/…`
when several lights are given), alpha = coverage of the pixel centre. The BRDF is DESIGN.md's
`albedo/π + specular·GGX(α)`; an albedo texture is sRGB-decoded and looked up by the mesh's UVs.

With `--scene`, shading reads the scene's G-buffers (stored ones where the camera matches, cast
otherwise; `--cameras` defaults to the scene's own), the texture is an image of the scene's atlas
(an R × R one is read per texel by the G-buffer's texel ids, any other size bilinearly at the
atlas UVs), and visibility is computed once per scene at the texel centres
(`relight.visibility.texel_visibility`, cached in `SCENE/cache/`) and gathered by texel id.

Every knob is also a key of `RenderConfig` (the flag's name with `_` for `-`; `--light` is
the list `light`): `--config FILE` reads them from YAML, `--set key=value` overrides, and a
flag given explicitly wins over the file. The resolved config is written to `DIR/config.yaml`,
so `relight render --config DIR/config.yaml --out OTHER` renders the same images again. An
existing non-empty `DIR` is refused unless `--force` (then the images and config.yaml made
are written over, other files are left).

Example: relight render --mesh ../shared/data/mesh/suzanne.obj --cameras sparse/ \\
             --light ../shared/data/hdri/noon_grass_1k.hdr --out renders/ --json
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from relight.errors import UserError
from relight.render.job import MC_MAP_HEIGHT, RenderConfig, render  # noqa: F401  (the job, as a library)
from relight.render.lights import FIT_LEVELS, load_light  # noqa: F401  (the old names)
from relight.render.shadows import VIEW_STEP, VIEW_TOLERANCE, lobe_visibility, visibility_mode  # noqa: F401

log = logging.getLogger(__name__)

# the flags that are config keys (argparse leaves them at None unless given; --device at auto)
FLAGS = ("mesh", "scene", "light", "cameras", "albedo", "albedo_texture", "specular", "alpha", "method", "quality",
         "visibility", "spp", "device")
# flags of which one is given at a time: one given explicitly clears the others the file may set
EXCLUSIVE = (("mesh", "scene"), ("albedo", "albedo_texture"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag
    from relight.config import add_config_arguments

    d = RenderConfig()
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--mesh", help="triangle mesh (OBJ/PLY/GLB/OFF; quads are triangulated)")
    source.add_argument("--scene", help="scene folder of `relight reconstruct` (mesh with atlas, G-buffers, cameras)")
    parser.add_argument(
        "--light", action="append", help="HDR map (.hdr/.exr) or light.json; repeat for several (required)"
    )
    parser.add_argument("--cameras", help="COLMAP model folder (text or binary, pinhole); with --scene default "
                        "SCENE/sparse")
    parser.add_argument("--out", required=True, help="output folder (config.yaml and the images)")
    add_force_flag(parser, "write over the outputs in an existing non-empty --out")
    albedo = parser.add_mutually_exclusive_group()
    albedo.add_argument("--albedo", help=f"linear RGB albedo R,G,B (default: {','.join(map(str, d.albedo))})")
    albedo.add_argument("--albedo-texture", help="sRGB albedo texture (PNG/JPG), looked up by the mesh's UVs")
    parser.add_argument("--specular", type=float, help=f"GGX specular weight (default: {d.specular})")
    parser.add_argument("--alpha", type=float, help=f"GGX alpha in [1e-4, 1] (default: {d.alpha})")
    parser.add_argument("--method", choices=("sg", "mc"), help=f"renderer (default: {d.method})")
    parser.add_argument("--quality", choices=("draft", "default", "high"), help=f"SG tolerances (default: {d.quality})")
    parser.add_argument(
        "--visibility", choices=("auto", "shared", "cones", "rays", "off"),
        help=f"SG shadows: auto = none when nothing occludes, else shared rays (default: {d.visibility})",
    )
    parser.add_argument("--spp", type=int, help=f"Monte Carlo samples per pixel (default: {d.spp})")
    parser.add_argument("--device", default="auto", help="SG device: auto|cpu|cuda (default: %(default)s)")
    add_config_arguments(parser)
    add_json_flag(parser)


def config_from_args(args: argparse.Namespace) -> RenderConfig:
    """The resolved config: the --config file, the flags given over it, --set over both."""
    from relight import config

    flags = [name for name in FLAGS if name != "device" or args.device != "auto"]
    if args.albedo is not None:
        args = argparse.Namespace(**{**vars(args), "albedo": _albedo(args.albedo)})
    return config.from_args(RenderConfig, args, flags, EXCLUSIVE)


def _albedo(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)) or min(values) < 0:
        raise UserError(f"--albedo: expected three non-negative numbers R,G,B, got {text!r}")
    return values


def run(args: argparse.Namespace) -> dict:
    from relight.files import check_folder, refuse_existing

    check_folder(args.out)
    refuse_existing(args.out, args.force)
    return render(config_from_args(args), args.out)


def summarize(result: dict) -> str:
    if result["method"] == "sg":
        timing = (f"visibility {result['visibility_s']:.2f} s/view, precompute {result['precompute_s']:.2f} s/view, "
                  f"relight {1e3 * result['relight_s_per_light']:.1f} ms/light")
    else:
        timing = f"{result['spp']} spp"
    return f"{len(result['images'])} images ({result['method']}, {timing}) in {result['time_s']:.1f} s"
