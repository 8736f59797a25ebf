"""Atomic file outputs — a reader never sees half a file under its final name (DESIGN.md) —,
the checked JSON read shared by the inputs, and where the shared data is (`shared_data`)."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def shared_data(*parts: str) -> Path:
    """A path in the shared test and benchmark data (meshes, HDR maps, captures, never
    committed): under $RELIGHT_DATA when set, else `../shared/data` beside the source tree
    (not the working directory). It may not exist: callers check and say what is missing."""
    root = os.environ.get("RELIGHT_DATA")
    base = Path(root) if root else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return base.joinpath(*parts)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary file name beside `path` (same suffix, so writers that go by the
    extension pick the right format); rename it to `path` when the block succeeds, delete it
    when the block raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` through a temporary file in the same folder and a rename."""
    with atomic_output(path) as tmp, open(tmp, "w") as f:
        f.write(text)


def atomic_savez(path: str | os.PathLike, compressed: bool = False, **arrays: np.ndarray) -> None:
    """`np.savez[_compressed]` of `arrays` to `path` (`.npz`), atomically."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


def read_json(path: str | os.PathLike, what: str = "") -> object:
    """The JSON document in `path`; a missing, unreadable or malformed file is a `UserError`
    naming it (`what`: what the file should be, for the message)."""
    from relight.errors import UserError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: cannot read{' ' + what if what else ''} ({error})") from None
