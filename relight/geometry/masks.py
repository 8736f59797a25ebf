"""Object masks for a capture that has none, from its cameras and sparse points.

Object-centric captures orbit the object: the cameras' optical axes pass near a common focus,
and the structure-from-motion points around that focus are the object's. The steps:

1. `find_object`: the points nearest the focus (closer to it than the cameras are, inside
   ≥ 30 % of the frames), their largest cluster (a radius graph at a few times the typical
   point spacing), without a supporting plane (a table: the dominant plane of those points,
   the cameras on one side, nothing below it, its points spreading beyond the rest; removed
   with a margin of 3σ of its points' scatter) — the object's points and extent.
2. `seed_labels` per view: GrabCut labels from the projected object points (certain object),
   their convex hull (probably object), a margin around it (probably background), everything
   beyond (the frame border included, except where the object reaches it) and the pixels where
   the view observed a background point (certain background); with a supporting plane, the
   pixels whose ray meets the plane before it could reach the object's volume (the points'
   convex hull down to the plane, grown by 10 % of the radius) are certain background too:
   floor, the object's cast shadow on it included, whatever GrabCut's colours say.
3. `grabcut` (OpenCV's GrabCut: colour models + graph cut, no learned weights) per view at a
   working resolution, its random state seeded per call (`MaskOptions.seed`).
4. Agreement across views: a visual hull of the per-view masks in which a point may lie
   outside 10 % of them (bad views), ray cast back into every view; a pixel outside that
   silhouette is background (the other views call that part of space empty). With a supporting
   plane, GrabCut then runs again with its colour models learnt inside that silhouette
   (`MaskOptions.refine`; else the mask is round one's inside it): on a sunlit floor round one
   takes in the object's cast shadow, which the views agree on only in part, and the second
   round's background model learns the shadow's colours from the floor the silhouette leaves
   out. Without a plane (DTU scan 37) the second round cuts into the object instead.
See `relight bench reconstruct` for how well this does on real and synthetic captures.

Masks are bool [H, W] at the camera's resolution, True = object (capture folders' convention).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float

from relight.errors import UserError
from relight.geometry.cameras import Camera

log = logging.getLogger(__name__)

__all__ = [
    "MaskOptions",
    "ObjectPoints",
    "find_object",
    "floor_before_object",
    "grabcut",
    "make_masks",
    "observations_from_model",
    "orbit_focus",
    "read_image",
    "seed_labels",
    "silhouette",
    "write_masks",
]


@dataclass
class ObjectPoints:
    """The object among the sparse points: `inside` bool [N] (the object's points), `centre`
    [3] and `radius` (of the object's points around their median), the orbit `focus` [3],
    `support` (unit normal n [3] towards the cameras, offset d with n·x = d, or None): the
    plane the object stands on, raised by a margin for the points' noise."""

    inside: np.ndarray
    centre: np.ndarray
    radius: float
    focus: np.ndarray
    support: tuple[np.ndarray, float] | None = None


@dataclass
class MaskOptions:
    """work_size: longer image side GrabCut works at; iterations: GrabCut iterations per round;
    margin: the probably-background band around the object's hull, as a fraction of the
    longer image side; hull_resolution: voxels along the object for the cross-view hull;
    tolerance: fraction of the views whose mask a point of that hull may lie outside;
    min_views: fraction of the views that must see a point of the hull; refine: run GrabCut
    again inside the agreed silhouette (else the mask is round one's inside it); None: when a
    supporting plane was found (it helps on a floor with a cast shadow and hurts on DTU scan
    37, which has none: experiments/results/reconstruct_shadow.md); floor: with a
    supporting plane, the pixels whose ray meets it before the object's (grown) hull are
    background seeds (`floor_before_object`), floor_dilation: that growth, in object radii;
    seed: OpenCV's random state before each GrabCut (the same inputs give the same masks)."""

    work_size: int = 640
    iterations: int = 5
    margin: float = 0.04
    hull_resolution: int = 128
    tolerance: float = 0.1
    min_views: float = 0.25
    refine: bool | None = None
    threads: int = 2
    floor: bool = True
    floor_dilation: float = 0.1
    seed: int = 0


def orbit_focus(cameras: list[Camera]) -> tuple[np.ndarray, float]:
    """The point nearest to all optical axes (least squares) and the median camera distance to it."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in cameras:
        axis = cam.R[2]
        P = np.eye(3) - np.outer(axis, axis)
        A += P
        b += P @ cam.center
    focus = np.linalg.lstsq(A, b, rcond=None)[0]
    return focus, float(np.median([np.linalg.norm(c.center - focus) for c in cameras]))


def _in_frame_fraction(cameras: list[Camera], points: np.ndarray) -> np.ndarray:
    """Per point, the fraction of the cameras whose image contains it (in front, inside the frame)."""
    count = np.zeros(len(points))
    for cam in cameras:
        uv, z = cam.project(points)
        count += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height)
    return count / len(cameras)


def _largest_cluster(points: np.ndarray, neighbours: int = 4, factor: float = 4.0) -> np.ndarray:
    """bool [N]: the largest connected component of the graph linking points closer than
    `factor` × the median distance to their `neighbours`-th nearest neighbour."""
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) <= neighbours + 1:
        return np.ones(len(points), bool)
    tree = cKDTree(points)
    spacing = float(np.median(tree.query(points, neighbours + 1)[0][:, -1]))
    graph = tree.sparse_distance_matrix(tree, factor * max(spacing, 1e-12), output_type="coo_matrix")
    _, labels = connected_components(graph, directed=False)
    return labels == np.bincount(labels).argmax()


def _support_plane(points: np.ndarray, cameras: list[Camera], threshold: float, rng) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC's dominant plane of `points` if it is a support: the cameras all on one side,
    (almost) no point more than 5 × `threshold` below it (beyond the points' noise), and its
    inliers spreading ≥ 1.2 × as far as the other points do (within the plane). Returns
    (normal towards the cameras, offset, inlier mask) or None."""
    if len(points) < 30:
        return None
    best, best_count = None, 0
    for _ in range(300):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs((points - a) @ n) < threshold).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        return None
    n, d = best
    inliers = np.abs(points @ n - d) < threshold
    sides = np.array([cam.center @ n - d for cam in cameras])
    if not ((sides > 0).all() or (sides < 0).all()) or inliers.sum() < 0.2 * len(points):
        return None
    if sides[0] < 0:
        n, d = -n, -d
    height = points @ n - d
    rest = points[~inliers & (height > threshold)]
    if len(rest) < 0.1 * len(points) or (height < -5 * threshold).sum() > 0.02 * len(points):
        return None  # too little on it, or things below it (beyond the points' noise): not a support

    def spread(p):  # extent within the plane: RMS distance from the centre
        q = p - np.outer(p @ n - d, n)
        return float(np.sqrt(((q - np.median(q, 0)) ** 2).sum(1).mean()))

    if spread(points[inliers]) < 1.2 * spread(rest):
        return None
    return n, d, inliers


def find_object(cameras: list[Camera], points: Float[np.ndarray, "N 3"], seed: int = 0) -> ObjectPoints:
    """The object the cameras orbit among the sparse `points` (see the module notes).

    UserError when fewer than 10 points qualify (the cameras do not orbit anything they saw)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    focus, distance = orbit_focus(cameras)
    near = (np.linalg.norm(points - focus, axis=1) < 0.75 * distance) & (_in_frame_fraction(cameras, points) >= 0.3)
    index = np.flatnonzero(near)
    if len(index) < 10:
        raise UserError(f"masks: only {len(index)} sparse points near the cameras' common focus; "
                        "is the capture object-centric (the cameras orbiting one object)?")
    candidates = points[index]
    # A robust scale of the object: the median distance of the candidates to their median.
    centre = np.median(candidates, 0)
    scale = float(np.median(np.linalg.norm(candidates - centre, axis=1)))
    keep = np.linalg.norm(candidates - centre, axis=1) < 4.0 * scale  # drop far stragglers first
    support = None
    plane = _support_plane(candidates[keep], cameras, 0.02 * scale, np.random.default_rng(seed))
    if plane is not None:  # drop it, raised by 3σ of its points' scatter (their noise)
        n, d, inliers = plane
        residual = candidates[keep][inliers] @ n - d
        d += 3.0 * 1.4826 * float(np.median(np.abs(residual - np.median(residual)))) + 1e-6 * scale
        keep &= candidates @ n - d > 0
        support = (n, d)
    sub = np.flatnonzero(keep)
    cluster = _largest_cluster(candidates[sub])
    inside = np.zeros(len(points), bool)
    inside[index[sub[cluster]]] = True
    if inside.sum() < 10:
        raise UserError(f"masks: the object cluster has only {int(inside.sum())} sparse points")
    obj = points[inside]
    centre = np.median(obj, 0)
    radius = float(np.percentile(np.linalg.norm(obj - centre, axis=1), 98))
    return ObjectPoints(inside=inside, centre=centre, radius=radius, focus=focus, support=support)


# --- per view ----------------------------------------------------------------------------------


def seed_labels(shape: tuple[int, int], object_xy: np.ndarray, background_xy: np.ndarray | None = None,
                margin: float = 0.04) -> np.ndarray:
    """GrabCut labels uint8 [H, W] (cv2.GC_*) for one view at working resolution.

    object_xy [N, 2]: the object's points projected (array coordinates, may lie outside the
    frame); background_xy [M, 2]: pixels where background points were observed. Inside the
    points' convex hull: probably object; a band of `margin` × the longer side around it:
    probably background; beyond: background; the object points: object (3 × 3 pixels);
    the background observations: background (5 × 5), unless an object point is there."""
    import cv2

    h, w = shape
    labels = np.full((h, w), cv2.GC_BGD, np.uint8)
    xy = np.clip(np.asarray(object_xy, np.float64), -4.0 * max(h, w), 5.0 * max(h, w))
    if len(xy) >= 3:
        hull = cv2.convexHull(np.round(xy * 16).astype(np.int32).reshape(-1, 1, 2))
        inside = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(inside, hull, 1, lineType=cv2.LINE_8, shift=4)
        band = max(1, round(margin * max(h, w)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
        labels[cv2.dilate(inside, kernel) > 0] = cv2.GC_PR_BGD
        labels[inside > 0] = cv2.GC_PR_FGD

    def stamp(points, value, r):
        if points is None or len(points) == 0:
            return
        p = np.round(points).astype(np.int64)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                x, y = np.clip(p[ok, 0] + dx, 0, w - 1), np.clip(p[ok, 1] + dy, 0, h - 1)
                labels[y, x] = value

    stamp(background_xy, cv2.GC_BGD, 2)
    stamp(xy, cv2.GC_FGD, 1)
    return labels


def floor_before_object(camera: Camera, object_points: np.ndarray, support: tuple[np.ndarray, float],
                        dilation: float, where: np.ndarray | None = None) -> Bool[np.ndarray, "H W"]:
    """bool [H, W]: the pixels of `camera` that see the supporting plane `support` (n, d) before
    they could reach the object: the ray from the camera meets the plane, and the segment up to
    that hit misses the object's volume — the convex hull of `object_points` and their feet on
    the plane, grown by `dilation` (world units). Such pixels are floor (a cast shadow
    included), whatever their colour; rays through the object pass its hull first. `where`
    (bool [H, W]): test only those pixels (the others come back False)."""
    from scipy.spatial import ConvexHull

    n, d = support
    pts = np.asarray(object_points, np.float64).reshape(-1, 3)
    feet = pts - (pts @ n - d)[:, None] * n
    equations = ConvexHull(np.concatenate([pts, feet])).equations  # a·x + b ≤ 0 inside
    a, b = equations[:, :3], equations[:, 3] - dilation
    origins, directions = camera.pixel_rays()
    o, v = origins.reshape(-1, 3), directions.reshape(-1, 3)
    pick = np.flatnonzero(np.ones(len(o), bool) if where is None else np.asarray(where, bool).ravel())
    o, v = o[pick], v[pick]
    dn = v @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(dn < 0, (d - o @ n) / dn, np.inf)
    floor = np.isfinite(t_floor) & (t_floor > 0)
    out = np.zeros(len(o), bool)
    for start in range(0, len(o), 65536):  # clip each segment [0, t_floor] by the hull's half-spaces
        sl = slice(start, start + 65536)
        num = -(o[sl] @ a.T + b)  # a·(o + t v) + b ≤ 0  ⇔  t (a·v) ≤ num
        den = v[sl] @ a.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        enter = np.where(den < 0, t, -np.inf).max(1)
        leave = np.where(den > 0, t, np.inf).min(1)
        never = ((den == 0) & (num < 0)).any(1)
        hits = ~never & (np.maximum(enter, 0.0) <= np.minimum(leave, t_floor[sl]))
        out[sl] = floor[sl] & ~hits
    full = np.zeros(camera.height * camera.width, bool)
    full[pick] = out
    return full.reshape(camera.height, camera.width)


def grabcut(image: np.ndarray, labels: np.ndarray, iterations: int = 5, seed: int = 0) -> np.ndarray:
    """OpenCV GrabCut from `labels` (cv2.GC_*, [H, W]) on `image` (uint8 BGR [H, W, 3]):
    bool [H, W] object mask. Labels without any background (or object) are returned as their
    probable-object part: GrabCut needs both colour models. OpenCV's random state (its colour
    models' k-means start) is set from `seed` first, so the same inputs give the same mask
    whatever ran before."""
    import cv2

    fg = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))
    if fg.all() or not fg.any():
        return fg
    cv2.setRNGSeed(seed)
    mask = labels.copy()
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(image, mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD))


def silhouette(caster, camera: Camera) -> Bool[np.ndarray, "H W"]:
    """bool [H, W]: the pixels whose ray through the pixel centre hits the mesh of `caster`
    (a relight.geometry.rays.RayCaster)."""
    origins, directions = camera.pixel_rays()
    hit = caster.occluded(origins.reshape(-1, 3), directions.reshape(-1, 3), unit=True)
    return hit.reshape(camera.height, camera.width)


def read_image(path: str | Path) -> np.ndarray:
    """uint8 BGR [H, W, 3] of an image file (EXR: linear, sRGB-encoded after clipping to [0, 1])."""
    import cv2

    path = Path(path)
    if path.suffix.lower() == ".exr":
        from relight.lighting import envmap

        x = np.clip(np.asarray(envmap._read_exr(path)[..., :3], np.float64), 0.0, 1.0)
        x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)
        return np.ascontiguousarray(np.round(255 * x).astype(np.uint8)[..., ::-1])
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UserError(f"{path}: cannot read image")
    if image.dtype != np.uint8:
        image = (image / 257).astype(np.uint8)
    return image


def observations_from_model(model, names: list[str] | None = None) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """From a pycolmap Reconstruction: the points [N, 3] and per registered image name the
    observed keypoints (xy [M, 2] in COLMAP pixels, point index [M] into the points)."""
    ids = list(model.points3D.keys())
    index = {pid: i for i, pid in enumerate(ids)}
    points = np.array([model.points3D[pid].xyz for pid in ids], np.float64).reshape(-1, 3)
    observations = {}
    for image in model.images.values():
        if not image.has_pose or (names is not None and image.name not in names):
            continue
        seen = [p for p in image.points2D if p.has_point3D()]
        xy = np.array([p.xy for p in seen], np.float64).reshape(-1, 2)
        observations[image.name] = (xy, np.array([index[p.point3D_id] for p in seen], np.int64))
    return points, observations


@dataclass
class MaskResult:
    """`masks` {name: bool [H, W]}, the `object` found, and `stats` (JSON-ready)."""

    masks: dict[str, np.ndarray]
    object: ObjectPoints
    stats: dict = field(default_factory=dict)
    rounds: dict | None = None  # with keep_rounds: per name (round one, agreed silhouette, mask) at work size


def make_masks(cameras: list[Camera], points: Float[np.ndarray, "N 3"],
               observations: dict[str, tuple[np.ndarray, np.ndarray]] | None,
               load: Callable[[str], np.ndarray], options: MaskOptions | None = None,
               progress: Callable[[str], None] | None = None, keep_rounds: bool = False) -> MaskResult:
    """Object masks for `cameras` (see the module notes).

    points: the sparse points [N, 3] in the cameras' frame; observations: per camera name the
    observed keypoints (xy [M, 2] COLMAP pixels, point index [M]) or None (then background
    seeds come from the hull margin only); load(name) → uint8 BGR [H, W, 3] at the camera's
    resolution. Returns the masks at the cameras' resolution."""
    import cv2

    from relight.geometry import meshing

    options = options or MaskOptions()
    say = progress or (lambda text: None)
    obj = find_object(cameras, points)
    say(f"object: {int(obj.inside.sum())} of {len(points)} sparse points, radius {obj.radius:.3g}"
        f"{', a supporting plane removed' if obj.support is not None else ''}")
    object_points = points[obj.inside]
    far = ~obj.inside & (np.linalg.norm(points - obj.centre, axis=1) > 1.05 * obj.radius)
    if obj.support is not None:  # the table is background however near, except right at the object
        from scipy.spatial import cKDTree

        n, d = obj.support
        table = ~obj.inside & (points @ n - d < 0)
        tree = cKDTree(object_points)
        spacing = float(np.median(tree.query(object_points, 2)[0][:, 1]))
        clear = tree.query(points[table])[0] > 3.0 * spacing  # not where the object meets it
        far[np.flatnonzero(table)[clear]] = True

    work, images, first = [], {}, []
    for cam in cameras:
        scale = min(1.0, options.work_size / max(cam.width, cam.height))
        small = cam.scaled(scale)
        image = load(cam.name)
        if image.shape[:2] != (cam.height, cam.width):
            raise UserError(f"{cam.name}: image is {image.shape[1]}x{image.shape[0]}, its camera {cam.width}x{cam.height}")
        images[cam.name] = cv2.resize(image, (small.width, small.height), interpolation=cv2.INTER_AREA) if scale < 1 else image
        work.append(small)
    for i, small in enumerate(work):
        uv, z = small.project(object_points)
        object_xy = uv[z > 0] - 0.5
        background_xy = None
        if observations is not None and small.name in observations:
            xy, idx = observations[small.name]
            background_xy = (xy[far[idx]] * np.array([small.width / cameras[i].width, small.height / cameras[i].height])) - 0.5
        labels = seed_labels((small.height, small.width), object_xy, background_xy, options.margin)
        if obj.support is not None and options.floor:  # floor seen before the object: background
            open_ = (labels == cv2.GC_PR_FGD) | (labels == cv2.GC_PR_BGD)  # the rest is certain already
            labels[floor_before_object(small, object_points, obj.support, options.floor_dilation * obj.radius,
                                       where=open_)] = cv2.GC_BGD
        first.append(grabcut(images[small.name], labels, options.iterations, seed=options.seed))
        if (i + 1) % 10 == 0 or i + 1 == len(work):
            say(f"grabcut round 1: {i + 1}/{len(work)} views")

    # agreement: the hull of the per-view masks, tolerating a few views that cut the object
    lo, hi = obj.centre - 1.3 * obj.radius, obj.centre + 1.3 * obj.radius
    tolerance = min(len(work) - 2, max(1, math.floor(options.tolerance * len(work))))
    min_views = max(tolerance + 1, math.ceil(options.min_views * len(work)))
    hull = meshing.visual_hull(work, first, lo, hi, resolution=options.hull_resolution, tolerance=tolerance,
                               min_views=min_views, threads=options.threads)
    say(f"cross-view hull: {len(hull.faces)} faces (a point may lie outside {tolerance} of {len(work)} masks)")
    from relight.geometry.rays import RayCaster

    caster = RayCaster(hull.vertices, hull.faces)
    masks, areas, agree, rounds = {}, [], [], {}
    refine = obj.support is not None if options.refine is None else options.refine
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    for i, (cam, small) in enumerate(zip(cameras, work, strict=True)):
        sil = silhouette(caster, small)
        second = first[i] & sil
        if refine:  # GrabCut again, its colour models learnt inside the agreed silhouette
            labels = np.full(sil.shape, cv2.GC_BGD, np.uint8)
            labels[cv2.dilate(sil.astype(np.uint8), kernel) > 0] = cv2.GC_PR_BGD
            labels[second] = cv2.GC_PR_FGD
            second = grabcut(images[small.name], labels, max(1, options.iterations // 2), seed=options.seed) & sil
        agree.append(float((second & first[i]).sum() / max(1, (second | first[i]).sum())))
        if keep_rounds:
            rounds[cam.name] = (first[i], sil, second)
        if (small.width, small.height) != (cam.width, cam.height):
            second = cv2.resize(second.astype(np.float32), (cam.width, cam.height), interpolation=cv2.INTER_LINEAR) >= 0.5
        masks[cam.name] = second
        areas.append(float(second.mean()))
        if (i + 1) % 10 == 0 or i + 1 == len(work):
            say(f"masks within the agreed silhouettes: {i + 1}/{len(work)} views")
    stats = {"masks_made": len(masks), "mask_area_mean": float(np.mean(areas)),
             "object_points": int(obj.inside.sum()), "object_radius": obj.radius,
             "support_plane": obj.support is not None, "work_size": options.work_size,
             "round_agreement_mean": float(np.mean(agree))}
    return MaskResult(masks, obj, stats, rounds if keep_rounds else None)


def write_masks(masks: dict[str, np.ndarray], folder: Path) -> None:
    """`folder/<image stem>.png`, 255 = object (a capture's masks/ layout)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for name, mask in masks.items():
        if not cv2.imwrite(str(folder / f"{Path(name).stem}.png"), np.where(mask, 255, 0).astype(np.uint8)):
            raise UserError(f"{folder}: cannot write mask {Path(name).stem}.png")
