"""Locate footage frames against a run's reconstruction with pycolmap, and smooth the poses.

The run directory keeps no training photos and, for runs made from known materials, no
feature tracks (its `scene/sparse/points3D.txt` may be empty), so the 2-D–3-D
correspondences come from the run itself: **references** are the run's training cameras
(at most `MAX_REFERENCES`, spread by farthest-point sampling of their centres, scaled to at
most `reference_size` pixels) rendered under the recovered light with the recovered
materials (`relighting.render_run`); their SIFT keypoints (pycolmap's extractor) are lifted
to 3-D by casting the keypoint's ray onto the run's mesh (sub-pixel exact, no track
needed). A frame's SIFT descriptors are matched (mutual nearest neighbours and Lowe's ratio
test) against the `nearest` references closest to its predecessor's pose (all of them for
the first frame and after a failure), and `pycolmap.estimate_and_refine_absolute_pose`
(LO-RANSAC, then non-linear refinement, intrinsics fixed) gives its pose. A frame with fewer
than `min_inliers` inliers is not registered.

Smoothing (`smooth`): registered poses whose rotation or centre jumps away from both temporal
neighbours (an outlier RANSAC accepted) are dropped; the rest are filtered by a Gaussian
over frame index (σ = `sigma` frames; centres averaged, rotations as sign-aligned quaternion
averages), using registered neighbours only, so a failure never drags its neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_REFERENCES = 24
RATIO = 0.8


@dataclass
class References:
    """Per reference view: `centres [V, 3]`, and for its lifted keypoints the descriptors
    (unit rows, float32) and world points, concatenated, with `owner [N]` the view index."""

    centres: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    owner: np.ndarray

    def to_arrays(self) -> dict:
        return {"centres": self.centres, "descriptors": self.descriptors, "points": self.points, "owner": self.owner}


_EXTRACTOR: dict = {}


def _extractor():
    import pycolmap

    if "sift" not in _EXTRACTOR:
        pycolmap.logging.minloglevel = 2
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = 1
        options.sift.max_num_features = 4096
        # lower than COLMAP's default (0.0067): the low-contrast features of a smooth albedo count
        options.sift.peak_threshold = 0.002
        _EXTRACTOR["sift"] = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)
    return _EXTRACTOR["sift"]


def grey(image: np.ndarray) -> np.ndarray:
    """Linear [H, W, 3] → float32 [H, W] in [0, 1] for SIFT: sRGB-encoded luma after scaling the
    99th percentile to 0.9 (renders and footage differ in exposure)."""
    luma = image.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    p = float(np.percentile(luma, 99)) if luma.size else 0.0
    x = np.clip(luma * (0.9 / p if p > 0 else 1.0), 0.0, 1.0)
    return np.ascontiguousarray(np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055), np.float32)


def features(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints [N, 2] (COLMAP pixels, float64) and unit descriptors [N, 128] float32."""
    keypoints, descriptors = _extractor().extract_from_float32_array(grey(image))
    xy = np.array([[p.x, p.y] for p in keypoints], np.float64).reshape(-1, 2)
    d = np.asarray(descriptors.data, np.float32).reshape(len(xy), -1)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return xy, d


def lift(caster, camera, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] where the rays through pixels `xy` [N, 2] meet the mesh, and hit [N]."""
    d = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(camera.K).T @ camera.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = np.broadcast_to(camera.center, d.shape).copy()
    hits = caster.intersect(origins, d)
    t = np.where(hits.hit, hits.t, 0.0)
    return origins + t[:, None] * d, hits.hit


def pick_views(cameras, count: int) -> list[int]:
    """Indices of at most `count` cameras spread by farthest-point sampling of their centres."""
    centres = np.stack([c.center for c in cameras])
    chosen = [0]
    dist = np.linalg.norm(centres - centres[0], axis=1)
    while len(chosen) < min(count, len(cameras)):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(centres - centres[nxt], axis=1))
    return sorted(chosen)


def build_references(run, reference_size: int = 640, quality: str = "draft", progress=None) -> References:
    """References of `run` (module notes)."""
    from relight.geometry.rays import RayCaster
    from relight.inverse.relighting import render_run

    cameras = [run.scene.cameras[i] for i in pick_views(run.scene.cameras, MAX_REFERENCES)]
    cameras = [c.scaled(min(1.0, reference_size / max(c.width, c.height))) for c in cameras]
    caster = RayCaster(run.scene.mesh.vertices, run.scene.mesh.faces)
    descriptors, points, owner = [], [], []
    for v, camera in enumerate(cameras):
        rendered = render_run(run, [camera], [run.light], quality=quality)[0]
        xy, d = features(rendered.images[0])
        X, hit = lift(caster, camera, xy)
        descriptors.append(d[hit])
        points.append(X[hit])
        owner.append(np.full(int(hit.sum()), v, np.int64))
        if progress is not None:
            progress(v + 1, len(cameras))
    return References(np.stack([c.center for c in cameras]), np.concatenate(descriptors),
                      np.concatenate(points), np.concatenate(owner))


def match(query: np.ndarray, reference: np.ndarray, ratio: float = RATIO) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours passing the ratio test: index pairs (into query, into reference)."""
    if len(query) == 0 or len(reference) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    sim = query @ reference.T
    top = np.argpartition(-sim, 1, axis=1)[:, :2]
    s = np.take_along_axis(sim, top, 1)
    order = np.argsort(-s, axis=1)
    top, s = np.take_along_axis(top, order, 1), np.take_along_axis(s, order, 1)
    dist = np.sqrt(np.maximum(2.0 - 2.0 * s, 0.0))
    good = dist[:, 0] < ratio * dist[:, 1]
    back = np.argmax(sim, axis=0)
    good &= back[top[:, 0]] == np.arange(len(query))
    return np.flatnonzero(good), top[good, 0]


@dataclass
class Pose:
    """A frame's registration: world→camera `R [3, 3]`, `t [3]` (None when not registered),
    RANSAC inliers, correspondences tried, and why it failed."""

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: int
    matches: int
    reason: str = ""

    def to_dict(self) -> dict:
        return {"R": None if self.R is None else self.R.tolist(), "t": None if self.t is None else self.t.tolist(),
                "inliers": self.inliers, "matches": self.matches, "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict) -> Pose:
        R = None if d["R"] is None else np.asarray(d["R"], np.float64)
        t = None if d["t"] is None else np.asarray(d["t"], np.float64)
        return cls(R, t, int(d["inliers"]), int(d["matches"]), d.get("reason", ""))

    @property
    def ok(self) -> bool:
        return self.R is not None


def register_frame(image: np.ndarray, K: np.ndarray, refs: References, previous: Pose | None = None,
                   nearest: int = 4, min_inliers: int = 15, max_error: float | None = None) -> Pose:
    """The pose of one frame (linear [H, W, 3]) with intrinsics `K` (module notes).
    `max_error`: RANSAC's reprojection threshold (px; default 0.4 % of the image diagonal, ≥ 1.5)."""
    import pycolmap

    h, w = image.shape[:2]
    xy, d = features(image)
    views = np.arange(len(refs.centres))
    if previous is not None and previous.ok and len(views) > nearest:
        centre = -previous.R.T @ previous.t
        cos = (refs.centres @ centre) / (np.linalg.norm(refs.centres, axis=1) * np.linalg.norm(centre) + 1e-30)
        views = np.sort(np.argsort(-cos)[:nearest])
    p2, p3 = [], []
    for v in views:
        rows = np.flatnonzero(refs.owner == v)
        a, b = match(d, refs.descriptors[rows])
        p2.append(xy[a])
        p3.append(refs.points[rows[b]])
    p2, p3 = np.concatenate(p2), np.concatenate(p3)
    if len(p2) < min_inliers:
        return Pose(None, None, 0, len(p2), f"{len(p2)} matches (< {min_inliers})")
    camera = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = max_error or max(1.5, 0.004 * math.hypot(h, w))
    result = pycolmap.estimate_and_refine_absolute_pose(p2, p3, camera, estimation)
    if result is None:
        return Pose(None, None, 0, len(p2), "RANSAC found no pose")
    inliers = int(result["num_inliers"])
    if inliers < min_inliers:
        return Pose(None, None, inliers, len(p2), f"{inliers} inliers (< {min_inliers})")
    M = np.asarray(result["cam_from_world"].matrix(), np.float64)
    return Pose(M[:, :3].copy(), M[:, 3].copy(), inliers, len(p2))


def _quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def _rot(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (degrees) of the rotation A·Bᵀ."""
    c = (np.trace(A @ B.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def smooth(poses: list[Pose], sigma: float = 1.0, max_jump_deg: float = 5.0, max_jump_rel: float = 0.1) -> list[Pose]:
    """Poses with outliers dropped and the rest Gaussian-filtered over time (module notes).
    A pose is an outlier when it differs from every registered neighbour within 2 frames by
    more than `max_jump_deg` or a centre distance of `max_jump_rel` × its distance to the origin;
    σ = 0 keeps the poses as they are (outliers still dropped)."""
    ok = [k for k, p in enumerate(poses) if p.ok]
    centres = {k: -poses[k].R.T @ poses[k].t for k in ok}
    out = list(poses)
    keep = []
    for k in ok:
        near = [j for j in ok if j != k and abs(j - k) <= 2]
        scale = max(np.linalg.norm(centres[k]), 1e-9)

        def close(j, k=k, scale=scale):
            return (rotation_error_deg(poses[j].R, poses[k].R) <= max_jump_deg * abs(j - k)
                    and np.linalg.norm(centres[j] - centres[k]) <= max_jump_rel * scale * abs(j - k))

        if near and not any(close(j) for j in near):
            out[k] = Pose(None, None, poses[k].inliers, poses[k].matches, "pose jumps away from its neighbours")
        else:
            keep.append(k)
    if sigma <= 0:
        return out
    radius = max(1, int(math.ceil(3 * sigma)))
    for k in keep:
        near = [j for j in keep if abs(j - k) <= radius]
        weights = np.array([math.exp(-0.5 * ((j - k) / sigma) ** 2) for j in near])
        weights /= weights.sum()
        centre = sum(wj * centres[j] for wj, j in zip(weights, near))
        q0 = _quat(poses[k].R)
        qs = []
        for j in near:
            q = _quat(poses[j].R)
            qs.append(q if q @ q0 >= 0 else -q)
        R = _rot(sum(wj * q for wj, q in zip(weights, qs)))
        out[k] = Pose(R, -R @ centre, poses[k].inliers, poses[k].matches)
    return out
