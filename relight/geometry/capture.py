"""Capture folders (DESIGN.md): `images/` (jpg/png/exr), optional `masks/` (same stem, png,
nonzero = object), optional `sparse/` (COLMAP model), optional `mesh.{ply,obj}`.

`open_capture` checks everything the reconstruction relies on before any work starts, so a
bad folder fails in a second with one line naming the file, not after minutes of SfM.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.errors import UserError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".exr")
MESH_NAMES = ("mesh.ply", "mesh.obj")


@dataclass(frozen=True)
class Capture:
    """A validated capture folder: image `names` (sorted, relative to `image_dir`), their common
    `width` × `height`, and the optional parts (None when absent)."""

    root: Path
    image_dir: Path
    names: list[str]
    width: int
    height: int
    mask_dir: Path | None
    sparse_dir: Path | None
    mesh_path: Path | None

    def mask_path(self, name: str) -> Path:
        return self.mask_dir / f"{Path(name).stem}.png"


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; UserError if it cannot be read."""
    import cv2

    if path.suffix.lower() == ".exr":
        from relight.lighting import envmap

        height, width = envmap._read_exr(path).shape[:2]  # an image, not a map: no 2:1 check
        return width, height
    from relight.files import native_output_held

    with native_output_held():
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UserError(f"{path}: cannot read image")
    return image.shape[1], image.shape[0]


def open_capture(root: str | Path) -> Capture:
    """Validate a capture folder: images readable and all the same size; when `masks/` exists,
    one readable mask per image, of the image's size."""
    root = Path(root)
    image_dir = root / "images"
    if not image_dir.is_dir():
        raise UserError(f"{image_dir}: no such folder (a capture has images/)")
    names = sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise UserError(f"{image_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    sizes = {name: _image_size(image_dir / name) for name in names}
    width, height = sizes[names[0]]
    mixed = [name for name in names if sizes[name] != (width, height)]
    if mixed:
        w, h = sizes[mixed[0]]
        raise UserError(
            f"{image_dir}: images have mixed sizes ({names[0]} is {width}x{height}, {mixed[0]} is "
            f"{w}x{h}; {len(mixed)} differ); resize or undistort them to one camera first"
        )
    mask_dir = root / "masks" if (root / "masks").is_dir() else None
    capture = Capture(
        root=root, image_dir=image_dir, names=names, width=width, height=height, mask_dir=mask_dir,
        sparse_dir=root / "sparse" if (root / "sparse").is_dir() else None,
        mesh_path=next((root / m for m in MESH_NAMES if (root / m).is_file()), None),
    )
    if mask_dir is not None:
        missing = [name for name in names if not capture.mask_path(name).is_file()]
        if missing:
            raise UserError(
                f"{mask_dir}: masks missing for {len(missing)} of {len(names)} images "
                f"(first: {Path(missing[0]).stem}.png)"
            )
    return capture


def read_mask(capture: Capture, name: str, threshold: int = 0) -> np.ndarray:
    """bool [H, W] object mask of image `name`: pixel value > `threshold` (DESIGN: nonzero);
    colour masks count a pixel where any channel passes."""
    import cv2

    path = capture.mask_path(name)
    from relight.files import native_output_held

    with native_output_held():
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise UserError(f"{path}: cannot read mask")
    if mask.shape[:2] != (capture.height, capture.width):
        raise UserError(
            f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, its image is {capture.width}x{capture.height}"
        )
    mask = mask > threshold
    return mask.any(axis=2) if mask.ndim == 3 else mask


def read_masks(capture: Capture, names: list[str] | None = None) -> dict[str, np.ndarray] | None:
    """{name: bool [H, W]} for `names` (default all images), or None without `masks/`."""
    if capture.mask_dir is None:
        return None
    return {name: read_mask(capture, name) for name in (names or capture.names)}
