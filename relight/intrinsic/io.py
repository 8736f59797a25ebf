"""Images in, decomposition out: input encodings, masks, atomic output folders.

Encodings: EXR and 16-bit PNG/TIFF are linear; 8-bit images are sRGB unless the caller says
`linear`. Images are float32 `[H, W, 3]` linear RGB (DESIGN.md); a grayscale file is repeated
into three channels. Masks are nonzero = object.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float

from relight.errors import UserError

ENCODINGS = ("auto", "linear", "srgb")


def _read_raw(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    if path.suffix.lower() == ".exr":
        from relight.lighting.envmap import _read_exr

        return _read_exr(path)
    import cv2

    from relight.files import native_output_held

    with native_output_held():
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UserError(f"{path}: unreadable or truncated image")
    if image.ndim == 3:
        image = image[..., 2::-1] if image.shape[2] >= 3 else image[..., :1]  # BGR(A) → RGB
    return image


def read_image(path: str | os.PathLike, encoding: str = "auto") -> Float[np.ndarray, "H W 3"]:
    """Read an image as float32 `[H, W, 3]` linear RGB.

    `encoding="auto"`: EXR, 16-bit and float files are linear, 8-bit files sRGB; `"linear"` or
    `"srgb"` force the decoding of integer files (EXR is always linear). NaN/Inf and negative
    values are refused with a `UserError` naming the file.
    """
    path = Path(path)
    if encoding not in ENCODINGS:
        raise UserError(f"encoding: expected one of {ENCODINGS}, got {encoding!r}")
    raw = _read_raw(path)
    if np.issubdtype(raw.dtype, np.integer):
        linear = encoding == "linear" or (encoding == "auto" and raw.dtype != np.uint8)
        image = raw / float(np.iinfo(raw.dtype).max)
        if not linear:
            from relight.lighting.envmap import srgb_to_linear

            image = srgb_to_linear(image)
    else:
        image = raw
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    if not np.isfinite(image).all():
        raise UserError(f"{path}: image contains NaN/Inf values")
    if (image < 0).any():
        raise UserError(f"{path}: image contains negative values")
    return np.ascontiguousarray(image)


def read_mask(path: str | os.PathLike, shape: tuple[int, int]) -> Bool[np.ndarray, "H W"]:
    """Read a mask (nonzero = object, any channel) of the image size `shape = (H, W)`."""
    path = Path(path)
    raw = _read_raw(path)
    mask = raw.reshape(raw.shape[0], raw.shape[1], -1).max(axis=2) > 0
    if mask.shape != tuple(shape):
        raise UserError(
            f"{path}: mask is {mask.shape[1]}×{mask.shape[0]} but the image is {shape[1]}×{shape[0]}"
        )
    if not mask.any():
        raise UserError(f"{path}: mask is empty")
    return mask


def write_folder(out: str | os.PathLike, files: dict[str, object]) -> list[str]:
    """Write `files` (name → `[H, W, 3]` image or text) into the folder `out`, all or nothing.

    Everything is written into a staging folder beside `out` first and then moved in, so an
    error part-way leaves no partial output. Images go through `envmap.write` (EXR linear
    float32, PNG sRGB-encoded previews).
    """
    from relight.lighting import envmap

    from relight.files import atomic_write_text, make_dir

    out = make_dir(out)
    staging = Path(tempfile.mkdtemp(dir=out, prefix=".staging-"))
    try:
        for name, content in files.items():
            try:  # both writers turn a full disk or a refused write into a UserError naming the file
                if isinstance(content, str):
                    atomic_write_text(staging / name, content)
                else:
                    envmap.write(staging / name, content)
            except UserError as error:  # name the output the user asked for, not the staging copy
                raise UserError(str(error).replace(str(staging / name), str(out / name))) from None
        for name in files:
            os.replace(staging / name, out / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return [str(out / name) for name in files]
