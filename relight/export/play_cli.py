"""Play an exported relighter with onnxruntime only (torch is never imported): one HDR map
turned about +Y, or an HDR video (a folder of maps, or a video file), to an H.264 MP4
(tone-mapped sRGB, views side by side) or a folder of EXR (linear RGBA) / PNG frames.

Example: relight play apps/pebble/relighter.onnx --env ../shared/data/hdri/noon_grass_1k.hdr \\
             --rotate 4 --frames 90 --out pebble.mp4
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag

    parser.add_argument("model", metavar="MODEL", help="relighter.onnx (relight export)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--env", help="HDR map (.exr/.hdr, or .png/.jpg sRGB)")
    source.add_argument("--env-video", help="folder of HDR frames, or a video file")
    parser.add_argument("--rotate", type=float, default=0.0, help="degrees per frame about +Y (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames to write (default: one turn with --rotate, 1 without; all of a video)")
    parser.add_argument("--out", required=True, help="OUT.mp4, or a folder for frames")
    parser.add_argument("--frame-format", default="exr", help="exr (linear RGBA) or png (sRGB) (default: %(default)s)")
    parser.add_argument("--exposure", default="auto", help="tone-mapping scale, or auto (default: %(default)s)")
    parser.add_argument("--fps", type=int, default=30, help="video frame rate (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    add_force_flag(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from relight.export import player
    from relight.files import refuse_existing

    refuse_existing(args.out, args.force)
    return player.play(args.model, args.out, args.env, args.env_video, args.rotate, args.frames, args.exposure,
                       args.frame_format, args.fps, args.threads)


def summarize(result: dict) -> str:
    return (f"{result['out']}: {result['frames']} frames ({result['format']}), relight "
            f"{1e3 * result['frame_s_median']:.1f} ms/frame")
