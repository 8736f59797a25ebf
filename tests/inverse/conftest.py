"""A tiny synthetic capture with known materials and light, rendered by the SG renderer (the
inverse crime is deliberate here: these tests check the optimiser's mechanics and its recovery
where the model is exact; the benchmark uses Mitsuba 3 captures)."""

from __future__ import annotations

import numpy as np
import pytest
import torch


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
    cameras = synthetic.orbit_cameras(8, 40, prefix="v", elevations=(25.0, -15.0), distance=3.0)
    views = synthetic.render_views(am, materials, light, cameras, "default")
    synthetic.write_capture(folder, am, cameras, views)
    fit.save(folder / "truth_light.json", light)
    rundir.save_materials(folder / "truth_materials.safetensors", materials)
    return folder, materials, light, am
