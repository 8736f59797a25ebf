"""Turn a capture folder or a video into a scene: COLMAP cameras, mesh, UV atlas, G-buffers.

The command line of `relight.geometry.reconstruct.reconstruct`. Stages (each reports on
stderr): frame selection (a video: sharpest frame per window, blurred and near-duplicate
frames dropped, see relight.geometry.video) → capture checks → structure from motion with
pycolmap (SIFT on the whole frames, within the masks when given; exhaustive or sequential
matching, incremental mapping with bundle adjustment; skipped when the capture has sparse/) →
masks when there are none (made from the cameras and sparse points, GrabCut, agreed across
views: relight.geometry.masks; written to SCENE/masks/) → mesh (the capture's mesh.{ply,obj} or
--mesh, registered to the sparse points when SfM ran here; else the CPU path: a visual hull of
the masks, see relight.geometry.meshing) → cleaning and decimation → xatlas UV atlas →
G-buffers by Embree ray casting. A scene reconstructed here is put in a frame with +Y up (the
cameras' mean up) and the mesh in the unit ball.

The scene is built in a temporary folder beside SCENE and renamed at the end, so a run that
fails before structure from motion leaves nothing behind; one that fails later leaves the
cameras (SCENE/sparse/, and SCENE/masks/ when made) with the failed stage in scene.json, and
exits with status 2 naming the stage. Layout: see relight.geometry.scene.

Every option is also a key of `ReconstructOptions` (the flag's name with `_` for `-`, and
`capture`): `--config FILE` reads them from YAML, `--set key=value` overrides, a flag given
explicitly wins over the file. The resolved config is saved as SCENE/config.yaml, so
`relight reconstruct --config SCENE/config.yaml --out OTHER` runs the same reconstruction.

Examples: relight reconstruct ../shared/data/capture/dtu_scan37 --out scenes/dtu37 --json
          relight reconstruct clip.mp4 --out scenes/clip
(the masks made go to SCENE/masks/: correct them there and rerun with --masks scenes/clip/masks)
"""

from __future__ import annotations

import argparse
import dataclasses


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag
    from relight.config import add_config_arguments
    from relight.geometry.reconstruct import ReconstructOptions

    d = ReconstructOptions()  # the defaults; a flag left out takes the config's value (--config), else these
    parser.add_argument("capture", nargs="?",
                        help="capture folder (images/, optional masks/, sparse/, mesh.{ply,obj}) or a video file "
                             "(required unless the --config names one)")
    parser.add_argument("--out", required=True, help="scene folder to create")
    add_force_flag(parser, "replace --out if it exists")
    parser.add_argument("--mesh", help="use this mesh (registered to the cameras) instead of building one")
    parser.add_argument("--masks", metavar="auto|given|none|FOLDER",
                        help="object masks: auto = the capture's masks/ if any, else made from the cameras and "
                             "sparse points (GrabCut) and written to SCENE/masks/; given = masks/ required; "
                             "none = ignore masks/ (then meshing needs --mesh); FOLDER = masks from there, one "
                             f"<image stem>.png per image (e.g. a run's SCENE/masks/, corrected) (default {d.masks})")
    g = parser.add_argument_group("structure from motion")
    g.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"),
                   help="exhaustive for small photo sets, sequential for video frames; auto: by the input (default)")
    g.add_argument("--frame-rate", type=float,
                   help=f"video input: frames kept per second of video, before the blur/duplicate drops (default {d.frame_rate})")
    g.add_argument("--max-frames", type=int, help=f"video input: at most this many frames (default {d.max_frames})")
    g.add_argument("--max-image-size", type=int,
                   help="downscale images to this many pixels on the longer side for features only; "
                        f"cameras stay at full resolution (default {d.max_image_size})")
    g.add_argument("--max-features", type=int, help=f"SIFT features per image (default {d.max_features})")
    g.add_argument("--min-registered", type=float,
                   help=f"fail unless this fraction of the images registers (default {d.min_registered})")
    g.add_argument("--principal-point", choices=("auto", "refine", "fixed"),
                   help="bundle adjustment of the principal point: auto = refine with ≥ 20 images (default)")
    g = parser.add_argument_group("mesh")
    g.add_argument("--resolution", type=int,
                   help=f"visual hull: voxels along the object's longest side (default {d.resolution})")
    g.add_argument("--tolerance", type=int,
                   help=f"visual hull: a point survives being outside this many masks (default {d.tolerance})")
    g.add_argument("--min-views", type=float,
                   help=f"visual hull: fraction of the views that must see a point (default {d.min_views})")
    g.add_argument("--faces", type=int, help=f"decimate to at most this many faces (default {d.faces})")
    g.add_argument("--texture", type=int, help=f"UV atlas resolution, square (default {d.texture})")
    g.add_argument("--gbuffer-scale", type=float,
                   help=f"G-buffer resolution relative to the images (default {d.gbuffer_scale}); 0 skips them")
    parser.add_argument("--threads", type=int, help=f"CPU threads (default {d.threads})")
    add_config_arguments(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from relight import config
    from relight.errors import UserError
    from relight.geometry.reconstruct import ReconstructOptions, reconstruct

    # every option is a flag of the same name (capture: the positional); given ones beat the file
    options = config.from_args(ReconstructOptions, args, [f.name for f in dataclasses.fields(ReconstructOptions)])
    if options.capture is None:
        raise UserError("CAPTURE: required (a capture folder or video, or `capture` in the --config)")
    return reconstruct(options.capture, args.out, options, force=args.force)


def summarize(result: dict) -> str:
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in result["stage_times"].items())
    made = f", {result['masks_made']} masks made" if result.get("masks_made") else ""
    return (f"{result['registered']}/{result['images']} images registered{made}, {result['points']} points, "
            f"{result['faces']} faces, {result['texels']} texels "
            f"({100 * result['texel_utilization']:.1f} % of {result['texture_resolution']}²) -> {result['out']} "
            f"in {result['time_s']:.1f} s ({stages})")
