"""Ray casting against a triangle mesh with Embree (embreex): closest hits and shadow rays.

Embree works in float32. Rays leaving a surface must start off it, or they hit the triangle they
start on: `offset_origins` moves the origin along the geometric normal, to the side the ray leaves
towards, by an epsilon that scales with the coordinates' magnitude (float32 spacing grows with it)
and with the scene size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# Rays per Embree call: bounds the temporaries (Embree's ray packets are ~100 B per ray).
CHUNK = 1 << 20
# Relative origin offset: a few hundred float32 ulps of the coordinates, and of the scene size.
OFFSET_RELATIVE = 1e-5


@dataclass
class Hits:
    """Closest hits of N rays: `t [N]` (inf on miss), `face [N]` int64 (−1 on miss),
    `bary [N, 2]` Embree's (u, v) with point = (1−u−v)·v0 + u·v1 + v·v2, `hit [N]` bool."""

    t: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


def _rays(origins, directions, unit: bool = False) -> tuple[np.ndarray, np.ndarray]:
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float32).reshape(-1, 3))
    if unit:
        d = np.ascontiguousarray(np.asarray(directions, dtype=np.float32).reshape(-1, 3))
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
        return o, d
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(norm > 0, d / np.where(norm > 0, norm, 1.0), 0.0)
    return o, np.ascontiguousarray(d.astype(np.float32))


class RayCaster:
    """Embree scene of one triangle mesh: vertices [V, 3], faces [F, 3] (int)."""

    def __init__(self, vertices, faces):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
        faces = np.ascontiguousarray(np.asarray(faces, dtype=np.int32))
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"expected vertices [V, 3] and faces [F, 3], got {vertices.shape}, {faces.shape}")
        if len(faces) == 0:
            raise ValueError("ray caster: the mesh has no faces")
        self.vertices, self.faces = vertices, faces
        self.scale = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 1.0
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=vertices, indices=faces)

    def __getstate__(self) -> dict:
        # an Embree scene does not pickle: the caster travels as its mesh (to worker processes)
        return {"vertices": self.vertices, "faces": self.faces}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["vertices"], state["faces"])

    @classmethod
    def from_mesh(cls, mesh) -> "RayCaster":
        """From a `trimesh.Trimesh` (or anything with `.vertices` and `.faces`)."""
        return cls(mesh.vertices, mesh.faces)

    def _run(self, origins, directions, t_max, query: str, unit: bool = False):
        o, d = _rays(origins, directions, unit)
        n = len(o)
        dists = None
        if t_max is not None:
            # a writable copy: embree refuses read-only buffers (broadcast views are)
            dists = np.array(np.broadcast_to(np.asarray(t_max, dtype=np.float32), (n,)))
        for start in range(0, n, CHUNK):
            stop = min(start + CHUNK, n)
            kwargs = {} if dists is None else {"dists": dists[start:stop]}
            if query == "OCCLUDED":
                yield start, stop, self._scene.run(o[start:stop], d[start:stop], query="OCCLUDED", **kwargs)
            else:
                yield start, stop, self._scene.run(o[start:stop], d[start:stop], output=1, **kwargs)

    def intersect(self, origins, directions, t_max=None) -> Hits:
        """Closest hits of rays origins [N, 3] + t·directions [N, 3] (normalised here), t < t_max."""
        n = int(np.asarray(origins).size // 3)
        t = np.full(n, np.inf)
        face = np.full(n, -1, dtype=np.int64)
        bary = np.zeros((n, 2))
        for start, stop, res in self._run(origins, directions, t_max, "INTERSECT"):
            prim = res["primID"].astype(np.int64)
            hit = prim >= 0
            face[start:stop] = prim
            t[start:stop] = np.where(hit, res["tfar"], np.inf)
            bary[start:stop, 0] = np.where(hit, res["u"], 0.0)
            bary[start:stop, 1] = np.where(hit, res["v"], 0.0)
        return Hits(t=t, face=face, bary=bary)

    def intersect_from(self, origin, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest hits of rays from one point `origin [3]` along unit float32 `directions
        [N, 3]` (not normalised again, no float64 copies: primary rays of a camera):
        (hit indices [n] int64, face [n] int64, barycentrics (u, v) [n, 2] float32)."""
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        index, face, bary = [], [], []
        for start in range(0, len(d), CHUNK):
            chunk = d[start:start + CHUNK]
            o = np.ascontiguousarray(np.broadcast_to(np.asarray(origin, np.float32), chunk.shape))
            res = self._scene.run(o, chunk, output=1)
            hit = np.flatnonzero(res["primID"] >= 0)
            index.append(hit + start)
            face.append(res["primID"][hit].astype(np.int64))
            bary.append(np.stack([res["u"][hit], res["v"][hit]], -1).astype(np.float32))
        if not index:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        return np.concatenate(index), np.concatenate(face), np.concatenate(bary)

    def occluded(self, origins, directions, t_max=None, unit: bool = False) -> np.ndarray:
        """bool [N]: whether anything lies on the ray before t_max (default: infinity).

        `unit=True`: the directions are unit already (float32 is best), not normalised again."""
        n = int(np.asarray(origins).size // 3)
        out = np.zeros(n, dtype=bool)
        for start, stop, res in self._run(origins, directions, t_max, "OCCLUDED", unit):
            out[start:stop] = res != -1
        return out

    def interpolate(self, hits: Hits, attribute) -> np.ndarray:
        """Per-vertex attribute [V, C] interpolated at the hits: [N, C] (zeros on misses)."""
        attribute = np.asarray(attribute)
        f = np.where(hits.hit, hits.face, 0)
        tri = attribute[self.faces[f]]  # [N, 3, C]
        u, v = hits.bary[:, :1], hits.bary[:, 1:]
        value = (1.0 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
        return np.where(hits.hit[:, None], value, 0.0)

    def offset_origins(self, points, geometric_normals, directions) -> np.ndarray:
        """Points [N, 3] moved off their surface towards `directions` [N, 3]: see the module notes."""
        p = np.asarray(points, dtype=np.float64)
        return offset_origins(p, geometric_normals, directions, self.scale)


def offset_origins(points, normals, directions, scene_scale: float = 1.0) -> np.ndarray:
    """points + ε·s·n with s = sign(n·direction) and ε = OFFSET_RELATIVE·(|p|∞ + scene_scale).

    points, normals, directions: [N, 3] (normals need not be unit; zero normals fall back to
    moving along the direction). Returns float64 [N, 3]."""
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), d)
    side = np.where((n * d).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    eps = OFFSET_RELATIVE * (np.abs(p).max(axis=-1, keepdims=True) + scene_scale)
    return p + eps * side * n
