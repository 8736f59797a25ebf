"""CPU meshing from masks and cameras: a visual hull as the zero level set of a smooth field.

Why a visual hull: without CUDA there is no PatchMatch stereo in pycolmap, and a capture that
has masks already pins down the silhouette of the object in every view, which is what the
relighting losses see. The hull is the intersection of the silhouette cones; we build it as
the zero level set of `φ(x) = k-th smallest over the views that see x of s_v(x)`, where
`s_v` is the signed distance to the mask boundary in view v (pixels, positive inside) times
depth / focal length, i.e. roughly a world distance. Benefits over binary voxel carving:
  * marching cubes on φ places vertices between samples (sub-voxel silhouettes, not stairs);
  * φ is ~1-Lipschitz, so a coarse-to-fine narrow band is safe: a level evaluates only the
    samples the coarser level finds within 1.5 voxel diagonals of the surface;
  * `tolerance` (k) lets a point survive being outside up to k masks (bad mask pixels, small
    pose errors); a view whose image does not contain x does not vote (partial views).
Concavities that no silhouette reveals stay filled: a visual hull is an outer bound.

Surface extraction is PyMCubes (marching cubes), cleaning and decimation trimesh (with
fast-simplification for the quadric decimation).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from jaxtyping import Bool, Float

from relight.errors import UserError
from relight.geometry.cameras import Camera

log = logging.getLogger(__name__)

CHUNK = 1 << 16  # samples per batch (and per thread): V × CHUNK float32 temporaries
UNSEEN = -1e3  # φ where too few views see a point: outside, far from any band


def silhouette_distance(mask: Bool[np.ndarray, "H W"]) -> Float[np.ndarray, "H W"]:
    """Signed distance to the mask boundary in pixels, float32, positive inside; the zero
    crossing lies on the pixel edges between object and background."""
    import cv2

    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask > 0, inside - 0.5, 0.5 - outside).astype(np.float32)


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image [H, W] at continuous array coordinates (x, y), clamped to the border."""
    h, w = image.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), w - 2) if w > 1 else np.zeros_like(x, np.int64)
    y0 = np.minimum(y.astype(np.int64), h - 2) if h > 1 else np.zeros_like(y, np.int64)
    fx, fy = x - x0, y - y0
    flat = image.ravel()
    i = y0 * w + x0
    dx, dy = (1 if w > 1 else 0), (w if h > 1 else 0)
    top = flat[i] * (1 - fx) + flat[i + dx] * fx
    bottom = flat[i + dy] * (1 - fx) + flat[i + dy + dx] * fx
    return top * (1 - fy) + bottom * fy


class HullField:
    """φ(x) for a set of cameras and masks (see the module notes).

    masks: bool [H, W] per camera, at the camera's resolution. tolerance: k, how many masks a
    point may lie outside of and stay. min_views: fewer seeing views than this → outside.
    threads: chunks evaluated in parallel."""

    def __init__(self, cameras: list[Camera], masks: list[np.ndarray], tolerance: int = 0,
                 min_views: int = 2, threads: int = 2):
        if len(cameras) != len(masks):
            raise ValueError(f"{len(cameras)} cameras for {len(masks)} masks")
        if not 0 <= tolerance < min_views <= len(cameras):
            raise UserError(
                f"visual hull: need 0 ≤ tolerance ({tolerance}) < min_views ({min_views}) ≤ views ({len(cameras)})"
            )
        for cam, mask in zip(cameras, masks, strict=True):
            if mask.shape != (cam.height, cam.width):
                raise ValueError(f"{cam.name}: mask {mask.shape} vs camera {cam.height}x{cam.width}")
        self.cameras = cameras
        self.projections = [cam.K @ np.column_stack([cam.R, cam.t]) for cam in cameras]
        self.distances = [silhouette_distance(m) for m in masks]
        self.tolerance, self.min_views, self.threads = tolerance, min_views, threads

    def __call__(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N"]:
        from concurrent.futures import ThreadPoolExecutor

        starts = range(0, len(points), CHUNK)
        # numpy releases the GIL in the array work, so threads over chunks use the cores.
        with ThreadPoolExecutor(max_workers=self.threads) as pool:
            parts = list(pool.map(lambda start: self._chunk(points[start:start + CHUNK]), starts))
        return np.concatenate(parts) if parts else np.empty(0, np.float32)

    def _chunk(self, p: np.ndarray) -> np.ndarray:
        values = np.full((len(self.cameras), len(p)), np.inf, np.float32)  # inf: does not vote
        for v, (cam, P, sd) in enumerate(zip(self.cameras, self.projections, self.distances, strict=True)):
            uvz = p @ P[:, :3].T + P[:, 3]  # one product: K (R x + t)
            z = uvz[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u, w = uvz[:, 0] / z, uvz[:, 1] / z
            seen = (z > 0) & (u >= 0) & (u <= cam.width) & (w >= 0) & (w <= cam.height)
            focal = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
            # pixel centres at +0.5 → array indices
            values[v, seen] = _bilinear(sd, u[seen] - 0.5, w[seen] - 0.5) * z[seen] / focal
        kth = np.partition(values, self.tolerance, axis=0)[self.tolerance]
        count = np.isfinite(values).sum(0)
        return np.where(count >= self.min_views, kth, UNSEEN).astype(np.float32)


def _grid_points(origin: np.ndarray, h: float, shape: tuple[int, int, int]) -> np.ndarray:
    axes = [origin[i] + h * np.arange(shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _upsample(field: np.ndarray) -> np.ndarray:
    """Trilinear upsampling of a corner-aligned grid of n samples per axis to 2n − 1: linear
    interpolation is separable, so midpoints axis by axis."""
    for axis in range(3):
        f = np.moveaxis(field, axis, 0)
        out = np.empty((2 * f.shape[0] - 1,) + f.shape[1:], f.dtype)
        out[::2] = f
        out[1::2] = 0.5 * (f[:-1] + f[1:])
        field = np.moveaxis(out, 0, axis)
    return np.ascontiguousarray(field)


def sample_field(field, lo: np.ndarray, hi: np.ndarray, resolution: int, coarse: int = 32, progress=None):
    """φ on a grid of ~`resolution` cells along the longest side of the box [lo, hi],
    evaluated coarse-to-fine in a narrow band. Returns (values float32 [nx, ny, nz],
    origin [3], voxel size h)."""
    levels = max(0, math.ceil(math.log2(max(resolution, coarse) / coarse)))
    h = float(np.max(hi - lo)) / (coarse * 2 ** levels)
    cells = np.ceil((hi - lo) / (h * 2 ** levels)).astype(int)  # coarse cells per axis
    h_level = h * 2 ** levels
    shape = tuple(int(c) + 1 for c in cells)
    values = field(_grid_points(lo, h_level, shape)).reshape(shape)
    for level in range(levels):
        band = 1.5 * math.sqrt(3) * h_level
        values = _upsample(values)
        h_level /= 2
        near = np.abs(values) < band
        values[near] = field(_grid_points(lo, h_level, values.shape).reshape(-1, 3)[near.ravel()])
        if progress:
            progress(f"level {level + 1}/{levels}: {values.shape}, {near.sum()} samples in the band")
    return values, lo, h_level


def extract_surface(values: np.ndarray, origin: np.ndarray, h: float):
    """Marching cubes of the zero level set (φ > 0 inside) → trimesh.Trimesh, outward normals."""
    import mcubes
    import trimesh

    if not (values > 0).any():
        raise UserError("visual hull: empty (no point lies inside enough masks; check cameras and masks)")
    padded = np.pad(values, 1, constant_values=UNSEEN)  # closes the surface at the grid border
    vertices, faces = mcubes.marching_cubes(padded.astype(np.float64), 0.0)
    mesh = trimesh.Trimesh(origin + h * (vertices - 1.0), faces, process=True)
    if mesh.volume < 0:  # PyMCubes' winding depends on the sign convention: make normals outward
        mesh.invert()
    return mesh


def clean(mesh, min_component: float = 0.05, face_count: int | None = None):
    """Drop degenerate faces and components with under `min_component` × the largest one's
    faces, merge duplicate vertices, decimate to `face_count` (quadric), fix normals."""
    mesh = mesh.copy()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        largest = max(len(p.faces) for p in parts)
        import trimesh

        mesh = trimesh.util.concatenate([p for p in parts if len(p.faces) >= min_component * largest])
    if face_count is not None and len(mesh.faces) > face_count:
        mesh = mesh.simplify_quadric_decimation(face_count=face_count)
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.remove_unreferenced_vertices()
    mesh.fix_normals()
    if len(mesh.faces) == 0:
        raise UserError("mesh: nothing left after cleaning (degenerate geometry)")
    return mesh


def bounds_from_points(points: Float[np.ndarray, "N 3"], margin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A box around the 2nd–98th percentile of the points (robust to stray points), enlarged
    by `margin` × its size on every side."""
    lo, hi = np.percentile(points, [2, 98], axis=0)
    size = np.maximum(hi - lo, 1e-9)
    return lo - margin * size, hi + margin * size


def bounds_from_cameras(cameras: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """A cube around the point nearest to all optical axes (least squares), of half-size the
    median camera distance to it: where a capture without points looks."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in cameras:
        axis = cam.R[2]  # optical axis in world coordinates
        P = np.eye(3) - np.outer(axis, axis)
        A += P
        b += P @ cam.center
    centre = np.linalg.lstsq(A, b, rcond=None)[0]
    radius = float(np.median([np.linalg.norm(c.center - centre) for c in cameras]))
    return centre - radius, centre + radius


def visual_hull(cameras: list[Camera], masks: list[np.ndarray], lo: np.ndarray, hi: np.ndarray,
                resolution: int = 256, tolerance: int = 0, min_views: int = 2, threads: int = 2,
                progress=None):
    """The visual hull mesh (trimesh, not yet cleaned) of `masks` seen by `cameras`, searched
    in the box [lo, hi]. The box is first shrunk to the occupied region found on a coarse grid,
    so `resolution` cells span the object, not the search box."""
    field = HullField(cameras, masks, tolerance=tolerance, min_views=min_views, threads=threads)
    coarse, origin, h = sample_field(field, lo, hi, resolution=48)
    inside = np.argwhere(coarse > 0)
    if len(inside) == 0:
        raise UserError("visual hull: empty (no point lies inside enough masks; check cameras and masks)")
    lo_fit = origin + h * (inside.min(0) - 2)
    hi_fit = origin + h * (inside.max(0) + 2)
    if progress:
        progress(f"object box {np.round(lo_fit, 3).tolist()} .. {np.round(hi_fit, 3).tolist()}")
    values, origin, h = sample_field(field, lo_fit, hi_fit, resolution=resolution, progress=progress)
    return extract_surface(values, origin, h)
