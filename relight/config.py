"""Run configs: YAML files mapped onto typed dataclasses, with `key=value` overrides.

A config is a (nested) `@dataclass` whose fields have defaults and plain types (bool, int,
float, str, `pathlib.Path`, Optional, tuples/lists of those, Literal, nested dataclasses).
`load` builds one from an optional YAML file and overrides such as `prior.weight=0.5`; unknown
keys, wrong types and unreadable files raise `UserError` naming the file or key, so a typo
never silently falls back to a default. A `Path` field reads a string (YAML has no path type)
and is written back as one. `save` writes the resolved config (run directories and outputs keep
it, so `--config` replays a run). Commands whose knobs are also flags pass the flags given to
`from_args`: a flag given explicitly wins over the file, `--set` over both.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence, TypeVar

from relight.errors import UserError

T = TypeVar("T")


def _is_config(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


YAML_BOOLEANS = {True: ("on", "yes", "true", "y"), False: ("off", "no", "false", "n")}


def _convert(value: Any, tp, key: str):
    """`value` checked against (and lightly coerced to) the annotation `tp`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, key)
            except UserError as error:
                errors.append(str(error))
        raise UserError(errors[0] if errors else f"{key}: expected None, got {value!r}")
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if isinstance(value, bool) and value not in choices:
            # YAML 1.1 reads a bare off/on/no/yes as a boolean: take the choice that spells it
            spelled = [c for c in choices if isinstance(c, str) and c.lower() in (YAML_BOOLEANS[value])]
            value = spelled[0] if len(spelled) == 1 else value
        if value not in choices:
            raise UserError(f"{key}: expected one of {list(choices)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise UserError(f"{key}: expected {len(args)} values, got {len(value)}")
            items = [_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item = args[0] if args else Any
            items = [_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if _is_config(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise UserError(f"{key}: expected a mapping of {tp.__name__} keys, got {value!r}")
        return _build(tp, value, f"{key}.")
    if tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-4 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise UserError(f"{key}: expected a string, got {value!r}")
        return value
    if tp is Path:
        if isinstance(value, Path):
            return value
        if not isinstance(value, str) or not value:
            raise UserError(f"{key}: expected a path (a non-empty string), got {value!r}")
        return Path(value)
    raise TypeError(f"{key}: unsupported config annotation {tp!r}")


def _build(cls: type[T], data: dict, prefix: str = "") -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UserError(f"{prefix}{unknown[0]}: unknown config key (expected one of {sorted(fields)})")
    values = {name: _convert(value, hints[name], f"{prefix}{name}") for name, value in data.items()}
    return cls(**values)


def _set(data: dict, cls: type, dotted: str, value: Any) -> None:
    """Put `value` at `a.b.c` in the nested dict, checking each part names a field."""
    parts = dotted.split(".")
    node, tp = data, cls
    for depth, part in enumerate(parts):
        names = {f.name for f in dataclasses.fields(tp)}
        key = ".".join(parts[: depth + 1])
        if part not in names:
            raise UserError(f"{key}: unknown config key (expected one of {sorted(names)})")
        if depth == len(parts) - 1:
            node[part] = value
            return
        tp = typing.get_type_hints(tp)[part]
        if not _is_config(tp):
            raise UserError(f"{key}: is a value, not a section")
        node = node.setdefault(part, {})


def load(cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = (),
         values: Mapping[str, Any] | None = None) -> T:
    """Build config `cls` from the YAML file at `path` (optional), then `values` (dotted key →
    value, e.g. the command-line flags given), then `key=value` overrides.

    Override values are parsed as YAML scalars (`3`, `0.5`, `true`, `[1, 2]`, `null`)."""
    import yaml

    data: dict = {}
    if path is not None:
        path = Path(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: no such config file") from None
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
            first = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise UserError(f"{path}: cannot read config ({first})") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise UserError(f"{path}: a config must be a mapping of keys, got {type(loaded).__name__}")
        data = loaded
        try:  # the file on its own: a bad key in it is an error even where a flag or --set overrides it
            _build(cls, copy.deepcopy(data))
        except UserError as error:
            raise UserError(f"{path}: {error}") from None
    for key, value in (values or {}).items():
        _set(data, cls, key, value)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise UserError(f"{item}: an override must be KEY=VALUE")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise UserError(f"{key}: cannot parse value {text!r}") from None
        _set(data, cls, key.strip(), value)
    try:
        return _build(cls, data)
    except UserError as error:
        if path is not None:
            raise UserError(f"{path}: {error}") from None
        raise


def to_dict(config) -> dict:
    """The config as plain data (tuples as lists), ready for YAML or JSON."""

    def plain(value):
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def save(config, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically."""
    import yaml

    from relight.files import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(to_dict(config), sort_keys=False))


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """`--config FILE` and `--set KEY=VALUE …` (see `from_args`)."""
    parser.add_argument("--config", metavar="FILE", help="YAML config (defaults for missing keys)")
    parser.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", nargs="+", action="extend", default=[],
        help="override config keys, e.g. --set prior.weight=0.5 steps=200 (may be repeated)",
    )


def from_args(cls: type[T], args: argparse.Namespace, flags: Sequence[str] = (),
              exclusive: Sequence[Sequence[str]] = ()) -> T:
    """`load(cls, args.config, args.overrides)`, with the flags named in `flags` (argparse
    dests that are also config keys, left at None unless given) over the file's values.
    `exclusive`: groups of such flags of which one is given at a time (argparse's mutually
    exclusive groups): one given resets the others of its group to their defaults."""
    given = {name: getattr(args, name) for name in flags if getattr(args, name, None) is not None}
    defaults = cls() if exclusive else None
    for group in exclusive:
        if any(name in given for name in group):
            given.update({name: getattr(defaults, name) for name in group if name not in given})
    return load(cls, args.config, args.overrides, given)


def parse_size(text: str, key: str) -> tuple[int, int]:
    """`WIDTHxHEIGHT` (e.g. `960x540`) → (width, height), both ≥ 1; a clear error naming `key`."""
    try:
        width, height = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise UserError(f"{key}: expected WIDTHxHEIGHT, got {text!r}") from None
    if width < 1 or height < 1:
        raise UserError(f"{key}: expected positive WIDTHxHEIGHT, got {text!r}")
    return width, height
