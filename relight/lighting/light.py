"""The SG light: its type, the HEALPix lobe grid it is fitted on, evaluation, light.json.

A light is a sum of spherical Gaussians `L(ω) = Σ_k μ_k exp(λ_k(ω·ξ_k − 1))` (DESIGN.md) with
non-negative RGB amplitudes μ_k in the map's radiance units and world axes ξ_k (+Y up), held
in float64. This module is what the renderer, the inverse solver and the exporter need of a
light; fitting one to an environment map is `relight.lighting.fit`.

light.json: `{"lobes": [{"axis": [x, y, z], "sharpness": λ, "amplitude": [r, g, b]}, …],
"meta": {…}}`; axes are renormalised on reading, sharpness and amplitudes must be finite and
≥ 0 (`UserError` naming the file otherwise).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import torch
from jaxtyping import Float
from torch import Tensor

from relight.errors import UserError
from relight.files import atomic_write_text, read_json
from relight.lighting import envmap
from relight.sphere import healpix, sg
from relight.sphere.directions import normalize

__all__ = [
    "SHARPNESS_C",
    "Light",
    "level_lobes",
    "radiance",
    "render",
    "rotate",
    "to_dict",
    "save",
    "from_dict",
    "load",
]

# λ_ℓ = SHARPNESS_C / spacing_ℓ²: each lobe's 1/e half-width is sqrt(2/c) = 0.5 spacings
# (the choice is measured in experiments/results/light_notes.md). Shared by the fit, the
# intrinsic light prior and visibility's culling.
SHARPNESS_C = 8.0


@dataclass
class Light:
    """SG lobes: `axes [K, 3]`, `sharpness [K]`, `amplitudes [K, 3]` (float64), and metadata."""

    axes: Float[Tensor, "K 3"]
    sharpness: Float[Tensor, "K"]
    amplitudes: Float[Tensor, "K 3"]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.axes.shape[0]

    def cat(self, other: "Light") -> "Light":
        return Light(
            torch.cat([self.axes, other.axes]),
            torch.cat([self.sharpness, other.sharpness]),
            torch.cat([self.amplitudes, other.amplitudes]),
            {**self.meta, **other.meta},
        )


def level_lobes(level: int, c: float = SHARPNESS_C) -> tuple[Tensor, Tensor]:
    """Axes `[12·4^ℓ, 3]` (HEALPix RING order) and sharpness `[12·4^ℓ]` of level ℓ, float64."""
    nside = healpix.nside_for_level(level)
    axes = healpix.centers(nside)
    lam = c / healpix.angular_spacing(nside) ** 2
    return axes, torch.full((axes.shape[0],), lam, dtype=torch.float64)


# --- evaluation -------------------------------------------------------------------------------


def radiance(light: Light, dirs: Float[Tensor, "*B 3"], chunk: int = 1 << 16) -> Float[Tensor, "*B 3"]:
    """Σ_k G_k(ω) at unit directions, float64, chunked over directions."""
    flat = dirs.reshape(-1, 3).to(torch.float64)
    out = torch.empty(flat.shape[0], 3, dtype=torch.float64)
    axes = normalize(light.axes)
    for s in range(0, flat.shape[0], chunk):
        d = flat[s : s + chunk]
        # In float64 the rounding of ω·ξ costs λ·1e-16 in the exponent: nothing up to λ ~ 1e10.
        exponent = light.sharpness * ((d @ axes.T).clamp(max=1.0) - 1.0)
        out[s : s + chunk] = torch.exp(exponent) @ light.amplitudes
    return out.reshape(*dirs.shape[:-1], 3)


def render(light: Light, h: int, w: int) -> Float[Tensor, "H W 3"]:
    """The light as an `h × w` map of pixel averages (float64).

    Lobes wider than a pixel are sampled at the pixel centres. Sharper ones (whose samples
    would miss or overshoot the lobe) are sampled too but rescaled so that their pixels hold
    exactly the lobe's integral; a lobe that falls between all pixel centres goes into the
    pixel of its axis.
    """
    omega = envmap.solid_angles(h, w)
    dirs = envmap.directions(h, w)
    sharp = light.sharpness * omega[h // 2, 0] > 0.5
    image = radiance(Light(light.axes[~sharp], light.sharpness[~sharp], light.amplitudes[~sharp]), dirs)
    flat = image.reshape(-1, 3)
    for k in torch.nonzero(sharp).flatten().tolist():
        lobe = Light(light.axes[k : k + 1], light.sharpness[k : k + 1], torch.ones(1, 3, dtype=torch.float64))
        shape = radiance(lobe, dirs)[..., 0].reshape(-1)
        energy = sg.integral(light.sharpness[k], light.amplitudes[k])
        mass = float((shape * omega.reshape(-1)).sum())
        if mass > 0.0:
            flat += (shape / mass)[:, None] * energy
        else:
            uv = envmap.to_uv(light.axes[k])
            i = min(int(uv[1] * h), h - 1)
            j = min(int(uv[0] * w), w - 1)
            flat[i * w + j] += energy / omega[i, j]
    return image


def rotate(light: Light, R: Float[Tensor, "3 3"]) -> Light:
    """The light rotated by R (exact: axes rotate, sharpness and amplitudes do not change)."""
    return Light(sg.rotate(light.axes, R.to(light.axes.dtype)), light.sharpness, light.amplitudes, dict(light.meta))


# --- light.json -------------------------------------------------------------------------------


def to_dict(light: Light) -> dict:
    """The light.json structure `{"lobes": [{"axis", "sharpness", "amplitude"}], "meta"}`."""
    lobes = [
        {"axis": a.tolist(), "sharpness": float(s), "amplitude": m.tolist()}
        for a, s, m in zip(light.axes, light.sharpness, light.amplitudes)
    ]
    return {"lobes": lobes, "meta": light.meta}


def save(path: str | os.PathLike, light: Light) -> None:
    """Write light.json (`to_dict`), atomically."""
    atomic_write_text(path, json.dumps(to_dict(light), allow_nan=False) + "\n")


def from_dict(data: dict, name: str = "light") -> Light:
    """A light from the light.json structure; `UserError` naming `name` and the bad key."""
    try:
        lobes = data["lobes"]
        axes = torch.tensor([lobe["axis"] for lobe in lobes], dtype=torch.float64).reshape(-1, 3)
        lam = torch.tensor([lobe["sharpness"] for lobe in lobes], dtype=torch.float64)
        amp = torch.tensor([lobe["amplitude"] for lobe in lobes], dtype=torch.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise UserError(f"{name}: not a light (lobes[*].axis/sharpness/amplitude: {error})") from None
    if not (torch.isfinite(axes).all() and torch.isfinite(lam).all() and torch.isfinite(amp).all()):
        raise UserError(f"{name}: lobes contain NaN/Inf")
    if bool((lam < 0).any()) or bool((amp < 0).any()):
        raise UserError(f"{name}: lobes need sharpness ≥ 0 and amplitudes ≥ 0")
    if not len(lam):
        raise UserError(f"{name}: the light has no lobes")
    if bool((torch.linalg.vector_norm(axes, dim=-1) <= 1e-12).any()):
        raise UserError(f"{name}: a lobe axis is zero (axes must be nonzero directions)")
    return Light(normalize(axes), lam, amp, dict(data.get("meta", {})))


def load(path: str | os.PathLike) -> Light:
    """Read light.json (see `save`)."""
    return from_dict(read_json(path, "light.json"), str(path))
