"""Pinhole cameras in the COLMAP/OpenCV convention, and COLMAP model I/O.

A camera maps a world point X to camera coordinates x_c = R·X + t (x right, y down, z forward)
and to pixels (u, v) = (K·x_c)[:2] / z with the centre of the top-left pixel at (0.5, 0.5), as
COLMAP. Models are read with pycolmap (text or binary); only undistorted models are accepted
(distortion must be removed first, e.g. by COLMAP's image undistorter) so that every part of the
system can cast exact pinhole rays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.errors import UserError

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass(frozen=True, eq=False)
class Camera:
    """One view: `name` (image file name), `width`, `height` (pixels), intrinsics `K` [3, 3],
    world→camera rotation `R` [3, 3] and translation `t` [3] (float64)."""

    name: str
    width: int
    height: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates [3]: −Rᵀ t."""
        return -self.R.T @ self.t

    def scaled(self, scale: float) -> "Camera":
        """The same view at `scale` × the resolution (K rescaled about the image corner)."""
        width, height = max(1, round(self.width * scale)), max(1, round(self.height * scale))
        s = np.diag([width / self.width, height / self.height, 1.0])
        return Camera(self.name, width, height, s @ self.K, self.R, self.t)

    def pixel_directions(self) -> np.ndarray:
        """K⁻¹ [u, v, 1] through the pixel centres, in camera axes: [H, W, 3] float64, not unit."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(self.K).T

    def pixel_rays(self, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """World rays through the pixel centres: origins [H, W, 3] and unit directions [H, W, 3]
        for the image at `scale` × the camera's resolution."""
        cam = self if scale == 1.0 else self.scaled(scale)
        d = cam.pixel_directions() @ self.R  # Rᵀ·d_cam for each pixel
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points [N, 3] → pixels [N, 2] (COLMAP convention) and depth z [N]."""
        x = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        z = x[:, 2]
        uvw = x @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = uvw[:, :2] / uvw[:, 2:3]
        return pixels, z


def read_colmap(sparse_dir: str | Path) -> list[Camera]:
    """The registered images of a COLMAP model (text or binary) as cameras, sorted by name."""
    import pycolmap

    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise UserError(f"{sparse_dir}: no such COLMAP model folder")
    try:
        model = pycolmap.Reconstruction(str(sparse_dir))
    except Exception as error:
        raise UserError(f"{sparse_dir}: cannot read COLMAP model ({error})") from None
    cameras = []
    for image in model.images.values():
        if not image.has_pose:
            continue
        camera = model.cameras[image.camera_id]
        if camera.model_name not in PINHOLE_MODELS:
            raise UserError(
                f"{sparse_dir}: camera {image.camera_id} of {image.name} uses the distorted model "
                f"{camera.model_name}; undistort the images first (expected {'/'.join(PINHOLE_MODELS)})"
            )
        try:
            name = Path(image.name)
        except UnicodeDecodeError:
            raise UserError(f"{sparse_dir}: image {image.image_id} has a name that is not UTF-8 text") from None
        if not image.name or name.is_absolute() or ".." in name.parts:
            # outputs are written as OUT/<image name>: a name may not leave OUT
            raise UserError(f"{sparse_dir}: image name {image.name!r} is absolute or goes up with '..' "
                            "(expected a name relative to the images folder)")
        K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
        if camera.width < 1 or camera.height < 1 or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise UserError(f"{sparse_dir}: camera {image.camera_id} of {image.name} has size "
                            f"{camera.width}×{camera.height} and focal lengths {K[0, 0]:g}, {K[1, 1]:g} "
                            "(expected a positive size and focal lengths)")
        pose = image.cam_from_world()
        matrix = np.asarray(pose.matrix(), dtype=np.float64)
        cameras.append(
            Camera(
                name=image.name,
                width=int(camera.width),
                height=int(camera.height),
                K=K,
                R=matrix[:, :3].copy(),
                t=matrix[:, 3].copy(),
            )
        )
    if not cameras:
        raise UserError(f"{sparse_dir}: the COLMAP model has no registered images")
    return sorted(cameras, key=lambda c: c.name)


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w ≥ 0 (COLMAP's order)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def write_colmap(cameras: list[Camera], sparse_dir: str | Path, points=None, colors=None) -> None:
    """Write cameras (one PINHOLE camera each) and optional points [N, 3] (colours [N, 3] uint8)
    as a COLMAP text model (`cameras.txt`, `images.txt`, `points3D.txt`) in `sparse_dir`.

    Each file is written to a temporary name and renamed, so a reader never sees half a model."""
    from relight.files import atomic_write_text

    sparse_dir = Path(sparse_dir)
    sparse_dir.mkdir(parents=True, exist_ok=True)
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for i, cam in enumerate(cameras, start=1):
        params = " ".join(repr(float(x)) for x in (cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]))
        cam_lines.append(f"{i} PINHOLE {cam.width} {cam.height} {params}")
        q = _quaternion(cam.R)
        values = " ".join(repr(float(x)) for x in (*q, *cam.t))
        img_lines += [f"{i} {values} {i} {cam.name}", ""]
    pts_lines = ["# 3D point list with one line of data per point:", "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]"]
    if points is not None:
        points = np.asarray(points, dtype=np.float64)
        colors = np.full_like(points, 128, dtype=np.uint8) if colors is None else np.asarray(colors, np.uint8)
        for j, (p, c) in enumerate(zip(points, colors), start=1):
            xyz = " ".join(repr(float(x)) for x in p)
            pts_lines.append(f"{j} {xyz} {c[0]} {c[1]} {c[2]} 0")
    atomic_write_text(sparse_dir / "cameras.txt", "\n".join(cam_lines) + "\n")
    atomic_write_text(sparse_dir / "images.txt", "\n".join(img_lines) + "\n")
    atomic_write_text(sparse_dir / "points3D.txt", "\n".join(pts_lines) + "\n")
