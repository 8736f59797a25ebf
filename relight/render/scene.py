"""What the renderers shade: a mesh with smooth normals and a DEFAULT-BRDF material
(`ShadedMesh`), the surface it shows along rays (`SurfaceHits`: per view, the primary hits of
its pixel rays), and the procedural demo scene (mesh + HDR sky).

Not to be confused with the scene *folder* of `relight reconstruct` (`relight.geometry.scene.Scene`)
and its per-view G-buffers (`relight.geometry.gbuffer.GBuffer`: hits, faces, texel ids, no
material); `relight render --scene` reads those. `Scene` and `GBuffer` here are the old names
of `ShadedMesh` and `SurfaceHits`, kept for callers outside the renderer.

Shading normals are trimesh's area-weighted vertex normals interpolated by the barycentrics of
the hit; every renderer (SG, Monte Carlo, the Mitsuba cross-check) receives the same ones.
UVs follow trimesh (OBJ convention: v = 0 at the bottom row of the texture). Textures are
stored linear (sRGB-decoded on read) and looked up bilinearly with wrapping, as Mitsuba 3's
`bitmap` with `raw=False` and default filtering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float


__all__ = ["GBuffer", "Material", "Scene", "ShadedMesh", "SurfaceHits", "demo_cameras", "demo_mesh", "demo_sky", "surface"]


@dataclass(frozen=True)
class Material:
    """DEFAULT BRDF parameters: `albedo` RGB (linear) or a linear `texture [h, w, 3]` looked up
    by UV, scalar `specular` and GGX `alpha`."""

    albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)
    specular: float = 0.0
    alpha: float = 0.3
    texture: np.ndarray | None = None

    def albedo_at(self, uv: Float[np.ndarray, "N 2"] | None, n: int) -> Float[np.ndarray, "N 3"]:
        if self.texture is None:
            return np.broadcast_to(np.asarray(self.albedo, dtype=np.float64), (n, 3)).copy()
        h, w = self.texture.shape[:2]
        x = np.mod(uv[:, 0], 1.0) * w - 0.5
        y = np.mod(1.0 - uv[:, 1], 1.0) * h - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        j0, i0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
        j1, i1 = (j0 + 1) % w, (i0 + 1) % h
        t = self.texture.astype(np.float64)
        top = t[i0, j0] * (1 - fx) + t[i0, j1] * fx
        bottom = t[i1, j0] * (1 - fx) + t[i1, j1] * fx
        return top * (1 - fy) + bottom * fy


@dataclass
class SurfaceHits:
    """Surface samples of a set of rays: `hit [N]`, and for the hits (M of them) `position`,
    geometric normal `ng`, shading normal `ns`, `view` ωo (unit, towards the eye) `[M, 3]`,
    `albedo [M, 3]`, `specular [M]`, `alpha [M]` (float64 numpy)."""

    hit: np.ndarray
    position: np.ndarray
    ng: np.ndarray
    ns: np.ndarray
    view: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray
    alpha: np.ndarray

    def repeat(self, count: int) -> "SurfaceHits":
        """The hits repeated `count` times (for several samples per point in one batch)."""
        fields = ("position", "ng", "ns", "view", "albedo", "specular", "alpha")
        tiled = {f: np.concatenate([getattr(self, f)] * count) for f in fields}
        return SurfaceHits(hit=np.tile(self.hit, count), **tiled)


class ShadedMesh:
    """A triangle mesh (`trimesh.Trimesh`) with one material, and its Embree ray caster."""

    def __init__(self, mesh, material: Material):
        from relight.geometry.rays import RayCaster

        if material.texture is not None and getattr(mesh.visual, "uv", None) is None:
            raise ValueError("albedo texture: the mesh has no UV coordinates")
        self.mesh = mesh
        self.material = material
        self.caster = RayCaster.from_mesh(mesh)
        self.vertex_normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        uv = getattr(mesh.visual, "uv", None)
        self.uv = None if uv is None else np.asarray(uv, dtype=np.float64)

    def trace(self, origins: Float[np.ndarray, "N 3"], directions: Float[np.ndarray, "N 3"]) -> SurfaceHits:
        """Closest hits of the rays and the surface there (see `SurfaceHits`)."""
        hits = self.caster.intersect(origins, directions)
        hit = hits.hit
        d = directions[hit]
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        position = origins[hit] + hits.t[hit, None] * d
        sub = type(hits)(t=hits.t[hit], face=hits.face[hit], bary=hits.bary[hit])
        ns = self.caster.interpolate(sub, self.vertex_normals)
        ns /= np.maximum(np.linalg.norm(ns, axis=-1, keepdims=True), 1e-30)
        uv = None if self.uv is None else self.caster.interpolate(sub, self.uv)
        m = self.material
        count = int(hit.sum())
        return SurfaceHits(
            hit=hit,
            position=position,
            ng=self.face_normals[sub.face],
            ns=ns,
            view=-d,
            albedo=m.albedo_at(uv, count),
            specular=np.full(count, m.specular),
            alpha=np.full(count, m.alpha),
        )


# the old names (module notes)
Scene = ShadedMesh
GBuffer = SurfaceHits


# --- the procedural demo scene ------------------------------------------------------------------


def demo_mesh(subdivisions: int = 5):
    """A smooth convex pebble: an icosphere squashed to a superellipsoid-like shape (no data)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = sphere.vertices
    # radial scaling by a smooth positive function keeps the surface star-shaped and, with these
    # gentle amplitudes, convex; the shape breaks the symmetry so highlights move across it.
    scale = np.array([1.0, 0.75, 0.9])
    bulge = 1.0 + 0.06 * v[:, 0] * v[:, 1] + 0.04 * v[:, 2]
    mesh = trimesh.Trimesh(v * scale * bulge[:, None], sphere.faces, process=False)
    return mesh


def demo_sky(height: int = 256, sun_elevation_deg: float = 35.0, sun_azimuth_deg: float = 60.0,
             sun_radiance: float = 4.0e4, sun_radius_deg: float = 1.5) -> np.ndarray:
    """A procedural HDR sky `[H, 2H, 3]` (float32, linear): a blue gradient sky brightening
    towards the horizon and around the sun, a warm ground, and a sun disk of radiance
    `sun_radiance` (a compact peak holding most of the energy, as in real sunny maps)."""
    from relight.lighting import envmap

    dirs = envmap.directions(height, 2 * height).numpy()
    y = dirs[..., 1]
    el, az = math.radians(sun_elevation_deg), math.radians(sun_azimuth_deg)
    sun = np.array([math.cos(el) * math.sin(az), math.sin(el), -math.cos(el) * math.cos(az)])
    cos_sun = dirs @ sun
    up = np.clip(y, 0.0, 1.0)[..., None]
    zenith, horizon = np.array([0.25, 0.45, 1.0]), np.array([0.9, 1.0, 1.1])
    sky = horizon + (zenith - horizon) * up**0.5
    sky = sky * (1.0 + 2.0 * np.exp(8.0 * (cos_sun - 1.0)))[..., None]  # circumsolar glow
    ground = np.array([0.35, 0.3, 0.22]) * (0.6 + 0.4 * np.clip(-y, 0.0, 1.0))[..., None]
    image = np.where((y >= 0)[..., None], sky, ground)
    disk = cos_sun >= math.cos(math.radians(sun_radius_deg))
    image[disk] = sun_radiance * np.array([1.0, 0.95, 0.85])
    return image.astype(np.float32)


def demo_cameras(count: int = 2, size: int = 128, distance: float = 3.2):
    """`count` views around the origin at 20° elevation, 40° field of view, square `size`²."""
    from relight.geometry.cameras import Camera

    cameras = []
    focal = 0.5 * size / math.tan(math.radians(20.0))
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    for i in range(count):
        az = math.radians(20.0 + 360.0 * i / count)
        el = math.radians(20.0)
        centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        cameras.append(Camera(f"view_{i:02d}.png", size, size, K, R, -R @ centre))
    return cameras


def surface(g: SurfaceHits, dtype=None, device=None):
    """The hits as a `relight.render.shading.Surface` (torch, float32 default)."""
    import torch

    from relight.render.shading import Surface

    dtype = dtype or torch.float32

    def t(x):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)

    return Surface(t(g.ns), t(g.view), t(g.albedo), t(g.specular)[:, None], t(g.alpha).clamp(1e-4, 1.0))
