"""The `relight` command line: one entry point, subcommands registered in `COMMANDS`.

Conventions (DESIGN.md): logs and progress go to stderr; a command that measures something
accepts `--json` and then prints exactly one JSON object on stdout; user errors
(`relight.errors.UserError`, bad arguments) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from typing import NoReturn

from relight import __version__
from relight.errors import UserError

# name -> (module, one-line help). A command module defines `add_arguments(parser)` and
# `run(args) -> dict | None`, and optionally `summarize(result) -> str` for human output.
# Command modules import their heavy dependencies inside `run`, so `relight --help` stays fast.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("relight.demo", "run the main job on a built-in default scene"),
    "bench": ("relight.bench", "run a benchmark; writes experiments/results/<name>.{md,json}"),
    "fit-light": ("relight.lighting.cli", "fit an SRBF light (light.json) to an HDR environment map"),
}


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="relight", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"relight {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        command = sub.add_parser(name, help=help_text, description=module.__doc__)
        module.add_arguments(command)
        command.set_defaults(_module=module)
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """The `--json` convention: exactly one JSON object on stdout, logs on stderr."""
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    try:
        result = args._module.run(args)
    except UserError as error:
        print(f"relight {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"relight {args.command}: interrupted", file=sys.stderr)
        return 130
    if result is not None:
        if getattr(args, "json", False):
            print(json.dumps(result, allow_nan=False))
        elif hasattr(args._module, "summarize"):
            print(args._module.summarize(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
