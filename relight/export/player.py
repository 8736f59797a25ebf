"""Play an exported relighter with onnxruntime alone — no torch is imported (an app ships the
model with onnxruntime, numpy, OpenCV/OpenEXR for maps and PyAV for video).

`Relighter(path)` wraps one session (graph optimisations on; `threads` intra-op threads);
`relighter(env, rotation)` returns `rgba [V, H, W, 4]` float32 linear for an env map of any
2:1 size (resized to the graph's He × We by `envio.resize`). `play` drives it over frames:
one map turned by `rotate` degrees per frame about +Y, or the frames of an HDR video (a
folder of maps, or a video file decoded by PyAV, 8-bit frames sRGB-decoded to linear), and
writes H.264 MP4 (tone-mapped sRGB, views side by side) or a folder of linear EXR / sRGB PNG
frames. Progress goes to stderr.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from relight.colour import LUMINANCE
from relight.errors import UserError
from relight.export import envio

FPS = 30


def rotation_y(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]], np.float32)


class Relighter:
    """An exported relighter (relighter.onnx; relighter.json beside it when present)."""

    def __init__(self, path: str | Path, threads: int | None = None, providers: list[str] | None = None):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: no such model file")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), options, providers=providers or ["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own Fail/InvalidProtobuf types
            raise UserError(f"{path}: not a loadable ONNX model ({str(error).splitlines()[0]})") from None
        names = [i.name for i in self.session.get_inputs()]
        if names != ["env", "rotation"]:
            raise UserError(f"{path}: not a relighter (inputs {names}, expected ['env', 'rotation'])")
        self.he, self.we = (int(d) for d in self.session.get_inputs()[0].shape[:2])
        self.output_shape = [int(d) for d in self.session.get_outputs()[0].shape]
        meta = path.with_suffix(".json")
        self.info = json.loads(meta.read_text()) if meta.is_file() else {}

    def __call__(self, env: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        """rgba `[V, H, W, 4]` for a linear 2:1 map of any size (resized here) and a rotation."""
        return self.run(envio.resize(env, self.he, self.we), rotation)

    def run(self, env: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        """The session on a map already at He × We."""
        rotation = np.eye(3, dtype=np.float32) if rotation is None else np.asarray(rotation, np.float32)
        return self.session.run(None, {"env": np.ascontiguousarray(env, np.float32), "rotation": rotation})[0]


def _video_frames(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    import av

    try:
        container = av.open(str(path))
    except Exception as error:  # PyAV raises av.error.* (subclasses of OSError/ValueError)
        raise UserError(f"{path}: unreadable video ({error})") from None
    with container:
        for k, frame in enumerate(container.decode(video=0)):
            yield f"{path.stem}_{k:05d}", envio.validate(envio.decode_ldr(frame.to_ndarray(format="rgb24")), str(path))


def env_frames(env: str | None, env_video: str | None, frames: int | None, rotate: float) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, map, rotation) per frame: `env` turned by `rotate`°/frame (`frames`, default 1
    without rotation, else one full turn, at most 360), or the frames of `env_video`."""
    if env is not None:
        image = envio.read(env)
        count = frames or (max(1, min(360, round(360.0 / abs(rotate)))) if rotate else 1)
        for k in range(count):
            yield f"frame_{k:05d}", image, rotation_y(rotate * k)
        return
    source = Path(env_video)
    if source.is_dir():
        paths = sorted(p for p in source.iterdir() if p.suffix.lower() in envio.HDR_SUFFIXES + envio.LDR_SUFFIXES)
        if not paths:
            raise UserError(f"{source}: no .exr/.hdr/.png/.jpg frames")
        items = ((p.stem, envio.read(p)) for p in paths)
    elif source.is_file():
        items = _video_frames(source)
    else:
        raise UserError(f"{source}: no such video file or frame folder")
    for k, (name, image) in enumerate(items):
        if frames is not None and k >= frames:
            return
        yield name, image, rotation_y(rotate * k)


def tile(rgba: np.ndarray) -> np.ndarray:
    """[V, H, W, 4] → [H, V·W, 4], views side by side."""
    return np.concatenate(list(rgba), axis=1)


def write_exr(path: Path, image: np.ndarray) -> None:
    import OpenEXR

    from relight.files import atomic_output

    image = np.ascontiguousarray(image, np.float32)
    with atomic_output(path) as tmp:
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        OpenEXR.File(header, {c: image[..., k].copy() for k, c in enumerate("RGBA"[: image.shape[-1]])}).write(tmp)


class _Progress:
    def __init__(self, total: int | None, stream=sys.stderr):
        self.total, self.stream, self.start = total, stream, time.perf_counter()

    def update(self, done: int) -> None:
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        if self.total:
            filled = int(30 * done / self.total)
            bar = f"[{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total}"
        else:
            bar = f"{done} frames"
        self.stream.write(f"\rplay {bar} {rate:.1f} frames/s")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def play(model: str, out: str, env: str | None = None, env_video: str | None = None, rotate: float = 0.0,
         frames: int | None = None, exposure: str = "auto", frame_format: str = "exr", fps: int = FPS,
         threads: int | None = None, progress: bool = True) -> dict:
    """Relight every frame and write `out` (.mp4: H.264; otherwise a folder of frames).
    `exposure`: a number, or "auto" (the first frame's 99th luminance percentile over the
    covered pixels maps to 0.9, then fixed). Returns a summary with frame times."""
    if (env is None) == (env_video is None):
        raise UserError("play: give exactly one of --env and --env-video")
    if frames is not None and frames < 1:
        raise UserError(f"--frames: must be ≥ 1, got {frames}")
    if not math.isfinite(rotate):
        raise UserError(f"--rotate: must be a finite number of degrees, got {rotate}")
    if fps < 1:
        raise UserError(f"--fps: must be ≥ 1, got {fps}")
    scale = None
    if exposure != "auto":
        try:
            scale = float(exposure)
        except ValueError:
            scale = -1.0
        if not (scale > 0 and math.isfinite(scale)):
            raise UserError(f"--exposure: expected a positive number or 'auto', got {exposure!r}")
    if frame_format not in ("exr", "png"):
        raise UserError(f"--frame-format: expected exr or png, got {frame_format!r}")
    relighter = Relighter(model, threads)
    out_path = Path(out)
    video = out_path.suffix.lower() == ".mp4"
    if out_path.suffix and not video:
        raise UserError(f"{out}: expected an .mp4 file or a folder for frames")
    from relight.files import check_folder

    check_folder(out_path.parent if video else out_path)
    source = env_frames(env, env_video, frames, rotate)
    first = next(source, None)
    if first is None:
        raise UserError(f"{env_video}: the video has no frames")
    total = frames if env_video is not None else (frames or sum(1 for _ in env_frames(env, None, frames, rotate)))
    bar = _Progress(total) if progress else None
    times, written = [], 0
    container = stream = None
    tmp_video = None

    def frames_iter():
        yield first
        yield from source

    try:
        cache = (None, None)  # a map turned over many frames is resized once
        for name, image, R in frames_iter():
            if cache[0] is not image:
                cache = (image, envio.resize(image, relighter.he, relighter.we))
            t = time.perf_counter()
            rgba = relighter.run(cache[1], R)
            times.append(time.perf_counter() - t)
            frame = tile(rgba)
            if scale is None:
                covered = frame[..., 3] > 0
                lum = frame[..., :3] @ np.array(LUMINANCE, np.float32)
                p99 = float(np.percentile(lum[covered], 99)) if covered.any() else 0.0
                scale = 0.9 / p99 if p99 > 0 else 1.0
            if video:
                import av

                if container is None:
                    out_path.parent.mkdir(parents=True, exist_ok=True)
                    tmp_video = out_path.with_name(f".{out_path.stem}.partial.mp4")
                    container = av.open(str(tmp_video), mode="w")
                    stream = container.add_stream("libx264", rate=fps)
                    stream.pix_fmt = "yuv420p"
                    stream.height, stream.width = frame.shape[0] + frame.shape[0] % 2, frame.shape[1] + frame.shape[1] % 2
                    stream.options = {"crf": "18"}
                pixels = envio.tonemap(frame, scale)
                pixels = np.pad(pixels, ((0, pixels.shape[0] % 2), (0, pixels.shape[1] % 2), (0, 0)), mode="edge")
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels), format="rgb24")):
                    container.mux(packet)
            else:
                out_path.mkdir(parents=True, exist_ok=True)
                if frame_format == "exr":
                    write_exr(out_path / f"{written:05d}.exr", frame)
                else:
                    import cv2

                    from relight.files import atomic_output

                    with atomic_output(out_path / f"{written:05d}.png") as tmp:
                        cv2.imwrite(tmp, np.ascontiguousarray(envio.tonemap(frame, scale)[..., ::-1]))
            written += 1
            if bar:
                bar.update(written)
        if container is not None:
            for packet in stream.encode():
                container.mux(packet)
            container.close()
            container = None
            tmp_video.replace(out_path)
    finally:
        if container is not None:
            container.close()
        if tmp_video is not None and tmp_video.exists():
            tmp_video.unlink()
        if bar:
            bar.close()
    steady = times[1:] or times
    return {
        "out": str(out_path),
        "format": "mp4 (H.264, sRGB, tone-mapped)" if video else f"{frame_format} frames",
        "frames": written,
        "views": relighter.output_shape[0],
        "size": relighter.output_shape[1:3],
        "env_size": [relighter.he, relighter.we],
        "exposure": scale,
        "frame_s_median": float(np.median(steady)),
        "frame_s_first": times[0],
        "fps_relight": 1.0 / float(np.median(steady)) if np.median(steady) > 0 else None,
    }
