"""UV atlas with xatlas, so that materials can live per texel.

Convention: uv in [0, 1]², u across the texture from the left, v down from the top row, as
xatlas lays out its atlas image: texel (row, col) = (⌊v·H⌋, ⌊u·W⌋), index row·W + col.
(OBJ/glTF writers that want v up flip it themselves.) xatlas cuts seams, so vertices are
duplicated there; shading normals are computed on the uncut mesh first, so they stay smooth
across seams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int


@dataclass
class AtlasMesh:
    """A mesh with a UV atlas: vertices [V, 3] float64, faces [F, 3] int64, vertex normals
    [V, 3] (unit, smooth across seams), uv [V, 2] in [0, 1], texture `resolution` (square),
    `source_vertex` [V]: the vertex of the uncut mesh each vertex copies."""

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    normals: Float[np.ndarray, "V 3"]
    uv: Float[np.ndarray, "V 2"]
    resolution: int
    source_vertex: Int[np.ndarray, V]

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(
            self.vertices, self.faces, vertex_normals=self.normals,
            visual=trimesh.visual.TextureVisuals(uv=self.uv), process=False,
        )

    @classmethod
    def from_trimesh(cls, mesh, resolution: int) -> AtlasMesh:
        """From a mesh that already carries `visual.uv` (e.g. a saved scene mesh)."""
        uv = np.asarray(mesh.visual.uv, np.float64)
        return cls(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                   np.asarray(mesh.vertex_normals, np.float64), uv, resolution,
                   np.arange(len(mesh.vertices)))

    def texel_coverage(self) -> Float[np.ndarray, "R R"]:
        """bool [R, R]: texels that some UV triangle touches — the texels a surface point can
        map to (interiors by OpenCV's polygon fill, plus the texels under the edges)."""
        import cv2

        image = np.zeros((self.resolution, self.resolution), np.uint8)
        # OpenCV rasterises on pixel centres; 8 fractional bits keep sub-texel vertex positions.
        shift = 8
        corners = list(np.round((self.uv[self.faces] * self.resolution - 0.5) * (1 << shift)).astype(np.int32))
        cv2.fillPoly(image, corners, 1, lineType=cv2.LINE_8, shift=shift)
        cv2.polylines(image, corners, True, 1, lineType=cv2.LINE_8, shift=shift)
        return image.astype(bool)


@dataclass
class TexelSamples:
    """The surface under each texel centre of an atlas: `texel [N]` ids (row·R + col), world
    `position [N, 3]`, unit shading `normal [N, 3]`, `face [N]` (float64 / int64 numpy).

    Texels whose centre lies inside a UV triangle sample it there; texels that a triangle only
    touches take the point of that triangle nearest to their centre in UV, so every texel a
    nearest-texel lookup can land on has a sample (a few texels next to a triangle, within
    √2/2 texel of it, get one too)."""

    texel: Int[np.ndarray, "N"]
    position: Float[np.ndarray, "N 3"]
    normal: Float[np.ndarray, "N 3"]
    face: Int[np.ndarray, "N"]


def texel_samples(mesh: AtlasMesh) -> TexelSamples:
    """Surface points of every covered texel (see `TexelSamples`)."""
    r = mesh.resolution
    tri = mesh.uv[mesh.faces] * r  # [F, 3, 2] in texel units
    lo = np.floor(tri.min(1) - 0.5).astype(np.int64).clip(0, r - 1)
    hi = np.ceil(tri.max(1) - 0.5).astype(np.int64).clip(0, r - 1)
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    counts = nx * ny
    face = np.repeat(np.arange(len(tri)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    col = lo[face, 0] + local % nx[face]
    row = lo[face, 1] + local // nx[face]
    centre = np.stack([col + 0.5, row + 0.5], -1)
    # the point of the triangle nearest to the centre (itself when inside), in texel units:
    # a texel whose square meets the triangle has its centre within √2/2 of it
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    best = np.full(len(face), np.inf)
    nearest = np.zeros_like(centre)
    for p, q in ((a, b), (b, c), (c, a)):
        e = q - p
        t = np.clip(((centre - p) * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-30), 0.0, 1.0)
        point = p + t[:, None] * e
        dist = np.linalg.norm(centre - point, axis=1)
        closer = dist < best
        best, nearest = np.where(closer, dist, best), np.where(closer[:, None], point, nearest)
    v0, v1 = b - a, c - a
    cross = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    ok = np.abs(cross) > 1e-18
    cross = np.where(ok, cross, 1.0)

    def bary(x):
        w = x - a
        return ((w[:, 0] * v1[:, 1] - w[:, 1] * v1[:, 0]) / cross, (v0[:, 0] * w[:, 1] - v0[:, 1] * w[:, 0]) / cross)

    u, v = bary(centre)
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    outside = np.where(inside, 0.0, best)
    nu, nv = bary(nearest)
    u, v = np.where(inside, u, nu).clip(0, 1), np.where(inside, v, nv).clip(0, 1)
    total = np.maximum(u + v, 1.0)
    u, v = u / total, v / total
    texel = row * r + col
    keep = ok & (outside <= 0.5 * math.sqrt(2.0) + 1e-9)
    # one sample per texel: inside hits first, then the nearest triangle
    rank = outside[keep]
    texel, face, u, v = texel[keep], face[keep], u[keep], v[keep]
    order = np.lexsort((rank, texel))
    first = np.ones(len(order), bool)
    first[1:] = texel[order][1:] != texel[order][:-1]
    pick = order[first]
    texel, face, u, v = texel[pick], face[pick], u[pick, None], v[pick, None]
    corners = mesh.faces[face]
    position = (1 - u - v) * mesh.vertices[corners[:, 0]] + u * mesh.vertices[corners[:, 1]] + v * mesh.vertices[corners[:, 2]]
    normal = (1 - u - v) * mesh.normals[corners[:, 0]] + u * mesh.normals[corners[:, 1]] + v * mesh.normals[corners[:, 2]]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return TexelSamples(texel.astype(np.int64), position, normal, face.astype(np.int64))


def parametrize(mesh, resolution: int = 1024, padding: int = 2) -> tuple[AtlasMesh, dict]:
    """xatlas charts packed into a `resolution`² texture (`padding` texels between charts).

    mesh: trimesh.Trimesh. Returns the atlas mesh and stats {"texels": texels covered,
    "utilization": covered / resolution², "charts", "xatlas_utilization"}."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = padding + 1
    pack.bilinear = True  # charts keep a texel of their own around them for bilinear lookups
    atlas.generate(xatlas.ChartOptions(), pack)
    if atlas.atlas_count != 1:
        raise ValueError(f"xatlas packed {atlas.atlas_count} atlases for one resolution")
    vmapping, indices, uv = atlas[0]
    vmapping = vmapping.astype(np.int64)
    # xatlas's texel density estimate overshoots a little (a 256² request packs into ~309²)
    # and re-running it costs the whole chart computation again: scale its layout (uv relative
    # to its own width × height) uniformly into the requested square instead. Charts stay
    # disjoint; the padding shrinks by the same factor, hence the +1 texel asked above.
    uv = uv.astype(np.float64) * np.array([atlas.width, atlas.height]) / max(atlas.width, atlas.height, resolution)
    result = AtlasMesh(
        vertices=np.asarray(mesh.vertices, np.float64)[vmapping],
        faces=indices.astype(np.int64),
        normals=np.asarray(mesh.vertex_normals, np.float64)[vmapping],
        uv=uv, resolution=resolution, source_vertex=vmapping,
    )
    covered = int(result.texel_coverage().sum())
    return result, {
        "texels": covered, "utilization": covered / resolution**2, "charts": int(atlas.chart_count),
        "xatlas_utilization": float(atlas.utilization),
    }
