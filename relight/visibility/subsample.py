"""Subsampling of wide lobes by narrower cones, weighted by the lobe.

A lobe wider than `WIDE_FACTOR` sub-cones (its own cone, `cones.lobe_aperture`) is not traced as
one cone: a wide cone reads coarse mip levels and smears the visibility it integrates over a
large part of the hemisphere. It is covered instead by sub-cones on the HEALPix centres of
`nside` (the equal-area packing of the sphere our lights already live on), of half-angle
`SUBCONE_SPREAD` × the pixel spacing, about a pixel's circumradius, so the cones cover the sphere.
A sub-cone's weight in a lobe is the lobe's value at its centre (every pixel has the same solid
angle), over the sub-cones above the point's horizon. The sub-cones are shared by every wide lobe
of a point, so a light of many wide lobes costs one set of cones per point, not one per lobe.

Adapting to the BRDF lobe: when `lobe_visibility` is given one, the weighting lobe is the product
light × BRDF (an SG narrower than either), so a sharp BRDF makes a wide light lobe sharp, traced
as one cone, and a broad one leaves it to the sub-cones.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere import healpix

DEFAULT_NSIDE = 8
SUBCONE_SPREAD = 0.6
WIDE_FACTOR = 2.0


def subcone_aperture(nside: int) -> float:
    """Half-angle (radians) of the sub-cones on HEALPix `nside`: 0.6 × the pixel spacing."""
    return SUBCONE_SPREAD * healpix.angular_spacing(nside)


def subcone_directions(nside: int, device=None) -> Float[Tensor, "S 3"]:
    """The sub-cone axes, HEALPix centres (RING order), float32."""
    return healpix.centers(nside, dtype=torch.float32, device=device)


def lobe_weights(
    dirs: Float[Tensor, "S 3"], axes: Float[Tensor, "M 3"], lam: Float[Tensor, "M"]
) -> Float[Tensor, "M S"]:
    """Lobe values exp(λ(ω·ξ − 1)) ∈ (0, 1] at the sub-cone axes (exponent ≤ 0: no overflow)."""
    cos = (axes @ dirs.T).clamp(-1.0, 1.0)
    return torch.exp(lam[:, None] * (cos - 1.0))
