"""Unit vectors on the sphere: normalisation, orthonormal frames, spherical coordinates.

World convention (DESIGN.md): right-handed, +Y up. Spherical angles here are relative to a
chosen pole; `frame` builds the basis that takes local (x, y, z=pole) to world coordinates.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def normalize(v: Float[Tensor, "*B 3"], eps: float = 1e-30) -> Float[Tensor, "*B 3"]:
    """`v / ‖v‖`, with zero vectors mapped to zero (not NaN), gradients finite everywhere.

    The norm is clamped from below by `eps` (in the dtype's normal range), so a zero vector
    gives a zero result and a zero gradient instead of 0/0.
    """
    eps = max(eps, torch.finfo(v.dtype).tiny)
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v / norm.clamp_min(eps)


def frame(pole: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 3 3"]:
    """Orthonormal basis whose columns are (tangent, bitangent, pole), right-handed.

    Branchless construction of Duff et al. 2017 ("Building an orthonormal basis, revisited"),
    continuous except at pole.z = 0 where the sign flips; `pole` is normalised first.
    """
    n = normalize(pole)
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=-1)
    s = torch.stack([b, sign + y * y * a, -y], dim=-1)
    return torch.stack([t, s, n], dim=-1)


def from_spherical(
    cos_theta: Float[Tensor, "*B"], phi: Float[Tensor, "*B"]
) -> Float[Tensor, "*B 3"]:
    """Local unit vector (sin θ cos φ, sin θ sin φ, cos θ) around the +z pole."""
    sin_theta = torch.sqrt((1.0 - cos_theta * cos_theta).clamp_min(0.0))
    return torch.stack([sin_theta * torch.cos(phi), sin_theta * torch.sin(phi), cos_theta], -1)
