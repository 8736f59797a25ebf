"""A tiny synthetic capture with known materials and light, rendered by the SG renderer (the
inverse crime is deliberate here: these tests check the optimiser's mechanics and its recovery
where the model is exact; the benchmark uses Mitsuba 3 captures)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch


def ring_cameras(count: int, size: int, distance: float = 3.0):
    """Cameras on two rings (elevations ±25°) looking at the origin, 40° field of view."""
    from relight.geometry.cameras import Camera

    focal = 0.5 * size / math.tan(math.radians(20.0))
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    cameras = []
    for i in range(count):
        az = 2 * math.pi * i / count
        el = math.radians(25.0 if i % 2 == 0 else -15.0)
        centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        cameras.append(Camera(f"v{i:02d}.png", size, size, K, R, -R @ centre))
    return cameras


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory):
    """(capture folder, truth materials, truth light, atlas mesh): an icosphere pebble, 32²
    atlas, 8 views of 40², a 2-level light fitted to the demo sky (no peak)."""
    import trimesh

    from relight.geometry import atlas
    from relight.inverse import rundir, synthetic
    from relight.lighting import fit
    from relight.render.scene import demo_sky

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("capture")
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = atlas.parametrize(mesh, 32)
    materials = synthetic.procedural_materials(am, seed=3, patches=4, alphas=(0.3,))
    light = fit.fit(torch.from_numpy(demo_sky(32, sun_radiance=3.0, sun_radius_deg=8.0)), levels=2, peaks="off")
    cameras = ring_cameras(8, 40)
    views = synthetic.render_views(am, materials, light, cameras, "default")
    synthetic.write_capture(folder, am, cameras, views)
    fit.save(folder / "truth_light.json", light)
    rundir.save_materials(folder / "truth_materials.safetensors", materials)
    return folder, materials, light, am
