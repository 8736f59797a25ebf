"""Equirectangular (lat-long) environment maps: file I/O, the direction mapping, quadrature.

Mapping (DESIGN.md, Mitsuba 3's `envmap` with identity transform): a unit direction d has
`u = atan2(d.x, −d.z) / 2π (mod 1)` across the width from the left and `v = acos(d.y) / π`
down the height from the top, so +Y is the top row, −Z the left edge and the centre column
looks along +Z. Pixel (i, j) is the cell `u ∈ [j, j+1)/W`, `v ∈ [i, i+1)/H`, sampled at its
centre ((j + ½)/W, (i + ½)/H) — the image convention of DESIGN.md (top-left centre at
(0.5, 0.5)). Its solid angle is exact: `ΔΩ_i = (2π/W)(cos θ_i − cos θ_{i+1})`, Σ ΔΩ = 4π.

Mitsuba agrees on u, v and on the column centres, but its bilinear lookup puts the H rows at
`v = i/(H − 1)` (first and last rows on the poles), not at the row centres used here; the two
differ by at most half a row at the poles and not at all on the equator. `lookup` follows the
row-centre convention, which is the one that matches the per-pixel solid angles; the tests
measure the difference against Mitsuba exactly.

Images are float32 `[H, W, 3]` linear RGB in memory (numpy for I/O, torch for the maths).
Files: OpenEXR (`.exr`, float32 RGB or Y), Radiance (`.hdr`), LDR `.png`/`.jpg` (sRGB-decoded
on read, sRGB-encoded and clipped to [0, 1] on write). Reading refuses what it cannot trust,
with a `UserError` naming the file: unreadable or truncated files, maps that are not 2:1,
and NaN/Inf values (never repaired silently: pass `nonfinite="zero"` to replace them with 0,
which is logged with their count). Negative values (EXR only) are clamped to 0 and logged:
radiance cannot be negative and a negative lobe amplitude has no meaning downstream.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.colour import linear_to_srgb, srgb_to_linear  # noqa: F401 (re-exported)
from relight.errors import UserError
from relight.sphere.directions import normalize

__all__ = [
    "HDR_SUFFIXES",
    "LDR_SUFFIXES",
    "read",
    "write",
    "validate",
    "to_uv",
    "from_uv",
    "directions",
    "solid_angles",
    "lookup",
    "rotate",
    "downsample",
    "srgb_to_linear",
    "linear_to_srgb",
]

log = logging.getLogger(__name__)

HDR_SUFFIXES = (".exr", ".hdr")
LDR_SUFFIXES = (".png", ".jpg", ".jpeg")


def list_maps(folder: str | os.PathLike, limit: int = 0) -> list[Path]:
    """The .hdr/.exr maps of `folder`, sorted by name (the first `limit` if > 0).

    Raises UserError when the folder holds none.
    """
    folder = Path(folder)
    paths = sorted(p for p in folder.glob("*") if p.suffix.lower() in HDR_SUFFIXES)
    if not paths:
        raise UserError(f"{folder}: no .hdr/.exr environment maps")
    return paths[:limit] if limit else paths


# --- colour ---------------------------------------------------------------------------------




# --- files ----------------------------------------------------------------------------------


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    from relight.files import native_output_held

    try:
        with native_output_held():
            channels = OpenEXR.File(str(path), separate_channels=True).channels()
    except Exception as error:  # the binding raises ValueError/RuntimeError/OSError alike
        raise UserError(f"{path}: unreadable OpenEXR file ({error})") from None
    if all(c in channels for c in "RGB"):
        planes = [channels[c].pixels for c in "RGB"]
    elif "Y" in channels:
        planes = [channels["Y"].pixels] * 3
    else:
        raise UserError(f"{path}: OpenEXR file has no R, G, B or Y channels ({sorted(channels)})")
    return np.stack([np.asarray(p, dtype=np.float32) for p in planes], axis=-1)


def _read_cv2(path: Path) -> np.ndarray:
    image = read_codes(path)
    if image.dtype == np.uint8:
        image = srgb_to_linear(image / 255.0)
    elif image.dtype == np.uint16:
        image = srgb_to_linear(image / 65535.0)
    return np.ascontiguousarray(image, dtype=np.float32)


def read_codes(path: str | os.PathLike) -> np.ndarray:
    """An image as OpenCV stores it, RGB `[H, W, 3]` (grey repeated, alpha dropped): the
    8/16-bit sRGB codes of a PNG/JPEG (uint8/uint16), the values of an HDR; `read_image`
    decodes the codes to linear. `UserError` when unreadable."""
    import cv2

    path = Path(path)

    # OpenCV logs its own decoder errors on stderr; the UserError below is the one line we want.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    from relight.files import native_output_held

    try:
        with native_output_held():  # libjpeg/libpng print past OpenCV's log level
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        raise UserError(f"{path}: unreadable or truncated image")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    elif image.shape[2] == 4:
        image = image[..., :3]
    return np.ascontiguousarray(image[..., ::-1])  # OpenCV is BGR


def validate(image: np.ndarray, name: str, nonfinite: str = "error") -> np.ndarray:
    """Check an `[H, W, 3]` map: 2:1 lat-long, finite (or repaired), non-negative.

    `nonfinite="error"` raises on NaN/Inf; `"zero"` replaces them with 0 and logs the count.
    Returns float32 `[H, W, 3]`; `name` (a file name) prefixes every error message.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise UserError(f"{name}: expected an RGB image, got shape {tuple(image.shape)}")
    h, w = image.shape[:2]
    if h < 2 or w != 2 * h:
        raise UserError(f"{name}: a lat-long map must be 2:1 (width = 2 × height), got {w}×{h}")
    image = np.asarray(image, dtype=np.float32)
    bad = ~np.isfinite(image)
    if bad.any():
        count, (row, col, _) = int(bad.sum()), np.argwhere(bad)[0]
        if nonfinite != "zero":
            raise UserError(
                f"{name}: {count} NaN/Inf values (first at row {row}, column {col}); "
                "fix the file or pass nonfinite='zero' to replace them with 0"
            )
        log.warning("%s: replaced %d NaN/Inf values with 0", name, count)
        image = np.where(bad, 0.0, image).astype(np.float32)
    negative = image < 0
    if negative.any():
        log.warning("%s: clamped %d negative values to 0", name, int(negative.sum()))
        image = np.maximum(image, 0.0)
    return image


def _read_any(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".exr":
        return _read_exr(path)
    if suffix == ".hdr" or suffix in LDR_SUFFIXES:
        return _read_cv2(path)
    raise UserError(f"{path}: unsupported image type {suffix!r} (use .exr, .hdr, .png, .jpg)")


def read(path: str | os.PathLike, nonfinite: str = "error") -> Float[np.ndarray, "H W 3"]:
    """Read an environment map as float32 `[H, W, 3]` linear RGB (see the module notes)."""
    path = Path(path)
    return validate(_read_any(path), str(path), nonfinite)


def read_image(path: str | os.PathLike) -> Float[np.ndarray, "H W 3"]:
    """Read any image (a photo, a render) as float32 `[H, W, 3]` linear RGB: EXR/HDR as
    stored, PNG/JPEG sRGB-decoded. NaN/Inf are a `UserError`, negative values are clamped."""
    path = Path(path)
    image = _read_any(path)
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise UserError(f"{path}: expected an RGB image, got shape {tuple(image.shape)}")
    if not np.isfinite(image).all():
        raise UserError(f"{path}: {int((~np.isfinite(image)).sum())} NaN/Inf values")
    return np.maximum(np.asarray(image, np.float32), 0.0)


def write(path: str | os.PathLike, image: np.ndarray | Tensor) -> None:
    """Write `[H, W, 3]` linear RGB to .exr (float32), .hdr or .png/.jpg (sRGB, 16/8 bit);
    .exr also takes `[H, W, 4]` linear RGBA (alpha: coverage).

    The file appears atomically (written under a temporary name, then renamed).
    """
    from relight.files import atomic_output

    path = Path(path)
    if isinstance(image, Tensor):
        image = image.detach().cpu().numpy()
    image = np.ascontiguousarray(image, dtype=np.float32)
    suffix = path.suffix.lower()
    if suffix not in HDR_SUFFIXES + LDR_SUFFIXES:
        raise UserError(f"{path}: unsupported image type {suffix!r} (use .exr, .hdr, .png, .jpg)")
    channels = "RGBA" if suffix == ".exr" else "RGB"
    if image.ndim != 3 or image.shape[-1] not in (3, len(channels)):
        raise ValueError(f"{path}: expected [H, W, 3] (or [H, W, 4] for .exr), got {image.shape}")
    with atomic_output(path) as tmp:
        if suffix == ".exr":
            import OpenEXR

            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            planes = {c: image[..., k].copy() for k, c in enumerate(channels[: image.shape[-1]])}
            OpenEXR.File(header, planes).write(tmp)
        else:
            import cv2

            if suffix == ".png":
                data = np.round(linear_to_srgb(image) * 65535.0).astype(np.uint16)
            elif suffix in (".jpg", ".jpeg"):
                data = np.round(linear_to_srgb(image) * 255.0).astype(np.uint8)
            else:
                data = image
            if not cv2.imwrite(tmp, np.ascontiguousarray(data[..., ::-1])):
                raise UserError(f"{path}: could not write image")


# --- mapping --------------------------------------------------------------------------------


def to_uv(dirs: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 2"]:
    """(u, v) ∈ [0, 1)×[0, 1] of directions (normalised here), the Mitsuba envmap mapping."""
    d = normalize(dirs)
    u = torch.atan2(d[..., 0], -d[..., 2]) / (2.0 * math.pi)
    u = u - torch.floor(u)
    v = torch.acos(d[..., 1].clamp(-1.0, 1.0)) / math.pi
    return torch.stack([u, v], dim=-1)


def from_uv(uv: Float[Tensor, "*B 2"]) -> Float[Tensor, "*B 3"]:
    """Unit directions of (u, v): the inverse of `to_uv`."""
    phi = 2.0 * math.pi * uv[..., 0]
    theta = math.pi * uv[..., 1]
    sin_theta = torch.sin(theta)
    return torch.stack(
        [sin_theta * torch.sin(phi), torch.cos(theta), -sin_theta * torch.cos(phi)], dim=-1
    )


def _centres(n: int, dtype: torch.dtype) -> Tensor:
    return (torch.arange(n, dtype=torch.float64) + 0.5).div(n).to(dtype)


def directions(h: int, w: int, dtype: torch.dtype = torch.float64) -> Float[Tensor, "H W 3"]:
    """Unit directions of the pixel centres of an `h × w` map."""
    v, u = torch.meshgrid(_centres(h, torch.float64), _centres(w, torch.float64), indexing="ij")
    return from_uv(torch.stack([u, v], dim=-1)).to(dtype)


def solid_angles(h: int, w: int, dtype: torch.dtype = torch.float64) -> Float[Tensor, "H W"]:
    """Exact solid angle of each pixel cell, `(2π/w)(cos θ_i − cos θ_{i+1})`; sums to 4π.

    Written as `(4π/w) sin(θ_mid) sin(Δθ/2)` so the polar rows keep full relative precision.
    """
    theta_mid = math.pi * _centres(h, torch.float64)
    rows = (4.0 * math.pi / w) * torch.sin(theta_mid) * math.sin(math.pi / (2 * h))
    return rows[:, None].expand(h, w).to(dtype).contiguous()


def lookup(
    image: Float[Tensor, "H W C"], dirs: Float[Tensor, "*B 3"]
) -> Float[Tensor, "*B C"]:
    """Bilinear lookup at arbitrary directions, pixel centres as in `directions`.

    Wraps around in u; beyond the first/last row centre (within half a row of a pole) the
    value is held constant along v. The result has `image`'s dtype.
    """
    h, w = image.shape[:2]
    uv = to_uv(dirs.to(torch.float64))
    x = uv[..., 0] * w - 0.5
    y = (uv[..., 1] * h - 0.5).clamp(0.0, h - 1.0)
    x0 = torch.floor(x)
    y0 = torch.floor(y).clamp(max=max(h - 2, 0))
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    j0 = x0.long() % w
    j1 = (j0 + 1) % w
    i0 = y0.long()
    i1 = (i0 + 1).clamp(max=h - 1)
    flat = image.reshape(h * w, -1).to(torch.float64)

    def at(i, j):
        return flat[i * w + j]

    top = at(i0, j0) * (1 - fx) + at(i0, j1) * fx
    bottom = at(i1, j0) * (1 - fx) + at(i1, j1) * fx
    return (top * (1 - fy) + bottom * fy).to(image.dtype)


def rotate(image: Float[Tensor, "H W C"], R: Float[Tensor, "3 3"]) -> Float[Tensor, "H W C"]:
    """The map rotated by R: `L'(ω) = L(Rᵀω)`, resampled bilinearly at the pixel centres.

    An SRBF light rotates exactly by rotating its axes (`relight.sphere.sg.rotate`); this is
    the resampled counterpart for maps, so it blurs by up to one pixel.
    """
    h, w = image.shape[:2]
    source = directions(h, w) @ R.to(torch.float64)  # rows: (Rᵀ ω)ᵀ = ωᵀ R
    return lookup(image, source)


def downsample(image: Float[Tensor, "H W C"], factor: int) -> Float[Tensor, "H/f W/f C"]:
    """Solid-angle-weighted box filter by an integer factor: preserves Σ L ΔΩ exactly.

    Each output pixel is the solid-angle-weighted mean of the `factor × factor` cells it
    covers (the cells tile it exactly), so energy and every band-limited integral survive up to
    the new resolution. `factor` must divide both sides.
    """
    h, w, c = image.shape
    if factor < 1 or h % factor or w % factor:
        raise ValueError(f"downsample factor {factor} must divide the map size {w}×{h}")
    if factor == 1:
        return image
    weights = solid_angles(h, w)[..., None]
    weighted = (image.to(torch.float64) * weights).reshape(h // factor, factor, w // factor, factor, c)
    energy = weighted.sum(dim=(1, 3))
    area = solid_angles(h // factor, w // factor)[..., None]
    return (energy / area).to(image.dtype)
