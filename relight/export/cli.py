"""Export a run as an ONNX relighter: `DIR/relighter.onnx` + `DIR/relighter.json`.

Inputs of the graph: `env` [He, We, 3] float32 linear lat-long (DESIGN.md's mapping) and
`rotation` [3, 3] (the lighting is L'(ω) = L(Rᵀω)); output `rgba` [V, H, W, 4] linear,
alpha = coverage, one slice per camera of --cameras. relighter.json holds names, shapes,
units, the lobe basis, the cameras, the env size and mapping, the opset, what was
compressed and the measured errors (parity with the torch relight, the projection against
fit-light's NNLS fit, the rank/fp16 compression).

Example: relight export runs/pebble --cameras runs/pebble/scene/sparse --out apps/pebble \\
             --env-size 64x128 --rank 32 --json
         relight export runs/pebble --cameras runs/pebble/scene/sparse --out apps/pebble --web
         python3 -m http.server -d apps/pebble -b 127.0.0.1 8000   # then open http://127.0.0.1:8000/
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag

    parser.add_argument("run_dir", metavar="RUN", help="run directory (relight train, or made from known materials)")
    parser.add_argument("--cameras", required=True, help="COLMAP model folder of the cameras to export (one image size)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--env-size", default="64x128", help="env input HEIGHTxWIDTH, 2:1 (default: %(default)s)")
    parser.add_argument("--rank", type=int, default=None, help="low-rank compression of each view's transfer")
    parser.add_argument("--clusters", type=int, default=None,
                        help="clustered PCA (Sloan et al. 2003): K pixel clusters per view, each with its own basis "
                             "of --rank vectors")
    parser.add_argument("--fp16", action="store_true", help="store the large weights as float16")
    parser.add_argument("--levels", type=int, default=None,
                        help="HEALPix lobe levels of the basis (default: the run light's)")
    parser.add_argument("--visibility", default="auto", help="auto|off|rays|cones (default: %(default)s)")
    parser.add_argument("--quality", choices=("draft", "default", "high"), default="default",
                        help="renderer tolerances of the precompute (default: %(default)s)")
    parser.add_argument("--probe", action="append", default=None,
                        help="HDR map to measure the errors on (repeat; default: the procedural demo sky)")
    parser.add_argument("--web", action="store_true",
                        help="also write a static viewer (index.html, onnxruntime-web's WebAssembly build, the probe "
                             "and a few procedural maps); needs `make web` once")
    parser.add_argument("--no-nnls-check", action="store_true", help="skip the projection-vs-NNLS measurement")
    add_force_flag(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from relight.errors import UserError
    from relight.export import onnx_export

    from relight.files import check_folder, refuse_existing

    size = onnx_export.parse_env_size(args.env_size)
    check_folder(args.out)
    refuse_existing(args.out, args.force)
    if not Path(args.run_dir).is_dir():
        raise UserError(f"{args.run_dir}: no such run directory")
    return onnx_export.export(args.run_dir, args.cameras, args.out, size, args.rank, args.fp16, args.levels,
                              args.visibility, args.quality, args.probe, nnls_check=not args.no_nnls_check,
                              web=args.web, clusters=args.clusters)


def summarize(result: dict) -> str:
    comp = result["compression"]
    what = f"rank {comp['rank']}" if comp["rank"] else "uncompressed"
    if comp.get("clusters"):
        what = f"{comp['clusters']} clusters of rank {comp['rank']}"
    return (f"{result['model']}: {len(result['cameras'])} views, {result['basis']['lobes']} lobes, {what}"
            f"{' fp16' if comp['fp16'] else ''}, {result['bytes'] / 1e6:.1f} MB; parity with the torch relight "
            f"{result['parity_rel_rmse_max']:.2e} (relative RMSE)"
            + (f"; web viewer: index.html ({len(result['web']['maps'])} maps)" if result.get("web") else ""))
