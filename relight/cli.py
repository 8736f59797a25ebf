"""The `relight` command line: one entry point, subcommands registered in `COMMANDS`.

Conventions (DESIGN.md): logs and progress go to stderr; a command that measures something
accepts `--json` and then prints exactly one JSON object on stdout; user errors
(`relight.errors.UserError`, bad arguments, and writes that fail for want of space or
permission) print one line and exit with status 2.

Threads and device are resolved here, once, for every command: `relight --threads N` (else
$RELIGHT_THREADS, else 1) sets torch's intra-op threads and OMP_NUM_THREADS before the
command runs — one thread is the fast default for the small tensor ops most commands do on a
few shared cores (measured in experiments/results/threads.md); a command's own `--threads` or
config `threads` still wins for that command. `relight --device auto|cpu|cuda` (else
$RELIGHT_DEVICE, else auto) is handed to commands that take a `--device` and were left at auto.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from typing import NoReturn

from relight import __version__
from relight.errors import UserError

# name -> (module, one-line help). A command module defines `add_arguments(parser)` and
# `run(args) -> dict | None`, and optionally `summarize(result) -> str` for human output.
# Only the module of the command being run is imported, so `relight --help` and light
# commands do not pay for torch or other heavy imports.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("relight.demo", "run the main job on a built-in default scene"),
    "bench": ("relight.bench", "run a benchmark; writes experiments/results/<name>.{md,json}"),
    "fit-light": ("relight.lighting.cli", "fit an SRBF light (light.json) to an HDR environment map"),
    "reconstruct": ("relight.geometry.cli", "capture folder -> scene: COLMAP cameras, mesh, UV atlas, G-buffers"),
    "render": ("relight.render.cli", "render a mesh under HDR lights for COLMAP cameras (SG or Monte Carlo)"),
    "intrinsic": ("relight.intrinsic.cli", "decompose one image into shape, reflectance and SRBF light"),
    "train": ("relight.inverse.cli", "recover SRBF light and per-texel materials from a capture (run directory)"),
    "relight": ("relight.inverse.relight_cli", "render a trained run under new HDR lights for COLMAP cameras"),
    "export": ("relight.export.cli", "export a run as an ONNX relighter (relighter.onnx + relighter.json)"),
    "play": ("relight.export.play_cli", "play an ONNX relighter with onnxruntime only: HDR map/video -> MP4 or frames"),
    "footage": ("relight.footage.cli", "relight captured footage (video or frames) of a trained run under a new light"),
}


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_choice(parser: argparse.ArgumentParser, dest: str, registry: dict[str, tuple[str, str]]) -> None:
    """A positional naming one entry of `registry`, followed by that entry's own arguments."""
    listing = "\n".join(f"  {name:<12} {help_text}" for name, (_, help_text) in registry.items())
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = f"{dest}s:\n{listing}"
    parser.add_argument(dest, metavar=dest.upper(), choices=list(registry), help=f"one of the {dest}s below")
    parser.add_argument("options", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def parse_entry(
    registry: dict[str, tuple[str, str]], name: str, prog: str, options: list[str], common=None
) -> tuple[object, argparse.Namespace]:
    """Import `registry[name]`'s module and parse `options` with the arguments it declares.

    `common(parser)` adds arguments shared by every entry of the registry.
    """
    module = importlib.import_module(registry[name][0])
    parser = _Parser(
        prog=f"{prog} {name}",
        description=module.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    if common is not None:
        common(parser)
    module.add_arguments(parser)
    return module, parser.parse_args(options)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """The `--json` convention: exactly one JSON object on stdout, logs on stderr."""
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def add_force_flag(parser: argparse.ArgumentParser, help_text: str = "write over an existing --out") -> None:
    """The `--force` convention: an existing output is refused without it (`files.refuse_existing`)."""
    parser.add_argument("--force", action="store_true", help=help_text)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="relight", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"relight {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    parser.add_argument(
        "--threads", type=int, default=None,
        help="torch/OpenMP CPU threads for the command (default: $RELIGHT_THREADS, else 1)",
    )
    parser.add_argument(
        "--device", choices=DEVICES, default=None,
        help="torch device for commands that take one (default: $RELIGHT_DEVICE, else auto)",
    )
    add_choice(parser, "command", COMMANDS)
    return parser


DEVICES = ("auto", "cpu", "cuda")


def resolve_threads(flag: int | None) -> int:
    """--threads, else $RELIGHT_THREADS, else 1 (UserError for anything but a positive integer)."""
    value = flag if flag is not None else os.environ.get("RELIGHT_THREADS", "1")
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    if threads < 1:
        source = "--threads" if flag is not None else "RELIGHT_THREADS"
        raise UserError(f"{source}: expected a positive integer, got {value!r}")
    return threads


def resolve_device(flag: str | None) -> str:
    """--device, else $RELIGHT_DEVICE, else "auto" (one of DEVICES)."""
    name = flag if flag is not None else os.environ.get("RELIGHT_DEVICE", "auto")
    if name not in DEVICES:
        raise UserError(f"RELIGHT_DEVICE: expected one of {', '.join(DEVICES)}, got {name!r}")
    return name


def configure(threads: int, device: str, args: argparse.Namespace) -> None:
    """Apply the resolved threads to torch if the command module loaded it (`main` has set
    OMP_NUM_THREADS, which torch reads when it loads later) and hand the device to a command's
    own `--device` left at "auto"."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    if device != "auto" and getattr(args, "device", None) == "auto":
        args.device = device


def main(argv: list[str] | None = None) -> int:
    top = build_parser().parse_args(argv)
    try:
        threads, device = resolve_threads(top.threads), resolve_device(top.device)
    except UserError as error:
        print(f"relight: error: {error}", file=sys.stderr)
        return 2
    # OpenMP reads its variable when torch loads, which the command module may do on import
    os.environ["OMP_NUM_THREADS"] = str(threads)
    module, args = parse_entry(COMMANDS, top.command, "relight", top.options)
    logging.basicConfig(
        level=logging.DEBUG if top.verbose else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    try:
        configure(threads, device, args)
        result = module.run(args)
    except UserError as error:
        print(f"relight {top.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"relight {top.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as error:
        # a full disk, a read-only or forbidden place met by a write that is not atomic (a log
        # appended to): the user's to fix, so one line too; other OSErrors stay tracebacks
        from relight.files import WRITE_ERRNOS

        if error.errno not in WRITE_ERRNOS:
            raise
        where = f"{error.filename}: " if error.filename else ""
        print(f"relight {top.command}: error: {where}{error.strerror or error}", file=sys.stderr)
        return 2
    if result is not None:
        if getattr(args, "json", False):
            print(json.dumps(result, allow_nan=False))
        elif hasattr(module, "summarize"):
            print(module.summarize(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
