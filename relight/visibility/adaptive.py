"""Visibility on a subset of surface samples, refined where neighbours disagree.

Visibility varies slowly over most of a surface and sharply at shadow boundaries. For a set of
samples (texel centres, pixels' surface points) with a typical spacing h:

1. Coarse set: one sample per cell of a grid of side `step`·h (and per dominant normal axis
   and sign, so the two sides of a thin part stay apart) — about 1/step² of the samples on a
   surface. Exact visibility (the given `compute`) there.
2. Every other sample looks at its `NEIGHBOURS` nearest coarse samples within `REACH`·step·h
   whose normals lie within `NORMAL_COS` of its own. When at least `MIN_NEIGHBOURS` qualify and
   they agree — the mean over lobes of (max − min over the neighbours) is ≤ `tolerance` and no
   lobe differs by more than `MAX_SPREAD` — the sample gets their inverse-square-distance
   weighted mean. Otherwise it is computed exactly ("refined").

h is the median distance from a sample to its nearest other sample (a random subset of 4096
estimates it). `step` ≤ 1 computes every sample exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

NEIGHBOURS = 4
MIN_NEIGHBOURS = 3
REACH = 1.5
NORMAL_COS = 0.9
MAX_SPREAD = 1.0
DEFAULT_STEP = 4
DEFAULT_TOLERANCE = 0.2
CHUNK = 1 << 13


@dataclass
class AdaptiveStats:
    samples: int
    coarse: int
    refined: int
    interpolated: int

    @property
    def computed_fraction(self) -> float:
        return (self.coarse + self.refined) / max(self.samples, 1)


def spacing(points: np.ndarray, seed: int = 0) -> float:
    """Median nearest-neighbour distance of points [N, 3] (a subset of 4096 estimates it)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 1.0
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), min(4096, len(points)), replace=False)
    d, _ = cKDTree(points).query(points[pick], k=2)
    h = float(np.median(d[:, 1]))
    return h if h > 0 else float(np.ptp(points, axis=0).max() or 1.0) / max(len(points), 1) ** 0.5


def coarse_subset(points: np.ndarray, normals: np.ndarray, cell: float) -> np.ndarray:
    """Indices of one sample per (cell, dominant normal axis and sign)."""
    key = np.floor(points / cell).astype(np.int64)
    axis = np.abs(normals).argmax(-1)
    sign = np.take_along_axis(normals, axis[:, None], 1)[:, 0] >= 0
    key = np.concatenate([key, (2 * axis + sign)[:, None]], 1)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def adaptive_visibility(compute, points, normals, n_lobes: int, step: float = DEFAULT_STEP,
                        tolerance: float = DEFAULT_TOLERANCE, seed: int = 0) -> tuple[Tensor, AdaptiveStats]:  # fmt: skip
    """Visibility [N, K] float32 of samples points [N, 3], normals [N, 3] (numpy or tensors),
    with `compute(indices) -> [len(indices), K]` the exact visibility of a subset (module notes)."""
    from scipy.spatial import cKDTree

    p = np.asarray(torch.as_tensor(points).detach().cpu().double().numpy()).reshape(-1, 3)
    n = np.asarray(torch.as_tensor(normals).detach().cpu().double().numpy()).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
    total = len(p)
    out = torch.ones(total, n_lobes, dtype=torch.float32)
    if total == 0 or n_lobes == 0:
        return out, AdaptiveStats(total, 0, 0, 0)
    if step <= 1 or total < 8:
        out[:] = compute(np.arange(total))
        return out, AdaptiveStats(total, total, 0, 0)
    cell = step * spacing(p, seed)
    coarse = coarse_subset(p, n, cell)
    known = np.zeros(total, bool)
    known[coarse] = True
    out[coarse] = compute(coarse)
    rest = np.nonzero(~known)[0]
    k = min(NEIGHBOURS, len(coarse))
    dist, nb = cKDTree(p[coarse]).query(p[rest], k=k)
    dist, nb = dist.reshape(len(rest), k), nb.reshape(len(rest), k)
    usable = (dist <= REACH * cell) & ((n[coarse][nb] * n[rest][:, None]).sum(-1) >= NORMAL_COS)
    # Unusable neighbours are replaced by the nearest usable one (no effect on the max − min
    # spread) and weigh 0 in the blend; samples with too few usable neighbours are refined.
    enough = usable.sum(1) >= MIN_NEIGHBOURS
    first = np.argmax(usable, axis=1)
    nb = np.where(usable, nb, np.take_along_axis(nb, first[:, None], 1))
    weight = np.where(usable, 1.0 / (dist + 1e-3 * cell) ** 2, 0.0)
    weight = weight / np.maximum(weight.sum(1, keepdims=True), 1e-30)
    agree = np.zeros(len(rest), bool)
    candidates = np.nonzero(enough)[0]
    for begin in range(0, len(candidates), CHUNK):
        rows = candidates[begin : begin + CHUNK]
        w = torch.from_numpy(weight[rows]).float()
        v = out.index_select(0, torch.from_numpy(coarse[nb[rows, 0]]))
        big, small, blend = v.clone(), v.clone(), v.mul_(w[:, :1])
        for j in range(1, k):
            v = out.index_select(0, torch.from_numpy(coarse[nb[rows, j]]))
            torch.maximum(big, v, out=big)
            torch.minimum(small, v, out=small)
            blend.add_(v.mul_(w[:, j : j + 1]))
        blend = torch.minimum(torch.maximum(blend, small), big)  # a convex combination, to rounding
        spread = big.sub_(small)
        ok = spread.mean(1) <= tolerance
        if MAX_SPREAD < 1.0:
            ok &= spread.amax(1) <= MAX_SPREAD
        pick = torch.nonzero(ok).squeeze(1)
        out[torch.from_numpy(rest[rows])[pick]] = blend[pick]
        agree[rows] = ok.numpy()
    interp = np.nonzero(agree)[0]
    refine = rest[~agree]
    if len(refine):
        out[refine] = compute(refine)
    return out, AdaptiveStats(total, len(coarse), len(refine), len(interp))
