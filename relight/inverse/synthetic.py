"""Objects with known, spatially varying materials, for tests, the demo and the benchmark's
synthetic captures: a mesh gets an xatlas atlas and a procedural texture painted in 3-D (so
atlas seams do not show), made of patches with their own albedo, specular weight and α.

The pattern: `patches` random centres on the surface; each texel takes the material of its
nearest centre (Voronoi cells in 3-D), with a smooth multiplicative variation of the albedo
(a sum of a few sinusoids of the 3-D position, ±`variation`), so the albedo has both sharp
edges and gradients. α takes values from `alphas` only, so the truth is exactly representable
in the basis-material model (`rundir.Materials`).
"""

from __future__ import annotations

import numpy as np

from relight.geometry.atlas import AtlasMesh, texel_samples
from relight.inverse.rundir import Materials, quantize_alpha

PALETTE = np.array([
    [0.80, 0.25, 0.20], [0.20, 0.45, 0.75], [0.85, 0.75, 0.30], [0.25, 0.60, 0.30],
    [0.70, 0.70, 0.68], [0.45, 0.30, 0.60], [0.15, 0.15, 0.15], [0.90, 0.55, 0.35],
])


def procedural_materials(
    mesh: AtlasMesh,
    seed: int = 0,
    patches: int = 10,
    alphas: tuple[float, ...] = (0.12, 0.35),
    specular_range: tuple[float, float] = (0.0, 0.6),
    variation: float = 0.25,
) -> Materials:
    """Known per-texel materials on `mesh`'s atlas (module notes); texels no triangle covers
    hold zeros and `observed` = False."""
    rng = np.random.default_rng(seed)
    s = texel_samples(mesh)
    r = mesh.resolution
    centres = s.position[rng.choice(len(s.position), size=min(patches, len(s.position)), replace=False)]
    cell = np.argmin(((s.position[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    colour = PALETTE[rng.permutation(len(PALETTE))[np.arange(len(centres)) % len(PALETTE)]]
    colour = colour * rng.uniform(0.8, 1.1, size=(len(centres), 1))
    spec = rng.uniform(*specular_range, size=len(centres))
    alpha = np.asarray(alphas, np.float64)[rng.integers(0, len(alphas), size=len(centres))]
    freq = rng.normal(size=(3, 3)) * 4.0
    phase = rng.uniform(0, 2 * np.pi, size=3)
    wave = np.sin(s.position @ freq.T + phase).mean(-1)  # in [-1, 1]
    albedo = np.zeros((r * r, 3), np.float32)
    albedo[s.texel] = np.clip(colour[cell] * (1.0 + variation * wave)[:, None], 0.0, 0.95)
    specular = np.zeros(r * r, np.float32)
    specular[s.texel] = spec[cell]
    alpha_map = np.full(r * r, alphas[0], np.float32)
    alpha_map[s.texel] = alpha[cell]
    observed = np.zeros(r * r, bool)
    observed[s.texel] = True
    weights = quantize_alpha(alpha_map.reshape(r, r), specular.reshape(r, r), np.asarray(alphas))
    return Materials(albedo.reshape(r, r, 3), weights, np.asarray(alphas, np.float32), observed.reshape(r, r))
