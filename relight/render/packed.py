"""Packed transfer: a view's ragged blocks of unit-amplitude responses as a few padded tensors,
so that one batched product per term relights every point (CPU or CUDA, no Python loop over
blocks, exportable as Gather + MatMul + Gather).

A term (diffuse or specular) of `relight.render.shading` is a list of blocks that partition
the points; block b holds the responses `values [p_b, j_b]` of its points to the lobes it
kept. Packing:

- entries below the dtype's smallest normal number are flushed to 0 (subnormal floats make a
  CPU product 5–10× slower; they carry < 1e-38 of a unit-amplitude response), and a block's
  columns that are then all 0 are dropped;
- the blocks are sorted by their column count and grouped into buckets, a new bucket starting
  where the count falls below `BUCKET_RATIO` × the bucket's first: each bucket is one tensor
  `values [B, j, p]` (transposed: `μᵀ V` is a [C, j] × [j, p] product per block, the fast
  layout for C = 3), padded with zeros, with `lobes [B, j]` (padding → index J, a zero
  amplitude row) and `points [B, p]` (padding → index P);
- `slot [P]` is each point's row in the concatenated bucket outputs, so scattering back is a
  gather.

Under amplitudes μ `[J, C]`: `term(μ) = concat_b((μ̄[lobes_b])ᵀ values_b)ᵀ [slot]` with
μ̄ = μ padded by a zero row. Differentiable in μ and in the values (packing keeps the graph).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

__all__ = ["Bucket", "PackedTerm", "pack_blocks"]

BUCKET_RATIO = 0.8


@dataclass
class Bucket:
    """Blocks of similar width: `values [B, j, p]`, `lobes [B, j]` (pad J), `points [B, p]` (pad P)."""

    values: Float[Tensor, "B j p"]
    lobes: Int[Tensor, "B j"]
    points: Int[Tensor, "B p"]


@dataclass
class PackedTerm:
    """One term of the transfer (module notes): buckets and each point's output row `slot [P]`;
    no buckets when the term was left out (it is then 0)."""

    points: int
    lobes: int
    buckets: list[Bucket]
    slot: Int[Tensor, "P"] | None

    @property
    def entries(self) -> int:
        """Stored values, padding included."""
        return sum(b.values.numel() for b in self.buckets)

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for b in self.buckets for t in (b.values, b.lobes, b.points)) + (
            0 if self.slot is None else self.slot.numel() * self.slot.element_size())

    def apply(self, mu: Float[Tensor, "J C"]) -> Float[Tensor, "P C"] | None:
        """`T μ` `[P, C]` in the values' dtype and device (None for a left-out term)."""
        if not self.buckets:
            return None
        values = self.buckets[0].values
        mu = mu.to(dtype=values.dtype, device=values.device)
        padded = torch.cat([mu, mu.new_zeros(1, mu.shape[-1])])
        out = [torch.bmm(padded[b.lobes].transpose(1, 2), b.values).transpose(1, 2).reshape(-1, mu.shape[-1])
               for b in self.buckets]  # fmt: skip
        return torch.cat([*out, mu.new_zeros(1, mu.shape[-1])])[self.slot]

    def dense(self) -> Float[Tensor, "P J"]:
        """The term as a dense matrix (padding dropped)."""
        values = self.buckets[0].values
        out = values.new_zeros(self.points + 1, self.lobes + 1)
        for b in self.buckets:
            out = out.index_put((b.points[:, None, :], b.lobes[:, :, None]), b.values, accumulate=True)
        return out[: self.points, : self.lobes]


def pack_blocks(blocks: list, points: int, lobes: int) -> PackedTerm:
    """Pack blocks (`shading.Block`: `points [p]`, `lobes [j]`, `values [p, j]`) that partition
    `points` points, for a basis of `lobes` lobes (module notes)."""
    if not blocks:
        return PackedTerm(points, lobes, [], None)
    values0 = blocks[0].values
    dtype, device = values0.dtype, values0.device
    tiny = torch.finfo(dtype).tiny
    items = []
    for b in blocks:
        v = b.values
        small = v.detach().abs() < tiny
        v = torch.where(small, torch.zeros((), dtype=dtype, device=device), v)
        keep = torch.nonzero(~small.all(0)).flatten()
        items.append((b.points.to(device), b.lobes.to(device)[keep], v[:, keep]))
    items.sort(key=lambda item: -len(item[1]))
    groups: list[list] = []
    for item in items:
        if not groups or len(item[1]) < BUCKET_RATIO * len(groups[-1][0][1]):
            groups.append([])
        groups[-1].append(item)
    buckets, slot, offset = [], torch.full((points,), -1, dtype=torch.int64, device=device), 0
    for group in groups:
        width = max(len(item[0]) for item in group)
        cols = max(1, len(group[0][1]))
        value_rows, lobe_rows, point_rows = [], [], []
        for pts, lb, v in group:
            value_rows.append(torch.nn.functional.pad(v.T, (0, width - len(pts), 0, cols - len(lb))))
            lobe_rows.append(torch.nn.functional.pad(lb, (0, cols - len(lb)), value=lobes))
            point_rows.append(torch.nn.functional.pad(pts, (0, width - len(pts)), value=points))
            slot[pts] = offset + torch.arange(len(pts), device=device)
            offset += width
        buckets.append(Bucket(torch.stack(value_rows).contiguous(), torch.stack(lobe_rows), torch.stack(point_rows)))
    slot[slot < 0] = offset  # points in no block read the zero row `apply` appends
    return PackedTerm(points, lobes, buckets, slot)
