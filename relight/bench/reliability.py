"""Reliability: every command over a corpus of bad input, and injected faults.

The corpus is made here, in a scratch folder, from small valid files (`Kit`: a sky map, a light,
a mesh, cameras, a run, a capture, a relighter, a clip) and their broken variants: zero-byte,
truncated and mislabelled files, NaN/Inf pixels, mixed sizes, bad masks, meshes without faces,
COLMAP models with unknown cameras, distortion or names that leave the output folder, bad
light.json, configs with unknown keys, wrong types or malformed YAML, out-of-range options,
outputs that exist, are files or cannot be made, and names with spaces and non-ASCII letters.

A case is clean when the command (run in-process through `relight.cli.main`) exits with
status 2, prints exactly one line on stdout+stderr (logging aside) that names the file or key,
raises no exception past the CLI, and leaves the scratch folder — inputs, the other cases and
the output it was given — exactly as it was. Faults: an injected `OSError(ENOSPC)` when an
output is published must give the clear error and leave the previous outputs byte-identical.

`relight bench reliability` runs every case and fault and writes
`experiments/results/reliability.{md,json}`: per command, cases tried, clean, crashes (an
exception other than the clear error), wrong status, noisy or unnamed errors, files left
behind, and the faults injected and survived with the bytes lost (must be 0). The tests in
tests/reliability/ run the same cases one by one.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import json
import logging
import os
import re
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# broken files

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def write_bytes(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def zero_bytes(path: Path) -> Path:
    return write_bytes(path, b"")


def text_file(path: Path) -> Path:
    """A text file under an image, mesh or model name."""
    return write_bytes(path, b"this is not what the name says\n")


def png_header_only(path: Path) -> Path:
    """A PNG signature and the start of an IHDR chunk, then nothing."""
    return write_bytes(path, PNG_SIGNATURE + b"\x00\x00\x00\rIHDR\x00\x00\x00\x10")


def truncated(source: Path, path: Path, fraction: float = 0.5) -> Path:
    data = source.read_bytes()
    return write_bytes(path, data[: max(1, int(len(data) * fraction))])


def image_file(path: Path, image: np.ndarray) -> Path:
    """`image` [H, W, 3] written as the suffix says (EXR/HDR linear, PNG/JPEG sRGB 8-bit)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        channels = {c: np.ascontiguousarray(image[..., k], np.float32) for k, c in enumerate("RGB")}
        with OpenEXR.File(header, channels) as f:
            f.write(str(path))
        return path
    if path.suffix.lower() == ".hdr":
        cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1], np.float32))
        return path
    from relight.lighting.envmap import linear_to_srgb

    pixels = np.round(255 * np.clip(linear_to_srgb(np.clip(image, 0, 1)), 0, 1)).astype(np.uint8)
    cv2.imwrite(str(path), np.ascontiguousarray(pixels[..., ::-1]))
    return path


def mask_file(path: Path, mask: np.ndarray) -> Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), mask.astype(np.uint8) * 255)
    return path


def poisoned(image: np.ndarray, value: float, count: int = 3) -> np.ndarray:
    """A copy of `image` with `count` pixels set to `value` (NaN, ±Inf, negative)."""
    out = np.array(image, np.float32)
    out.reshape(-1, 3)[1: 1 + count] = value
    return out


def mp4_file(path: Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    """An H.264 MP4 of 8-bit sRGB frames [H, W, 3] (even sizes)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for pixels in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def colmap_text(folder: Path, cameras: list[str], images: list[str], points: bool = True) -> Path:
    """A COLMAP text model from raw lines: cameras.txt (`ID MODEL W H PARAMS…`), images.txt
    (`ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, each followed by an empty 2D-points line)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("".join(line + "\n" for line in cameras))
    (folder / "images.txt").write_text("".join(line + "\n\n" for line in images))
    if points:
        (folder / "points3D.txt").write_text("")
    return folder


def light_json(path: Path, lobes: list[dict] | object, raw: str | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(raw if raw is not None else json.dumps({"lobes": lobes}))
    return path


def obj_file(path: Path, vertices: list[tuple], faces: list[tuple] = (), uv: bool = False) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += [f"f {' '.join(str(i + 1) for i in face)}" for face in faces]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# the valid inputs the broken ones are made from


class Kit:
    """Small valid inputs under `root/kit/`, made on first use: `sky` (an 8 × 16 HDR map),
    `light` (light.json fitted to it), `mesh` (OBJ), `cameras` (COLMAP model of two 16² views),
    `run` (a run directory from known materials), `capture` (images, masks, sparse/, mesh of
    the run's object), `model` (relighter.onnx exported from the run), `frames` (a folder of
    PNG frames) and `clip` (an MP4)."""

    SIZE = 16

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.dir = self.root / "kit"
        self.dir.mkdir(parents=True, exist_ok=True)

    @cached_property
    def sky_image(self) -> np.ndarray:
        from relight.render.scene import demo_sky

        return demo_sky(8, sun_radiance=30.0, sun_radius_deg=12.0)

    @cached_property
    def sky(self) -> Path:
        return image_file(self.dir / "sky.exr", self.sky_image)

    @cached_property
    def sky_hdr(self) -> Path:
        return image_file(self.dir / "sky.hdr", self.sky_image)

    @cached_property
    def sky_jpg(self) -> Path:
        return image_file(self.dir / "sky.jpg", self.sky_image)

    @cached_property
    def fitted(self):
        import torch

        from relight.lighting import fit

        return fit.fit(torch.from_numpy(self.sky_image), levels=1, peaks="off", iterations=50)

    @cached_property
    def light(self) -> Path:
        from relight.lighting import fit

        fit.save(self.dir / "light.json", self.fitted)
        return self.dir / "light.json"

    @cached_property
    def atlas(self):
        import trimesh

        from relight.geometry import atlas

        return atlas.parametrize(trimesh.creation.icosphere(2), 16)[0]

    @cached_property
    def mesh(self) -> Path:
        import trimesh

        path = self.dir / "mesh.obj"
        trimesh.creation.icosphere(2).export(path)
        return path

    @cached_property
    def camera_list(self):
        from relight.inverse import synthetic

        return synthetic.orbit_cameras(2, self.SIZE, prefix="v", distance=3.0)

    @cached_property
    def cameras(self) -> Path:
        from relight.geometry.cameras import write_colmap

        write_colmap(self.camera_list, self.dir / "cameras")
        return self.dir / "cameras"

    @cached_property
    def materials(self):
        from relight.inverse import synthetic

        return synthetic.procedural_materials(self.atlas, seed=1, patches=2, alphas=(0.3,))

    @cached_property
    def run(self) -> Path:
        from relight.inverse import rundir

        rundir.write_run(self.dir / "run", self.atlas, self.camera_list, self.fitted, self.materials)
        return self.dir / "run"

    @cached_property
    def views(self) -> list:
        from relight.inverse import synthetic

        return synthetic.render_views(self.atlas, self.materials, self.fitted, self.camera_list, "draft")

    @cached_property
    def capture(self) -> Path:
        from relight.inverse import synthetic

        synthetic.write_capture(self.dir / "capture", self.atlas, self.camera_list, self.views)
        return self.dir / "capture"

    @cached_property
    def model(self) -> Path:
        from relight.export import onnx_export

        onnx_export.export(str(self.run), str(self.run / "scene/sparse"), str(self.dir / "app"), (8, 16),
                           nnls_check=False)
        return self.dir / "app" / "relighter.onnx"

    @cached_property
    def frame_images(self) -> list[np.ndarray]:
        from relight.lighting.envmap import linear_to_srgb

        return [np.round(255 * np.clip(linear_to_srgb(np.clip(v[0], 0, 1)), 0, 1)).astype(np.uint8)
                for v in self.views]

    @cached_property
    def frames(self) -> Path:
        import cv2

        folder = self.dir / "frames"
        folder.mkdir(exist_ok=True)
        for k, pixels in enumerate(self.frame_images):
            cv2.imwrite(str(folder / f"{k:05d}.png"), pixels[..., ::-1])
        return folder

    @cached_property
    def sequence(self) -> Path:
        """A folder of two HDR maps (an environment sequence)."""
        for k in range(2):
            image_file(self.dir / "sequence" / f"{k:03d}.exr", self.sky_image * (1.0 + k))
        return self.dir / "sequence"

    @cached_property
    def views_exr(self) -> Path:
        """The first view as a linear EXR photo."""
        return image_file(self.dir / "photo.exr", self.views[0][0])

    @cached_property
    def frame_cameras(self) -> Path:
        """A COLMAP model of the frames (names 00000.png, …: the frames' stems)."""
        from relight.geometry.cameras import Camera, write_colmap

        cameras = [Camera(f"{k:05d}.png", c.width, c.height, c.K, c.R, c.t)
                   for k, c in enumerate(self.camera_list * 2)]
        write_colmap(cameras, self.dir / "frame_cameras")
        return self.dir / "frame_cameras"

    @cached_property
    def clip(self) -> Path:
        return mp4_file(self.dir / "clip.mp4", self.frame_images * 2)

    def copy(self, name: str, dest: Path) -> Path:
        """A copy of the valid input `name` (a file or folder attribute) at `dest`."""
        import shutil

        source = getattr(self, name)
        if source.is_dir():
            shutil.copytree(source, dest)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, dest)
        return dest


# ---------------------------------------------------------------------------------------------
# running one case


@dataclass
class Outcome:
    """What one bad-input case did. `clean` is the verdict."""

    command: str
    case: str
    status: int | None
    lines: list[str]
    crash: str | None = None  # exception type and message, with the innermost relight frame
    left: list[str] = field(default_factory=list)  # files created, changed or removed
    named: bool = False
    logs: int = 0
    seconds: float = 0.0

    @property
    def problems(self) -> list[str]:
        out = []
        if self.crash:
            out.append(f"crash: {self.crash}")
        elif self.status != 2:
            out.append(f"exit status {self.status}")
        if not self.crash and len(self.lines) != 1:
            out.append(f"{len(self.lines)} lines on stdout/stderr: {self.lines[:4]}")
        if any("Traceback" in line for line in self.lines):
            out.append("traceback")
        if not self.crash and self.status == 2 and len(self.lines) == 1 and not self.named:
            out.append(f"error does not name the file or key: {self.lines[0]}")
        if self.left:
            out.append(f"changed on disk: {self.left[:4]}")
        return out

    @property
    def clean(self) -> bool:
        return not self.problems


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under `root` with (kind, size, mtime) — what a case may not change."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            out[os.path.relpath(os.path.join(dirpath, name), root)] = ("dir",)
        for name in filenames:
            path = os.path.join(dirpath, name)
            stat = os.lstat(path)
            out[os.path.relpath(path, root)] = ("file", stat.st_size, stat.st_mtime_ns)
    return out


def changes(before: dict, after: dict) -> list[str]:
    return sorted([f"+{k}" for k in after.keys() - before.keys()] + [f"-{k}" for k in before.keys() - after.keys()]
                  + [f"~{k}" for k in before.keys() & after.keys() if before[k] != after[k]])


@contextlib.contextmanager
def captured_output() -> Iterator[io.StringIO]:
    """Everything printed on stdout/stderr — Python's streams and the file descriptors 1 and 2
    (C libraries) — into one buffer; logging records go to a separate handler (counted, not
    printed: progress on stderr is allowed before an error)."""
    text = io.StringIO()
    sys.stdout.flush(), sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as raw:
        os.dup2(raw.fileno(), 1), os.dup2(raw.fileno(), 2)
        old = sys.stdout, sys.stderr
        sys.stdout = sys.stderr = text
        try:
            yield text
        finally:
            sys.stdout, sys.stderr = old
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
            os.close(saved[0]), os.close(saved[1])
            raw.seek(0)
            low = raw.read().decode("utf-8", "replace")
            if low:
                text.write(low)


class _Count(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records = 0

    def emit(self, record):
        self.records += 1


@contextlib.contextmanager
def quiet_logging() -> Iterator[_Count]:
    """Route logging to a counter while a case runs (the CLI's basicConfig then adds nothing)."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    counter = _Count()
    root.handlers = [counter]
    try:
        yield counter
    finally:
        root.handlers, root.level = handlers, level


def _innermost(error: BaseException) -> str:
    frames = [f for f in traceback.extract_tb(error.__traceback__) if "relight" in f.filename]
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
    return f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}{where}"


# progress that commands print on stderr themselves (allowed before an error, like logging)
PROGRESS = re.compile(r"^(footage \w+ \[[#.]*\]|train: )")


def run_cli(argv: list[str], cwd: Path) -> tuple[int | None, list[str], str | None, int]:
    """(status, printed lines, crash or None, log records) of `relight ARGV` run in-process."""
    from relight import cli

    status, crash = None, None
    here = os.getcwd()
    os.chdir(cwd)
    try:
        with quiet_logging() as counter, captured_output() as text, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                status = cli.main(argv)
            except SystemExit as exit_:
                status = exit_.code if isinstance(exit_.code, int) else 1
            except Exception as error:  # what a user would see as a traceback
                crash = _innermost(error)
    finally:
        os.chdir(here)
    lines = [line for line in text.getvalue().splitlines() if line.strip() and not PROGRESS.match(line)]
    return status, lines, crash, counter.records


# ---------------------------------------------------------------------------------------------
# the corpus


@dataclass
class Case:
    """One bad input: `build(kit, folder)` makes the files in `folder` and returns the argv of
    the command (after its name) and the text the error line must contain (a file name or key)."""

    command: str
    name: str
    build: Callable[[Kit, Path], tuple[list[str], str]]
    slow: bool = False
    allow: tuple[str, ...] = ()  # resumable state a mid-sequence error keeps (hidden names)

    @property
    def id(self) -> str:
        return f"{self.command}:{self.name}"


def run_case(case: Case, kit: Kit, scratch: Path) -> Outcome:
    """Run `case` in its own folder under `scratch` (the kit's root) and judge it."""
    folder = scratch / "cases" / case.id.replace(":", "-").replace("/", "_")
    folder.mkdir(parents=True, exist_ok=True)
    argv, token = case.build(kit, folder)
    before = snapshot(scratch)
    start = time.perf_counter()
    status, lines, crash, logs = run_cli([case.command, *argv], folder)
    seconds = time.perf_counter() - start
    left = [p for p in changes(before, snapshot(scratch)) if not any(a in p for a in case.allow)]
    if case.command == "reconstruct":
        left = _without_incomplete_scenes(left, scratch)
    named = bool(lines) and token in lines[-1]
    return Outcome(case.command, case.name, status, lines, crash, left, named, logs, seconds)


def _without_incomplete_scenes(left: list[str], scratch: Path) -> list[str]:
    """`left` without the scene folders `reconstruct` keeps on purpose: when a stage after
    structure from motion fails, the cameras come out as a scene marked `incomplete` in its
    scene.json (which `Scene.load` refuses) — a result the error line points to, not debris."""
    import json

    roots = []
    for entry in left:
        if entry.startswith("+") and entry.endswith("/scene.json"):
            try:
                info = json.loads((scratch / entry[1:]).read_text())
            except (OSError, ValueError):
                continue
            if isinstance(info, dict) and info.get("incomplete"):
                roots.append(entry[1:-len("/scene.json")])
    return [e for e in left if not any(e[1:] == r or e[1:].startswith(r + "/") for r in roots)]


CASES: list[Case] = []


def case(command: str, name: str, slow: bool = False, allow: tuple[str, ...] = ()):
    def register(build):
        CASES.append(Case(command, name, build, slow, allow))
        return build
    return register


def _bad_images(kind: str) -> dict[str, Callable[[Kit, Path], Path]]:
    """Broken image files (name → maker(kit, folder) → path); `kind` "map" (2:1) or "photo"."""
    def src(kit):
        return kit.sky_image if kind == "map" else kit.views[0][0]

    def exr(kit, folder, name="good.exr"):
        return image_file(folder / name, src(kit))

    return {
        "zero-byte.exr": lambda kit, d: zero_bytes(d / "empty.exr"),
        "zero-byte.png": lambda kit, d: zero_bytes(d / "empty.png"),
        "text-named.png": lambda kit, d: text_file(d / "notes.png"),
        "text-named.exr": lambda kit, d: text_file(d / "notes.exr"),
        "png-header-only": lambda kit, d: png_header_only(d / "header.png"),
        "truncated.exr": lambda kit, d: truncated(exr(kit, d, "full.exr"), d / "cut.exr"),
        "truncated.hdr": lambda kit, d: truncated(image_file(d / "full.hdr", src(kit)), d / "cut.hdr", 0.3),
        "truncated.jpg": lambda kit, d: truncated(image_file(d / "full.jpg", src(kit)), d / "cut.jpg", 0.3),
        "nan-pixels.exr": lambda kit, d: image_file(d / "nan.exr", poisoned(src(kit), np.nan)),
        "inf-pixels.exr": lambda kit, d: image_file(d / "inf.exr", poisoned(src(kit), np.inf)),
        "minus-inf-pixels.exr": lambda kit, d: image_file(d / "minf.exr", poisoned(src(kit), -np.inf)),
        "unsupported-suffix": lambda kit, d: text_file(d / "image.tiff.txt"),
        "missing-file": lambda kit, d: d / "missing.exr",
        "a-folder": lambda kit, d: (d / "folder.exr").mkdir() or d / "folder.exr",
        "spaces-and-non-ascii": lambda kit, d: text_file(d / "ciel d'été n°1.png"),
    }


MAPS = _bad_images("map")
PHOTOS = _bad_images("photo")


def _register_map_cases(command: str, argv: Callable[[Kit, Path, Path], list[str]],
                        only: tuple[str, ...] | None = None) -> None:
    for name, make in MAPS.items():
        if only is not None and name not in only:
            continue

        def build(kit, d, make=make):
            path = make(kit, d)
            return argv(kit, d, path), path.name
        case(command, f"map {name}")(build)


def _register_config_cases(command: str, argv: Callable[[Kit, Path], list[str]], key: str, number: str) -> None:
    """Config cases: unknown key, wrong type, malformed YAML, a missing/unreadable --config.
    `key` is a real integer key of the command's config, `number` a float key."""
    configs = {
        "unknown key": (["--set", "no_such_key=1"], "no_such_key"),
        "unknown nested key": (["--set", f"{key}.deeper=1"], key),
        "wrong type (text for an integer)": (["--set", f"{key}=many"], key),
        "wrong type (list for a number)": (["--set", f"{number}=[1,2]"], number),
        "override without =": (["--set", key], key),
        "unparsable value": (["--set", f"{number}=[1,"], number),
    }
    for name, (extra, token) in configs.items():
        @case(command, f"config {name}")
        def _(kit, d, extra=extra, token=token):
            return [*argv(kit, d), *extra], token

    files = {
        "malformed YAML": "iterations: [1, 2\n  bad: : :\n",
        "YAML list, not a mapping": "- 1\n- 2\n",
        "unknown key in file": "no_such_key: 3\n",
        "python object tag": "iterations: !!python/object/apply:os.system ['echo hi']\n",
        "binary garbage": "\x00\x01\x02\xff",
    }
    for name, text in files.items():
        @case(command, f"--config {name}")
        def _(kit, d, text=text):
            path = d / "my config.yaml"
            path.write_text(text, errors="surrogateescape") if "\x00" not in text else path.write_bytes(
                text.encode("latin-1"))
            return [*argv(kit, d), "--config", str(path)], "my config.yaml"

    @case(command, "--config missing")
    def _(kit, d):
        return [*argv(kit, d), "--config", str(d / "none.yaml")], "none.yaml"


# fit-light -----------------------------------------------------------------------------------

_register_map_cases("fit-light", lambda kit, d, p: [str(p), "--out", str(d / "out" / "light.json"), "--levels", "1"])


@case("fit-light", "map not 2:1")
def _(kit, d):
    p = image_file(d / "square.exr", np.ones((8, 8, 3), np.float32))
    return [str(p), "--out", str(d / "light.json")], "square.exr"


@case("fit-light", "map 1x2 pixels")
def _(kit, d):
    p = image_file(d / "tiny.exr", np.ones((1, 2, 3), np.float32))
    return [str(p), "--out", str(d / "light.json")], "tiny.exr"


for _levels in ("0", "7", "99", "-1"):
    @case("fit-light", f"--levels {_levels}")
    def _(kit, d, levels=_levels):
        return [str(kit.sky), "--levels", levels, "--out", str(d / "light.json")], "--levels"


@case("fit-light", "--levels not a number")
def _(kit, d):
    return [str(kit.sky), "--levels", "four"], "--levels"


@case("fit-light", "--out is a folder")
def _(kit, d):
    (d / "out.json").mkdir()
    return [str(kit.sky), "--levels", "1", "--out", str(d / "out.json")], "out.json"


@case("fit-light", "--out under a file")
def _(kit, d):
    text_file(d / "plain")
    return [str(kit.sky), "--levels", "1", "--out", str(d / "plain" / "light.json")], "plain"


@case("fit-light", "--preview unsupported type")
def _(kit, d):
    return [str(kit.sky), "--levels", "1", "--out", str(d / "l.json"), "--preview", str(d / "p.tiff")], "p.tiff"


@case("fit-light", "sequence: empty folder")
def _(kit, d):
    (d / "frames").mkdir()
    return [str(d / "frames"), "--levels", "1", "--out", str(d / "l.jsonl")], "frames"


@case("fit-light", "sequence: a broken frame", allow=(".partial",))
def _(kit, d):
    image_file(d / "seq" / "000.exr", kit.sky_image)
    zero_bytes(d / "seq" / "001.exr")
    return [str(d / "seq"), "--levels", "1", "--out", str(d / "l.jsonl")], "001.exr"


@case("fit-light", "sequence: zero-byte mp4")
def _(kit, d):
    return [str(zero_bytes(d / "sky.mp4")), "--levels", "1", "--out", str(d / "l.jsonl")], "sky.mp4"


@case("fit-light", "sequence: text named .mp4")
def _(kit, d):
    return [str(text_file(d / "sky.mp4")), "--levels", "1", "--out", str(d / "l.jsonl")], "sky.mp4"


@case("fit-light", "sequence: truncated mp4")
def _(kit, d):
    full = mp4_file(d / "full.mp4", [np.full((8, 16, 3), 90, np.uint8)] * 4)
    return [str(truncated(full, d / "cut.mp4", 0.4)), "--levels", "1", "--out", str(d / "l.jsonl")], "cut.mp4"


@case("fit-light", "sequence: --preview")
def _(kit, d):
    image_file(d / "seq" / "000.exr", kit.sky_image)
    return [str(d / "seq"), "--preview", str(d / "p.exr"), "--out", str(d / "l.jsonl")], "--preview"


# render --------------------------------------------------------------------------------------


def _render(kit, d, mesh=None, cameras=None, light=None, *extra):
    return ["--mesh", str(mesh or kit.mesh), "--cameras", str(cameras or kit.cameras), "--light",
            str(light or kit.light), "--out", str(d / "out"), "--quality", "draft", *extra]


MESHES = {
    "zero-byte.obj": lambda d: zero_bytes(d / "empty.obj"),
    "text-named.ply": lambda d: text_file(d / "notes.ply"),
    "text-named.glb": lambda d: text_file(d / "notes.glb"),
    "vertices, no faces": lambda d: obj_file(d / "points.obj", [(0, 0, 0), (1, 0, 0), (0, 1, 0)]),
    "degenerate faces": lambda d: obj_file(d / "flat.obj", [(0, 0, 0), (1, 0, 0), (2, 0, 0)], [(0, 1, 2)]),
    "nan vertex": lambda d: obj_file(d / "nan.obj", [(0, 0, 0), (1, 0, 0), (0, float("nan"), 0)], [(0, 1, 2)]),
    "face index out of range": lambda d: obj_file(d / "index.obj", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 7)]),
    "missing": lambda d: d / "missing.obj",
    "unsupported suffix": lambda d: text_file(d / "mesh.xyz"),
    "non-ascii name": lambda d: zero_bytes(d / "maillage été.obj"),
}

for _name, _make in MESHES.items():
    @case("render", f"mesh {_name}")
    def _(kit, d, make=_make):
        path = make(d)
        return _render(kit, d, mesh=path), path.name


def _pinhole(kit) -> str:
    c = kit.camera_list[0]
    return f"1 PINHOLE {c.width} {c.height} {c.K[0, 0]} {c.K[1, 1]} {c.K[0, 2]} {c.K[1, 2]}"


_POSE = "1 0 0 0 0 0 3"
MODELS = {
    "missing folder": lambda kit, d: d / "nope",
    "empty folder": lambda kit, d: (d / "sparse").mkdir() or d / "sparse",
    "no images.txt": lambda kit, d: (colmap_text(d / "sparse", [_pinhole(kit)], []), (d / "sparse/images.txt").unlink())[0],
    "zero-byte cameras.txt": lambda kit, d: colmap_text(d / "sparse", [""], [f"1 {_POSE} 1 v00.png"]),
    "truncated cameras line": lambda kit, d: colmap_text(d / "sparse", ["1 PINHOLE 16"], [f"1 {_POSE} 1 v00.png"]),
    "unknown camera id": lambda kit, d: colmap_text(d / "sparse", [_pinhole(kit)], [f"1 {_POSE} 7 v00.png"]),
    "non-pinhole (OPENCV)": lambda kit, d: colmap_text(d / "sparse", ["1 OPENCV 16 16 20 20 8 8 0.1 0.01 0 0"],
                                                       [f"1 {_POSE} 1 v00.png"]),
    "image name ../": lambda kit, d: colmap_text(d / "sparse", [_pinhole(kit)], [f"1 {_POSE} 1 ../escape.png"]),
    "absolute image name": lambda kit, d: colmap_text(d / "sparse", [_pinhole(kit)], [f"1 {_POSE} 1 /tmp/abs.png"]),
    "zero-size camera": lambda kit, d: colmap_text(d / "sparse", ["1 PINHOLE 0 0 20 20 8 8"], [f"1 {_POSE} 1 v00.png"]),
    "non-finite pose": lambda kit, d: colmap_text(d / "sparse", [_pinhole(kit)], ["1 nan 0 0 0 0 0 3 1 v00.png"]),
    "binary model truncated": lambda kit, d: _binary_truncated(kit, d),
}

# what the error line names for each model case (the folder, else the bad name)
MODEL_TOKENS = {"image name ../": "escape.png", "absolute image name": "abs.png"}


def _binary_truncated(kit, d):
    import pycolmap

    model = pycolmap.Reconstruction(str(kit.cameras))
    (d / "sparse").mkdir()
    model.write_binary(str(d / "sparse"))
    truncated(d / "sparse" / "images.bin", d / "sparse" / "images.bin", 0.5)
    return d / "sparse"


for _name, _make in MODELS.items():
    @case("render", f"cameras {_name}")
    def _(kit, d, make=_make, name=_name):
        path = make(kit, d)
        return _render(kit, d, cameras=path), MODEL_TOKENS.get(name, path.name)


LIGHTS = {
    "malformed json": lambda d: light_json(d / "l.json", None, raw='{"lobes": [ {"axis": [0, 1'),
    "zero-byte": lambda d: zero_bytes(d / "l.json"),
    "not an object": lambda d: light_json(d / "l.json", None, raw="[1, 2, 3]"),
    "no lobes key": lambda d: light_json(d / "l.json", None, raw='{"lobe": []}'),
    "empty lobes": lambda d: light_json(d / "l.json", []),
    "nan sharpness": lambda d: light_json(d / "l.json", None, raw='{"lobes": [{"axis": [0, 1, 0], '
                                          '"sharpness": NaN, "amplitude": [1, 1, 1]}]}'),
    "infinite sharpness": lambda d: light_json(d / "l.json", None, raw='{"lobes": [{"axis": [0, 1, 0], '
                                               '"sharpness": Infinity, "amplitude": [1, 1, 1]}]}'),
    "negative sharpness": lambda d: light_json(d / "l.json", [{"axis": [0, 1, 0], "sharpness": -2,
                                                                "amplitude": [1, 1, 1]}]),
    "zero axis": lambda d: light_json(d / "l.json", [{"axis": [0, 0, 0], "sharpness": 2, "amplitude": [1, 1, 1]}]),
    "axis of two numbers": lambda d: light_json(d / "l.json", [{"axis": [0, 1], "sharpness": 2,
                                                                 "amplitude": [1, 1, 1]}]),
    "string amplitude": lambda d: light_json(d / "l.json", [{"axis": [0, 1, 0], "sharpness": 2, "amplitude": "red"}]),
    "negative amplitude": lambda d: light_json(d / "l.json", [{"axis": [0, 1, 0], "sharpness": 2,
                                                               "amplitude": [-1, 1, 1]}]),
}

for _name, _make in LIGHTS.items():
    @case("render", f"light.json {_name}")
    def _(kit, d, make=_make):
        return _render(kit, d, light=make(d)), "l.json"

_register_map_cases("render", lambda kit, d, p: _render(kit, d, light=p),
                    only=("zero-byte.exr", "truncated.hdr", "nan-pixels.exr", "text-named.png", "missing-file"))

for _flag, _value, _token in (("--alpha", "0", "--alpha"), ("--alpha", "nan", "--alpha"), ("--alpha", "2", "--alpha"),
                              ("--specular", "-1", "--specular"), ("--specular", "inf", "--specular"),
                              ("--albedo", "1,2", "--albedo"), ("--albedo", "0.5,nan,0.5", "--albedo"),
                              ("--albedo", "-1,0,0", "--albedo"), ("--device", "tpu", "--device"),
                              ("--quality", "best", "--quality"), ("--visibility", "magic", "--visibility")):
    @case("render", f"{_flag} {_value}")
    def _(kit, d, flag=_flag, value=_value, token=_token):
        return _render(kit, d, None, None, None, flag, value), token


for _spp in ("0", "-3"):
    @case("render", f"--spp {_spp}")
    def _(kit, d, spp=_spp):
        return _render(kit, d, None, None, None, "--method", "mc", "--spp", spp), "--spp"


@case("render", "--albedo-texture zero-byte")
def _(kit, d):
    return _render(kit, d, None, None, None, "--albedo-texture", str(zero_bytes(d / "tex.png"))), "tex.png"


@case("render", "--albedo-texture text")
def _(kit, d):
    return _render(kit, d, None, None, None, "--albedo-texture", str(text_file(d / "tex.png"))), "tex.png"


@case("render", "--out is a file")
def _(kit, d):
    text_file(d / "out")
    return _render(kit, d), "out"


@case("render", "two lights of one name")
def _(kit, d):
    kit.copy("light", d / "a" / "light.json")
    return _render(kit, d, None, None, None, "--light", str(d / "a" / "light.json")), "--light"


@case("render", "--scene missing")
def _(kit, d):
    return ["--scene", str(d / "scene"), "--light", str(kit.light), "--out", str(d / "out")], "scene"


@case("render", "--scene is not a scene")
def _(kit, d):
    (d / "scene").mkdir()
    text_file(d / "scene" / "readme.txt")
    return ["--scene", str(d / "scene"), "--light", str(kit.light), "--out", str(d / "out")], "scene"


_register_config_cases("render", lambda kit, d: _render(kit, d), "spp", "alpha")


@case("render", "--config mesh not a path")
def _(kit, d):
    (d / "c.yaml").write_text("mesh: [a.obj, b.obj]\n")
    return ["--config", str(d / "c.yaml"), "--light", str(kit.light), "--out", str(d / "out")], "mesh"


@case("render", "--config without mesh or scene")
def _(kit, d):
    (d / "c.yaml").write_text("light: [sky.exr]\n")
    return ["--config", str(d / "c.yaml"), "--out", str(d / "out")], "--mesh"


@case("render", "--config out-of-range alpha")
def _(kit, d):
    (d / "c.yaml").write_text("alpha: 7\n")
    return [*_render(kit, d), "--config", str(d / "c.yaml")], "alpha"


@case("render", "--out exists (no --force)")
def _(kit, d):
    (d / "out").mkdir()
    (d / "out" / "keep.txt").write_text("mine\n")
    return _render(kit, d), "out"


# reconstruct ---------------------------------------------------------------------------------


def _capture_copy(kit, d) -> Path:
    return kit.copy("capture", d / "cap")


def _reconstruct(cap, d, *extra):
    return [str(cap), "--out", str(d / "scene"), "--texture", "16", "--gbuffer-scale", "0", *extra]


@case("reconstruct", "capture missing")
def _(kit, d):
    return _reconstruct(d / "nowhere", d), "nowhere"


@case("reconstruct", "capture without images/")
def _(kit, d):
    (d / "cap").mkdir()
    return _reconstruct(d / "cap", d), "images"


@case("reconstruct", "images/ empty")
def _(kit, d):
    (d / "cap" / "images").mkdir(parents=True)
    return _reconstruct(d / "cap", d), "images"


for _name, _make in PHOTOS.items():
    # what open_capture reads (sizes): an image it cannot decode; .hdr is not a capture image
    if _name in ("missing-file", "unsupported-suffix", "a-folder", "truncated.hdr") or "pixels" in _name:
        continue

    @case("reconstruct", f"image {_name}")
    def _(kit, d, make=_make):
        cap = _capture_copy(kit, d)
        bad = make(kit, d / "bad")
        target = cap / "images" / f"v00{bad.suffix}"
        for old in (cap / "images").glob("v00.*"):
            old.unlink()
        bad.rename(target)
        return _reconstruct(cap, d), target.name


@case("reconstruct", "images of mixed sizes")
def _(kit, d):
    cap = _capture_copy(kit, d)
    image_file(cap / "images" / "v01.exr", np.ones((12, 20, 3), np.float32))
    return _reconstruct(cap, d), "v01.exr"


def _hull_capture(kit, d) -> Path:
    """The capture without its mesh: reconstruct builds a visual hull from the masks."""
    cap = _capture_copy(kit, d)
    (cap / "mesh.ply").unlink()
    return cap


def _reconstruct_hull(cap, d):
    return _reconstruct(cap, d, "--resolution", "16")


@case("reconstruct", "mask of the wrong size")
def _(kit, d):
    cap = _hull_capture(kit, d)
    mask_file(cap / "masks" / "v01.png", np.ones((8, 8), bool))
    return _reconstruct_hull(cap, d), "v01.png"


@case("reconstruct", "mask zero-byte")
def _(kit, d):
    cap = _hull_capture(kit, d)
    zero_bytes(cap / "masks" / "v01.png")
    return _reconstruct_hull(cap, d), "v01.png"


@case("reconstruct", "masks empty (all background)")
def _(kit, d):
    cap = _hull_capture(kit, d)
    for k in range(2):
        mask_file(cap / "masks" / f"v0{k}.png", np.zeros((Kit.SIZE, Kit.SIZE), bool))
    return _reconstruct_hull(cap, d), "mask"


@case("reconstruct", "mask missing for one image")
def _(kit, d):
    cap = _capture_copy(kit, d)
    (cap / "masks" / "v01.png").unlink()
    return _reconstruct(cap, d), "v01"


# reconstruct reads the model for SfM's result (distortion allowed); names must match images/
RECONSTRUCT_TOKENS = {"non-pinhole (OPENCV)": "images", "image name ../": "images"}

for _name in ("unknown camera id", "non-pinhole (OPENCV)", "image name ../", "truncated cameras line"):
    @case("reconstruct", f"sparse {_name}")
    def _(kit, d, name=_name):
        import shutil

        cap = _capture_copy(kit, d)
        shutil.rmtree(cap / "sparse")
        MODELS[name](kit, d)
        (d / "sparse").rename(cap / "sparse")
        return _reconstruct(cap, d), RECONSTRUCT_TOKENS.get(name, "sparse")


for _name in ("vertices, no faces", "zero-byte.obj", "degenerate faces"):
    @case("reconstruct", f"--mesh {_name}")
    def _(kit, d, name=_name):
        cap = _capture_copy(kit, d)
        mesh = MESHES[name](d)
        return _reconstruct(cap, d, "--mesh", str(mesh)), mesh.name


@case("reconstruct", "capture mesh.ply is text")
def _(kit, d):
    cap = _capture_copy(kit, d)
    text_file(cap / "mesh.ply")
    return _reconstruct(cap, d), "mesh.ply"


@case("reconstruct", "--out exists (no --force)")
def _(kit, d):
    (d / "scene").mkdir()
    (d / "scene" / "keep.txt").write_text("mine\n")
    return _reconstruct(kit.capture, d), "scene"


@case("reconstruct", "--out is a file")
def _(kit, d):
    text_file(d / "scene")
    return _reconstruct(kit.capture, d, "--force"), "scene"


@case("reconstruct", "--out under a file")
def _(kit, d):
    text_file(d / "plain")
    return [str(kit.capture), "--out", str(d / "plain" / "scene"), "--texture", "16"], "plain"


for _flag, _value in (("--texture", "0"), ("--faces", "0"), ("--min-registered", "1.5"), ("--resolution", "1"),
                      ("--gbuffer-scale", "-1"), ("--max-features", "0"), ("--threads", "0"),
                      ("--min-views", "nan"), ("--max-image-size", "0")):
    @case("reconstruct", f"{_flag} {_value}")
    def _(kit, d, flag=_flag, value=_value):
        return [str(kit.capture), "--out", str(d / "scene"), flag, value], flag


_register_config_cases("reconstruct", lambda kit, d: _reconstruct(kit.capture, d), "faces", "min_views")


@case("reconstruct", "--config without a capture")
def _(kit, d):
    (d / "c.yaml").write_text("faces: 500\n")
    return ["--config", str(d / "c.yaml"), "--out", str(d / "scene")], "CAPTURE"


@case("reconstruct", "--config capture not a path")
def _(kit, d):
    (d / "c.yaml").write_text("capture: 12\n")
    return ["--config", str(d / "c.yaml"), "--out", str(d / "scene")], "capture"


@case("reconstruct", "--config out-of-range texture")
def _(kit, d):
    import yaml

    (d / "c.yaml").write_text(yaml.safe_dump({"capture": str(kit.capture), "texture": 3}))
    return ["--config", str(d / "c.yaml"), "--out", str(d / "scene")], "--texture"


# intrinsic -----------------------------------------------------------------------------------


def _intrinsic(image, d, *extra):
    return [str(image), "--out", str(d / "out"), "--set", "iterations=2", *extra]


for _name, _make in PHOTOS.items():
    @case("intrinsic", f"image {_name}")
    def _(kit, d, make=_make):
        path = make(kit, d)
        return _intrinsic(path, d), path.name


@case("intrinsic", "image with negative pixels")
def _(kit, d):
    path = image_file(d / "neg.exr", poisoned(kit.views[0][0], -0.5))
    return _intrinsic(path, d), "neg.exr"


def _photo(kit, d):
    return image_file(d / "photo.exr", kit.views[0][0])


@case("intrinsic", "mask missing")
def _(kit, d):
    return _intrinsic(_photo(kit, d), d, "--mask", str(d / "nomask.png")), "nomask.png"


@case("intrinsic", "mask empty")
def _(kit, d):
    mask = mask_file(d / "mask.png", np.zeros((Kit.SIZE, Kit.SIZE), bool))
    return _intrinsic(_photo(kit, d), d, "--mask", str(mask)), "mask.png"


@case("intrinsic", "mask of the wrong size")
def _(kit, d):
    mask = mask_file(d / "mask.png", np.ones((5, 7), bool))
    return _intrinsic(_photo(kit, d), d, "--mask", str(mask)), "mask.png"


@case("intrinsic", "mask zero-byte")
def _(kit, d):
    return _intrinsic(_photo(kit, d), d, "--mask", str(zero_bytes(d / "mask.png"))), "mask.png"


_register_config_cases("intrinsic", lambda kit, d: [str(_photo(kit, d)), "--out", str(d / "out")],
                       "iterations", "max_size")


@case("intrinsic", "--out is a file")
def _(kit, d):
    text_file(d / "out")
    return _intrinsic(_photo(kit, d), d), "out"


# train ---------------------------------------------------------------------------------------

TRAIN_FAST = ["light.levels=1", "data.texture_resolution=16", "material.alphas=[0.3]", "light.peaks=0",
              "iterations=1", "refine.steps=2"]


def _train(cap, d, *extra):
    return [str(cap), "--out", str(d / "run"), *extra, "--set", *TRAIN_FAST]


_register_config_cases("train", lambda kit, d: [str(kit.capture), "--out", str(d / "run")], "iterations",
                       "refine.lr")


@case("train", "capture missing")
def _(kit, d):
    return _train(d / "nowhere", d), "nowhere"


@case("train", "capture without images")
def _(kit, d):
    (d / "cap" / "images").mkdir(parents=True)
    return _train(d / "cap", d), "images"


for _name in ("zero-byte.exr", "nan-pixels.exr", "inf-pixels.exr", "truncated.exr", "text-named.png",
              "png-header-only"):
    @case("train", f"image {_name}")
    def _(kit, d, name=_name):
        cap = _capture_copy(kit, d)
        bad = PHOTOS[name](kit, d / "bad")
        for old in (cap / "images").glob("v01.*"):
            old.unlink()
        target = cap / "images" / f"v01{bad.suffix}"
        bad.rename(target)
        return _train(cap, d), target.name


@case("train", "image of another size than its camera")
def _(kit, d):
    cap = _capture_copy(kit, d)
    image_file(cap / "images" / "v01.exr", np.ones((12, 20, 3), np.float32))
    return _train(cap, d), "v01"


@case("train", "mask of the wrong size")
def _(kit, d):
    cap = _capture_copy(kit, d)
    mask_file(cap / "masks" / "v01.png", np.ones((8, 8), bool))
    return _train(cap, d), "v01.png"


@case("train", "mask empty")
def _(kit, d):
    cap = _capture_copy(kit, d)
    for k in range(2):
        mask_file(cap / "masks" / f"v0{k}.png", np.zeros((Kit.SIZE, Kit.SIZE), bool))
    return _train(cap, d), "mask"


for _name in ("unknown camera id", "non-pinhole (OPENCV)", "image name ../", "truncated cameras line"):
    @case("train", f"sparse {_name}")
    def _(kit, d, name=_name):
        import shutil

        cap = _capture_copy(kit, d)
        shutil.rmtree(cap / "sparse")
        MODELS[name](kit, d)
        (d / "sparse").rename(cap / "sparse")
        return _train(cap, d), MODEL_TOKENS.get(name, "sparse")


@case("train", "capture mesh without faces")
def _(kit, d):
    cap = _capture_copy(kit, d)
    (cap / "mesh.ply").unlink()
    obj_file(cap / "mesh.obj", [(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    return _train(cap, d), "mesh.obj"


@case("train", "capture mesh.ply zero-byte")
def _(kit, d):
    cap = _capture_copy(kit, d)
    zero_bytes(cap / "mesh.ply")
    return _train(cap, d), "mesh.ply"


@case("train", "--out exists (no --force/--resume)")
def _(kit, d):
    (d / "run").mkdir()
    (d / "run" / "keep.txt").write_text("mine\n")
    return _train(kit.capture, d), "run"


@case("train", "--out is a file")
def _(kit, d):
    text_file(d / "run")
    return _train(kit.capture, d), "run"


@case("train", "--scene missing")
def _(kit, d):
    return _train(kit.capture, d, "--scene", str(d / "scene")), "scene"


for _key, _value in (("iterations", "0"), ("iterations", "-1"), ("refine.lr", "nan"), ("light.levels", "99"),
                     ("data.texture_resolution", "0"), ("material.alphas", "[0]"), ("material.alphas", "[]"),
                     ("checkpoint_every", "0")):
    @case("train", f"{_key}={_value}")
    def _(kit, d, key=_key, value=_value):
        return [*_train(kit.capture, d), f"{key}={value}"], key.split(".")[-1]


# relight -------------------------------------------------------------------------------------


def _relight(kit, d, run=None, light=None, cameras=None, *extra):
    return [str(run or kit.run), "--light", str(light or kit.light), "--cameras", str(cameras or kit.cameras),
            "--out", str(d / "out"), "--quality", "draft", *extra]


def _broken_run(what: str):
    def make(kit, d):
        run = kit.copy("run", d / "run")
        if what == "no materials":
            (run / "materials" / "materials.safetensors").unlink()
        elif what == "materials zero-byte":
            zero_bytes(run / "materials" / "materials.safetensors")
        elif what == "materials truncated":
            truncated(run / "materials" / "materials.safetensors", run / "materials" / "materials.safetensors", 0.5)
        elif what == "materials text":
            text_file(run / "materials" / "materials.safetensors")
        elif what == "light.json malformed":
            light_json(run / "light" / "light.json", None, raw="{")
        elif what == "light.json zero axis":
            light_json(run / "light" / "light.json", [{"axis": [0, 0, 0], "sharpness": 2, "amplitude": [1, 1, 1]}])
        elif what == "no scene":
            import shutil

            shutil.rmtree(run / "scene")
        elif what == "scene mesh zero-byte":
            for mesh in (run / "scene").glob("mesh.*"):
                zero_bytes(mesh)
        elif what == "empty folder":
            import shutil

            shutil.rmtree(run)
            run.mkdir()
        return run
    return make


RUNS = {w: _broken_run(w) for w in ("no materials", "materials zero-byte", "materials truncated", "materials text",
                                     "light.json malformed", "light.json zero axis", "no scene",
                                     "scene mesh zero-byte", "empty folder")}
RUN_TOKENS = {"no materials": "materials", "materials zero-byte": "materials", "materials truncated": "materials",
              "materials text": "materials", "light.json malformed": "light.json",
              "light.json zero axis": "light.json", "no scene": "scene", "scene mesh zero-byte": "mesh",
              "empty folder": "run"}

for _name, _make in RUNS.items():
    @case("relight", f"run {_name}")
    def _(kit, d, make=_make, name=_name):
        return _relight(kit, d, run=make(kit, d)), RUN_TOKENS[name]


@case("relight", "run missing")
def _(kit, d):
    return _relight(kit, d, run=d / "nope"), "nope"


for _name, _make in LIGHTS.items():
    @case("relight", f"light.json {_name}")
    def _(kit, d, make=_make):
        return _relight(kit, d, light=make(d)), "l.json"

for _name in ("zero-byte.exr", "nan-pixels.exr", "text-named.png", "truncated.hdr"):
    @case("relight", f"light map {_name}")
    def _(kit, d, name=_name):
        path = MAPS[name](kit, d)
        return _relight(kit, d, light=path), path.name

for _name in ("missing folder", "unknown camera id", "non-pinhole (OPENCV)", "image name ../", "absolute image name",
              "zero-size camera", "non-finite pose"):
    @case("relight", f"cameras {_name}")
    def _(kit, d, name=_name):
        path = MODELS[name](kit, d)
        return _relight(kit, d, cameras=path), MODEL_TOKENS.get(name, path.name)


@case("relight", "--aov unknown")
def _(kit, d):
    return _relight(kit, d, None, None, None, "--aov", "albedo,glow"), "--aov"


@case("relight", "--out is a file")
def _(kit, d):
    text_file(d / "out")
    return _relight(kit, d), "out"


# export --------------------------------------------------------------------------------------


def _export(kit, d, run=None, cameras=None, *extra):
    return [str(run or kit.run), "--cameras", str(cameras or kit.cameras), "--out", str(d / "app"),
            "--env-size", "8x16", "--no-nnls-check", *extra]


for _name in ("no materials", "materials truncated", "light.json malformed", "no scene", "empty folder"):
    @case("export", f"run {_name}")
    def _(kit, d, name=_name):
        return _export(kit, d, run=RUNS[name](kit, d)), RUN_TOKENS[name]


@case("export", "run missing")
def _(kit, d):
    return _export(kit, d, run=d / "nope"), "nope"


for _name in ("missing folder", "unknown camera id", "non-pinhole (OPENCV)", "zero-size camera", "non-finite pose"):
    @case("export", f"cameras {_name}")
    def _(kit, d, name=_name):
        path = MODELS[name](kit, d)
        return _export(kit, d, cameras=path), MODEL_TOKENS.get(name, path.name)


for _flag, _value in (("--env-size", "64"), ("--env-size", "64x64"), ("--env-size", "0x0"), ("--env-size", "axb"),
                      ("--rank", "0"), ("--rank", "-2"), ("--clusters", "0"), ("--levels", "0"), ("--levels", "99"),
                      ("--visibility", "magic")):
    @case("export", f"{_flag} {_value}")
    def _(kit, d, flag=_flag, value=_value):
        return [*_export(kit, d), flag, value], flag


@case("export", "--clusters without --rank")
def _(kit, d):
    return [*_export(kit, d), "--clusters", "2"], "--clusters"


for _name in ("zero-byte.exr", "nan-pixels.exr", "text-named.png", "missing-file"):
    @case("export", f"--probe {_name}")
    def _(kit, d, name=_name):
        path = MAPS[name](kit, d)
        return [*_export(kit, d), "--probe", str(path)], path.name


@case("export", "--out is a file")
def _(kit, d):
    text_file(d / "app")
    return _export(kit, d), "app"


# play ----------------------------------------------------------------------------------------


def _play(kit, d, model=None, *extra, env=True):
    return [str(model or kit.model), *(["--env", str(kit.sky)] if env else []), "--out", str(d / "frames"), *extra]


MODEL_FILES = {
    "missing": lambda d: d / "none.onnx",
    "zero-byte": lambda d: zero_bytes(d / "empty.onnx"),
    "text": lambda d: text_file(d / "notes.onnx"),
    "a folder": lambda d: (d / "dir.onnx").mkdir() or d / "dir.onnx",
}

for _name, _make in MODEL_FILES.items():
    @case("play", f"model {_name}")
    def _(kit, d, make=_make):
        path = make(d)
        return [str(path), "--env", str(kit.sky), "--out", str(d / "frames")], path.name


@case("play", "model truncated")
def _(kit, d):
    path = truncated(kit.model, d / "cut.onnx", 0.5)
    return [str(path), "--env", str(kit.sky), "--out", str(d / "frames")], "cut.onnx"


for _name in ("zero-byte.exr", "text-named.png", "truncated.hdr", "nan-pixels.exr", "png-header-only", "missing-file"):
    @case("play", f"--env {_name}")
    def _(kit, d, name=_name):
        path = MAPS[name](kit, d)
        return [*_play(kit, d, None, env=False), "--env", str(path)], path.name


for _name, _make in (("empty folder", lambda kit, d: (d / "vid").mkdir() or d / "vid"),
                     ("zero-byte mp4", lambda kit, d: zero_bytes(d / "vid.mp4")),
                     ("text mp4", lambda kit, d: text_file(d / "vid.mp4")),
                     ("truncated mp4", lambda kit, d: truncated(
                         mp4_file(d / "full.mp4", [np.full((8, 16, 3), 90, np.uint8)] * 4), d / "vid.mp4", 0.4))):
    @case("play", f"--env-video {_name}")
    def _(kit, d, make=_make):
        path = make(kit, d)
        return [*_play(kit, d, None, env=False), "--env-video", str(path)], path.name


for _flag, _value in (("--frames", "0"), ("--fps", "0"), ("--rotate", "nan"), ("--exposure", "-1"),
                      ("--exposure", "bright"), ("--frame-format", "gif")):
    @case("play", f"{_flag} {_value}")
    def _(kit, d, flag=_flag, value=_value):
        return [*_play(kit, d), flag, value], flag


@case("play", "--out with a video suffix other than .mp4")
def _(kit, d):
    return [str(kit.model), "--env", str(kit.sky), "--out", str(d / "out.avi")], "out.avi"


@case("play", "--out is a file")
def _(kit, d):
    text_file(d / "frames")
    return _play(kit, d), "frames"


# footage -------------------------------------------------------------------------------------


def _footage(kit, d, run=None, source=None, light=None, *extra):
    return [str(run or kit.run), "--input", str(source or kit.frames), "--light", str(light or kit.light),
            "--out", str(d / "out"), "--cameras", str(kit.frame_cameras), "--quality", "draft", *extra]


for _name in ("no materials", "materials truncated", "no scene", "empty folder"):
    @case("footage", f"run {_name}")
    def _(kit, d, name=_name):
        return _footage(kit, d, run=RUNS[name](kit, d)), RUN_TOKENS[name]


@case("footage", "run missing")
def _(kit, d):
    return _footage(kit, d, run=d / "nope"), "nope"


for _name, _make in (("missing", lambda kit, d: d / "none.mp4"),
                     ("empty folder", lambda kit, d: (d / "clip").mkdir() or d / "clip"),
                     ("zero-byte mp4", lambda kit, d: zero_bytes(d / "clip.mp4")),
                     ("text mp4", lambda kit, d: text_file(d / "clip.mp4")),
                     ("truncated mp4", lambda kit, d: truncated(kit.clip, d / "clip.mp4", 0.3)),
                     ("a zero-byte frame", lambda kit, d: zero_bytes(kit.copy("frames", d / "clip") / "00001.png").parent),
                     ("a text frame", lambda kit, d: text_file(kit.copy("frames", d / "clip") / "00001.png").parent),
                     ("frames of mixed sizes", lambda kit, d: (mask_file(kit.copy("frames", d / "clip") / "00001.png",
                                                                          np.ones((10, 12), bool)).parent)),
                     ("EXR and PNG frames mixed", lambda kit, d: image_file(kit.copy("frames", d / "clip") / "00002.exr",
                                                                            kit.views[0][0]).parent),
                     ("NaN EXR frame", lambda kit, d: image_file(d / "clip" / "00000.exr",
                                                                 poisoned(kit.views[0][0], np.nan)).parent)):
    @case("footage", f"--input {_name}", allow=(".out.work",))
    def _(kit, d, make=_make):
        path = make(kit, d)
        return _footage(kit, d, None, path), path.name


for _name, _make in LIGHTS.items():
    if _name in ("no lobes key", "axis of two numbers", "string amplitude"):
        continue

    @case("footage", f"light.json {_name}")
    def _(kit, d, make=_make):
        return _footage(kit, d, light=make(d)), "l.json"


for _name in ("zero-byte.exr", "nan-pixels.exr", "missing-file"):
    @case("footage", f"light map {_name}")
    def _(kit, d, name=_name):
        path = MAPS[name](kit, d)
        return _footage(kit, d, light=path), path.name


for _flag, _value in (("--mode", "blend"), ("--background", "black"), ("--workers", "0"), ("--floor", "0"),
                      ("--max-ratio", "1"), ("--edge", "-1"), ("--smooth", "-1"), ("--floor", "nan"),
                      ("--min-inliers", "0")):
    @case("footage", f"{_flag} {_value}")
    def _(kit, d, flag=_flag, value=_value):
        return [*_footage(kit, d), flag, value], flag


@case("footage", "--out exists and is not empty")
def _(kit, d):
    (d / "out").mkdir()
    (d / "out" / "keep.txt").write_text("mine\n")
    return _footage(kit, d), "out"


@case("footage", "--out with another suffix")
def _(kit, d):
    args = _footage(kit, d)
    args[args.index("--out") + 1] = str(d / "out.avi")
    return args, "out.avi"


for _name in ("unknown camera id", "non-pinhole (OPENCV)", "missing folder"):
    @case("footage", f"--cameras {_name}")
    def _(kit, d, name=_name):
        path = MODELS[name](kit, d)
        args = _footage(kit, d)
        args[args.index("--cameras") + 1] = str(path)
        return args, MODEL_TOKENS.get(name, path.name)


# bench ---------------------------------------------------------------------------------------

for _args, _token in ((["no-such-bench"], "no-such-bench"), (["sphere", "--batch", "x"], "--batch"),
                      (["sphere", "--batch", "0"], "--batch"), (["sphere", "--repeats", "0"], "--repeats"),
                      (["reliability", "--only", "no-such-command"], "--only")):
    @case("bench", " ".join(_args))
    def _(kit, d, args=_args, token=_token):
        return [*args, "--out", str(d / "results")] if args[0] != "no-such-bench" else args, token


@case("bench", "--out is a file")
def _(kit, d):
    text_file(d / "results")
    return ["sphere", "--batch", "100", "--repeats", "1", "--out", str(d / "results")], "results"


# an existing output, refused without --force (files.refuse_existing) -------------------------


def _into_kept_folder(name: str, argv: Callable[[Kit, Path], list[str]]):
    """A case maker: `d/name` is a folder holding a file of the user's, then `argv(kit, d)`."""
    def make(kit, d):
        (d / name).mkdir(parents=True)
        (d / name / "keep.txt").write_text("mine\n")
        return argv(kit, d), name
    return make


EXISTING_OUT = {
    "fit-light": lambda kit, d: ([str(kit.sky), "--levels", "1", "--out", str(text_file(d / "light.json"))], "light.json"),
    "fit-light sequence": lambda kit, d: (
        [str(kit.sequence), "--levels", "1", "--out", str(text_file(d / "lights.jsonl"))], "lights.jsonl"),
    "fit-light --preview": lambda kit, d: (
        [str(kit.sky), "--levels", "1", "--out", str(d / "l.json"), "--preview", str(text_file(d / "p.exr"))], "p.exr"),
    "relight": _into_kept_folder("out", _relight),
    "export": _into_kept_folder("app", _export),
    "intrinsic": _into_kept_folder("out", lambda kit, d: _intrinsic(_photo(kit, d), d)),
    "play": _into_kept_folder("frames", _play),
    "play mp4": lambda kit, d: (
        [str(kit.model), "--env", str(kit.sky), "--out", str(text_file(d / "out.mp4"))], "out.mp4"),
    "footage": _into_kept_folder("out", _footage),
}

for _name, _make in EXISTING_OUT.items():
    @case(_name.split()[0], f"--out exists (no --force): {_name}")
    def _(kit, d, make=_make):
        return make(kit, d)


def cases(command: str | None = None, slow: bool | None = None) -> list[Case]:
    """The corpus, optionally of one command and only the slow (or fast) cases."""
    return [c for c in CASES if (command is None or c.command == command) and (slow is None or c.slow == slow)]


COMMANDS_COVERED = ("fit-light", "render", "reconstruct", "intrinsic", "train", "relight", "export", "play",
                    "footage", "bench")


# ---------------------------------------------------------------------------------------------
# faults: a full disk when an output is published (the rerun writes over the first run's
# outputs, so it takes --force)


@dataclass
class Fault:
    """A full disk: `argv(kit, out)` is a valid job writing under `out`; it runs once to make
    the previous outputs, then again with the `nth` publish of the atomic writer failing with
    ENOSPC."""

    command: str
    name: str
    argv: Callable[[Kit, Path], list[str]]
    nth: int = 1


@dataclass
class FaultOutcome:
    command: str
    fault: str
    status: int | None
    lines: list[str]
    crash: str | None
    bytes_lost: int  # bytes of the previous outputs changed or gone
    leftovers: list[str]  # files the failed run added (temporaries)
    injected: bool

    @property
    def survived(self) -> bool:
        return (self.injected and self.crash is None and self.status == 2 and len(self.lines) == 1
                and "No space left" in self.lines[0] and self.bytes_lost == 0 and not self.leftovers)


def _digests(root: Path) -> dict[str, tuple[int, str]]:
    import hashlib

    out = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        data = path.read_bytes()
        out[str(path.relative_to(root))] = (len(data), hashlib.sha256(data).hexdigest())
    return out


@contextlib.contextmanager
def disk_full_after(publishes: int, under: Path) -> Iterator[list[int]]:
    """While active, the atomic writer (`relight.files.atomic_output`) fails with ENOSPC on its
    `publishes`-th publish of a file under `under` (the earlier ones succeed), as a full disk
    fails the write of the temporary file; yields [publishes seen]."""
    import relight.files as files

    real = os.replace
    seen = [0]
    files_code = files.atomic_output.__wrapped__.__code__ if hasattr(files.atomic_output, "__wrapped__") else None

    def replace(src, dst, *args, **kwargs):
        caller = sys._getframe(1).f_code
        if caller is files_code and Path(dst).resolve().is_relative_to(under.resolve()):
            seen[0] += 1
            if seen[0] == publishes:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))
        return real(src, dst, *args, **kwargs)

    os.replace = replace
    try:
        yield seen
    finally:
        os.replace = real


def run_fault(fault: Fault, kit: Kit, scratch: Path) -> FaultOutcome:
    folder = scratch / "faults" / f"{fault.command}-{fault.name}".replace(" ", "_")
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "out"
    argv = [fault.command, *fault.argv(kit, out)]
    status, lines, crash, _ = run_cli(argv, folder)
    if status != 0 or crash:
        raise RuntimeError(f"{fault.command}: the valid job failed ({crash or lines[-1:]})")
    before = _digests(folder)
    with disk_full_after(fault.nth, folder) as seen:
        status, lines, crash, _ = run_cli(argv, folder)
    after = _digests(folder)
    lost = sum(size for name, (size, digest) in before.items() if after.get(name, (0, ""))[1] != digest)
    leftovers = sorted(set(after) - set(before))
    return FaultOutcome(fault.command, fault.name, status, lines, crash, lost, leftovers, seen[0] >= fault.nth)


FAULTS = [
    Fault("fit-light", "disk full writing light.json",
          lambda kit, out: [str(kit.sky), "--levels", "1", "--out", str(out / "light.json"), "--force"]),
    Fault("fit-light", "disk full writing a sequence",
          lambda kit, out: [str(kit.sequence), "--levels", "1", "--out", str(out / "lights.jsonl"), "--force"]),
    Fault("render", "disk full at the second image",
          lambda kit, out: ["--mesh", str(kit.mesh), "--cameras", str(kit.cameras), "--light", str(kit.light),
                            "--out", str(out), "--quality", "draft", "--force"], nth=2),
    Fault("intrinsic", "disk full at the third file",
          lambda kit, out: [str(kit.views_exr), "--out", str(out), "--set", "iterations=2", "--force"], nth=3),
    Fault("relight", "disk full at the first image",
          lambda kit, out: [str(kit.run), "--light", str(kit.light), "--cameras", str(kit.cameras), "--out",
                            str(out), "--quality", "draft", "--force"]),
    Fault("export", "disk full writing relighter.json",
          lambda kit, out: [str(kit.run), "--cameras", str(kit.cameras), "--out", str(out), "--env-size", "8x16",
                            "--no-nnls-check", "--force"], nth=2),
]


# ---------------------------------------------------------------------------------------------
# faults: kill -9 at a random moment, then the same command again


def _subprocess_env() -> dict:
    root = Path(__file__).resolve().parents[2]
    return {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
            "RELIGHT_THREADS": "1"}


def kill_at_random(command: list[str], ready: str, window_s: float, seed: int,
                   watch: Callable[[], None] | None = None) -> bool:
    """Start `relight COMMAND` in a subprocess, wait for its stderr line containing `ready`, then
    SIGKILL its process group at a moment drawn uniformly from the next `window_s` seconds
    (`seed`). `watch()` runs every few milliseconds until then (it asserts what may be visible).
    Returns whether the process was still running when killed."""
    import random
    import signal
    import subprocess
    import threading

    process = subprocess.Popen([sys.executable, "-m", "relight.cli", *command], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=_subprocess_env(), start_new_session=True)
    seen = threading.Event()

    def read():
        for line in process.stderr:
            if ready in line:
                seen.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        if not seen.wait(120):
            raise RuntimeError(f"relight {command[0]} never printed {ready!r}")
        deadline = time.monotonic() + random.Random(seed).uniform(0.05, window_s)
        while time.monotonic() < deadline and process.poll() is None:
            if watch:
                watch()
            time.sleep(0.005)
        killed = process.poll() is None
        if killed:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(30)
        return killed
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(30)
        reader.join(5)


@dataclass
class KillOutcome:
    command: str
    fault: str
    killed: bool
    seed: int
    published_early: bool  # something appeared under the final name before the job was done
    rerun_status: int | None
    equal: bool  # the rerun's outputs equal an uninterrupted run's
    stale: list[str] = field(default_factory=list)  # hidden temporaries the kill left

    @property
    def survived(self) -> bool:
        return self.killed and not self.published_early and self.rerun_status == 0 and self.equal


def sky_sequence(folder: Path, frames: int) -> Path:
    """`frames` HDR maps of 32 × 64 with a sun moving in azimuth."""
    from relight.render.scene import demo_sky

    for k in range(frames):
        image_file(folder / f"{k:03d}.exr", demo_sky(32, sun_azimuth_deg=20.0 * k, sun_radiance=50.0,
                                                     sun_radius_deg=6.0))
    return folder


def _lobes(path: Path) -> list:
    """The fitted lobes per frame of a lights.jsonl (the meta holds timings)."""
    return [{k: v for k, v in json.loads(line).items() if k != "meta"} for line in path.read_text().splitlines()]


def _scene_files(scene: Path) -> dict[str, bytes]:
    """A scene folder's files, scene.json without its timings and paths."""
    files = {}
    for path in sorted(p for p in scene.rglob("*") if p.is_file()):
        data = path.read_bytes()
        if path.name == "scene.json":
            info = {k: v for k, v in json.loads(data).items() if k not in ("time_s", "stage_times", "capture", "out")}
            data = json.dumps(info, sort_keys=True).encode()
        files[str(path.relative_to(scene))] = data
    return files


def _killed_and_rerun(name: str, argv: list[str], out: Path, moment: Callable[[int], tuple[str, float]], seed: int,
                      complete: Callable[[Path], bool], same: Callable[[], bool]) -> KillOutcome:
    """Kill `relight NAME ARGV` at `moment(seed)` = (stderr text to wait for, window in s), up
    to five seeds until it dies before publishing `out`; then run it again in-process."""
    from relight.cli import main

    early = [False]

    def watch():
        if out.exists() and not complete(out):
            early[0] = True

    import shutil

    killed, status, ready = False, None, ""
    for attempt in range(5):  # a loaded machine may finish before the moment drawn
        shutil.rmtree(out.parent, ignore_errors=True)
        ready, window = moment(seed + attempt)
        killed = kill_at_random([name, *argv], ready, window, seed + attempt, watch)
        if killed and not (out.exists() and complete(out)):
            seed += attempt
            break  # killed before the job was done (not after it published, while exiting)
        killed = False
    early[0] = early[0] or (killed and out.exists())
    stale = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
    fault = f"kill -9 after '{ready.strip()}'"
    if not killed:
        return KillOutcome(name, fault, killed, seed, early[0], None, False, stale)
    with quiet_logging(), captured_output():
        status = main([name, *argv])
    after = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
    equal = status == 0 and same() and after == [out.name]  # the rerun leaves only its output
    return KillOutcome(name, fault, killed, seed, early[0], status, equal, stale)


def kill_fit_light_sequence(folder: Path, seed: int) -> KillOutcome:
    """fit-light on a 6-frame sequence (3 levels), killed while it fits a random frame, then run again
    (it resumes from lights.jsonl.partial); the lobes must equal an uninterrupted run's."""
    from relight.cli import main

    frames = sky_sequence(folder / "sky", 6)
    import random

    args = ["--levels", "3", "--peaks", "off"]
    with quiet_logging(), captured_output():
        assert main(["fit-light", str(frames), *args, "--out", str(folder / "full.jsonl")]) == 0
    out = folder / "killed" / "lights.jsonl"
    # the moment: a random frame's line on stderr (its record is written), then up to 0.1 s into the next
    return _killed_and_rerun(
        "fit-light", [str(frames), *args, "--out", str(out)], out,
        lambda s: (f"frame {random.Random(s).randrange(0, 4)} ", 0.1),
        seed, lambda path: len(path.read_text().splitlines()) == 6,
        lambda: _lobes(out) == _lobes(folder / "full.jsonl"))


def kill_reconstruct(kit: Kit, folder: Path, seed: int) -> KillOutcome:
    """reconstruct of the kit's capture by its visual hull (mesh, cleaning, atlas, G-buffers),
    killed at a random moment, then run again; the scene must equal an uninterrupted run's."""
    from relight.cli import main

    capture = kit.copy("capture", folder / "capture")
    (capture / "mesh.ply").unlink()
    import random

    args = ["--resolution", "48", "--faces", "3000", "--texture", "32", "--gbuffer-scale", "1"]
    with quiet_logging(), captured_output():
        assert main(["reconstruct", str(capture), "--out", str(folder / "full"), *args]) == 0
    out = folder / "killed" / "scene"
    # the moment: the start or end line of a random stage on stderr, then up to 0.1 s later
    # (not the last stages: G-buffers of two small views take less than the window)
    stages = ["[sfm] done", "[mesh] visual", "[mesh] done", "[clean] done", "[atlas] xatlas"]
    return _killed_and_rerun(
        "reconstruct", [str(capture), "--out", str(out), *args], out, lambda s: (random.Random(s).choice(stages), 0.1),
        seed, lambda path: (path / "scene.json").is_file(),
        lambda: _scene_files(out) == _scene_files(folder / "full"))


def file_size_limit_fit_light_sequence(folder: Path, limit: int = 100_000) -> KillOutcome:
    """A real write failure while a sequence is appended: fit-light in a subprocess under
    RLIMIT_FSIZE (EFBIG, as a full disk fails an append; about two and a half frames fit),
    then the same command without the limit. Survived when the limited run printed one clear
    line with status 2, kept some frames, published nothing, and the rerun equals an
    uninterrupted run. (`rerun_status` holds the limited run's status when it was not 2.)"""
    import resource
    import signal
    import subprocess

    from relight.cli import main

    frames = sky_sequence(folder / "sky", 6)
    args = ["--levels", "3", "--peaks", "off"]
    out = folder / "limited" / "lights.jsonl"

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = subprocess.run([sys.executable, "-m", "relight.cli", "fit-light", str(frames), *args, "--out", str(out)],
                          preexec_fn=limited, capture_output=True, text=True, env=_subprocess_env(), timeout=300)
    errors = [line for line in done.stderr.splitlines() if "error" in line.lower() or "Traceback" in line]
    partial = out.with_name(out.name + ".partial")
    kept = len(partial.read_text().splitlines()) - 1 if partial.exists() else 0  # the last line is cut
    clean = done.returncode == 2 and len(errors) == 1 and "File too large" in errors[0] and kept >= 1
    published = out.exists()
    with quiet_logging(), captured_output():
        status = main(["fit-light", str(frames), *args, "--out", str(out)])
        full = main(["fit-light", str(frames), *args, "--out", str(folder / "full.jsonl")])
    equal = status == 0 and full == 0 and _lobes(out) == _lobes(folder / "full.jsonl")
    return KillOutcome("fit-light", f"file-size limit {limit} B while appending a sequence ({kept} frames kept)",
                       clean, 0, published, status if clean else done.returncode, equal)


# ---------------------------------------------------------------------------------------------
# the benchmark


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", action="append", default=None, metavar="COMMAND",
                        help=f"only this command's cases and faults (repeat; one of {', '.join(COMMANDS_COVERED)})")
    parser.add_argument("--no-faults", action="store_true", help="bad input only")


def summary_rows(outcomes: list[Outcome]) -> list[dict]:
    rows = []
    for command in COMMANDS_COVERED:
        mine = [o for o in outcomes if o.command == command]
        if not mine:
            continue
        rows.append({
            "command": command, "cases": len(mine), "clean": sum(o.clean for o in mine),
            "crashes": sum(o.crash is not None for o in mine),
            "wrong_status": sum(o.crash is None and o.status != 2 for o in mine),
            "not_one_line": sum(o.crash is None and len(o.lines) != 1 for o in mine),
            "unnamed": sum(o.crash is None and o.status == 2 and len(o.lines) == 1 and not o.named for o in mine),
            "left_files": sum(bool(o.left) for o in mine),
        })
    return rows


def run(args: argparse.Namespace) -> dict:
    import shutil

    import torch

    from relight.errors import UserError
    from relight.report import machine, machine_line, write_results

    only = args.only or list(COMMANDS_COVERED)
    unknown = sorted(set(only) - set(COMMANDS_COVERED))
    if unknown:
        raise UserError(f"--only: unknown command {unknown[0]!r} (expected some of {', '.join(COMMANDS_COVERED)})")
    torch.set_num_threads(1)
    load_start = os.getloadavg()
    start = time.perf_counter()
    scratch = Path(tempfile.mkdtemp(prefix="relight-reliability-"))
    try:
        kit = Kit(scratch)
        outcomes = []
        for c in CASES:
            if c.command in only and not (c.command == "bench" and "reliability" in c.name):
                outcomes.append(run_case(c, kit, scratch))
                log.info("%s %s", "clean" if outcomes[-1].clean else "NOT CLEAN", c.id)
        faults = [] if args.no_faults else [run_fault(f, kit, scratch) for f in FAULTS if f.command in only]
        seed = int.from_bytes(os.urandom(2), "little")
        kills = []
        if not args.no_faults and "fit-light" in only:
            kills.append(kill_fit_light_sequence(scratch / "kill-fit-light", seed))
        if not args.no_faults and "reconstruct" in only:
            kills.append(kill_reconstruct(kit, scratch / "kill-reconstruct", seed))
        if not args.no_faults and "fit-light" in only:
            kills.append(file_size_limit_fit_light_sequence(scratch / "limit-fit-light"))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    rows = summary_rows(outcomes)
    failures = [{"case": f"{o.command}: {o.case}", "problems": o.problems} for o in outcomes if not o.clean]
    def scrub(text):
        return text.replace(str(scratch), "SCRATCH") if text else text

    for f in failures:
        f["problems"] = [scrub(p) for p in f["problems"]]
    fault_rows = [{"command": f.command, "fault": f.fault, "injected": f.injected, "survived": f.survived,
                   "status": f.status, "message": scrub(f.lines[-1] if f.lines else f.crash),
                   "bytes_lost": f.bytes_lost, "leftovers": f.leftovers} for f in faults]
    fault_rows += [{"command": k.command, "fault": k.fault, "injected": k.killed, "survived": k.survived,
                    "status": k.rerun_status, "message": f"{f'seed {k.seed}; ' if k.seed else ''}rerun "
                    f"{'equals' if k.equal else 'DIFFERS FROM'} an uninterrupted run"
                    f"{'; PUBLISHED EARLY' if k.published_early else ''}"
                    f"{'; the kill left ' + ', '.join(k.stale) + ' (gone after the rerun)' if k.stale else ''}",
                    "bytes_lost": 0 if k.equal else None, "leftovers": k.stale} for k in kills]
    load_end = os.getloadavg()
    result = {
        "rows": rows, "failures": failures, "faults": fault_rows,
        "cases": len(outcomes), "clean": sum(o.clean for o in outcomes),
        "faults_injected": sum(f["injected"] for f in fault_rows),
        "faults_survived": sum(f["survived"] for f in fault_rows),
        "bytes_lost": sum(f["bytes_lost"] or 0 for f in fault_rows),
        "time_s": time.perf_counter() - start, "machine": machine(), "load_start": load_start, "load_end": load_end,
    }
    lines = ["# Reliability: bad input and faults", "",
             "Every command over a corpus of bad input made in a scratch folder (`relight.bench.reliability`); a case "
             "is clean when it exits with status 2, prints exactly one line naming the file or key (progress "
             "logging aside), raises nothing past the CLI and changes nothing on disk.", "",
             "| command | cases | clean | crashes | wrong status | not one line | unnamed | left files |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['command']} | {r['cases']} | {r['clean']} | {r['crashes']} | {r['wrong_status']} | "
              f"{r['not_one_line']} | {r['unnamed']} | {r['left_files']} |" for r in rows]
    lines += ["", f"{result['clean']} of {result['cases']} cases clean."]
    if failures:
        lines += ["", "Not clean:", ""] + [f"- {f['case']}: {'; '.join(f['problems'])}" for f in failures]
    if fault_rows:
        lines += ["", "Faults: a full disk — the atomic writer's n-th publish fails with ENOSPC after a successful "
                  "run into the same output (the previous outputs, which must stay byte-identical) —, and kill -9 at a "
                  "random moment of a subprocess, then the same command again.", "",
                  "| command | fault | injected | survived | bytes lost | message |", "|---|---|---|---|---:|---|"]
        lines += [f"| {f['command']} | {f['fault']} | {f['injected']} | {f['survived']} | {f['bytes_lost']} | "
                  f"{(f['message'] or '').replace('|', '/')[:140]} |" for f in fault_rows]
        lines += ["", f"{result['faults_survived']} of {len(fault_rows)} faults survived, "
                  f"{result['bytes_lost']} bytes lost."]
    lines += ["", f"{machine_line(result['machine'], load_end, load_start, threads=1)}. "
              f"Total {result['time_s']:.0f} s.", ""]
    table = "\n".join(lines)
    result["table"] = table
    result["written"] = write_results(args.out, "reliability", {k: v for k, v in result.items() if k != "table"}, table)
    return result

