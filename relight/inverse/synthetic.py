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


def orbit_cameras(count: int, size: int, offset: float = 0.0, prefix: str = "view_",
                  elevations: tuple[float, float] = (30.0, -5.0), distance: float = 3.2, height: int | None = None):
    """`count` cameras of `size` × `height` pixels (default square) around the origin, 40°
    horizontal field of view, azimuths 2π(i + offset)/count, elevations alternating between the
    two `elevations` (degrees)."""
    import math

    from relight.geometry.cameras import Camera

    height = size if height is None else height
    focal = 0.5 * size / math.tan(math.radians(20.0))
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    out = []
    for i in range(count):
        az = 2 * math.pi * (i + offset) / count
        el = math.radians(elevations[i % 2])
        centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        out.append(Camera(f"{prefix}{i:02d}.png", size, height, K, R, -R @ centre))
    return out


def render_views(mesh: AtlasMesh, materials: Materials, light, cameras, quality: str = "high",
                 visibility=None) -> list[tuple]:
    """Images of the object under an SG `light` (`relight.lighting.fit.Light`, or a list of
    them: one plan per camera serves them all) by the SG renderer (`transfer.pack`, per-texel
    materials at the nearest texel): per camera a linear `[H, W, 3]` float32 image (a list of
    them for a list of lights; black background) and its coverage mask `[H, W]`.

    visibility: None, or a callable (points [P, 3], normals [P, 3]) → V [P, J] for the lights' lobes."""
    import torch

    from relight.inverse.transfer import pack, view_surface

    from relight.render.shading import lobe_union

    albedo, weights = (torch.from_numpy(a) for a in materials.flat())
    lights = light if isinstance(light, list) else [light]
    xi, lam, amplitudes, _ = lobe_union([(lt.axes, lt.sharpness, lt.amplitudes) for lt in lights])
    xi, lam = xi.float(), lam.float()
    out = []
    for camera in cameras:
        g, surface, texel = view_surface(mesh, camera)
        hit = g.hit.reshape(-1)
        vis = None if visibility is None else visibility(g.position.reshape(-1, 3)[hit], g.normal.reshape(-1, 3)[hit])
        t = pack([surface], xi, lam, [float(a) for a in materials.alphas], [vis], quality)
        images = []
        for mu in amplitudes:
            with torch.no_grad():
                rgb = t.radiance(mu.float(), albedo[texel], weights[texel]).numpy()
            image = np.zeros((camera.height * camera.width, 3), np.float32)
            image[hit] = rgb
            images.append(image.reshape(camera.height, camera.width, 3))
        out.append((images if isinstance(light, list) else images[0], g.hit.copy()))
    return out


def write_capture(folder, mesh: AtlasMesh, cameras, views: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """A capture folder (DESIGN.md): images/NAME.exr, masks/NAME.png, sparse/, mesh.ply (the
    atlas mesh, UVs in the atlas convention)."""
    from pathlib import Path

    import cv2

    from relight.files import atomic_output
    from relight.geometry.cameras import write_colmap
    from relight.lighting import envmap

    folder = Path(folder)
    for camera, (image, mask) in zip(cameras, views, strict=True):
        stem = Path(camera.name).stem
        envmap.write(folder / "images" / f"{stem}.exr", image)
        (folder / "masks").mkdir(parents=True, exist_ok=True)
        with atomic_output(folder / "masks" / f"{stem}.png") as tmp:
            cv2.imwrite(tmp, mask.astype(np.uint8) * 255)
    write_colmap(cameras, folder / "sparse")
    with atomic_output(folder / "mesh.ply") as tmp:
        mesh.to_trimesh().export(tmp)
