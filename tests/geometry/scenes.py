"""Small synthetic scenes for the geometry tests: meshes, cameras looking at them, captures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relight.geometry.cameras import Camera
from relight.geometry.synthetic import (  # noqa: F401  (the tests' scenes live in the package)
    brick_and_ball,
    handheld,
    look_at,
    object_on_floor,
    solid_texture,
    write_cluttered_capture,
)


def blob_and_ball(subdivisions: int = 3):
    """A smooth bumpy blob (radius ≈ 0.8) with a small ball in front of it (occlusion and depth
    discontinuities); returns (trimesh mesh, number of faces of the blob)."""
    import trimesh

    blob = trimesh.creation.icosphere(subdivisions)
    v = blob.vertices
    blob.vertices = v * (0.8 + 0.12 * np.sin(3 * v[:, :1]) * np.cos(2 * v[:, 1:2]))[:, :1]
    ball = trimesh.creation.icosphere(2, radius=0.25)
    ball.apply_translation([0.35, 0.2, 0.95])
    return trimesh.util.concatenate([blob, ball]), len(blob.faces)


def ring(count: int, radius: float = 3.0, elevation: float = 0.25, **kwargs) -> list[Camera]:
    """`count` cameras on a ring around the origin, alternately a little above and below `elevation`."""
    cameras = []
    for i in range(count):
        a = 2 * np.pi * i / count
        y = radius * (elevation + (0.1 if i % 2 == 0 else -0.1))
        centre = [radius * np.sin(a), y, radius * np.cos(a)]
        cameras.append(look_at(centre, name=f"{i:03d}.png", **kwargs))
    return cameras


def write_capture(folder, mesh, cameras, masks: bool = True, light=(0.3, 0.8, 0.5)) -> None:
    """A capture folder (DESIGN.md) of `mesh` seen by `cameras`: images/ (PNG, a solid texture
    under a directional light plus ambient, 2×2 samples per pixel), masks/ when asked."""
    import cv2

    from relight.geometry.rays import RayCaster

    folder = Path(folder)
    (folder / "images").mkdir(parents=True)
    if masks:
        (folder / "masks").mkdir()
    caster = RayCaster(mesh.vertices, mesh.faces)
    light = np.asarray(light) / np.linalg.norm(light)
    for cam in cameras:
        fine = cam.scaled(2.0)  # 2×2 samples per pixel: anti-aliased edges, as in a photo
        origins, directions = fine.pixel_rays()
        hits = caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3))
        points = origins.reshape(-1, 3) + hits.t[:, None] * directions.reshape(-1, 3)
        normals = mesh.face_normals[np.where(hits.hit, hits.face, 0)]
        shade = 0.35 + 0.65 * np.clip(normals @ light, 0, 1)
        image = np.full((len(points), 3), 0.85)  # flat background: no features there
        image[hits.hit] = solid_texture(points[hits.hit]) * shade[hits.hit, None]
        image = image.reshape(cam.height, 2, cam.width, 2, 3).mean((1, 3))
        cv2.imwrite(str(folder / "images" / cam.name), (255 * image).round().astype(np.uint8))
        if masks:
            coverage = hits.hit.reshape(cam.height, 2, cam.width, 2).mean((1, 3))
            cv2.imwrite(str(folder / "masks" / cam.name), (255 * (coverage >= 0.5)).astype(np.uint8))