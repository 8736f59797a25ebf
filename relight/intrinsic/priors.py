"""Priors of the decomposition (negative log-likelihoods up to constants), one function each.

Each returns a scalar that is a mean over the pixels or pixel pairs it looks at, so its weight
in the config does not depend on the working resolution. They follow SIRFS (Barron & Malik
2015) in simpler forms:

- reflectance: `smoothness` (a heavy-tailed Cauchy penalty on neighbour differences of
  log-reflectance, chroma weighted apart from gray), `parsimony` (Rényi quadratic entropy of
  the log-reflectances: few distinct reflectances), `absolute` (log-reflectance near a
  typical value; it fixes the scale the image alone leaves free);
- shape: `curvature_smoothness` (Cauchy on neighbour differences of mean curvature: a
  sphere costs nothing, wrinkles do), `flatness` (`−log n_z`, SIRFS's isotropy prior),
  `contour` (normals at the occluding contour perpendicular to the view and pointing out);
- light: `light` (a Gaussian over the centred log-amplitudes, learned from HDR maps by
  `tools/learn_light_prior.py`).

All are written for float32 with finite gradients: no square root or log at zero.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from jaxtyping import Bool, Float
from torch import Tensor

LIGHT_PRIOR = Path(__file__).with_name("light_prior.json")
# Neighbour offsets (row, column): each unordered pair of 8-neighbours once.
OFFSETS = ((0, 1), (1, 0), (1, 1), (1, -1))


def neighbour_differences(
    x: Float[Tensor, "H W *C"], mask: Bool[Tensor, "H W"]
) -> Float[Tensor, "E *C"]:
    """`x[q] − x[p]` for every pair of 8-neighbours p, q both inside `mask`."""
    h, w = mask.shape
    out = []
    for di, dj in OFFSETS:
        a = (slice(0, h - di), slice(max(0, -dj), w - max(0, dj)))
        b = (slice(di, h), slice(max(0, dj), w - max(0, -dj)))
        both = mask[a] & mask[b]
        out.append((x[b] - x[a])[both])
    return torch.cat(out)


def _mean(x: Tensor) -> Tensor:
    """Mean that is 0, not NaN, over no elements (a one-pixel mask has no neighbour pairs)."""
    return x.sum() / max(x.numel(), 1)


def _cauchy(r2: Tensor, sigma: float) -> Tensor:
    return torch.log1p(r2 / (sigma * sigma))


def whiten(x: Float[Tensor, "*B 3"], chroma_weight: float) -> Float[Tensor, "*B 3"]:
    """`x A` with `A = P_gray + √w P_chroma` (P_gray projects on (1, 1, 1)), so that
    `‖(a − b) A‖² = 3·gray(a − b)² + w·‖chroma(a − b)‖²`: log-RGB distances that weigh a
    change of colour `w` times a change of brightness."""
    gray = x.mean(-1, keepdim=True)
    return gray + chroma_weight**0.5 * (x - gray)


def reflectance_smoothness(
    log_r: Float[Tensor, "H W 3"], mask: Bool[Tensor, "H W"], sigma: float, chroma_weight: float
) -> Tensor:
    """Mean Cauchy penalty `log(1 + D²/σ²)` of neighbour log-reflectance differences
    (D in the `whiten` metric)."""
    d = neighbour_differences(whiten(log_r, chroma_weight), mask)
    return _mean(_cauchy((d * d).sum(-1), sigma))


def parsimony(samples: Float[Tensor, "N 3"], sigma: float, chroma_weight: float) -> Tensor:
    """Rényi quadratic entropy `−log mean_ij exp(−D²_ij / 4σ²)` of log-reflectance samples
    (D in the `whiten` metric; formed as ‖a‖² + ‖b‖² − 2a·b, no N × N × 3 tensor)."""
    y = whiten(samples - samples.mean(0), chroma_weight)  # centred: less cancellation
    sq = (y * y).sum(-1)
    d2 = (sq[:, None] + sq[None, :] - 2.0 * (y @ y.T)).clamp_min(0.0)
    return -torch.log(torch.exp(-d2 / (4.0 * sigma * sigma)).mean())


def absolute_reflectance(log_r: Float[Tensor, "P 3"], typical: float) -> Tensor:
    """Mean squared distance of log-gray reflectance from `log(typical)`, plus a barrier on
    reflectance above 1 (no surface reflects more light than it receives)."""
    gray = log_r.mean(-1)
    above = torch.relu(log_r)
    return ((gray - torch.log(torch.tensor(typical))) ** 2).mean() + (above * above).mean()


def curvature_smoothness(curvature: Float[Tensor, "H W"], mask: Bool[Tensor, "H W"], sigma: float) -> Tensor:
    """Mean Cauchy penalty of neighbour differences of mean curvature."""
    d = neighbour_differences(curvature, mask)
    return _mean(_cauchy(d * d, sigma))


def flatness(n: Float[Tensor, "P 3"]) -> Tensor:
    """Mean `−log n_z`: slanted surfaces are rarer than fronto-parallel ones."""
    return -torch.log(n[:, 2].clamp_min(torch.finfo(n.dtype).tiny)).mean()


def contour(n: Float[Tensor, "B 3"], outward: Float[Tensor, "B 3"]) -> Tensor:
    """Mean `1 − n·c` over contour pixels, `c` the outward unit normal of the mask (z = 0)."""
    return _mean(1.0 - (n * outward).sum(-1))


@dataclass
class LightPrior:
    """The 12-lobe light basis and the Gaussian over its centred log-amplitudes (float64)."""

    axes: Float[Tensor, "K 3"]
    sharpness: Float[Tensor, "K"]
    mean: Float[Tensor, "K*3"]
    precision: Float[Tensor, "K*3 K*3"]

    @classmethod
    def load(cls, path: str | Path = LIGHT_PRIOR) -> LightPrior:
        data = json.loads(Path(path).read_text())
        f64 = torch.float64
        cov = torch.tensor(data["covariance"], dtype=f64)
        return cls(
            torch.tensor(data["axes"], dtype=f64),
            torch.tensor(data["sharpness"], dtype=f64),
            torch.tensor(data["mean"], dtype=f64),
            torch.linalg.inv(cov),
        )

    def __call__(self, theta: Float[Tensor, "K 3"]) -> Tensor:
        """`½ (v − m)ᵀ Σ⁻¹ (v − m) / dim` with `v = θ − mean(θ)`, θ the log-amplitudes."""
        v = (theta - theta.mean()).reshape(-1) - self.mean.to(theta)
        return 0.5 * (v @ (self.precision.to(theta) @ v)) / v.numel()
