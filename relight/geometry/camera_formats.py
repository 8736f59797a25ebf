"""Camera formats users arrive with, and how to compare two camera sets.

COLMAP (text/binary models) is read and written by `relight.geometry.cameras`; its `Camera`
is already the OpenCV convention (x right, y down, z forward; `x_cam = R x_world + t`;
pixel centres at +0.5). Here: IDR/NeuS `cameras_sphere.npz` (`world_mat_i` = K·[R|t] as 4×4,
`scale_mat_i` maps the unit sphere onto the object) and NeRF-style `transforms.json`
(camera-to-world matrices in OpenGL axes: x right, y up, z backwards), plus the Umeyama
similarity between two camera sets and the pose errors after it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from jaxtyping import Float

from relight.errors import UserError
from relight.files import read_json
from relight.geometry.cameras import Camera

# OpenCV camera axes -> OpenGL camera axes (and back): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


def _check_rotation(R: np.ndarray, where: str) -> None:
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise UserError(f"{where}: not a rotation (orthonormal, det +1)")


# --- IDR / NeuS cameras_sphere.npz -------------------------------------------------------------


def read_idr(path: str | Path, width: int, height: int, names: list[str] | None = None,
             unit_sphere: bool = True) -> list[Camera]:
    """Cameras from an IDR/NeuS `cameras_sphere.npz`, in the unit-sphere frame by default.

    unit_sphere: express the cameras in the frame where the object is the unit sphere
    (`P = world_mat · scale_mat`, what IDR/NeuS train in); False keeps the capture's world.
    names: one per camera index (default "000000.png"-style indices).
    """
    import cv2

    path = Path(path)
    try:
        data = np.load(path)
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: cannot read IDR cameras ({error})") from None
    count = len([k for k in data.files if k.startswith("world_mat_") and not k.startswith("world_mat_inv")])
    if count == 0:
        raise UserError(f"{path}: no world_mat_<i> arrays (not an IDR/NeuS cameras file)")
    names = names if names is not None else [f"{i:06d}.png" for i in range(count)]
    if len(names) != count:
        raise UserError(f"{path}: {count} cameras for {len(names)} images")
    cameras = []
    for i, name in enumerate(names):
        P = data[f"world_mat_{i}"].astype(np.float64)
        if unit_sphere:
            P = P @ data[f"scale_mat_{i}"].astype(np.float64)
        K, R, centre_h = cv2.decomposeProjectionMatrix(P[:3, :4])[:3]
        K = K / K[2, 2]
        # decomposeProjectionMatrix may return K with negative diagonal entries; move the
        # signs into R so that K has a positive focal length, as a pinhole camera must.
        signs = np.diag(np.sign(np.diag(K)))
        K, R = K @ signs, signs @ R
        if np.linalg.det(R) < 0:  # P was given up to a negative scale
            R = -R
        centre = centre_h[:3, 0] / centre_h[3, 0]
        cameras.append(Camera(name=name, width=width, height=height, K=K, R=R, t=-R @ centre))
    return cameras


def write_idr(cameras: list[Camera], path: str | Path,
              scale_mat: Float[np.ndarray, "4 4"] | None = None) -> None:
    """Write `cameras_sphere.npz`; `cameras` are in the unit-sphere frame that `scale_mat`
    (default identity) maps onto the capture's world, as `read_idr` returns them."""
    from relight.files import atomic_savez

    S = np.eye(4) if scale_mat is None else np.asarray(scale_mat, np.float64)
    arrays = {}
    for i, cam in enumerate(cameras):
        P = np.eye(4)
        P[:3, :4] = cam.K @ np.hstack([cam.R, cam.t[:, None]])
        world = P @ np.linalg.inv(S)
        arrays |= {f"world_mat_{i}": world, f"world_mat_inv_{i}": np.linalg.inv(world),
                   f"scale_mat_{i}": S, f"scale_mat_inv_{i}": np.linalg.inv(S)}
    atomic_savez(path, **arrays)


# --- NeRF transforms.json -----------------------------------------------------------------------


def to_nerf(cameras: list[Camera]) -> dict:
    """A NeRF/instant-ngp `transforms.json` object: per-frame intrinsics and camera-to-world
    `transform_matrix` in OpenGL camera axes; `file_path` is the camera name."""
    frames = []
    for cam in cameras:
        c2w = np.eye(4)
        c2w[:3, :3] = cam.R.T @ _CV_TO_GL
        c2w[:3, 3] = cam.center
        frames.append({
            "file_path": cam.name, "w": cam.width, "h": cam.height,
            "fl_x": float(cam.K[0, 0]), "fl_y": float(cam.K[1, 1]),
            "cx": float(cam.K[0, 2]), "cy": float(cam.K[1, 2]),
            "transform_matrix": c2w.tolist(),
        })
    return {"camera_model": "OPENCV", "frames": frames}


def from_nerf(data: dict, where: str = "transforms.json") -> list[Camera]:
    """Cameras from a `transforms.json` object. Intrinsics per frame or at the top level, as
    `fl_x`/`fl_y`/`cx`/`cy` or Blender's `camera_angle_x` (then `cx, cy` = image centre);
    `cx, cy` are in COLMAP's convention (the top-left pixel centre is at 0.5), as nerfstudio's."""
    cameras = []
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{where}: no 'frames' list")
    for i, frame in enumerate(frames):
        item = {**data, **frame}
        try:
            w, h = int(item["w"]), int(item["h"])
            fx = float(item["fl_x"]) if "fl_x" in item else 0.5 * w / np.tan(0.5 * float(item["camera_angle_x"]))
            fy = float(item.get("fl_y", fx))
            cx, cy = float(item.get("cx", w / 2)), float(item.get("cy", h / 2))
            c2w = np.asarray(item["transform_matrix"], np.float64)
        except KeyError as error:
            raise UserError(f"{where}: frame {i} lacks {error}") from None
        if c2w.shape not in ((4, 4), (3, 4)) or not np.isfinite(c2w).all():
            raise UserError(f"{where}: frame {i}: transform_matrix must be a finite 4x4 matrix")
        R = (c2w[:3, :3] @ _CV_TO_GL).T
        _check_rotation(R, f"{where}: frame {i} transform_matrix")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cameras.append(Camera(name=str(item.get("file_path", f"{i:06d}")), width=w, height=h,
                              K=K, R=R, t=-R @ c2w[:3, 3]))
    return cameras


def read_nerf(path: str | Path) -> list[Camera]:
    return from_nerf(read_json(path), str(path))


def write_nerf(cameras: list[Camera], path: str | Path) -> None:
    from relight.files import atomic_write_text

    atomic_write_text(path, json.dumps(to_nerf(cameras), indent=2) + "\n")


# --- similarity alignment and pose errors -------------------------------------------------------


def umeyama(src: Float[np.ndarray, "N 3"], dst: Float[np.ndarray, "N 3"], scale: bool = True
            ) -> tuple[float, Float[np.ndarray, "3 3"], Float[np.ndarray, 3]]:
    """Least-squares similarity `dst ≈ s · R · src + t` (Umeyama 1991), float64.

    Needs N ≥ 3 points not all on a line."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama: need matching [N ≥ 3, 3] arrays, got {src.shape}, {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, never a reflection
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / xs.var(0).sum()) if scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def transform_cameras(cameras: list[Camera], s: float, R: np.ndarray, t: np.ndarray) -> list[Camera]:
    """The same cameras after the world moves by `x' = s R x + t` (images unchanged)."""
    out = []
    for cam in cameras:
        R_new = cam.R @ R.T
        centre = s * R @ cam.center + t
        out.append(Camera(name=cam.name, width=cam.width, height=cam.height, K=cam.K,
                          R=R_new, t=-R_new @ centre))
    return out


def pose_errors(estimate: list[Camera], reference: list[Camera], align: str = "centers") -> dict:
    """Align `estimate` to `reference` (matched by name) by a similarity and measure per camera
    the rotation angle (degrees) and centre distance (reference units).

    align: "centers" — Umeyama on the camera centres; "poses" — the rotation from the
    orientations instead (chordal mean of R_refᵀ R_est), then scale and shift from the centres:
    needed when the centres are nearly collinear (a short arc), which leaves Umeyama's rotation
    about that line undetermined.
    Returns {"matched", "scale", "R", "t" (estimate → reference), "rotation_deg",
    "center_error" (lists, reference order), "median_rotation_deg", "median_center_error"}."""
    by_name = {cam.name: cam for cam in estimate}
    pairs = [(by_name[ref.name], ref) for ref in reference if ref.name in by_name]
    if len(pairs) < 3:
        raise ValueError(f"pose errors: only {len(pairs)} cameras in common (need ≥ 3)")
    src = np.stack([e.center for e, _ in pairs])
    dst = np.stack([r.center for _, r in pairs])
    s, R, t = umeyama(src, dst)
    if align == "poses":
        U, _, Vt = np.linalg.svd(sum(r.R.T @ e.R for e, r in pairs))
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        xs, xd = src - src.mean(0), dst - dst.mean(0)
        s = float((xd * (xs @ R.T)).sum() / (xs**2).sum())
        t = dst.mean(0) - s * R @ src.mean(0)
    elif align != "centers":
        raise ValueError(f"align: expected 'centers' or 'poses', got {align!r}")
    aligned = transform_cameras([e for e, _ in pairs], s, R, t)
    rotation, centre = [], []
    for est, (_, ref) in zip(aligned, pairs, strict=True):
        cos = 0.5 * (np.trace(est.R @ ref.R.T) - 1.0)
        rotation.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
        centre.append(float(np.linalg.norm(est.center - ref.center)))
    return {
        "matched": len(pairs), "scale": s, "R": R.tolist(), "t": t.tolist(),
        "rotation_deg": rotation, "center_error": centre,
        "median_rotation_deg": float(np.median(rotation)),
        "median_center_error": float(np.median(centre)),
    }
