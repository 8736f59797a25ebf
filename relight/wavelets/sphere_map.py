"""Spherical functions as images on an equal-area square, and lat-long maps to wavelets and back.

Parameterisation: the octahedral equal-area map of Clarberg 2008 ("Fast equal-area mapping of
the (hemi)sphere using SIMD"; pbrt-v4's `EqualAreaSquareToSphere`), with the octahedron's pole
on world +Y. In its local frame (x, y, z) = (d.x, −d.z, d.y) (the frame of `relight.sphere.sh`)
the upper hemisphere fills the inner diamond |u| + |v| ≤ 1 of (u, v) = 2 (s, t) − 1 ∈ [−1, 1]²
and the lower one the four corners. The map is continuous, and every pixel of an r × r image
on it covers the same solid angle 4π / r², so `∫_{S²} f dω = 4π ∫_{[0,1]²} f ds dt` and a
wavelet basis orthonormal on the square is orthonormal on the sphere up to that factor.
Images have rows along t (from the top) and columns along s (from the left).

A lat-long map (DESIGN.md's equirectangular mapping, float32 `[H, W, 3]`) is projected by box
filtering: each square pixel is the mean of `samples²` stratified bilinear lookups
(`relight.lighting.envmap.lookup`) — the orthogonal projection onto pixel-constant functions,
up to that quadrature — followed by the wavelet transform. Back, every lat-long pixel centre
takes the value of the square pixel it falls into (the piecewise-constant function itself).
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from relight.lighting.envmap import directions, lookup
from relight.sphere.directions import normalize
from relight.wavelets.bases import forward, inverse, levels

__all__ = ["square_to_direction", "direction_to_square", "pixel_directions", "to_square", "project", "unproject"]


def square_to_direction(st: Float[Tensor, "*B 2"]) -> Float[Tensor, "*B 3"]:
    """Unit world directions of points (s, t) ∈ [0, 1]² of the equal-area square."""
    u, v = 2 * st[..., 0] - 1, 2 * st[..., 1] - 1
    signed = 1 - (u.abs() + v.abs())
    r = 1 - signed.abs()
    phi = torch.where(r > 0, (v.abs() - u.abs()) / r.clamp(min=1e-300) + 1, torch.ones_like(r))
    phi = phi * (math.pi / 4)
    z = torch.copysign(1 - r * r, signed)
    ring = r * torch.sqrt((2 - r * r).clamp(min=0))
    x = torch.copysign(torch.cos(phi), u) * ring
    y = torch.copysign(torch.sin(phi), v) * ring
    return torch.stack([x, z, -y], dim=-1)


def direction_to_square(d: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 2"]:
    """(s, t) ∈ [0, 1]² of world directions (normalised here); inverse of `square_to_direction`."""
    d = normalize(d)
    x, y, z = d[..., 0], -d[..., 2], d[..., 1]
    r = torch.sqrt((1 - z.abs()).clamp(min=0))
    a = torch.maximum(x.abs(), y.abs())
    b = torch.minimum(x.abs(), y.abs())
    phi = torch.atan2(b, a) * (2 / math.pi)
    phi = torch.where(x.abs() < y.abs(), 1 - phi, phi)
    v = phi * r
    u = r - v
    lower = z < 0
    u, v = torch.where(lower, 1 - v, u), torch.where(lower, 1 - u, v)
    u, v = torch.copysign(u, x), torch.copysign(v, y)
    return torch.stack([(u + 1) / 2, (v + 1) / 2], dim=-1)


def pixel_directions(res: int) -> Float[Tensor, "res res 3"]:
    """World directions of the pixel centres of an `res × res` square (rows along t), float64."""
    c = (torch.arange(res, dtype=torch.float64) + 0.5) / res
    t, s = torch.meshgrid(c, c, indexing="ij")
    return square_to_direction(torch.stack([s, t], dim=-1))


def to_square(envmap: Float[Tensor, "H W C"], res: int, samples: int = 4) -> Float[Tensor, "res res C"]:
    """Pixel averages of a lat-long map on the `res × res` square (module notes), float64."""
    if samples < 1:
        raise ValueError(f"samples must be ≥ 1, got {samples}")
    values = lookup(envmap.to(torch.float64), pixel_directions(res * samples))
    return values.reshape(res, samples, res, samples, -1).mean(dim=(1, 3))


def project(
    envmap: Float[Tensor, "H W C"], name: str, res: int, samples: int = 4
) -> Float[Tensor, "N C"]:
    """Wavelet coefficients (family `name`, `res × res` square) of a lat-long map, float64."""
    levels(res)
    return forward(to_square(envmap, res, samples).permute(2, 0, 1), name).T


def unproject(coeffs: Float[Tensor, "N C"], name: str, height: int) -> Float[Tensor, "H 2H C"]:
    """The lat-long map `[height, 2 height, C]` of wavelet coefficients (input's dtype)."""
    square = inverse(coeffs.T, name)  # [C, r, r]
    res = square.shape[-1]
    st = direction_to_square(directions(height, 2 * height, dtype=torch.float64))
    ij = (st * res).floor().long().clamp(0, res - 1)
    return square[:, ij[..., 1], ij[..., 0]].permute(1, 2, 0)
