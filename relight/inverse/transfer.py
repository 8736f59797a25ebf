"""Packed transfer: the renderer's lighting-independent responses of many shading points as
matrices, so that one product relights every point.

For a lobe basis of size J and P points, `PackedTransfer` holds the diffuse matrix `D [P, J]`
and one specular matrix `S_m [P, J]` per basis α (each the unit-amplitude, unit-albedo
response of `relight.render.shading.precompute`, culled pairs left out, visibility folded in),
so that under lobe amplitudes μ [J, 3]

    radiance = albedo ⊙ (D μ) + Σ_m w_m ⊙ (S_m μ).

Each `TransferMatrix` is dense float32 when more than a quarter of its entries survive the
culling (the usual case for the diffuse term and broad lobes: 4 bytes an entry, a BLAS
product), else CSR with int32 indices, float32 values and its CSR transpose (built once, so
products are differentiable in μ at the cost of a second product; torch's own CSR backward
transposes the matrix on every call). The same code runs on CPU and CUDA.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch
from jaxtyping import Float
from torch import Tensor

from relight.render import shading


def _csr(crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CSR support is flagged beta on every construction
        return torch.sparse_csr_tensor(crow.int(), col.int(), values, shape)


def _sorted_csr(rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """(crow [R + 1] int64, col [nnz] int32, values [nnz] float32) of triplets, rows and then
    columns ascending, repeated (row, col) pairs summed. Entries below float32's smallest
    normal number are left out (subnormals slow every product and carry nothing)."""
    values = values.detach().float()
    keep = values.abs() >= torch.finfo(torch.float32).tiny
    rows, cols, values = rows[keep], cols[keep], values[keep]
    key = rows.long() * shape[1] + cols.long()
    key, order = torch.sort(key)
    values = values[order]
    if len(key) > 1 and bool((key[1:] == key[:-1]).any()):
        key, inverse = torch.unique_consecutive(key, return_inverse=True)
        values = torch.zeros(len(key), dtype=values.dtype).index_add_(0, inverse, values)
    rows, cols = key // shape[1], (key % shape[1]).int()
    crow = torch.zeros(shape[0] + 1, dtype=torch.long)
    crow[1:] = torch.cumsum(torch.bincount(rows.long(), minlength=shape[0]), 0)
    return crow, cols, values


def _transpose(crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """The CSR parts of the transpose `[C, R]` of the CSR matrix `[R, C]` (a stable sort by
    column keeps each column's rows ascending)."""
    order = torch.sort(col, stable=True).indices
    rows = torch.repeat_interleave(torch.arange(shape[0], dtype=torch.int32), crow[1:] - crow[:-1])
    tcrow = torch.zeros(shape[1] + 1, dtype=torch.long)
    tcrow[1:] = torch.cumsum(torch.bincount(col.long(), minlength=shape[1]), 0)
    return tcrow, rows[order], values[order]


DENSE_FRACTION = 0.25  # above this fraction of non-zeros a matrix is stored dense


Part = Tensor | tuple[Tensor, Tensor, Tensor]  # a block of rows: dense [n, J] float32, or CSR parts


def _part_rows(part: Part) -> int:
    return part.shape[0] if isinstance(part, Tensor) else len(part[0]) - 1


def _part_nnz(part: Part) -> int:
    return int(torch.count_nonzero(part)) if isinstance(part, Tensor) else int(part[0][-1])


def _parts_to_dense(parts: list[Part], rows: int, columns: int) -> Tensor:
    """The rows of `parts` stacked into one dense [rows, columns] float32; the list is emptied
    as it is copied, so each part is freed once it is in place (the peak is the output plus
    one part, not twice the matrix)."""
    out = torch.zeros(rows, columns)
    offset = 0
    while parts:
        part = parts.pop(0)
        n = _part_rows(part)
        if isinstance(part, Tensor):
            out[offset : offset + n] = part
        else:
            crow, col, values = part
            r = torch.repeat_interleave(torch.arange(n), crow[1:] - crow[:-1]) + offset
            out[r, col.long()] = values.float()
        offset += n
        del part
    return out


@dataclass
class TransferMatrix:
    """A transfer matrix `[P, J]`, stored as CSR with its CSR transpose `[J, P]`, or dense
    float32 when more than `DENSE_FRACTION` of its entries are non-zero (4 bytes an entry
    against 16 a stored non-zero with the transpose, and a BLAS product). Exactly one of
    (`matrix`, `transpose`) and `dense` is set."""

    matrix: Tensor | None = None
    transpose: Tensor | None = None
    dense: Tensor | None = None

    @classmethod
    def from_csr(cls, crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> TransferMatrix:
        """From CSR parts (rows' columns ascending, each entry once)."""
        return cls.vstack([(crow, col, values)], shape[1]) if shape[0] else cls(dense=torch.zeros(shape))

    @classmethod
    def from_dense(cls, dense: Float[Tensor, "P J"]) -> TransferMatrix:
        """From a dense matrix, kept dense unless at most `DENSE_FRACTION` of it is non-zero."""
        dense = dense.detach().float()
        dense = torch.where(dense.abs() >= torch.finfo(torch.float32).tiny, dense, torch.zeros(()))
        if torch.count_nonzero(dense) > DENSE_FRACTION * dense.numel():
            return cls(dense=dense.contiguous())
        r, c = torch.nonzero(dense, as_tuple=True)
        return cls.from_triplets(r.int(), c.int(), dense[r, c], tuple(dense.shape))

    @classmethod
    def from_triplets(cls, rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int]) -> TransferMatrix:
        """From triplets (repeated (row, col) pairs are summed)."""
        return cls.from_csr(*_sorted_csr(rows, cols, values, shape), shape)

    @classmethod
    def vstack(cls, parts: list[Part], columns: int) -> TransferMatrix:
        """The matrix whose rows are those of `parts` in order: CSR parts `(crow, col, values)`
        or dense `[n, columns]` float32 blocks. The list is emptied (its parts are freed as
        they are copied)."""
        rows = sum(_part_rows(p) for p in parts)
        nnz = sum(_part_nnz(p) for p in parts)
        if rows and nnz > DENSE_FRACTION * rows * columns:
            return cls(dense=_parts_to_dense(parts, rows, columns))
        csr = []
        while parts:  # dense blocks (a view kept dense in a sparse total) as CSR, each freed as it goes
            part = parts.pop(0)
            if isinstance(part, Tensor):
                if not len(part):
                    continue  # an empty dense block holds no row
                part = cls.from_dense(part).parts()
            csr.append(part)
        parts = csr
        crows, offset = [torch.zeros(1, dtype=torch.long)], 0
        for crow, _, _ in parts:
            crows.append(crow[1:].long() + offset)
            offset += int(crow[-1])
        crow = torch.cat(crows)
        col = torch.cat([p[1].int() for p in parts]) if parts else torch.zeros(0, dtype=torch.int32)
        values = torch.cat([p[2].detach().float() for p in parts]) if parts else torch.zeros(0)
        shape = (len(crow) - 1, columns)
        return cls(_csr(crow, col, values, shape), _csr(*_transpose(crow, col, values, shape), (shape[1], shape[0])))

    @property
    def shape(self) -> tuple[int, int]:
        return tuple((self.dense if self.dense is not None else self.matrix).shape)

    @property
    def nnz(self) -> int:
        """Stored non-zeros (all entries of a dense matrix that are not 0)."""
        if self.dense is not None:
            return int(torch.count_nonzero(self.dense))
        return int(self.matrix.values().numel())

    def parts(self) -> tuple[Tensor, Tensor, Tensor]:
        """CSR parts (crow int64, col int32, values float32) of the matrix."""
        if self.dense is not None:
            r, c = torch.nonzero(self.dense, as_tuple=True)
            return _sorted_csr(r.int(), c.int(), self.dense[r, c], self.shape)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return self.matrix.crow_indices().long(), self.matrix.col_indices().int(), self.matrix.values()

    def to_dense(self) -> Float[Tensor, "P J"]:
        return self.dense if self.dense is not None else self.matrix.to_dense()

    def rows(self, index: Tensor) -> Float[Tensor, "N J"]:
        """Dense rows `index [N]` (for the lighting step's subsample)."""
        if self.dense is not None:
            return self.dense[index]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            crow = self.matrix.crow_indices().long()
            start, stop = crow[index], crow[index + 1]
            counts = stop - start
            flat = torch.repeat_interleave(start, counts) + (
                torch.arange(int(counts.sum())) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts))
            out = torch.zeros(len(index), self.shape[1], dtype=self.matrix.values().dtype)
            out[torch.repeat_interleave(torch.arange(len(index)), counts), self.matrix.col_indices().long()[flat]] = \
                self.matrix.values()[flat]
            return out

    def mm(self, x: Float[Tensor, "J C"]) -> Float[Tensor, "P C"]:
        """`matrix @ x`, differentiable in x (float32)."""
        if self.dense is not None:
            return self.dense @ x.float()
        return _SparseMM.apply(self, x.float())

    def nbytes(self) -> int:
        if self.dense is not None:
            return self.dense.numel() * self.dense.element_size()
        return sum(t.numel() * t.element_size() for m in (self.matrix, self.transpose)
                   for t in (m.crow_indices(), m.col_indices(), m.values()))

    def tensors(self, prefix: str) -> dict[str, Tensor]:
        """The storage as named tensors (for a safetensors cache); `from_tensors` reads them."""
        if self.dense is not None:
            return {f"{prefix}.dense": self.dense}
        out = {}
        for part, csr in (("m", self.matrix), ("t", self.transpose)):
            out[f"{prefix}.{part}.crow"] = csr.crow_indices()
            out[f"{prefix}.{part}.col"] = csr.col_indices()
            out[f"{prefix}.{part}.val"] = csr.values()
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], prefix: str, shape: tuple[int, int]) -> TransferMatrix:
        if f"{prefix}.dense" in tensors:
            return cls(dense=tensors[f"{prefix}.dense"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = torch.sparse_csr_tensor(tensors[f"{prefix}.m.crow"], tensors[f"{prefix}.m.col"], tensors[f"{prefix}.m.val"], shape)
            t = torch.sparse_csr_tensor(tensors[f"{prefix}.t.crow"], tensors[f"{prefix}.t.col"], tensors[f"{prefix}.t.val"],
                                        (shape[1], shape[0]))
        return cls(m, t)


class _SparseMM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, matrix: TransferMatrix, x: Tensor) -> Tensor:
        ctx.matrix = matrix
        return matrix.matrix @ x

    @staticmethod
    def backward(ctx, grad: Tensor):
        return None, ctx.matrix.transpose @ grad


@dataclass
class PackedTransfer:
    """`diffuse` D [P, J] and `specular` [S_m [P, J] per basis α] (module notes)."""

    diffuse: TransferMatrix
    specular: list[TransferMatrix]
    report: dict = field(default_factory=dict)

    @property
    def points(self) -> int:
        return self.diffuse.shape[0]

    @property
    def lobes(self) -> int:
        return self.diffuse.shape[1]

    def responses(self, mu: Float[Tensor, "J 3"]) -> tuple[Float[Tensor, "P 3"], Float[Tensor, "M P 3"]]:
        """D μ and S_m μ: the diffuse irradiance/π and each basis lobe's reflected radiance."""
        d = self.diffuse.mm(mu)
        s = torch.stack([m.mm(mu) for m in self.specular]) if self.specular else d.new_zeros(0, *d.shape)
        return d, s

    def radiance(self, mu: Tensor, albedo: Float[Tensor, "P 3"], weights: Float[Tensor, "P M"]) -> Float[Tensor, "P 3"]:
        return self.combine(*self.responses(mu), albedo, weights)

    @staticmethod
    def combine(d: Float[Tensor, "P 3"], s: Float[Tensor, "M P 3"], albedo: Float[Tensor, "P 3"],
                weights: Float[Tensor, "P M"]) -> Float[Tensor, "P 3"]:
        """The radiance a ⊙ D μ + Σ_m w_m S_m μ from the responses (`responses`), for a caller
        that holds them."""
        out = albedo * d
        for m in range(s.shape[0]):
            out = out + weights[:, m : m + 1] * s[m]
        return out

    def nbytes(self) -> int:
        return self.diffuse.nbytes() + sum(m.nbytes() for m in self.specular)

    def append(self, other: PackedTransfer) -> PackedTransfer:
        """Append `other`'s lobes (same points) as columns J..J+J', in place (returns self).

        One matrix at a time, each old one released before the next is built: the peak is the
        transfer plus one matrix's copy, not two transfers (at the thesis's size the transfer
        is 10.8 GiB, and a second copy did not fit)."""
        if other.points != self.points or len(other.specular) != len(self.specular):
            raise ValueError("append: transfers of different points or basis α")

        def hstack(a: TransferMatrix, b: TransferMatrix) -> TransferMatrix:
            if a.dense is not None:
                extra = b.dense if b.dense is not None else b.matrix.to_dense()
                return TransferMatrix(dense=torch.cat([a.dense, extra.float()], 1))
            rows, cols, vals = [], [], []
            for m, offset in ((a, 0), (b, a.shape[1])):
                crow, col, values = m.parts()
                rows.append(torch.repeat_interleave(torch.arange(m.shape[0], dtype=torch.int32), crow[1:] - crow[:-1]))
                cols.append(col + offset)
                vals.append(values)
            return TransferMatrix.from_triplets(torch.cat(rows), torch.cat(cols), torch.cat(vals),
                                                (a.shape[0], a.shape[1] + b.shape[1]))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.diffuse = hstack(self.diffuse, other.diffuse)
            for m, extra in enumerate(other.specular):
                self.specular[m] = hstack(self.specular[m], extra)
        self.report = {**self.report, "lobes": self.lobes, "bytes": self.nbytes(), "diffuse_nnz": self.diffuse.nnz,
                       "specular_nnz": sum(m.nnz for m in self.specular),
                       "precompute_s": self.report.get("precompute_s", 0) + other.report.get("precompute_s", 0)}
        return self


def view_surface(mesh, camera):
    """The pixels of `camera` that the `AtlasMesh` covers, as a unit-material `Surface` of the
    renderer (shading normals, unit directions to the eye), with the view's G-buffer and the
    pixels' texel ids [P] (`relight.geometry.gbuffer`)."""
    import numpy as np

    from relight.geometry import gbuffer

    g = gbuffer.cast(mesh, [camera])[0]
    hit = g.hit.reshape(-1)
    position = g.position.reshape(-1, 3)[hit].astype(np.float64)
    direction = camera.center[None] - position
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    n = torch.from_numpy(g.normal.reshape(-1, 3)[hit]).float()
    d = torch.from_numpy(direction).float()
    surface = shading.Surface(n, d, torch.ones_like(n), torch.ones_like(n[:, :1]), torch.ones_like(n[:, 0]))
    return g, surface, torch.from_numpy(g.texel.reshape(-1)[hit]).long()


def _view_part(blocks: list[shading.Block], points: int, lobes: int) -> Part:
    """One view's blocks `[points, lobes]`: dense float32 when the blocks keep more than
    `DENSE_FRACTION` of the pairs (written in place: no triplets and no sort, which took a
    quarter of `pack`'s time and 5× the matrix's memory), else CSR parts (`_view_csr`).
    Entries below float32's smallest normal number are 0 either way."""
    kept = sum(len(b.points) * len(b.lobes) for b in blocks)
    if not points or kept <= DENSE_FRACTION * points * lobes:
        return _view_csr(blocks, points, lobes)
    out = torch.zeros(points, lobes)
    tiny = torch.finfo(torch.float32).tiny
    for b in blocks:
        v = b.values.detach().float().cpu()
        out[b.points.long().cpu()[:, None], b.lobes.long().cpu()[None, :]] = torch.where(v.abs() >= tiny, v, 0.0)
    return out


def _view_csr(blocks: list[shading.Block], points: int, lobes: int) -> tuple[Tensor, Tensor, Tensor]:
    """CSR parts `[points, lobes]` of one view's blocks (the blocks partition the points, so
    each (point, lobe) occurs once)."""
    if not blocks:
        return torch.zeros(points + 1, dtype=torch.long), torch.zeros(0, dtype=torch.int32), torch.zeros(0)
    rows = torch.cat([b.points.int().repeat_interleave(len(b.lobes)) for b in blocks]).cpu()
    cols = torch.cat([b.lobes.int().repeat(len(b.points)) for b in blocks]).cpu()
    vals = torch.cat([b.values.detach().float().reshape(-1) for b in blocks]).cpu()
    return _sorted_csr(rows, cols, vals, (points, lobes))


def pack(
    surfaces: list[shading.Surface],
    xi: Float[Tensor, "J 3"],
    lam: Float[Tensor, "J"],
    alphas: list[float],
    visibility: list[Tensor | None] | None = None,
    quality: str = "default",
    progress=None,
) -> PackedTransfer:
    """The packed transfer of the points of several `surfaces` (e.g. one per view) stacked in
    order, for the lobe basis (xi, lam) and the basis α list: one diffuse precompute and one
    specular precompute per α per surface (`shading.precompute`, its culling and exact routes).

    visibility: per surface `[P_i, J]` or None (unoccluded). `progress(i)` is called after
    each surface."""
    visibility = visibility or [None] * len(surfaces)
    J = xi.shape[0]
    diffuse, specular = [], [[] for _ in alphas]
    offset, seconds = 0, 0.0
    for i, (s, vis) in enumerate(zip(surfaces, visibility, strict=True)):
        P = len(s)
        flat = shading.Surface(s.normals, s.view, torch.ones_like(s.normals), torch.zeros_like(s.normals[:, :1]),
                               torch.ones_like(s.normals[:, 0]))
        t = shading.precompute(flat, xi, lam, vis, quality, packed=False)
        seconds += t.report["precompute_s"]
        diffuse.append(_view_part(t.diffuse, P, J))
        for m, a in enumerate(alphas):
            glossy = shading.Surface(s.normals, s.view, torch.zeros_like(s.normals[:, :1]),
                                     torch.ones_like(s.normals[:, :1]), torch.full_like(s.normals[:, 0], float(a)))
            t = shading.precompute(glossy, xi, lam, vis, quality, packed=False)
            seconds += t.report["precompute_s"]
            specular[m].append(_view_part(t.specular, P, J))
        del t
        offset += P
        if progress is not None:
            progress(i)

    packed = PackedTransfer(TransferMatrix.vstack(diffuse, J), [TransferMatrix.vstack(p, J) for p in specular])
    packed.report = {"points": offset, "lobes": J, "alphas": [float(a) for a in alphas], "precompute_s": seconds,
                     "bytes": packed.nbytes(), "diffuse_nnz": packed.diffuse.nnz,
                     "specular_nnz": sum(m.nnz for m in packed.specular)}
    return packed
