"""The image, mesh, light and camera readers over randomly mutated valid files (bit flips,
truncations, insertions, duplicated spans; seeded): each either reads the file or raises the
clear `UserError` — any other exception is a failure. Slow: 2000 files per reader
(`-m slow`; RELIGHT_FUZZ_ITERATIONS sets how many)."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

from relight.errors import UserError

ITERATIONS = int(os.environ.get("RELIGHT_FUZZ_ITERATIONS", "2000"))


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


@pytest.mark.slow
@pytest.mark.parametrize("name", ["map.exr", "map.hdr", "map.jpg", "photo.exr", "mesh.obj", "mesh.ply", "light.json",
                                  "images.txt", "cameras.txt"])
def test_reader_survives_mutated_files(kit, tmp_path, name):
    import shutil

    source, reader = _readers(kit)[name]
    data = source.read_bytes()
    rng = random.Random(f"{name}-{ITERATIONS}")
    folder = tmp_path / "f"
    failures = []
    for k in range(ITERATIONS):
        shutil.rmtree(folder, ignore_errors=True)
        if name.endswith(".txt"):  # a COLMAP model: the other two files stay valid
            shutil.copytree(source.parent, folder)
        folder.mkdir(exist_ok=True)
        path = folder / source.name
        path.write_bytes(mutate(data, rng))
        try:
            reader(path)
        except UserError:
            pass
        except Exception as error:  # noqa: BLE001 — the point: anything but the clear error
            failures.append(f"{k}: {type(error).__name__}: {str(error)[:120]}")
    assert not failures, f"{len(failures)} of {ITERATIONS}:\n" + "\n".join(failures[:10])
