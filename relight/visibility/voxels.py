"""Solid voxelisation of a triangle mesh and its 3-D mip pyramid of occupancy.

Grid. A cube of `resolution³` voxels (a power of two) around the mesh's bounding box, with a
margin of `MARGIN_VOXELS` empty voxels on every side so that trilinear lookups fade to zero
outside the object instead of being cut by the grid's faces.

Solid occupancy of meshes that are not watertight (the bunny's open bottom, the teapot's
separate, intersecting, open parts). A voxel centre is inside when at least two of the three
axis-aligned lines through it say so. Along one line (Embree, all crossings collected by
re-casting past each hit) every crossing carries the sign of `n_face · direction` (entering −1,
leaving +1, for outward-oriented faces); the winding before a point counted from the line's start
is w = −Σ signs of the crossings before it, counted from its end w + S (S = Σ signs, zero for a
line that crosses a closed surface). The point is inside along that line when both counts are
positive, so a line through a hole, which misses an entry and has S ≠ 0, says "outside" instead of
filling everything up to the grid's border; the other two lines through the point still see the
surface closed around it and outvote it. Overlapping closed parts (teapot spout in the body) have
winding 2 and stay inside. The surface itself is added too: every voxel holding a crossing of one of
the 3·n² lines (the classic three-axis voxelisation: the axis closest to a triangle's normal marks
one voxel per column it covers), so thin sheets that enclose nothing still block. That inflates
the solid by half a voxel on average, which the cone tracer's start offset absorbs.

Pyramid. Level 0 is the occupancy as a density in [0, 1]; level l + 1 averages 2×2×2 blocks of
level l, down to one voxel. All levels live in one flat float16 buffer (density needs no more
precision, and a 512³ pyramid then takes 306 MB instead of 612 MB) with per-level offsets, so that
one gather serves lookups at different levels in the same batch.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

log = logging.getLogger(__name__)

MARGIN_VOXELS = 2
# Re-casts per line when collecting every crossing; beyond this depth the line is abandoned (no
# vote), which no mesh in ../shared/data comes near (the bunny needs 14).
MAX_CROSSINGS = 64


@dataclass(frozen=True)
class Grid:
    """Placement of a cubic grid: voxel (i, j, k) spans origin + [i, i+1]·size along x (etc.)."""

    origin: tuple[float, float, float]
    voxel_size: float
    resolution: int

    @classmethod
    def around(cls, lower: np.ndarray, upper: np.ndarray, resolution: int) -> "Grid":
        if resolution < 4 or resolution & (resolution - 1):
            raise ValueError(f"voxel resolution must be a power of two ≥ 4, got {resolution}")
        extent = float(np.max(upper - lower))
        extent = extent if extent > 0 else 1.0
        size = extent / (resolution - 2 * MARGIN_VOXELS)
        centre = (np.asarray(lower, np.float64) + np.asarray(upper, np.float64)) / 2
        origin = centre - size * resolution / 2
        return cls(tuple(float(x) for x in origin), size, resolution)


def _crossings(caster, grid: Grid, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every crossing of the lines along `axis` through the voxel centres: (line, t, sign).

    t is measured from the grid's lower face along +axis; the lines are shifted by an irrational
    fraction of a voxel so that they do not run exactly along mesh edges or vertices.
    """
    n, size = grid.resolution, grid.voxel_size
    a, b = [c for c in range(3) if c != axis]
    ia, ib = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    origins = np.zeros((n * n, 3))
    origins[:, a] = grid.origin[a] + (ia.ravel() + 0.5 + 1.1e-3 * math.sqrt(2)) * size
    origins[:, b] = grid.origin[b] + (ib.ravel() + 0.5 + 1.3e-3 * math.sqrt(3)) * size
    origins[:, axis] = grid.origin[axis]
    direction = np.zeros(3)
    direction[axis] = 1.0
    face_sign = np.sign(_face_normals(caster) @ direction)
    lines, ts, signs = [], [], []
    line = np.arange(n * n)
    t = np.zeros(n * n)
    for _ in range(MAX_CROSSINGS):
        o = origins[line].copy()
        o[:, axis] += t
        # The mesh lies inside the grid, so every hit is within the line's length.
        hits = caster.intersect(o, np.broadcast_to(direction, o.shape))
        hit = hits.hit
        line, t_hit, face = line[hit], t[hit] + hits.t[hit], hits.face[hit]
        if len(line) == 0:
            break
        lines.append(line)
        ts.append(t_hit)
        signs.append(face_sign[face])
        # Step past the hit: Embree has no t_min, so restart a float32 ulp-safe distance beyond.
        t = t_hit + 1e-4 * size
    else:
        # Lines still crossing after MAX_CROSSINGS are dropped (no vote) rather than half counted.
        keep = ~np.isin(np.concatenate(lines), line)
        return tuple(np.concatenate(x)[keep] for x in (lines, ts, signs))
    if not lines:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return np.concatenate(lines), np.concatenate(ts), np.concatenate(signs)


def _face_normals(caster) -> np.ndarray:
    """Unit face normals [F, 3] of the caster's triangles (zero for degenerate faces)."""
    v = caster.vertices.astype(np.float64)[caster.faces]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return np.where(length > 0, normal / np.where(length > 0, length, 1.0), 0.0)


def _axis_votes(caster, grid: Grid, axis: int, surface: np.ndarray) -> np.ndarray:
    """uint8 [n, n, n] (x, y, z order): 1 where the lines along `axis` say "inside".

    Also marks in `surface` (bool [n, n, n], updated in place) the voxels holding a crossing.
    """
    n = grid.resolution
    line, t, sign = _crossings(caster, grid, axis)
    a, b = [c for c in range(3) if c != axis]
    cell = np.clip(np.floor(t / grid.voxel_size), 0, n - 1).astype(np.int64)
    index = [None, None, None]
    index[a], index[b], index[axis] = line // n, line % n, cell
    surface[tuple(index)] = True
    # Winding at voxel centre k counts the crossings with t < (k + ½)·size.
    first = np.clip(np.ceil(t / grid.voxel_size - 0.5), 0, n).astype(np.int64)
    delta = np.zeros((n * n, n + 1), np.int16)
    np.add.at(delta, (line, first), -sign.astype(np.int16))
    total = -delta.sum(axis=1, dtype=np.int32)  # S = Σ signs, per line
    winding = np.cumsum(delta[:, :n], axis=1, dtype=np.int16)
    inside = (winding > 0) & (winding + total[:, None] > 0)
    # Lines are indexed (a, b) and run along `axis`: move the axes back to (x, y, z).
    return np.moveaxis(inside.reshape(n, n, n), [0, 1, 2], [a, b, axis]).astype(np.uint8)


def voxelize(mesh, caster, resolution: int) -> tuple[Grid, np.ndarray]:
    """Solid occupancy of `mesh` (a trimesh) as bool [n, n, n] indexed (x, y, z); see module notes.

    `caster` is a `relight.geometry.rays.RayCaster` of the same mesh.
    """
    grid = Grid.around(mesh.bounds[0], mesh.bounds[1], resolution)
    votes = np.zeros((resolution,) * 3, np.uint8)
    surface = np.zeros((resolution,) * 3, bool)
    for axis in range(3):
        votes += _axis_votes(caster, grid, axis, surface)
    solid = (votes >= 2) | surface
    log.debug("voxelised %d³: %.1f%% solid", resolution, 100 * solid.mean())
    return grid, solid


@dataclass
class Pyramid:
    """Mip pyramid of occupancy density: `buffer` float16 [Σ n_l³] (level l at `offsets[l]`,
    indexed (x, y, z) row-major, n_l = resolution / 2^l), on one device."""

    grid: Grid
    buffer: Tensor
    offsets: Tensor  # int64 [levels]

    @property
    def levels(self) -> int:
        return self.offsets.numel()

    @classmethod
    def build(cls, grid: Grid, solid: np.ndarray, device=None) -> "Pyramid":
        level = torch.from_numpy(solid.astype(np.float32))[None, None]
        flat, offsets, offset = [], [], 0
        while True:
            flat.append(level.reshape(-1).to(torch.float16))
            offsets.append(offset)
            offset += level.numel()
            if level.shape[-1] == 1:
                break
            level = torch.nn.functional.avg_pool3d(level, 2)
        return cls(grid, torch.cat(flat).to(device), torch.tensor(offsets, device=device))

    def to(self, device) -> "Pyramid":
        return Pyramid(self.grid, self.buffer.to(device), self.offsets.to(device))

    def sample(
        self, positions: Float[Tensor, "N 3"], level: Float[Tensor, "N"]
    ) -> Float[Tensor, "N"]:
        """Density at world `positions`, trilinear within a level and linear between levels.

        `level` is fractional (clamped to [0, levels − 1]); outside the grid density is zero.
        float32 in and out, on the pyramid's device.
        """
        level = level.clamp(0.0, self.levels - 1)
        lower = level.floor()
        frac = level - lower
        lower = lower.to(torch.int64)
        upper = (lower + 1).clamp_max(self.levels - 1)
        both = self._trilinear(positions.repeat(2, 1), torch.cat([lower, upper]))
        a, b = both.chunk(2)
        return a + frac * (b - a)

    def _trilinear(self, positions: Tensor, level: Tensor) -> Tensor:
        grid = self.grid
        n = grid.resolution >> level  # [N]
        inv_size = (1.0 / grid.voxel_size) / (1 << level).to(positions.dtype)
        origin = torch.tensor(grid.origin, dtype=positions.dtype, device=positions.device)
        u = (positions - origin) * inv_size[:, None] - 0.5
        base = u.floor()
        f = u - base
        base = base.to(torch.int64)
        # Per axis: the two corner weights, zeroed where a corner lies outside the level's grid
        # (zero padding), and the clamped corner indices.
        n1 = n[:, None]
        w0 = torch.where((base >= 0) & (base < n1), 1.0 - f, 0.0)
        w1 = torch.where((base >= -1) & (base + 1 < n1), f, 0.0)
        i0 = base.clamp(min=torch.zeros_like(n1), max=n1 - 1)
        i1 = (base + 1).clamp(min=torch.zeros_like(n1), max=n1 - 1)
        start = self.offsets[level]
        result = torch.zeros_like(f[:, 0])
        for ix, wx in ((i0[:, 0], w0[:, 0]), (i1[:, 0], w1[:, 0])):
            row_x = ix * n
            for iy, wy in ((i0[:, 1], w0[:, 1]), (i1[:, 1], w1[:, 1])):
                row = start + (row_x + iy) * n
                wxy = wx * wy
                pair = self.buffer[torch.stack([row + i0[:, 2], row + i1[:, 2]])].to(f.dtype)
                result = result + wxy * (w0[:, 2] * pair[0] + w1[:, 2] * pair[1])
        return result
