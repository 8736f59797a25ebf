"""Benchmarks: `relight bench NAME [--json] [options]`.

Each benchmark prints a table (or one JSON object with `--json`) and writes
`experiments/results/<name>.{md,json}` naming the machine it ran on. Benchmarks are registered
in `BENCHMARKS` (name -> module); a module defines `add_arguments(parser)` and
`run(args) -> dict`, and optionally `summarize(result) -> str`.
"""

from __future__ import annotations

import argparse

BENCHMARKS: dict[str, tuple[str, str]] = {
    "sphere": ("relight.bench.sphere", "stable vs naive SG triple product: throughput, failures"),
    "brdf": ("relight.bench.brdf", "BRDF slices as SGs: rendered error vs lobes vs time"),
    "wavelets": ("relight.bench.wavelets", "wavelet binding tensors: sparsity, algorithms, time"),
    "light": ("relight.bench.light", "SRBF light fit over HDR maps: error vs time, peaks, SH"),
    "bases": ("relight.bench.bases", "SH, Haar, D4 and SRBF lights at equal budgets: error vs time"),
    "visibility": ("relight.bench.visibility", "lobe visibility: voxel cones vs embree rays, error vs time"),
    "render": ("relight.bench.render", "SG renderer vs Monte Carlo and Mitsuba 3: error vs time"),
    "intrinsic": ("relight.bench.intrinsic", "single-image decomposition on MIT intrinsic images: LMSE"),
    "inverse": ("relight.bench.inverse", "inverse rendering on Mitsuba captures: relit/albedo PSNR vs time, oracle and baseline"),
    "export": ("relight.bench.export", "ONNX relighter: onnxruntime frame time vs error (rank, fp16) vs torch"),
    "reconstruct": ("relight.bench.reconstruct", "reconstruct DTU scan 37 with its masks hidden vs given: mask IoU, camera errors, mesh IoU, stage times"),
    "footage": ("relight.bench.footage", "relight footage on a synthetic H.264 clip: registration, relit PSNR-H, flicker, frames/s"),
    "reliability": ("relight.bench.reliability", "every command over a corpus of bad input, and a full disk: clean errors, bytes lost"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_choice

    add_choice(parser, "benchmark", BENCHMARKS)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_json_flag

    parser.add_argument(
        "--out", default="experiments/results", help="results folder (default: %(default)s)"
    )
    add_json_flag(parser)


def run(args: argparse.Namespace) -> dict:
    from relight.cli import parse_entry

    module, bench_args = parse_entry(
        BENCHMARKS, args.benchmark, "relight bench", args.options, common=add_common_arguments
    )
    args.json = bench_args.json
    return module.run(bench_args)


def summarize(result: dict) -> str:
    return result.get("table", "")
