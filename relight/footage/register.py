"""Locate footage frames against a run's reconstruction with pycolmap, and smooth the poses.

The run directory keeps no training photos and, for runs made from known materials, no
feature tracks (its `scene/sparse/points3D.txt` may be empty), so the 2-D–3-D
correspondences come from the run itself: **references** are the run's training cameras
(at most `MAX_REFERENCES`, spread by farthest-point sampling of their centres, scaled to the
frames' larger side, at most `reference_size` pixels) rendered under the recovered light with the recovered
materials (`relighting.render_run`); their SIFT keypoints (pycolmap's extractor) are lifted
to 3-D by casting the keypoint's ray onto the run's mesh (sub-pixel exact, no track
needed). A frame's SIFT descriptors are matched (mutual nearest neighbours and Lowe's ratio
test) against the `nearest` references closest to its predecessor's pose (all of them for
the first frame and after a failure), and `pycolmap.estimate_and_refine_absolute_pose`
(LO-RANSAC, then non-linear refinement, intrinsics fixed) gives a hypothesis, which
render-and-compare (`refine`) must confirm with `min_inliers` inliers against the run rendered
from it; when it gives none or the render contradicts it, the previous frame's pose is the
start (tracking). A second pass (`retry`) starts render-and-compare for each frame still
missing from its registered neighbours' poses on both sides (their interpolation first).
A third pass (`recheck`) does the same for each frame whose pose is an outlier (`outliers`:
it disagrees with the interpolation of its two temporal neighbours, the rule `smooth` drops
poses by; a wrong pose that RANSAC or render-and-compare settled on), from its neighbours
with the outliers taken out, and keeps a pose only when the render confirms it and it
agrees with them; otherwise the frame is not registered. A frame that no start confirms is
not registered. The passes register frames; none lowers what confirms a pose.

Smoothing (`smooth`): registered poses that disagree with the interpolation of their two
temporal neighbours (`outliers`; the pipeline smooths after `recheck`, which normally
leaves none) are dropped; the rest are filtered by a Gaussian over frame index (σ = `sigma`
frames, a local linear fit of the centres and of the rotations' tangent vectors, so steady
camera motion is not biased), using registered neighbours only, so a failure never drags
its neighbours.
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
    if len(xy) == 0:  # nothing to match: a blank frame, or a render that misses the object
        return xy, np.zeros((0, 128), np.float32)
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
    """References of `run` (module notes), rendered with their larger side at `reference_size`
    pixels (the frames' size is a good choice: SIFT then sees the texture at the same scale)."""
    from relight.geometry.rays import RayCaster
    from relight.inverse.relighting import render_run

    cameras = [run.scene.cameras[i] for i in pick_views(run.scene.cameras, MAX_REFERENCES)]
    cameras = [c.scaled(reference_size / max(c.width, c.height)) for c in cameras]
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


def _solve(p2, p3, K, size, min_inliers, max_error) -> Pose:
    import pycolmap

    h, w = size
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


def register_frame(image: np.ndarray, K: np.ndarray, refs: References, previous: Pose | None = None,
                   nearest: int = 4, min_inliers: int = 15, max_error: float | None = None,
                   render=None, caster=None, rounds: int = 1) -> Pose:
    """The pose of one frame (linear [H, W, 3]) with intrinsics `K` (module notes).

    `max_error`: RANSAC's reprojection threshold (px; default 0.4 % of the image diagonal,
    ≥ 1.5). With `render(camera) -> [H, W, 3]` (the run under its recovered light) and the
    mesh's `caster`, the pose is verified and refined by render-and-compare (`refine`): the
    pose from the training views first, then, if it gives none or it fails the check,
    `previous` (tracking); the first start that the check confirms is the frame's pose, and
    a frame that none confirms is not registered. With the refinement, a pose from the
    training views needs only `min_inliers` / 2 (≥ 6) inliers: it is a hypothesis that the
    refinement must confirm with `min_inliers`."""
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
    refining = render is not None and caster is not None and rounds > 0
    # with a refinement to verify it, a coarse pose needs fewer inliers: it is only a hypothesis
    coarse_min = max(6, min_inliers // 2) if refining else min_inliers
    pose = _solve(np.concatenate(p2), np.concatenate(p3), K, (h, w), coarse_min, max_error)
    if not refining:
        return pose
    starts = [p for p in (pose, previous) if p is not None and p.ok]
    verified = refine(image, K, starts, render, caster, min_inliers, max_error, rounds, (xy, d))
    if verified.ok:
        return verified
    # a pose the render contradicts is not kept, however many inliers the training views gave
    reason = pose.reason or f"{pose.inliers} inliers against the training views"
    if starts:
        reason += f"; render-and-compare from {' or '.join(_start_names(starts, pose))} failed ({verified.reason})"
    return Pose(None, None, pose.inliers, pose.matches, reason)


def _start_names(starts: list[Pose], coarse: Pose) -> list[str]:
    return ["the training views' pose" if p is coarse else "the previous frame's pose" for p in starts]


def refine(image: np.ndarray, K: np.ndarray, starts: list[Pose], render, caster, min_inliers: int = 15,
           max_error: float | None = None, rounds: int = 1, frame_features=None) -> Pose:
    """Render-and-compare from each pose of `starts` in turn; the first one confirmed.

    A round matches the frame's SIFT features against those of the run rendered from the
    current pose (`render(camera) -> [H, W, 3]`; nearly the same view, so many more and more
    exact matches than against the training views), lifts the render's keypoints to the mesh
    through that pose (`caster`), and solves the pose again (RANSAC, `min_inliers` inliers
    needed); `rounds` rounds from each start, a failed round ends it. A start is confirmed
    when its first round succeeds; the pose is that of its last successful round. Not
    registered (`ok` False, the last failure as `reason`) when no start is confirmed.
    `frame_features`: the frame's (keypoints, descriptors) when already extracted."""
    from relight.geometry.cameras import Camera

    h, w = image.shape[:2]
    xy, d = frame_features if frame_features is not None else features(image)
    failure = Pose(None, None, 0, 0, "no start pose")
    for start in starts:
        verified = None
        for _ in range(rounds):
            camera = Camera("render", w, h, K, start.R, start.t)
            rxy, rd = features(render(camera))
            X, hit = lift(caster, camera, rxy)
            a, b = match(d, rd[hit])
            refined = _solve(xy[a], X[hit][b], K, (h, w), min_inliers, max_error)
            if not refined.ok:
                failure = refined
                break
            verified = start = refined
        if verified is not None:
            return verified
    return Pose(None, None, failure.inliers, failure.matches, failure.reason)


def _neighbours(poses: list[Pose], k: int, max_gap: int) -> tuple[int | None, int | None]:
    """The nearest registered frames before and after k, within `max_gap` frames (or None)."""
    before = next((j for j in range(k - 1, max(-1, k - 1 - max_gap), -1) if poses[j].ok), None)
    after = next((j for j in range(k + 1, min(len(poses), k + 1 + max_gap)) if poses[j].ok), None)
    return before, after


def predict(poses: list[Pose], k: int, max_gap: int = 4) -> list[Pose]:
    """Start poses for frame k from its registered neighbours within `max_gap` frames: the
    interpolation of the nearest on each side at k's time (rotation slerp, centre linear)
    when there are both, then the neighbours' own poses (the nearer first)."""
    before, after = _neighbours(poses, k, max_gap)
    out = []
    if before is not None and after is not None:
        f = (k - before) / (after - before)
        a, b = poses[before], poses[after]
        R = _slerp(a.R, b.R, f)
        c = (1 - f) * (-a.R.T @ a.t) + f * (-b.R.T @ b.t)
        out.append(Pose(R, -R @ c, 0, 0))
    near = sorted((j for j in (before, after) if j is not None), key=lambda j: abs(j - k))
    return out + [poses[j] for j in near]


def retry(poses: list[Pose], image_of, K: np.ndarray, render, caster, min_inliers: int = 15,
          max_error: float | None = None, rounds: int = 1, max_gap: int = 4, skip=()) -> dict[int, Pose]:
    """A second pass over the frames that did not register: render-and-compare (`refine`,
    the same check as the first pass) from the poses `predict` gives from their registered
    neighbours on both sides, repeated while it registers frames (one it registers gives its
    failed neighbours new starts; a frame is tried again only with other neighbours).
    `image_of(ks) -> {k: image}` gives the frames; `skip`: frames not to try (retried
    before). Returns the frames it tried, each with its pose (registered, or not with the
    first pass's reason and the second's)."""
    tried: dict[int, Pose] = {}
    used: dict[int, tuple] = {}  # frame → the neighbours it was last tried from
    first_reason = {k: p.reason for k, p in enumerate(poses) if not p.ok}
    poses = list(poses)
    while True:
        near = {k: _neighbours(poses, k, max_gap) for k, p in enumerate(poses) if not p.ok and k not in skip}
        todo = [k for k, n in near.items() if n != (None, None) and used.get(k) != n]
        if not todo:
            return tried
        images = image_of(todo)
        progress = False
        for k in todo:
            used[k] = _neighbours(poses, k, max_gap)  # as `predict` sees them now (the sweep may have added one)
            pose = refine(images[k], K, predict(poses, k, max_gap), render, caster, min_inliers, max_error, rounds)
            if pose.ok:
                progress = True
            else:
                pose = Pose(None, None, poses[k].inliers, poses[k].matches,
                            f"{first_reason[k]} (second pass from its neighbours' poses: {pose.reason})")
            tried[k] = poses[k] = pose
        if not progress:
            return tried


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (degrees) of the rotation A·Bᵀ."""
    c = (np.trace(A @ B.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _slerp(A: np.ndarray, B: np.ndarray, f: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation, Slerp

    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A, B])))([f]).as_matrix()[0]


def _badness(poses: list[Pose], k: int, a: int, b: int, max_jump_deg: float = 3.0,
             max_jump_rel: float = 0.05) -> float:
    """How far pose k is outside the tolerance of the interpolation of registered poses a < k < b
    at its time (> 1: an outlier; `outliers`' rule)."""
    centre = {j: -poses[j].R.T @ poses[j].t for j in (a, k, b)}
    f = (k - a) / (b - a)
    R = _slerp(poses[a].R, poses[b].R, f)
    c = (1 - f) * centre[a] + f * centre[b]
    room = 0.5 * np.linalg.norm(centre[b] - centre[a]) + max_jump_rel * np.linalg.norm(centre[k])
    return max(rotation_error_deg(poses[k].R, R) / max_jump_deg, np.linalg.norm(centre[k] - c) / room)


def outliers(poses: list[Pose], max_jump_deg: float = 3.0, max_jump_rel: float = 0.05,
             max_gap: int = 3) -> list[int]:
    """The registered frames whose poses disagree with their neighbours' (sorted; what `smooth`
    drops). A pose between two registered neighbours (the nearest on each side, at most
    `max_gap` frames away) is an outlier when its rotation is more than `max_jump_deg` from
    their slerp at its time, or its centre farther from their linear interpolation than half
    their distance plus `max_jump_rel` × its distance from the origin (the chord of an orbit,
    with room). A pose with a neighbour on one side only is kept. The worst offender is
    dropped first and the rest looked at again (an outlier makes its neighbours look bad too)."""
    keep = [k for k, p in enumerate(poses) if p.ok]
    dropped = []

    def badness(i: int) -> float:
        k = keep[i]
        a = keep[i - 1] if i > 0 and k - keep[i - 1] <= max_gap else None
        b = keep[i + 1] if i + 1 < len(keep) and keep[i + 1] - k <= max_gap else None
        return 0.0 if a is None or b is None else _badness(poses, k, a, b, max_jump_deg, max_jump_rel)

    while keep:
        scores = [badness(i) for i in range(len(keep))]
        worst = int(np.argmax(scores))
        if scores[worst] <= 1.0:
            break
        dropped.append(keep.pop(worst))
    return sorted(dropped)


OUTLIER = "pose disagrees with its neighbours'"


def recheck(poses: list[Pose], image_of, K: np.ndarray, render, caster, min_inliers: int = 15,
            max_error: float | None = None, rounds: int = 1, max_gap: int = 4, skip=(),
            max_jump_deg: float = 3.0, max_jump_rel: float = 0.05) -> dict[int, Pose]:
    """A third pass over the frames whose registered poses are `outliers` (RANSAC or the
    render-and-compare of the first passes settled on a wrong pose): render-and-compare
    (`refine`, the same check as the other passes) from each pose `predict` gives from their
    neighbours with the outliers taken out (their interpolation first). A start's result is
    kept only when the render confirms it AND it agrees with those neighbours (`outliers`'
    rule against its nearest kept neighbours, at most 3 frames away on each side, both
    needed); else the frame is not registered (reason: the outlier's, then why each start
    failed). Repeated while the poses it gives make other frames outliers. `image_of(ks) -> {k: image}` gives
    the frames; `skip`: frames not to try (rechecked before). Returns the frames it tried,
    each with its new pose (registered or not)."""
    tried: dict[int, Pose] = {}
    poses = list(poses)
    while True:
        bad = outliers(poses, max_jump_deg, max_jump_rel)
        todo = [k for k in bad if k not in skip and k not in tried]
        if not todo:
            return tried
        clean = list(poses)
        for k in bad:
            clean[k] = Pose(None, None, poses[k].inliers, poses[k].matches, OUTLIER)
        images = image_of(todo)
        for k in todo:
            why = []
            result = Pose(None, None, poses[k].inliers, poses[k].matches, OUTLIER)
            for start in predict(clean, k, max_gap):
                pose = refine(images[k], K, [start], render, caster, min_inliers, max_error, rounds)
                if not pose.ok:
                    why.append(f"render-and-compare failed ({pose.reason})")
                    continue
                trial = list(clean)
                trial[k] = pose
                a, b = _neighbours(trial, k, 3)
                if a is None or b is None:
                    why.append("no registered neighbours on both sides to check it against")
                    continue
                if _badness(trial, k, a, b, max_jump_deg, max_jump_rel) > 1.0:
                    why.append("its pose still disagrees")
                    continue
                result = pose
                break
            if not result.ok:
                result.reason = f"{OUTLIER} (rechecked from their poses: {'; '.join(why) or 'no start'})"
            tried[k] = poses[k] = clean[k] = result


def smooth(poses: list[Pose], sigma: float = 1.0, max_jump_deg: float = 3.0, max_jump_rel: float = 0.05) -> list[Pose]:
    """Poses with `outliers` dropped (reason: `OUTLIER`) and the rest Gaussian-filtered over
    time (module notes). σ = 0 keeps the poses (outliers still dropped)."""
    ok = [k for k, p in enumerate(poses) if p.ok]
    centres = {k: -poses[k].R.T @ poses[k].t for k in ok}
    out = list(poses)
    dropped = set(outliers(poses, max_jump_deg, max_jump_rel))
    for k in dropped:
        out[k] = Pose(None, None, poses[k].inliers, poses[k].matches, OUTLIER)
    keep = [k for k in ok if k not in dropped]
    if sigma <= 0:
        return out
    from scipy.spatial.transform import Rotation

    radius = max(1, int(math.ceil(3 * sigma)))
    for k in keep:
        near = np.array([j for j in keep if abs(j - k) <= radius])
        weights = np.exp(-0.5 * ((near - k) / sigma) ** 2)
        # a local linear fit (Gaussian-weighted): constant camera motion passes unbiased, at the
        # ends of the clip too, where a plain average would pull the pose towards the middle
        A = np.stack([np.ones(len(near)), near - k], 1) * np.sqrt(weights)[:, None]
        if len(near) < 3:
            A = A[:, :1]
        rotvec = np.stack([Rotation.from_matrix(poses[j].R @ poses[k].R.T).as_rotvec() for j in near])
        values = np.concatenate([rotvec, np.stack([centres[j] for j in near])], 1) * np.sqrt(weights)[:, None]
        fitted = np.linalg.lstsq(A, values, rcond=None)[0][0]
        R = Rotation.from_rotvec(fitted[:3]).as_matrix() @ poses[k].R
        out[k] = Pose(R, -R @ fitted[3:], poses[k].inliers, poses[k].matches)
    return out
