"""Per-view G-buffers by ray casting (Embree through `relight.geometry.rays`).

A G-buffer holds, per pixel of a camera: hit mask, face id, barycentrics (Embree's u, v:
point = (1−u−v)·v0 + u·v1 + v·v2) — the primary data — and what follows from them and the
mesh: world position, shading normal (interpolated vertex normals, normalised, not flipped
towards the viewer, as Mitsuba's `sh_normal`), uv, texel index (`atlas` convention) and depth
(camera z, COLMAP/OpenCV). Rays go through pixel centres (COLMAP: top-left centre at 0.5).

Storage (`save`/`load`): one `gbuffers/<image stem>.npz` per view with only the primary data,
compactly — hit mask as bits, face int32 and barycentrics float16 for hit pixels only
(float16 places a point within 1e-3 of a triangle's size) — plus the camera it was cast for.
Everything else is derived on load. `cast` makes G-buffers for any camera (novel views too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, Int

from relight.errors import UserError
from relight.geometry.atlas import AtlasMesh
from relight.geometry.cameras import Camera


@dataclass
class GBuffer:
    """One view's G-buffer; arrays are [H, W, ...] numpy at the camera's resolution; misses
    hold face −1, texel −1, depth inf and zeros elsewhere."""

    camera: Camera
    hit: Bool[np.ndarray, "H W"]
    face: Int[np.ndarray, "H W"]
    bary: Float[np.ndarray, "H W 2"]
    position: Float[np.ndarray, "H W 3"]
    normal: Float[np.ndarray, "H W 3"]
    uv: Float[np.ndarray, "H W 2"]
    texel: Int[np.ndarray, "H W"]
    depth: Float[np.ndarray, "H W"]


def _interpolate(mesh: AtlasMesh, face: np.ndarray, bary: np.ndarray, attribute: np.ndarray) -> np.ndarray:
    """Per-vertex attribute [V, C] at (face [N], bary [N, 2]) of hit pixels: [N, C] float64."""
    tri = attribute[mesh.faces[face]]  # [N, 3, C]
    u, v = bary[:, :1], bary[:, 1:]
    return (1.0 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]


def assemble(mesh: AtlasMesh, camera: Camera, hit: np.ndarray, face: np.ndarray, bary: np.ndarray) -> GBuffer:
    """The full G-buffer from the primary data: hit bool [H, W], face [N], bary [N, 2] of the
    N hit pixels in row-major order."""
    h, w = hit.shape
    face = face.astype(np.int64)
    bary = bary.astype(np.float64)
    position = _interpolate(mesh, face, bary, mesh.vertices)
    normal = _interpolate(mesh, face, bary, mesh.normals)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    uv = _interpolate(mesh, face, bary, mesh.uv)
    r = mesh.resolution
    col = np.clip((uv[:, 0] * r).astype(np.int64), 0, r - 1)
    row = np.clip((uv[:, 1] * r).astype(np.int64), 0, r - 1)
    depth = position @ camera.R[2] + camera.t[2]

    def full(values, fill, dtype):
        out = np.full((h, w) + values.shape[1:], fill, dtype)
        out[hit] = values
        return out

    return GBuffer(
        camera=camera, hit=hit, face=full(face, -1, np.int64), bary=full(bary, 0.0, np.float32),
        position=full(position, 0.0, np.float32), normal=full(normal, 0.0, np.float32),
        uv=full(uv, 0.0, np.float32), texel=full(row * r + col, -1, np.int64),
        depth=full(depth, np.inf, np.float32),
    )


def cast(mesh: AtlasMesh, cameras: list[Camera], caster=None) -> list[GBuffer]:
    """G-buffers of `cameras` by primary rays through the pixel centres.

    caster: a `rays.RayCaster` of `mesh` to reuse (built here when None)."""
    from relight.geometry.rays import RayCaster

    caster = caster or RayCaster(mesh.vertices, mesh.faces)
    out = []
    for camera in cameras:
        origins, directions = camera.pixel_rays()
        hits = caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3))
        hit = hits.hit.reshape(camera.height, camera.width)
        out.append(assemble(mesh, camera, hit, hits.face[hits.hit], hits.bary[hits.hit]))
    return out


@dataclass
class Hits:
    """The hit pixels of one view, compactly (what `cast` starts from, for callers that need
    only these): `pixel [N]` row-major indices (ascending), `face [N]` int64, Embree's
    barycentrics `bary [N, 2]` float32."""

    pixel: Int[np.ndarray, "N"]
    face: Int[np.ndarray, "N"]
    bary: Float[np.ndarray, "N 2"]


_DIRECTIONS: dict = {}


def _camera_directions(camera: Camera) -> np.ndarray:
    """Unit ray directions through the pixel centres in camera axes, [H, W, 3] float32; kept
    for the last few intrinsics (a clip's frames share one K)."""
    key = (camera.width, camera.height, np.asarray(camera.K, np.float64).tobytes())
    if key not in _DIRECTIONS:
        d = camera.pixel_directions()
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        if len(_DIRECTIONS) >= 4:
            _DIRECTIONS.pop(next(iter(_DIRECTIONS)))
        _DIRECTIONS[key] = d.astype(np.float32)
    return _DIRECTIONS[key]


def primary_hits(mesh: AtlasMesh, camera: Camera, caster) -> Hits:
    """The hit pixels of `camera` on `mesh` (`caster`: its `rays.RayCaster`), the same rays as
    `cast` (pixel centres) in float32: only the pixels inside the box the mesh's vertices
    project to are cast (all of them when a vertex lies behind the camera)."""
    h, w = camera.height, camera.width
    x = mesh.vertices @ camera.R.T + camera.t
    rows, cols = slice(0, h), slice(0, w)
    if (x[:, 2] > 0).all():
        p = x[:, :2] / x[:, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
        c0, r0 = np.floor(p.min(0)).astype(np.int64) - 1
        c1, r1 = np.ceil(p.max(0)).astype(np.int64) + 1
        rows, cols = slice(int(np.clip(r0, 0, h)), int(np.clip(r1, 0, h))), slice(int(np.clip(c0, 0, w)), int(np.clip(c1, 0, w)))
    box = _camera_directions(camera)[rows, cols]
    bh, bw = box.shape[:2]
    if bh == 0 or bw == 0:
        return Hits(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32))
    import torch

    # Rᵀ·d per pixel (torch: numpy's float32 [N, 3] @ [3, 3] is ~10× slower here)
    world = (torch.from_numpy(np.ascontiguousarray(box)).reshape(-1, 3) @ torch.from_numpy(camera.R.astype(np.float32))).numpy()
    index, face, bary = caster.intersect_from(camera.center, world)
    pixel = (index // bw + rows.start) * w + (index % bw + cols.start)
    return Hits(pixel, face, bary)


def _camera_arrays(camera: Camera) -> dict:
    return {"name": np.array(camera.name), "size": np.array([camera.width, camera.height]),
            "K": camera.K, "R": camera.R, "t": camera.t}


def save(gbuffer: GBuffer, path: str | Path) -> None:
    """Write the primary data of one G-buffer to `path` (.npz, atomically)."""
    from relight.files import atomic_savez

    hit = gbuffer.hit
    atomic_savez(
        path, compressed=True, hit_bits=np.packbits(hit.ravel()),
        face=gbuffer.face[hit].astype(np.int32), bary=gbuffer.bary[hit].astype(np.float16),
        **_camera_arrays(gbuffer.camera),
    )


def load(mesh: AtlasMesh, path: str | Path) -> GBuffer:
    """A G-buffer saved by `save`, completed from `mesh` (the scene mesh it was cast on)."""
    path = Path(path)
    try:
        data = np.load(path)
        width, height = (int(x) for x in data["size"])
        camera = Camera(name=str(data["name"]), width=width, height=height,
                        K=data["K"], R=data["R"], t=data["t"])
        hit = np.unpackbits(data["hit_bits"], count=width * height).astype(bool).reshape(height, width)
        face, bary = data["face"], data["bary"]
    except (OSError, KeyError, ValueError) as error:
        raise UserError(f"{path}: not a G-buffer file ({error})") from None
    if len(face) != hit.sum() or (len(face) and face.max() >= len(mesh.faces)):
        raise UserError(f"{path}: G-buffer does not match the scene mesh ({len(mesh.faces)} faces)")
    return assemble(mesh, camera, hit, face, bary)
