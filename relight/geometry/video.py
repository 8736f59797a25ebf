"""Frames for structure from motion from a video clip (PyAV decoding).

A handheld clip has far more frames than SfM needs, many of them motion-blurred and, where the
camera paused, many alike. `extract_frames` keeps about `rate` frames per second of video:

- the clip is cut into windows of `fps / rate` frames; from each window the sharpest frame is
  kept, sharpness being the variance of the Laplacian of the grey frame at ≤ 640 px;
- a kept frame is dropped as blurred when its sharpness is under `blur` × the median
  sharpness of the kept frames (a window where the camera whipped);
- a kept frame is dropped as a near-duplicate when its 64-pixel-wide grey thumbnail differs
  from the last frame kept by less than `duplicate` (mean absolute difference, 0–1 scale):
  the camera did not move.

Frames are written as `images/<frame index, 5 digits>.jpg` (JPEG quality 95), so name order is
time order (what sequential matching needs). Phone clips' rotation metadata is applied when
PyAV reports it (`frame.rotation`), so frames come out upright.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relight.errors import UserError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v")


@dataclass
class FrameSelection:
    """What `extract_frames` did: `names` written (in time order), `decoded` frame count, the
    video `fps`, and the frame indices dropped as `blurred` and as `duplicates`."""

    names: list[str]
    decoded: int
    fps: float
    blurred: list[int] = field(default_factory=list)
    duplicates: list[int] = field(default_factory=list)
    sharpness: dict[int, float] = field(default_factory=dict)

    def stats(self) -> dict:
        return {"video_frames": self.decoded, "video_fps": self.fps, "frames_extracted": len(self.names),
                "frames_blurred": len(self.blurred), "frames_duplicate": len(self.duplicates)}


def is_video(path: str | Path) -> bool:
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian of a grey uint8 image (higher = sharper)."""
    import cv2

    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _thumbnail(grey: np.ndarray) -> np.ndarray:
    import cv2

    h, w = grey.shape
    return cv2.resize(grey, (64, max(1, round(64 * h / w))), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _decode(path: Path):
    """(index, BGR uint8 [H, W, 3]) for every frame, upright."""
    import av
    import cv2

    try:
        container = av.open(str(path))
    except Exception as error:  # PyAV raises av.error.* (OSError/ValueError subclasses)
        raise UserError(f"{path}: unreadable video ({error})") from None
    with container:
        if not container.streams.video:
            raise UserError(f"{path}: no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        yield float(stream.average_rate or stream.base_rate or 30)
        try:
            for k, frame in enumerate(container.decode(stream)):
                image = frame.to_ndarray(format="bgr24")
                turn = int(getattr(frame, "rotation", 0) or 0) % 360
                if turn:  # rotation: degrees counter-clockwise to display the frame upright
                    image = cv2.rotate(image, {90: cv2.ROTATE_90_COUNTERCLOCKWISE, 180: cv2.ROTATE_180,
                                               270: cv2.ROTATE_90_CLOCKWISE}[turn])
                yield k, image
        except av.error.FFmpegError as error:
            raise UserError(f"{path}: video decoding failed ({error})") from None


def extract_frames(video: str | Path, folder: str | Path, rate: float = 2.0, max_frames: int = 150,
                   blur: float = 0.35, duplicate: float = 0.01, progress=None) -> FrameSelection:
    """Write the selected frames of `video` to `folder/images/` (module notes). `rate`: frames
    per second of video to keep (before the drops); `max_frames`: the rate is lowered so that
    at most this many are kept (ValueError unless rate > 0 and max_frames ≥ 3). UserError
    when fewer than 3 frames survive."""
    import cv2

    video = Path(video)
    if rate <= 0 or max_frames < 3:
        raise ValueError(f"frame selection: rate {rate} and max_frames {max_frames} must be > 0 and ≥ 3")
    frames = _decode(video)
    fps = next(frames)
    count = _frame_count(video)
    window = max(1, round(fps / rate))
    if count and count / window > max_frames:
        window = int(np.ceil(count / max_frames))
    images = Path(folder) / "images"
    images.mkdir(parents=True, exist_ok=True)
    best: tuple[float, int, np.ndarray] | None = None
    chosen: list[tuple[int, float, np.ndarray]] = []  # (index, sharpness, frame)
    decoded = 0
    for k, image in frames:
        decoded += 1
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = min(1.0, 640 / max(grey.shape))
        small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey
        score = sharpness(small)
        if best is None or score > best[0]:
            best = (score, k, image)
        if (k + 1) % window == 0:
            chosen.append((best[1], best[0], best[2]))
            best = None
        if progress and decoded % 100 == 0:
            progress(f"{decoded} frames decoded, {len(chosen)} chosen")
    if best is not None:
        chosen.append((best[1], best[0], best[2]))
    if decoded == 0:
        raise UserError(f"{video}: the video has no frames")
    selection = FrameSelection(names=[], decoded=decoded, fps=fps, sharpness={k: s for k, s, _ in chosen})
    median = float(np.median([s for _, s, _ in chosen]))
    last = None
    for k, score, image in chosen:
        if score < blur * median:
            selection.blurred.append(k)
            continue
        thumb = _thumbnail(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        if last is not None and float(np.abs(thumb - last).mean()) < duplicate:
            selection.duplicates.append(k)
            continue
        last = thumb
        name = f"{k:05d}.jpg"
        if not cv2.imwrite(str(images / name), image, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise UserError(f"{images / name}: cannot write frame")
        selection.names.append(name)
    if len(selection.names) < 3:
        raise UserError(f"{video}: only {len(selection.names)} usable frames of {decoded} "
                        f"({len(selection.blurred)} blurred, {len(selection.duplicates)} near-duplicates)")
    return selection


def _frame_count(video: Path) -> int:
    """Frames in the first video stream (from the container, 0 when it does not say)."""
    import av

    with av.open(str(video)) as container:
        return int(container.streams.video[0].frames or 0)


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 10.0, crf: int = 12) -> None:
    """Encode BGR uint8 frames [H, W, 3] (even sizes) as H.264 (yuv420p, CRF `crf`) with PyAV:
    a clip as a camera gives it, for tests and benchmarks."""
    import fractions

    import av

    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fractions.Fraction(fps).limit_denominator(1001))
        stream.pix_fmt = "yuv420p"
        stream.height, stream.width = frames[0].shape[:2]
        stream.options = {"crf": str(crf)}
        for pixels in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels), format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
