"""Make a synthetic capture with known materials and light (Mitsuba 3 `scalar_rgb`) for
`relight bench inverse`: the layout and the rendering are described in
`relight/inverse/captures.py`.

A bare mesh or map name is looked up in the shared data folder (../shared/data relative to the
repository root: `mesh/NAME.obj`, `hdri/NAME.hdr`); anything else is a path.

Usage: .venv/bin/python tools/make_capture.py --mesh suzanne --map noon_grass_1k \
           --test-maps studio_small_05_1k,brown_photostudio_02_1k --out CAPTURE \
           [--views 24] [--test-views 5] [--size 256] [--spp 128] [--test-spp 512] [--seed 0] \
           [--texture-resolution 512]
       .venv/bin/python tools/make_capture.py --rerender-truth --out CAPTURE --test-maps … [--test-spp N]
Prints truth.json (with the timings) on stdout; bad input exits with status 2 and one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _resolve(value: str, folder: str, suffix: str) -> Path:
    path = Path(value)
    if path.suffix or len(path.parts) > 1:
        return path
    from relight.files import shared_data

    return shared_data(folder, f"{value}{suffix}")


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(ROOT))
    from relight.errors import UserError
    from relight.inverse.captures import make_capture

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default=None, help="mesh file, or a name of ../shared/data/mesh")
    parser.add_argument("--map", default=None, help="training HDR map, or a name of ../shared/data/hdri")
    parser.add_argument("--test-maps", required=True, help="comma-separated held-out maps (≥ 1; the bench uses 2)")
    parser.add_argument("--out", required=True, help="capture folder to create (must not exist or be empty)")
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--test-views", type=int, default=5)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--spp", type=int, default=128)
    parser.add_argument("--test-spp", type=int, default=None, help="spp of the held-out truth (default: 4 × --spp)")
    parser.add_argument("--rerender-truth", action="store_true",
                        help="--out is an existing capture: render only its held-out truth again (--test-maps, --test-spp)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--texture-resolution", type=int, default=512)
    parser.add_argument("--patches", type=int, default=12)
    parser.add_argument("--alphas", default="0.12,0.35", help="basis GGX α values (comma list)")
    args = parser.parse_args(argv)
    try:
        try:
            alphas = tuple(float(a) for a in args.alphas.split(","))
        except ValueError:
            raise UserError(f"--alphas: expected numbers, got {args.alphas!r}") from None
        test_maps = [_resolve(m, "hdri", ".hdr") for m in args.test_maps.split(",") if m]
        if args.rerender_truth:
            from relight.inverse.captures import rerender_truth

            truth = rerender_truth(args.out, test_maps, args.test_spp or 4 * args.spp)
            print(json.dumps(truth, indent=2))
            return 0
        if args.mesh is None or args.map is None:
            raise UserError("--mesh and --map are required (unless --rerender-truth)")
        truth = make_capture(
            _resolve(args.mesh, "mesh", ".obj"), args.out, _resolve(args.map, "hdri", ".hdr"),
            test_maps, views=args.views, test_views=args.test_views, size=args.size, spp=args.spp,
            test_spp=args.test_spp, seed=args.seed,
            texture_resolution=args.texture_resolution, patches=args.patches, alphas=alphas,
        )
    except UserError as error:
        print(f"make_capture: {error}", file=sys.stderr)
        return 2
    print(json.dumps(truth, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
