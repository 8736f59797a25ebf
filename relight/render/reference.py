"""Monte Carlo reference renderer: direct illumination from an environment map, ray-traced.

`L_r(x, ωo) = ∫ L(ω) V(x, ω) f(ω, ωo) (n·ω)⁺ dω`, estimated per sample with two strategies
combined by multiple importance sampling (Veach's power heuristic, β = 2):
- environment sampling: a pixel of the lat-long map is drawn with probability ∝ luminance ×
  solid angle (the 2-D piecewise-constant distribution, drawn by one binary search in the cumulative
  sum over all pixels), then a direction uniformly in the pixel's solid angle (lat-long cells are rectangles in
  (φ, cos θ)), so pdf(ω) = P(pixel) / ΔΩ(pixel);
- BRDF sampling: `brdf.DEFAULT.sample` (cosine-weighted diffuse / GGX visible normals, mixed by
  the colour parameters), with its exact pdf.
The BRDF is evaluated exactly (`DEFAULT.evaluate`), shadows are Embree rays. The map is taken as
piecewise constant per pixel (the radiance the SG light fit sees: box-filtered pixels with exact
solid angles), so L/pdf is constant inside a pixel. Nothing here uses an SG approximation: this
is the ground truth of the error reports. Mitsuba 3's `envmap` interpolates bilinearly instead;
on the 1k maps the two agree to well under 1 % (tests and `relight bench render`).

Float64 throughout (torch for the BRDF, numpy for the rays); sampling is seeded.
"""

from __future__ import annotations

import logging
import math
import sys
import time

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight import colour
from relight.brdf import DEFAULT
from relight.lighting import envmap

__all__ = ["EnvironmentSampler", "render"]

log = logging.getLogger(__name__)

# Samples per batch of the renderer (bounds memory: ~2 KB of temporaries per sample).
BATCH_SAMPLES = 1 << 17
LUMINANCE = torch.tensor(colour.LUMINANCE, dtype=torch.float64)


class EnvironmentSampler:
    """Importance sampling of a lat-long map `[H, W, 3]` (module notes); float64."""

    def __init__(self, image: Float[Tensor, "H W 3"] | np.ndarray):
        image = torch.as_tensor(np.asarray(image) if isinstance(image, np.ndarray) else image).double()
        self.image = image
        self.h, self.w = image.shape[:2]
        self.omega = envmap.solid_angles(self.h, self.w)
        weight = (image @ LUMINANCE).clamp_min(0.0) * self.omega
        if not float(weight.sum()) > 0.0:  # a black map: sample uniformly (nothing to find)
            weight = self.omega.clone()
        self.total = weight.sum()
        self.p_pixel = (weight / self.total).reshape(-1)
        self.cdf = torch.cumsum(self.p_pixel, 0)
        # cos θ at the row edges: row i spans [cos θ_{i+1}, cos θ_i]
        self.cos_edges = torch.cos(torch.arange(self.h + 1, dtype=torch.float64) * math.pi / self.h)

    def _pixel(self, dirs: Tensor) -> Tensor:
        uv = envmap.to_uv(dirs)
        i = (uv[..., 1] * self.h).long().clamp(0, self.h - 1)
        j = (uv[..., 0] * self.w).long().clamp(0, self.w - 1)
        return i * self.w + j

    def radiance(self, dirs: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        """The map's value at unit directions (piecewise constant per pixel)."""
        return self.image.reshape(-1, 3)[self._pixel(dirs)]

    def pdf(self, dirs: Float[Tensor, "N 3"]) -> Float[Tensor, "N"]:
        """Density per unit solid angle of `sample`."""
        k = self._pixel(dirs)
        return self.p_pixel[k] / self.omega.reshape(-1)[k]

    def sample(self, u: Float[Tensor, "N 3"]) -> tuple[Float[Tensor, "N 3"], Float[Tensor, "N"]]:
        """Directions and their pdf from uniform `u ∈ [0, 1)³` (pixel, then φ and cos θ in it)."""
        k = torch.searchsorted(self.cdf, (u[:, 0] * self.cdf[-1]).contiguous(), right=True)
        k = k.clamp(max=self.h * self.w - 1)
        i, j = k // self.w, k % self.w
        # uniform in the cell: φ uniform, cos θ uniform between the row edges
        phi_u = (j.double() + u[:, 1]) / self.w
        c = self.cos_edges[i] + (self.cos_edges[i + 1] - self.cos_edges[i]) * u[:, 2]
        v = torch.acos(c.clamp(-1.0, 1.0)) / math.pi
        dirs = envmap.from_uv(torch.stack([phi_u, v], -1))
        return dirs, self.p_pixel[k] / self.omega.reshape(-1)[k]


def _power(a: Tensor, b: Tensor) -> Tensor:
    """Power-heuristic weight of the strategy with pdf a against b (0 where both are 0)."""
    a2, b2 = a * a, b * b
    s = a2 + b2
    return torch.where(s > 0, a2 / torch.where(s > 0, s, torch.ones_like(s)), torch.zeros_like(s))


def shade_points(scene, g, sampler: EnvironmentSampler, generator: torch.Generator) -> Float[Tensor, "M 3"]:
    """One two-strategy MIS sample of direct light at each G-buffer point `g` (`scene.SurfaceHits`)."""
    m = len(g.position)
    if m == 0:
        return torch.zeros(0, 3, dtype=torch.float64)
    n = torch.from_numpy(g.ns)
    wo = torch.from_numpy(g.view)
    params = {
        "albedo": torch.from_numpy(g.albedo),
        "specular": torch.from_numpy(g.specular)[:, None].expand(m, 3),
        "alpha": torch.from_numpy(g.alpha).clamp(1e-4, 1.0),
    }
    u = torch.rand(m, 5, dtype=torch.float64, generator=generator)
    wi_e, p_e = sampler.sample(u[:, :3])
    wi_b, p_b = DEFAULT.sample(n, wo, params, u[:, 3:5])
    wi = torch.cat([wi_e, wi_b])
    pts = np.concatenate([g.position, g.position])
    ng = np.concatenate([g.ng, g.ng])
    origins = scene.caster.offset_origins(pts, ng, wi.numpy())
    visible = torch.from_numpy(~scene.caster.occluded(origins, wi.numpy()))
    n2, wo2 = torch.cat([n, n]), torch.cat([wo, wo])
    params2 = {k: torch.cat([v, v]) for k, v in params.items()}
    f = DEFAULT.evaluate(n2, wi, wo2, params2, validate=False)  # checked by `sample` above
    cos = (n2 * wi).sum(-1).clamp_min(0.0)
    pdf_own = torch.cat([p_e, p_b])
    pdf_other = torch.cat([DEFAULT.pdf(n, wi_e, wo, params), sampler.pdf(wi_b)])
    weight = _power(pdf_own, pdf_other)
    ok = visible & (pdf_own > 0)
    scale = torch.where(ok, weight * cos / torch.where(ok, pdf_own, torch.ones_like(pdf_own)), torch.zeros_like(cos))
    value = sampler.radiance(wi) * f * scale[:, None]
    return value[:m] + value[m:]


def render(
    scene,
    camera,
    image: Float[np.ndarray, "H W 3"],
    spp: int,
    seed: int = 0,
    jitter: bool = False,
    sampler: EnvironmentSampler | None = None,
    progress: bool = False,
) -> tuple[Float[np.ndarray, "H W 3"], Float[np.ndarray, "H W"]]:
    """Direct illumination of `scene` (`relight.render.scene.ShadedMesh`) seen by `camera` under the
    lat-long map `image`: (radiance [H, W, 3], coverage [H, W]), float32.

    Without `jitter` every sample goes through the pixel centre (the points the SG renderer
    shades; the primary hits are traced once); with it, uniformly over the pixel (a box filter,
    as Mitsuba's `box` reconstruction filter). Coverage is the fraction of samples that hit.
    """
    sampler = sampler or EnvironmentSampler(image)
    generator = torch.Generator().manual_seed(seed)
    h, w = camera.height, camera.width
    total = np.zeros((h * w, 3))
    covered = np.zeros(h * w)
    start = time.perf_counter()
    if not jitter:
        o, d = camera.pixel_rays()
        g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
        pixel = np.nonzero(g.hit)[0]
    # several samples of every pixel per batch: the per-call overheads stay small
    per_batch = max(1, min(spp, BATCH_SAMPLES // (h * w)))
    done = 0
    while done < spp:
        count = min(per_batch, spp - done)
        if jitter:
            o, d = _jittered_rays(camera, generator, count)
            g = scene.trace(o, d)
            pixel = np.nonzero(g.hit)[0] % (h * w)
            batch = g
        else:
            batch = g.repeat(count)
            pixel = np.tile(np.nonzero(g.hit)[0], count)
        value = shade_points(scene, batch, sampler, generator).numpy()
        for c in range(3):
            total[:, c] += np.bincount(pixel, value[:, c], minlength=h * w)
        covered += np.bincount(pixel, minlength=h * w)
        done += count
        if progress:
            print(f"  mc {camera.name}: {done}/{spp} spp, {time.perf_counter() - start:.1f} s", file=sys.stderr)
    radiance = total / spp
    return radiance.reshape(h, w, 3).astype(np.float32), (covered / spp).reshape(h, w).astype(np.float32)


def _jittered_rays(camera, generator: torch.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` rays per pixel through uniform random positions in the pixel, `[count·H·W, 3]`."""
    h, w = camera.height, camera.width
    jitter = torch.rand(count, h, w, 2, dtype=torch.float64, generator=generator).numpy()
    u = np.arange(w)[None, None, :] + jitter[..., 0]
    v = np.arange(h)[None, :, None] + jitter[..., 1]
    pixels = np.stack([u, v, np.ones_like(u)], -1)
    d = pixels @ np.linalg.inv(camera.K).T @ camera.R
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(camera.center, d.shape).reshape(-1, 3).copy(), d.reshape(-1, 3)
