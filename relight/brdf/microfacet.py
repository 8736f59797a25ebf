"""Exact BRDF pieces: GGX and Beckmann normal distributions, Smith masking, Fresnel, sampling,
and the isotropic lobe profiles the SG approximations (`relight.brdf.lobes`) are fitted to.

Every function works in world space with a unit normal `n` and unit directions pointing away
from the surface (callers normalise). Cosines are `c = n·v`; the squared sine `s² = ‖n × v‖²`
is formed from the cross product, not as 1 − c², because near the pole 1 − c² cancels: at
α = 1e-3 the GGX peak has width ~α² = 1e-6 in 1 − c, below float32's resolution of c itself.

Conventions match Mitsuba 3's `MicrofacetDistribution` (isotropic): GGX
`D = α² / (π (α²c² + s²)²)`, Beckmann `D = exp(−s²/(α²c²)) / (πα²c⁴)`, both zero for c ≤ 0;
separable Smith masking `G = G1(ωi)·G1(ωo)` with `G1(v, h) = 0` unless (v·h)(n·v) > 0. GGX's
G1 is exact (`2c / (c + √(c² + α²s²))`); Beckmann's uses the exact Λ with erfc, where Mitsuba
uses Walter et al.'s rational fit (≤ 0.35 % apart).
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import frame, normalize

__all__ = [
    "NDFS",
    "ALPHA_RANGE",
    "PROFILES",
    "dot",
    "sin2",
    "reflect",
    "half_vector",
    "ggx_d",
    "beckmann_d",
    "ggx_g1",
    "beckmann_g1",
    "fresnel_schlick",
    "ggx_cosine_slice",
    "sample_ggx_visible",
    "sample_around",
    "cosine_power",
    "ward_lobe",
    "profile",
]

NDFS = ("ggx", "beckmann")
# The α every model and the SG tables accept (GGX alpha, not perceptual roughness); Mitsuba
# clamps α at 1e-4 too.
ALPHA_RANGE = (1e-4, 1.0)
PROFILES = ("phong", "ggx", "beckmann", "ward")  # the lobe shapes of `profile`


def dot(a: Float[Tensor, "*B 3"], b: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B"]:
    return (a * b).sum(-1)


def sin2(n: Float[Tensor, "*B 3"], v: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B"]:
    """‖n × v‖² = sin² of the angle between unit vectors, exact near 0 (no 1 − c²)."""
    n, v = torch.broadcast_tensors(n, v)
    return torch.linalg.cross(n, v, dim=-1).square().sum(-1)


def reflect(v: Float[Tensor, "*B 3"], n: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 3"]:
    """Mirror direction of unit `v` about unit `n`: 2(n·v)n − v."""
    return 2.0 * dot(n, v)[..., None] * n - v


def half_vector(wi: Float[Tensor, "*B 3"], wo: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 3"]:
    """normalize(ωi + ωo); zero (not NaN) for opposite directions."""
    return normalize(wi + wo)


def _positive(c: Tensor) -> tuple[Tensor, Tensor]:
    """(c > 0 mask, c with non-positive entries replaced by 1) for safe branches."""
    up = c > 0
    return up, torch.where(up, c, torch.ones_like(c))


def ggx_d(c: Float[Tensor, "*B"], s2: Float[Tensor, "*B"], alpha: Float[Tensor, "*B"]):
    """GGX (Trowbridge–Reitz) D(h) from c = n·h and s² = ‖n × h‖²; 0 for c ≤ 0."""
    a2 = alpha * alpha
    up, c = _positive(c)
    denom = a2 * c * c + s2
    return torch.where(up, a2 / (math.pi * denom * denom), torch.zeros_like(c))


def beckmann_d(c: Float[Tensor, "*B"], s2: Float[Tensor, "*B"], alpha: Float[Tensor, "*B"]):
    """Beckmann D(h) = exp(−tan²θ/α²)/(πα²cos⁴θ) from c = n·h, s² = ‖n × h‖²; 0 for c ≤ 0."""
    a2 = alpha * alpha
    up, c = _positive(c)
    c2 = c * c
    value = torch.exp(-s2 / (a2 * c2)) / (math.pi * a2 * c2 * c2)
    return torch.where(up, value, torch.zeros_like(c))


def ggx_g1(c: Float[Tensor, "*B"], s2: Float[Tensor, "*B"], alpha: Float[Tensor, "*B"]):
    """Smith G1 for GGX, `2c / (c + √(c² + α²s²))`, c = n·v > 0 (0 otherwise).

    The side condition (v·h)(n·v) > 0 is the caller's (it depends on h)."""
    up, c = _positive(c)
    value = 2.0 * c / (c + torch.sqrt(c * c + alpha * alpha * s2))
    return torch.where(up, value, torch.zeros_like(c))


def beckmann_g1(c: Float[Tensor, "*B"], s2: Float[Tensor, "*B"], alpha: Float[Tensor, "*B"]):
    """Smith G1 = 1/(1 + Λ(a)) for Beckmann, a = c/(α s), Λ = (e^{−a²}/(a√π) − erfc a)/2.

    Λ cancels for large a, but then G1 = 1 to within that cancellation (absolute 1e-16);
    s = 0 (v along n) gives a = ∞ and G1 = 1.
    """
    up, c = _positive(c)
    s = torch.sqrt(s2)
    pole = s <= 0
    a = c / (alpha * torch.where(pole, torch.ones_like(s), s))
    a = torch.where(pole, torch.ones_like(a), a)
    lam = 0.5 * (torch.exp(-a * a) / (a * math.sqrt(math.pi)) - torch.erfc(a))
    value = torch.where(pole, torch.ones_like(a), 1.0 / (1.0 + lam.clamp_min(0.0)))
    return torch.where(up, value, torch.zeros_like(c))


def ggx_cosine_slice(
    wi: tuple[Tensor, Tensor, Tensor], wo: tuple[Tensor, Tensor, Tensor], alpha: Tensor
) -> Tensor:
    """The cosine-weighted GGX slice `D·G1(ωi)G1(ωo)/(4 n·ωo)` = f·(n·ωi)⁺ (Fresnel 1) from
    the components (x, y, z) of unit ωi and ωo in a frame whose z axis is n; all broadcast.

    For many (point, direction) pairs at once (the renderer's exact route): the components
    come from matrix products, and every sine is formed from the tangential components, so
    nothing cancels near the pole (as `sin2`). Zero where either direction is below the
    horizon (then Smith's side condition (v·h)(n·v) > 0 holds for both).
    """
    (x, y, z), (xo, yo, zo) = wi, wo
    sx, sy, sz = x + xo, y + yo, z + zo  # ωi + ωo = |ωi + ωo|·h
    t2 = sx * sx + sy * sy
    a2 = alpha * alpha
    # with both above the horizon, n·h > 0 and ωi·h > 0 hold; the floor only keeps the masked
    # (ωi = −ωo) entries finite
    ratio = (t2 + sz * sz) / (a2 * sz * sz + t2).clamp_min(1e-18)  # |ωi + ωo|² / (…), D's denominator
    d = a2 * ratio * ratio / math.pi
    # Smith G1 of ωi without `ggx_g1`'s branches (the result is masked below the horizon
    # anyway; the floor keeps the masked entries and their gradients finite)
    zi = z.clamp_min(torch.finfo(z.dtype).tiny)
    g1 = 2.0 * zi / (zi + torch.sqrt(zi * zi + a2 * (x * x + y * y))) * ggx_g1(zo, xo * xo + yo * yo, alpha)
    value = d * g1 / (4.0 * zo.clamp_min(torch.finfo(zo.dtype).tiny))
    return torch.where((z > 0) & (zo > 0), value, torch.zeros_like(value))


def fresnel_schlick(
    f0: Float[Tensor, "*B C"], cos_theta: Float[Tensor, "*B"]
) -> Float[Tensor, "*B C"]:
    """Schlick's Fresnel F0 + (1 − F0)(1 − cos θ)⁵ with cos θ = ωi·h (clamped to [0, 1])."""
    m = (1.0 - cos_theta.clamp(0.0, 1.0))[..., None]
    return f0 + (1.0 - f0) * m**5


def _to_world(n: Tensor, local: Tensor) -> Tensor:
    return (frame(n) @ local[..., None])[..., 0]


def _to_local(n: Tensor, v: Tensor) -> Tensor:
    return (frame(n).transpose(-1, -2) @ v[..., None])[..., 0]


def sample_ggx_visible(
    n: Float[Tensor, "*B 3"],
    wo: Float[Tensor, "*B 3"],
    alpha: Float[Tensor, "*B"],
    u: Float[Tensor, "*B 2"],
) -> Float[Tensor, "*B 3"]:
    """A GGX microfacet normal drawn from the distribution of normals visible from ωo,
    `D_ωo(h) = G1(ωo) max(0, ωo·h) D(h) / (n·ωo)` (Heitz 2018, "Sampling the GGX distribution
    of visible normals"). Mitsuba samples the same density (its default `sample_visible`)."""
    v = _to_local(n, wo)
    a = alpha[..., None]
    vh = normalize(torch.cat([a * v[..., :2], v[..., 2:].clamp_min(0.0)], dim=-1))
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    safe = lensq > 0
    inv = torch.rsqrt(torch.where(safe, lensq, torch.ones_like(lensq)))
    t1 = torch.stack(
        [
            torch.where(safe, -vh[..., 1] * inv, torch.ones_like(lensq)),
            torch.where(safe, vh[..., 0] * inv, torch.zeros_like(lensq)),
            torch.zeros_like(lensq),
        ],
        dim=-1,
    )
    t2 = torch.linalg.cross(vh, t1, dim=-1)
    r = torch.sqrt(u[..., 0])
    phi = 2.0 * math.pi * u[..., 1]
    p1 = r * torch.cos(phi)
    p2 = r * torch.sin(phi)
    s = 0.5 * (1.0 + vh[..., 2])
    p2 = (1.0 - s) * torch.sqrt((1.0 - p1 * p1).clamp_min(0.0)) + s * p2
    p3 = torch.sqrt((1.0 - p1 * p1 - p2 * p2).clamp_min(0.0))
    nh = p1[..., None] * t1 + p2[..., None] * t2 + p3[..., None] * vh
    h = normalize(torch.cat([a * nh[..., :2], nh[..., 2:].clamp_min(0.0)], dim=-1))
    return _to_world(n, h)


def sample_around(
    axis: Float[Tensor, "*B 3"], one_minus_cos: Float[Tensor, "*B"], u1: Float[Tensor, "*B"]
) -> Float[Tensor, "*B 3"]:
    """Unit vector at polar angle θ around unit `axis`, given 1 − cos θ ∈ [0, 2] (so that
    sharp lobes keep their width: at exponent 1e6 the angle is ~1e-3, 1 − cos θ ~ 1e-6),
    azimuth 2πu1."""
    t = one_minus_cos.clamp(0.0, 2.0)
    cos_theta = 1.0 - t
    sin_theta = torch.sqrt((t * (2.0 - t)).clamp_min(0.0))
    phi = 2.0 * math.pi * u1
    local = torch.stack([sin_theta * torch.cos(phi), sin_theta * torch.sin(phi), cos_theta], -1)
    return _to_world(axis, local)


def cosine_power(one_minus_t: Float[Tensor, "*B"], exponent: Float[Tensor, "*B"]) -> Float[Tensor, "*B"]:
    """t^p for t = 1 − one_minus_t > 0, else 0, formed as exp(p log1p(−(1 − t))) so that sharp
    lobes (p up to 1e6, 1 − t ~ 1e-6) keep their precision."""
    up = 1.0 - one_minus_t > 0
    value = torch.exp(exponent * torch.log1p(-torch.where(up, one_minus_t, torch.zeros_like(one_minus_t))))
    return torch.where(up, value, torch.zeros_like(value))


def _tangent2(one_minus_t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(t > 0 mask, t with non-positive entries replaced by 1, sin² = (1 − t)(1 + t))."""
    t = 1.0 - one_minus_t
    up = t > 0
    return up, torch.where(up, t, torch.ones_like(t)), one_minus_t * (1.0 + t)  # 1 − t², no cancellation


def ward_lobe(one_minus_t: Float[Tensor, "*B"], alpha: Float[Tensor, "*B"]) -> Float[Tensor, "*B"]:
    """Ward's half-vector lobe exp(−tan²θ/α²) at t = cos θ = 1 − one_minus_t; 0 for t ≤ 0."""
    up, ts, s2 = _tangent2(one_minus_t)
    value = torch.exp(-s2 / (alpha * alpha * ts * ts))
    return torch.where(up, value, torch.zeros_like(value))


def profile(name: str, param: Tensor, one_minus_t: Tensor) -> Tensor:
    """An isotropic lobe (unnormalised, as in the BRDF) at 1 − t, t = cos(angle to its axis).

    `name` in PROFILES: "phong" `max(0, t)^p` (param = exponent p); "ggx" and "beckmann" the
    normal distribution `D(t)`, "ward" `exp(−tan²θ/α²)` (param = α); all 0 for t ≤ 0.
    `one_minus_t` is taken as given so that sharp profiles keep their precision."""
    if name == "phong":
        return cosine_power(one_minus_t, param)
    if name == "ward":
        return ward_lobe(one_minus_t, param)
    if name not in NDFS:
        raise ValueError(f"profile: expected one of {PROFILES}, got {name!r}")
    _, _, s2 = _tangent2(one_minus_t)
    return (ggx_d if name == "ggx" else beckmann_d)(1.0 - one_minus_t, s2, param)
