"""UV atlas with xatlas, so that materials can live per texel.

Convention: uv in [0, 1]², u across the texture from the left, v down from the top row, as
xatlas lays out its atlas image: texel (row, col) = (⌊v·H⌋, ⌊u·W⌋), index row·W + col.
(OBJ/glTF writers that want v up flip it themselves.) xatlas cuts seams, so vertices are
duplicated there; shading normals are computed on the uncut mesh first, so they stay smooth
across seams.
"""

from __future__ import annotations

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
    touches (under an edge: `AtlasMesh.texel_coverage`) take the nearest point of that
    triangle to their centre in UV, so every texel a lookup can land on has a sample."""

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
    # barycentrics of the centre; clamped onto the triangle (nearest point in barycentric space
    # is enough for edge texels, whose centre lies within a texel of the triangle)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    v0, v1, v2 = b - a, c - a, centre - a
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-18
    den = np.where(ok, den, 1.0)
    u = (d11 * d20 - d01 * d21) / den
    v = (d00 * d21 - d01 * d20) / den
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    # distance of the centre outside the triangle, in barycentric units (0 inside)
    outside = np.maximum(-u, 0) + np.maximum(-v, 0) + np.maximum(u + v - 1, 0)
    u, v = np.clip(u, 0, 1), np.clip(v, 0, 1)
    s = np.maximum(u + v, 1.0)
    u, v = u / s, v / s
    texel = row * r + col
    covered = mesh.texel_coverage().reshape(-1)
    keep = ok & covered[texel] & (inside | (outside < 1.0))
    # one sample per texel: inside hits first, then the least-outside candidate
    rank = np.where(inside, 0.0, 1.0 + outside)[keep]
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
