"""Train: recover the SRBF light and per-texel materials of an object from a capture.

CAPTURE is a capture folder (DESIGN.md: images/, masks/, optional sparse/ and mesh.{ply,obj});
with `--scene` the geometry of a `relight reconstruct` scene folder is used instead. Writes the
run directory `--out` (DESIGN.md's contract): config.yaml, checkpoints/, metrics.jsonl,
light/light.json + light/env.exr, materials/, mesh.glb, report.md. Configs: configs/train.yaml
documents every key; `--set key=value` overrides. `--resume` continues a killed run from its
newest checkpoint.

Example: relight train capture/ --out runs/obj --set iterations=4 refine.steps=50 --json
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag
    from relight.config import add_config_arguments

    parser.add_argument("capture", help="capture folder (images/, masks/, sparse/, mesh.{ply,obj})")
    parser.add_argument("--out", required=True, help="run directory to write")
    parser.add_argument("--scene", help="a relight reconstruct scene folder to train on")
    parser.add_argument("--resume", action="store_true", help="continue from the run's newest checkpoint")
    add_force_flag(parser, "start again in an existing run directory")
    add_config_arguments(parser)
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from relight import config
    from relight.errors import UserError
    from relight.inverse.train import TrainConfig, train

    cfg = config.from_args(TrainConfig, args)
    out = Path(args.out)
    created = not out.exists()
    try:
        return train(args.capture, args.out, cfg, scene=args.scene, resume=args.resume, force=args.force)
    except UserError:
        # bad input found before the first checkpoint: leave no run directory behind
        if created and out.is_dir() and not any((out / "checkpoints").glob("*.safetensors")):
            import shutil

            shutil.rmtree(out, ignore_errors=True)
        raise


def summarize(result: dict) -> str:
    return (f"trained {result['steps']} steps in {result['time_s']:.1f} s (wall {result['wall_s']:.1f} s): "
            f"loss {result['loss']:.5g}, training PSNR {result['train_psnr']:.2f} dB -> {result['run']}")
