"""Run the main job on a built-in default scene.

Until the renderer lands, the default scene is the spherical-Gaussian core itself: the stable
vs naive triple-product benchmark on the stiff grid (`relight bench sphere`, small batch).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> dict:
    from relight.bench import BENCHMARKS, add_common_arguments
    from relight.cli import parse_entry

    options = ["--batch", "200000", "--repeats", "3", "--out", args.out]
    module, bench_args = parse_entry(BENCHMARKS, "sphere", "relight bench", options, add_common_arguments)
    return module.run(bench_args)


def summarize(result: dict) -> str:
    return result["table"]
