"""HDR video → one SRBF light per frame (`lights.jsonl`), warm-started, resumable.

Input: a folder of frames (`.exr`, `.hdr`, or LDR `.png`/`.jpg`, sRGB-decoded; in name order)
or a video file read with OpenCV's `VideoCapture` (its 8-bit frames are sRGB-decoded to
linear: the codecs OpenCV reads carry no HDR). Every frame must be a 2:1 lat-long map.

Output: `lights.jsonl`, one line per frame in order, each the light.json structure plus the
frame: `{"frame": i, "name": ..., "lobes": [...], "meta": {..., "time_s", "irradiance_change"}}`.

Warm start: frame i's joint refinement starts from frame i−1's amplitudes (`fit(warm_start=)`),
skipping the coarse-to-fine pass. The NNLS converges (Jacobi-scaled FISTA, `fit.nnls`), so a
warm and a cold fit of a frame land on the same optimum: no drift and no flicker from the
starting point. `irradiance_change` measures the coherence: the mean relative change of
diffuse irradiance (error (b) of `fit.errors`, 256 normals) from the previous frame's light;
on a static scene it is the flicker.

Resumable and atomic: lines are appended to `<out>.partial` and flushed frame by frame; an
interrupted run leaves it, and the next run with the same options skips the frames it holds
(a line cut short by the interruption is dropped) and warm-starts from its last light. The
finished file is renamed to `<out>`, so `lights.jsonl` is never incomplete; running again on
a folder that has grown fits only the new frames.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from relight.errors import UserError
from relight.lighting import envmap, fit

log = logging.getLogger(__name__)

__all__ = ["VIDEO_SUFFIXES", "fit_sequence", "frames", "irradiance_change", "is_sequence"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
# Irradiance is smooth: a 32 × 64 rendering of both lights measures its change exactly enough.
_CHANGE_GRID = (32, 64)


def is_sequence(path: str | os.PathLike) -> bool:
    """Whether `path` names a sequence (a folder or a video file) rather than one map."""
    path = Path(path)
    return path.is_dir() or path.suffix.lower() in VIDEO_SUFFIXES


def frames(
    path: str | os.PathLike, skip: int = 0, nonfinite: str = "error"
) -> Iterator[tuple[int, str, np.ndarray]]:
    """Yield `(index, name, map)` for the frames of a folder or video, from frame `skip` on.

    Maps are float32 `[H, W, 3]` linear RGB (`envmap.read`; video frames sRGB-decoded). The
    skipped frames are not decoded (a video's are only grabbed).
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(
            p for p in path.iterdir() if p.suffix.lower() in envmap.HDR_SUFFIXES + envmap.LDR_SUFFIXES
        )
        if not files:
            raise UserError(f"{path}: no frames (.exr, .hdr, .png, .jpg) in this folder")
        for index, file in enumerate(files[skip:], start=skip):
            yield index, file.name, envmap.read(file, nonfinite)
        return
    import cv2

    if not path.is_file():
        raise UserError(f"{path}: no such file")
    from relight.files import native_output_held

    with native_output_held():  # FFmpeg prints its own decoder errors
        capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise UserError(f"{path}: unreadable video (OpenCV could not open it)")
        index = 0
        while index < skip:
            if not capture.grab():
                return
            index += 1
        while True:
            with native_output_held():
                ok, frame = capture.read()
            if not ok:
                if index == 0:
                    raise UserError(f"{path}: video has no readable frame")
                return
            rgb = envmap.srgb_to_linear(frame[..., ::-1] / 255.0)
            yield index, f"{path.name}#{index}", envmap.validate(rgb, f"{path} frame {index}", nonfinite)
            index += 1
    finally:
        capture.release()


def irradiance_change(previous: fit.Light, current: fit.Light) -> float:
    """Mean relative change of diffuse irradiance over 256 normals from `previous`."""
    h, w = _CHANGE_GRID
    before, after = fit.render_map(previous, h, w), fit.render_map(current, h, w)
    return fit.errors(before, after, alphas=())["irradiance_rel_err"]


def _completed(partial: Path, done_file: Path) -> list[dict]:
    """The complete lines of an interrupted (`partial`) or finished run, in frame order."""
    source = partial if partial.exists() else done_file if done_file.exists() else None
    if source is None:
        return []
    lines = []
    for number, text in enumerate(source.read_text().splitlines(), start=1):
        try:
            line = json.loads(text)
            fit.from_dict(line, f"{source}:{number}")
        except (ValueError, UserError):
            break  # the line an interruption cut short, and anything after it
        if line.get("frame") != len(lines):
            raise UserError(f"{source}:{number}: expected frame {len(lines)}, got {line.get('frame')!r}")
        lines.append(line)
    return lines


def fit_sequence(
    source: str | os.PathLike,
    out: str | os.PathLike,
    levels: int = 4,
    peaks: str = "auto",
    refine: bool = True,
    nonfinite: str = "error",
    warm: bool = True,
    fresh: bool = False,
) -> dict:
    """Fit every frame of `source` into `out` (lights.jsonl; module notes); returns a summary.

    `warm=False` fits every frame cold (for comparison). `fresh=True` fits from frame 0,
    ignoring the frames an existing `out` or an interrupted run holds (`out` is replaced only
    when the new fit is complete). Progress goes to the log (stderr).
    """
    out = Path(out)
    made = [p for p in (out.parent, *out.parent.parents) if not p.exists()]  # innermost first
    partial = out.with_name(out.name + ".partial")
    done = [] if fresh else _completed(partial, out)
    options = {"levels": levels, "peaks_mode": peaks, "refine": refine}
    if done and any(done[0]["meta"].get(k) != v for k, v in options.items()):
        held = {k: done[0]["meta"].get(k) for k in options}
        raise UserError(f"{out}: its frames were fitted with {held}, not {options}; remove it or match them")
    from relight.files import atomic_write_text

    # Rewrite the kept lines (dropping a cut-short one) before appending to them.
    atomic_write_text(partial, "".join(json.dumps(line, allow_nan=False) + "\n" for line in done))
    previous = fit.from_dict(done[-1], str(partial)) if done else None
    times, changes, total = [], [], len(done)
    start = time.perf_counter()
    try:
        with partial.open("a") as handle:
            for index, name, image in frames(source, skip=len(done), nonfinite=nonfinite):
                light = fit.fit(
                    torch.from_numpy(image), levels=levels, peaks=peaks, refine=refine,
                    warm_start=previous if warm else None,
                )
                change = None if previous is None else irradiance_change(previous, light)
                light.meta.update(source=name, irradiance_change=change)
                record = {"frame": index, "name": name, **fit.to_dict(light)}
                handle.write(json.dumps(record, allow_nan=False) + "\n")
                handle.flush()
                times.append(light.meta["time_s"])
                if change is not None:
                    changes.append(change)
                total = index + 1
                log.info(
                    "frame %d (%s): %d lobes, %d peaks, %.2f s%s", index, name, len(light),
                    len(light.meta["peaks"]), light.meta["time_s"],
                    "" if change is None else f", irradiance change {100 * change:.3f} %",
                )
                previous = light
    except OSError as error:  # a full disk while appending: the frames done stay for a rerun
        from relight.files import WRITE_ERRNOS

        if error.errno not in WRITE_ERRNOS:
            raise
        raise UserError(f"{partial}: cannot write ({error.strerror}); {total} frames kept, run again to resume") from None
    except UserError:
        if total == 0:  # a bad source: leave nothing behind
            partial.unlink()
            for folder in made:
                with contextlib.suppress(OSError):
                    folder.rmdir()
        raise
    os.replace(partial, out)
    return {
        "frames": total,
        "fitted": len(times),
        "skipped": total - len(times),
        "time_s": time.perf_counter() - start,
        "frame_time_s_mean": float(np.mean(times)) if times else None,
        "frame_time_s_max": max(times) if times else None,
        "irradiance_change_mean": float(np.mean(changes)) if changes else None,
        "irradiance_change_max": max(changes) if changes else None,
        "warm_start": warm,
        "out": str(out),
    }
