"""Environment maps without torch, for `relight play` and the graph builder.

Same conventions as `relight.lighting.envmap` (DESIGN.md's lat-long mapping, pixel centres,
float32 linear RGB `[H, W, 3]`), reimplemented with numpy, OpenEXR and OpenCV so that an app
ships onnxruntime without torch. `read` refuses what it cannot trust with a `UserError` naming
the file: missing, unreadable, not 2:1, NaN/Inf; negative values are clamped to 0.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from relight.colour import linear_to_srgb, srgb_to_linear  # noqa: F401 (re-exported)

from relight.errors import UserError

HDR_SUFFIXES = (".exr", ".hdr")
LDR_SUFFIXES = (".png", ".jpg", ".jpeg")


def directions(h: int, w: int) -> np.ndarray:
    """Unit directions `[h, w, 3]` (float64) of the pixel centres: u = (j + ½)/w, v = (i + ½)/h,
    d = (sin θ sin φ, cos θ, −sin θ cos φ) with φ = 2πu, θ = πv (envmap.directions)."""
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    phi, theta = 2.0 * math.pi * u, math.pi * v
    return np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], -1)


def solid_angles(h: int, w: int) -> np.ndarray:
    """Exact pixel solid angles `[h, w]` (float64), Σ = 4π."""
    theta = math.pi * (np.arange(h) + 0.5) / h
    rows = (4.0 * math.pi / w) * np.sin(theta) * math.sin(math.pi / (2 * h))
    return np.repeat(rows[:, None], w, 1)




def validate(image: np.ndarray, name: str) -> np.ndarray:
    if image.ndim != 3 or image.shape[2] != 3:
        raise UserError(f"{name}: expected an RGB image, got shape {tuple(image.shape)}")
    h, w = image.shape[:2]
    if h < 2 or w != 2 * h:
        raise UserError(f"{name}: a lat-long map must be 2:1 (width = 2 × height), got {w}×{h}")
    image = np.asarray(image, np.float32)
    if not np.isfinite(image).all():
        raise UserError(f"{name}: {int((~np.isfinite(image)).sum())} NaN/Inf values")
    return np.maximum(image, 0.0)


def decode_ldr(image: np.ndarray) -> np.ndarray:
    """8/16-bit sRGB → linear float32 (RGB order kept)."""
    scale = 65535.0 if image.dtype == np.uint16 else 255.0 if image.dtype == np.uint8 else 1.0
    image = image.astype(np.float64) / scale
    return (srgb_to_linear(image) if scale != 1.0 else image).astype(np.float32)


def read(path: str | Path) -> np.ndarray:
    """A map file (.exr, .hdr, .png, .jpg) as float32 `[H, W, 3]` linear RGB."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".exr":
        import OpenEXR

        try:
            channels = OpenEXR.File(str(path), separate_channels=True).channels()
        except Exception as error:  # the binding raises ValueError/RuntimeError/OSError alike
            raise UserError(f"{path}: unreadable OpenEXR file ({error})") from None
        if all(c in channels for c in "RGB"):
            planes = [channels[c].pixels for c in "RGB"]
        elif "Y" in channels:
            planes = [channels["Y"].pixels] * 3
        else:
            raise UserError(f"{path}: OpenEXR file has no R, G, B or Y channels")
        image = np.stack([np.asarray(p, np.float32) for p in planes], -1)
    elif suffix in (".hdr",) + LDR_SUFFIXES:
        import cv2

        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if data is None:
            raise UserError(f"{path}: unreadable or truncated image")
        if data.ndim == 2:
            data = np.repeat(data[..., None], 3, -1)
        image = decode_ldr(np.ascontiguousarray(data[..., 2::-1]))
    else:
        raise UserError(f"{path}: unsupported image type {suffix!r} (use .exr, .hdr, .png, .jpg)")
    return validate(image, str(path))


def resize(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """The map at `h × w`: a solid-angle-weighted box filter when the size divides (energy
    exact, as `envmap.downsample`), else OpenCV's area / linear resampling. float32."""
    ih, iw = image.shape[:2]
    if (ih, iw) == (h, w):
        return np.ascontiguousarray(image, np.float32)
    if ih % h == 0 and iw % w == 0 and ih // h == iw // w:
        f = ih // h
        weights = solid_angles(ih, iw)[..., None]
        energy = (image.astype(np.float64) * weights).reshape(h, f, w, f, 3).sum((1, 3))
        return (energy / solid_angles(h, w)[..., None]).astype(np.float32)
    import cv2

    mode = cv2.INTER_AREA if ih >= h else cv2.INTER_LINEAR
    return cv2.resize(image.astype(np.float32), (w, h), interpolation=mode)


def tonemap(rgba: np.ndarray, exposure: float, background: float = 0.0) -> np.ndarray:
    """Linear RGBA `[..., 4]` → 8-bit sRGB `[..., 3]`: rgb × exposure over a grey `background`
    by the coverage alpha, clipped to [0, 1], sRGB-encoded."""
    rgb = rgba[..., :3] * exposure + background * (1.0 - rgba[..., 3:4])
    return np.round(linear_to_srgb(rgb) * 255.0).astype(np.uint8)
