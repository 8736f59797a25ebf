"""The image, mesh, light and camera readers over randomly mutated valid files (bit flips,
truncations, insertions, duplicated spans, extreme values): each either reads the file or raises
the clear `UserError` — any other exception is a failure. Two drivers, both slow (`-m slow`): a
seeded mutator, 2000 files per reader (RELIGHT_FUZZ_ITERATIONS), and hypothesis, which draws
the edit lists itself and shrinks a failing one to a minimal edit (RELIGHT_FUZZ_EXAMPLES, 500
per reader; derandomized, so a run is repeatable)."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

from relight.errors import UserError

ITERATIONS = int(os.environ.get("RELIGHT_FUZZ_ITERATIONS", "2000"))
EXAMPLES = int(os.environ.get("RELIGHT_FUZZ_EXAMPLES", "500"))
READERS = ["map.exr", "map.hdr", "map.jpg", "photo.exr", "mesh.obj", "mesh.ply", "light.json", "images.txt",
           "cameras.txt"]
EXTREMES = [b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"\x7f\x80\x00\x00", b"\x00\x00\x80\x7f"]


def mutate(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        kind = rng.random()
        if not b:
            b = bytearray(rng.randbytes(rng.randint(1, 64)))
        elif kind < 0.4:  # flip bits
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif kind < 0.55:  # truncate
            del b[rng.randrange(len(b)):]
        elif kind < 0.7:  # insert random bytes
            i = rng.randrange(len(b) + 1)
            b[i:i] = rng.randbytes(rng.randint(1, 16))
        elif kind < 0.85:  # duplicate a span
            i = rng.randrange(len(b))
            b[i:i] = b[i:i + rng.randint(1, 64)]
        else:  # overwrite with an extreme value's bytes
            i = rng.randrange(len(b))
            b[i:i + 4] = rng.choice([b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"\x7f\x80\x00\x00", b"\x00\x00\x80\x7f"])
    return bytes(b)


def _readers(kit):
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.intrinsic import io
    from relight.lighting import envmap, light

    def colmap(path: Path):
        return read_colmap(path.parent)

    return {
        "map.exr": (kit.sky, envmap.read),
        "map.hdr": (kit.sky_hdr, envmap.read),
        "map.jpg": (kit.sky_jpg, envmap.read),
        "photo.exr": (kit.views_exr, io.read_image),
        "mesh.obj": (kit.mesh, load_mesh),
        "mesh.ply": (kit.run / "scene" / "mesh.ply", load_mesh),
        "light.json": (kit.light, light.load),
        "images.txt": (kit.cameras / "images.txt", colmap),
        "cameras.txt": (kit.cameras / "cameras.txt", colmap),
    }


def _read_one(source: Path, reader, data: bytes, folder: Path) -> str | None:
    """None when `reader` reads the mutated file or raises the clear error, else the failure."""
    import shutil

    shutil.rmtree(folder, ignore_errors=True)
    if source.suffix == ".txt":  # a COLMAP model: the other two files stay valid
        shutil.copytree(source.parent, folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / source.name
    path.write_bytes(data)
    try:
        reader(path)
    except UserError:
        pass
    except Exception as error:  # noqa: BLE001 — the point: anything but the clear error
        return f"{type(error).__name__}: {str(error)[:120]}"
    return None


def apply_edits(data: bytes, edits) -> bytes:
    """`edits`: (kind, where in [0, 1), payload bytes, bit) applied in turn (hypothesis's input)."""
    b = bytearray(data)
    for kind, where, payload, bit in edits:
        i = int(where * len(b))
        if not b:
            b = bytearray(payload)
        elif kind == "flip":
            b[i] ^= 1 << bit
        elif kind == "truncate":
            del b[i:]
        elif kind == "insert":
            b[i:i] = payload
        elif kind == "duplicate":
            b[i:i] = b[i:i + 4 * len(payload)]
        else:
            b[i:i + 4] = EXTREMES[bit % len(EXTREMES)]
    return bytes(b)


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_reader_survives_hypothesis_edits(kit, tmp_path_factory, name):
    from hypothesis import given, settings
    from hypothesis import strategies as st

    source, reader = _readers(kit)[name]
    data = source.read_bytes()
    folder = tmp_path_factory.mktemp("hypothesis") / "f"
    edit = st.tuples(st.sampled_from(["flip", "truncate", "insert", "duplicate", "extreme"]),
                     st.floats(0, 1, exclude_max=True), st.binary(min_size=1, max_size=16), st.integers(0, 7))

    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True)
    @given(st.lists(edit, min_size=1, max_size=8))
    def reads_or_refuses(edits):
        failure = _read_one(source, reader, apply_edits(data, edits), folder)
        assert failure is None, failure

    reads_or_refuses()


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_reader_survives_mutated_files(kit, tmp_path, name):

    source, reader = _readers(kit)[name]
    data = source.read_bytes()
    rng = random.Random(f"{name}-{ITERATIONS}")
    failures = []
    for k in range(ITERATIONS):
        failure = _read_one(source, reader, mutate(data, rng), tmp_path / "f")
        if failure is not None:
            failures.append(f"{k}: {failure}")
    assert not failures, f"{len(failures)} of {ITERATIONS}:\n" + "\n".join(failures[:10])
