"""Footage in and out: a video file (decoded by PyAV) or a folder of frames, and the relit
result as H.264 MP4 (PyAV) or a folder of PNG / EXR frames.

A frame is float32 `[H, W, 3]` linear RGB. LDR sources (8-bit video, PNG/JPEG) are
sRGB-decoded (`Source.ldr` is True) and their results sRGB-encoded back to 8 bits; EXR
frames are linear and stay linear. Frames are named by their stem: the file stem in a
folder, `00000`, `00001`, … in a video (the names `--cameras` models use).
"""

from __future__ import annotations

import fractions
import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.colour import linear_to_srgb, srgb_to_linear
from relight.errors import UserError

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v")
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr")
DEFAULT_FPS = fractions.Fraction(30)


# the decoding curve at the 256 codes (float64, rounded to float32 as the formula's result is)
_DECODE8 = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)


def srgb_decode(pixels: np.ndarray) -> np.ndarray:
    """8/16-bit sRGB → linear float32 in [0, 1] (8 bits: a table of the formula's values)."""
    if pixels.dtype == np.uint8:
        return _DECODE8[pixels]
    scale = 65535.0 if pixels.dtype == np.uint16 else 255.0
    return srgb_to_linear(pixels.astype(np.float64) / scale).astype(np.float32)


def srgb_code(linear: np.ndarray) -> np.ndarray:
    """Linear → 8-bit sRGB by the formula in float64: round(255 · encode(clip(x, 0, 1)))."""
    return np.round(linear_to_srgb(np.asarray(linear, np.float64)) * 255.0).astype(np.uint8)


def encode_thresholds() -> np.ndarray:
    """`[255]` float32: level k + 1 starts at the k-th, the smallest float32 whose `srgb_code`
    is ≥ k + 1 (a bisection over the bit patterns of [0, 1], where the code is monotone)."""
    return _encode_table()[0].view(np.float32)


@functools.cache
def _encode_table() -> tuple[np.ndarray, np.ndarray]:
    """`encode_thresholds`' bit patterns (int32) and the code at the start of each bucket of
    2¹⁵ bit patterns below 1.0f (uint8), as `_kernels.encode8` takes them."""
    levels = np.arange(1, 256)
    lo = np.zeros(255, np.int64)  # code(lo) < level
    hi = np.full(255, np.float32(1.0).view(np.int32), np.int64)  # code(hi) ≥ level
    while (hi - lo > 1).any():
        mid = (lo + hi) // 2
        up = srgb_code(mid.astype(np.int32).view(np.float32)) >= levels
        hi, lo = np.where(up, mid, hi), np.where(up, lo, mid)
    bits = hi.astype(np.int32)
    start = np.searchsorted(bits, np.arange(np.float32(1.0).view(np.int32) >> 15) << 15, "right")
    return bits, start.astype(np.uint8)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear → 8-bit sRGB (clipped to [0, 1] first), uint8: `srgb_code`'s values, for float32
    input by the thresholds (`encode_thresholds`, exact; a compiled loop), else by the formula."""
    linear = np.asarray(linear)
    if linear.dtype != np.float32:
        return srgb_code(linear)
    from relight.footage import _kernels

    bits, start = _encode_table()
    out = np.empty(linear.shape, np.uint8)
    _kernels.encode8(np.ascontiguousarray(linear).reshape(-1).view(np.int32), bits, start, out.reshape(-1))
    return out


@dataclass
class Source:
    """An opened input: `names` (frame stems, in order), `ldr`, `fps` (a Fraction), `size`
    (H, W). `frames()` decodes them in order; a video's audio stream, if any, is `audio`."""

    path: Path
    names: list[str]
    ldr: bool
    fps: fractions.Fraction
    size: tuple[int, int]
    video: bool
    audio: bool = False
    files: list[Path] | None = None

    def frames(self, codes: bool = False, only=None) -> Iterator[tuple[int, np.ndarray]]:
        """(index, linear float32 [H, W, 3]) for every frame in order, or for the indices in
        `only` (the others are not read: a folder's files are skipped, a video is not
        converted there and stops after the last). With `codes`, an LDR frame comes as its
        stored 8/16-bit sRGB codes (uint8/uint16 [H, W, 3], a quarter / half of the float
        frame to hand to a worker); `decoded` turns it into the same float32 values as
        without."""
        wanted = None if only is None else set(only)
        if self.video:
            yield from _decode_video(self.path, self.size, codes, wanted)
            return
        for k, file in enumerate(self.files):
            if wanted is None or k in wanted:
                yield k, _read_frame(file, self.size, codes)


def decoded(image: np.ndarray) -> np.ndarray:
    """A frame of `Source.frames` (either form) as linear float32 [H, W, 3]."""
    return image if image.dtype == np.float32 else srgb_decode(image)


def _read_frame(file: Path, size: tuple[int, int] | None, codes: bool = False) -> np.ndarray:
    from relight.lighting import envmap

    if codes and file.suffix.lower() in (".png", ".jpg", ".jpeg"):
        image = envmap.read_codes(file)
        if image.dtype not in (np.uint8, np.uint16):  # what read_image would decode otherwise
            image = envmap.read_image(file)
    else:
        image = envmap.read_image(file)
    if size is not None and image.shape[:2] != tuple(size):
        raise UserError(f"{file}: frame is {image.shape[1]}×{image.shape[0]}, the first frame {size[1]}×{size[0]}")
    return image


def _decode_video(path: Path, size, codes: bool = False, wanted: set | None = None) -> Iterator[tuple[int, np.ndarray]]:
    import av

    last = None if wanted is None else max(wanted, default=-1)

    try:
        container = av.open(str(path))
    except Exception as error:  # PyAV raises av.error.* (OSError/ValueError subclasses)
        raise UserError(f"{path}: unreadable video ({error})") from None
    with container:
        try:
            for k, frame in enumerate(container.decode(video=0)):
                if wanted is not None:
                    if k > last:
                        break
                    if k not in wanted:
                        continue
                pixels = frame.to_ndarray(format="rgb24")
                if size is not None and pixels.shape[:2] != tuple(size):
                    raise UserError(f"{path}: frame {k} is {pixels.shape[1]}×{pixels.shape[0]}, expected {size[1]}×{size[0]}")
                yield k, pixels if codes else srgb_decode(pixels)
        except av.error.FFmpegError as error:
            raise UserError(f"{path}: video decoding failed ({error})") from None


def open_source(path: str | Path) -> Source:
    """Open a video file or a frame folder (module notes); `UserError` when it holds no frame."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES and not p.name.startswith("."))
        if not files:
            raise UserError(f"{path}: no frames ({', '.join(FRAME_SUFFIXES)}) in this folder")
        kinds = {p.suffix.lower() == ".exr" for p in files}
        if len(kinds) > 1:
            raise UserError(f"{path}: mixes EXR and LDR frames; use one kind")
        first = _read_frame(files[0], None)
        names = [p.stem for p in files]
        if len(set(names)) != len(names):
            raise UserError(f"{path}: two frames share a name stem")
        return Source(path, names, not kinds.pop(), DEFAULT_FPS, first.shape[:2], False, files=files)
    if not path.is_file():
        raise UserError(f"{path}: no such video file or frame folder")
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"{path}: expected a video ({', '.join(VIDEO_SUFFIXES)}) or a frame folder")
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise UserError(f"{path}: no video stream")
            stream = container.streams.video[0]
            fps = stream.average_rate or stream.base_rate or DEFAULT_FPS
            audio = bool(container.streams.audio)
            count = sum(1 for _ in container.demux(stream) if _.size)  # packets: no decoding
            size = (stream.codec_context.height, stream.codec_context.width)
    except av.error.FFmpegError as error:
        raise UserError(f"{path}: unreadable video ({error})") from None
    if count == 0 or 0 in size:
        raise UserError(f"{path}: the video has no frames")
    return Source(path, [f"{k:05d}" for k in range(count)], True, fractions.Fraction(fps), size, True, audio)


class VideoWriter:
    """H.264 (libx264, yuv420p, CRF 18) MP4 of 8-bit sRGB frames `[H, W, 3]` uint8, written
    under a temporary name and renamed by `close()`; `abort()` removes it. Odd sizes are
    padded by one edge row/column (yuv420p needs even sizes). With `audio_from`, that
    video's first audio stream is copied across (remuxed, not re-encoded)."""

    def __init__(self, path: Path, fps: fractions.Fraction, size: tuple[int, int], audio_from: Path | None = None):
        import av

        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
        self.container = av.open(str(self.tmp), mode="w")
        self.stream = self.container.add_stream("libx264", rate=fps)
        self.stream.pix_fmt = "yuv420p"
        self.stream.height, self.stream.width = size[0] + size[0] % 2, size[1] + size[1] % 2
        self.stream.options = {"crf": "18"}
        self.audio_from = audio_from
        self.audio_in = self.audio_out = None
        if audio_from is not None:
            self.audio_in = av.open(str(audio_from))
            self.audio_out = self.container.add_stream_from_template(self.audio_in.streams.audio[0])

    def write(self, pixels: np.ndarray) -> None:
        import av

        h, w = pixels.shape[:2]
        pixels = np.pad(pixels, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        for packet in self.stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels), format="rgb24")):
            self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        if self.audio_in is not None:
            source = self.audio_in.streams.audio[0]
            for packet in self.audio_in.demux(source):
                if packet.dts is None:
                    continue
                packet.stream = self.audio_out
                self.container.mux(packet)
            self.audio_in.close()
        self.container.close()
        self.tmp.replace(self.path)

    def abort(self) -> None:
        for handle in (self.container, self.audio_in):
            if handle is not None:
                try:
                    handle.close()
                except Exception:  # closing a half-written container may fail again; the file goes anyway
                    pass
        self.tmp.unlink(missing_ok=True)


def write_frame(path: Path, image: np.ndarray) -> None:
    """One output frame, atomically: uint8 sRGB [H, W, 3] → PNG, float32 linear → EXR."""
    import cv2

    from relight.files import atomic_output
    from relight.lighting import envmap

    if image.dtype == np.uint8:
        with atomic_output(path) as tmp:
            if not cv2.imwrite(tmp, np.ascontiguousarray(image[..., ::-1])):
                raise UserError(f"{path}: could not write image")
    else:
        envmap.write(path, image)
