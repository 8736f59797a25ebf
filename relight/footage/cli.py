"""Relight captured footage of a trained object under a new light.

Each frame of CLIP (a video, or a folder of PNG/JPEG/EXR frames) is located against the run
(pycolmap: SIFT matches against renders of the run's training views, absolute pose with
LO-RANSAC and refinement, poses smoothed over time), or takes its pose from --cameras (a
COLMAP model whose image stems are the frame names; a video's frames are 00000, 00001, …).
The run's object is rendered from that pose under the recovered and the new light (`--renderer
fast`: tables built once per light, a G-buffer and lookups per frame; `per-pixel`: the
renderer's transfer per frame, the reference);
`--mode ratio` multiplies the frame by new / recovered (a floored, clamped ratio, soft mask
edges: the footage's own detail survives), `--mode replace` writes the render at the frame's
exposure. LDR footage is sRGB-decoded, relit in linear and encoded back; EXR frames stay
linear. A frame that does not register is passed through unchanged and reported.
`--light-video` (a folder of HDR maps or a video) gives each frame its own light: the maps
are fitted by fit-light's warm-started sequence fit (`relight.lighting.video`, resumable in the
work folder) and frame k is relit under light k, looping when the light video is shorter.

Resumable: results go to `.<OUT name>.work/` beside OUT, frame by frame; running the same
command after an interruption skips the frames already done.

Example: relight footage runs/pebble --input clip.mp4 --light ../shared/data/hdri/noon_grass_1k.hdr --out relit.mp4
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag

    parser.add_argument("run", metavar="RUN", help="run directory (relight train)")
    parser.add_argument("--input", required=True, help="video file or folder of frames")
    light = parser.add_mutually_exclusive_group(required=True)
    light.add_argument("--light", help="new light: HDR map (.hdr/.exr, fitted on the fly) or light.json")
    light.add_argument("--light-video", help="new light per frame: a folder of HDR maps or a video (fit-light's warm-started "
                                             "sequence fit; frame k of the footage under light frame k, looping)")
    parser.add_argument("--out", required=True, help="OUT.mp4 (H.264), or a folder for PNG (LDR) / EXR frames")
    parser.add_argument("--cameras", default=None, help="COLMAP model with the frames' poses (skips registration)")
    parser.add_argument("--mode", default="ratio", help="ratio or replace (default: %(default)s)")
    parser.add_argument("--background", default="keep", help="keep, or env: the new map behind the object (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=1, help="local processes (or Ray CPUs with --ray auto)")
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                        help="relight as Ray tasks: auto starts a local cluster, ADDRESS joins one (needs relight[ray])")
    parser.add_argument("--quality", choices=("draft", "default", "high"), default="default",
                        help="SG renderer tolerances (default: %(default)s)")
    parser.add_argument("--renderer", default="fast",
                        help="fast (per-light tables, a G-buffer and gathers per frame) or per-pixel (the renderer's "
                             "transfer per frame, the reference; per-texel visibility: per-texel shadowing factors in fast) "
                             "(default: %(default)s)")
    parser.add_argument("--floor", type=float, default=0.05, help="ratio floor, × the render's mean (default: %(default)s)")
    parser.add_argument("--max-ratio", type=float, default=8.0, help="ratio clamp (default: %(default)s)")
    parser.add_argument("--edge", type=float, default=None, help="soft mask edge in pixels (default: min(H, W) / 270, ≥ 1)")
    parser.add_argument("--smooth", type=float, default=1.0, help="pose smoothing σ in frames, 0 = off (default: %(default)s)")
    parser.add_argument("--min-inliers", type=int, default=15, help="RANSAC inliers a registered frame needs (default: %(default)s)")
    parser.add_argument("--keep-work", action="store_true", help="keep the work folder after success")
    add_force_flag(parser, "write over an existing --out (an interrupted run's work folder is resumed either way)")
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from relight.footage.pipeline import Job, footage
    from relight.footage.shade import Options
    from relight.files import refuse_existing

    refuse_existing(args.out, args.force)

    options = Options(args.mode, args.background, args.floor, args.max_ratio, args.edge, args.quality, args.renderer)
    job = Job(args.run, args.input, args.light or args.light_video, args.out, args.cameras, options, args.workers,
              args.ray, args.smooth, args.min_inliers, keep_work=args.keep_work, light_video=args.light_video is not None)
    return footage(job)


def summarize(result: dict) -> str:
    def number(x):
        return "-" if x is None else f"{x:.4f}"

    return (f"{result['out']}: {result['frames_relit']} frames relit, {result['frames_passed_through']} passed through, "
            f"{result['time_s']:.1f} s ({result['frames_per_s']:.2f} frames/s); flicker output "
            f"{number(result['flicker_output'])}, input {number(result['flicker_input'])}")
