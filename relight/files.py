"""Atomic file outputs — a reader never sees half a file under its final name (DESIGN.md) —,
output folders, the checked JSON read shared by the inputs, native libraries' stderr held back
while a reader decodes, and where the shared data is (`shared_data`).

A write that fails for a reason of the file system (no space, read-only, not a folder, no
permission) is a `UserError` naming the path, raised after the temporary file is gone: the
previous file under the final name, if any, is untouched."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# OSErrors of writing that the user can act on (disk full, quota, read-only, permissions, a
# file where a folder should be, a name too long); anything else stays a bug to see.
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR,
                errno.EISDIR, errno.EEXIST, errno.EFBIG, errno.ENAMETOOLONG}


def _write_error(path: Path, error: OSError):
    from relight.errors import UserError

    return UserError(f"{path}: cannot write ({error.strerror or error})")


def check_folder(path: str | os.PathLike, flag: str = "--out") -> None:
    """Before a command works: a `UserError` unless the output folder `path` exists as a folder
    or can be made (no file at `path` or at one of its parents)."""
    from relight.errors import UserError

    path = Path(path)
    for parent in (path, *path.parents):
        if parent.exists():
            if not parent.is_dir():
                where = "" if parent == path else f" (a parent of {flag} {path})"
                raise UserError(f"{parent}: exists and is not a folder{where}")
            return


def refuse_existing(path: str | os.PathLike, force: bool, flag: str = "--out", also: str = "") -> None:
    """The one rule for outputs (every command but `demo` and `bench`, which regenerate their own
    folders): before any work, a `UserError` when `path` exists — a file, or a folder that is not
    empty — and `force` is off. An empty folder is taken as it is. With `force` the command
    writes over the outputs it makes (other files in a folder are left alone; `reconstruct` and
    `train` replace theirs). `also`: another way out, appended to the message (e.g. "--resume
    to continue it")."""
    from relight.errors import UserError

    path = Path(path)
    if force or not (path.is_file() or path.is_symlink() or (path.is_dir() and any(path.iterdir()))):
        return
    what = " and is not empty" if path.is_dir() else ""
    other = f", or {also}" if also else ""
    raise UserError(f"{path}: {flag} exists{what} (use --force to write over it{other})")


def make_dir(path: str | os.PathLike) -> Path:
    """Create the folder `path` (and its parents) if missing; a `UserError` naming it when it is
    a file, lies under a file, or cannot be made."""
    from relight.errors import UserError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        if error.errno not in WRITE_ERRNOS:
            raise
        raise _write_error(path, error) from None
    return path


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
    from relight.errors import UserError

    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, expected a file name")
    make_dir(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    except OSError as error:
        if error.errno not in WRITE_ERRNOS:
            raise
        raise _write_error(path, error) from None
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as error:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(error, OSError) and error.errno in WRITE_ERRNOS:
            raise _write_error(path, error) from None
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


@contextlib.contextmanager
def native_output_held() -> Iterator[None]:
    """Hold back what native libraries print while a reader decodes a file — on file
    descriptors 1 and 2 (OpenCV, libjpeg, libpng, FFmpeg) or through Python's streams (the
    OpenEXR binding's warnings): the reader's `UserError` is the one line the user sees, and
    stdout stays free for `--json`. The held text goes to the debug log (`relight -v`)."""
    import io

    streams = sys.stdout, sys.stderr
    try:
        for stream in streams:
            stream.flush()
        saved = [os.dup(1)]
        saved.append(os.dup(2))
    except (OSError, ValueError):  # no usable descriptors (a daemon, a closed stream): nothing to hold
        for copy in locals().get("saved", []):
            os.close(copy)
        saved = None
    if saved is None:
        yield
        return
    python = io.StringIO()
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 1)
        os.dup2(held.fileno(), 2)
        sys.stdout = sys.stderr = python
        try:
            yield
        finally:
            sys.stdout, sys.stderr = streams
            for fd, copy in zip((1, 2), saved):
                os.dup2(copy, fd)
                os.close(copy)
            held.seek(0)
            text = (held.read().decode("utf-8", "replace") + python.getvalue()).strip()
            if text:
                log.debug("native library output: %s", text)
