"""Benchmarks: `relight bench NAME [--json] [options]`.

Each benchmark prints a table (or one JSON object with `--json`) and writes
`experiments/results/<name>.{md,json}` naming the machine it ran on. Benchmarks are registered
in `BENCHMARKS` (name -> module); a module defines `add_arguments(parser)` and
`run(args) -> dict`, and optionally `summarize(result) -> str`.
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS: dict[str, tuple[str, str]] = {
    "sphere": ("relight.bench.sphere", "stable vs naive SG triple product: throughput, failures"),
    "brdf": ("relight.bench.brdf", "BRDF slices as SGs: rendered error vs lobes vs time"),
    "wavelets": ("relight.bench.wavelets", "wavelet binding tensors: sparsity, algorithms, time"),
    "light": ("relight.bench.light", "SRBF light fit over HDR maps: error vs time, peaks, SH"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import _Parser

    sub = parser.add_subparsers(dest="benchmark", metavar="NAME", parser_class=_Parser)
    sub.required = True
    for name, (module_name, help_text) in BENCHMARKS.items():
        module = importlib.import_module(module_name)
        bench = sub.add_parser(name, help=help_text, description=module.__doc__)
        bench.add_argument(
            "--out", default="experiments/results", help="results folder (default: %(default)s)"
        )
        bench.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        module.add_arguments(bench)
        bench.set_defaults(_bench=module)


def run(args: argparse.Namespace) -> dict:
    return args._bench.run(args)


def summarize(result: dict) -> str:
    return result.get("table", "")
