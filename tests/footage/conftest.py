"""A tiny run made from known materials and footage of it rendered by the project's SG renderer
(so a correct relighting reproduces the truth under the new light up to 8-bit quantisation)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch


@dataclass
class Footage:
    run: Path
    frames: Path  # PNG frames (8-bit sRGB) under the run's light × EXPOSURE
    exr_frames: Path  # the same, linear EXR
    cameras: Path  # COLMAP model of the frames
    new_light: Path  # light.json
    truth: list  # linear [H, W, 3] renders under the new light (× EXPOSURE)
    masks: list  # coverage [H, W] bool
    clip_cameras: list


EXPOSURE = 0.7


def _render_lights(mesh, materials, lights, cameras):
    from relight.inverse import synthetic

    return synthetic.render_views(mesh, materials, lights, cameras, "default")


@pytest.fixture(scope="session")
def tiny_footage(tmp_path_factory) -> Footage:
    """A 32² atlas pebble, 6 training views of 40², 6 clip frames of 48² on another path."""
    import trimesh

    from relight.footage import frames as fio
    from relight.geometry import atlas
    from relight.geometry.cameras import write_colmap
    from relight.inverse import rundir, synthetic
    from relight.lighting import envmap, fit
    from relight.render.scene import demo_sky

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("footage")
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = atlas.parametrize(mesh, 32)
    materials = synthetic.procedural_materials(am, seed=3, patches=6, alphas=(0.3,))
    old = fit.fit(torch.from_numpy(demo_sky(32, sun_radiance=3.0, sun_radius_deg=8.0)), levels=2, peaks="off")
    new = fit.fit(torch.from_numpy(demo_sky(32, sun_elevation_deg=60.0, sun_azimuth_deg=-100.0, sun_radiance=5.0,
                                            sun_radius_deg=10.0)), levels=2, peaks="off")
    train = synthetic.orbit_cameras(6, 40, prefix="v", elevations=(25.0, -15.0), distance=3.0)
    rundir.write_run(root / "run", am, train, old, materials)
    fit.save(root / "new_light.json", new)
    clip = synthetic.orbit_cameras(6, 48, offset=0.3, prefix="", elevations=(10.0, 5.0), distance=3.3)
    clip = [type(c)(f"{k:05d}.png", c.width, c.height, c.K, c.R, c.t) for k, c in enumerate(clip)]
    views = _render_lights(am, materials, [old, new], clip)
    write_colmap(clip, root / "cameras")
    for k, ((images, mask), camera) in enumerate(zip(views, clip)):
        shot = EXPOSURE * images[0]
        fio.write_frame(root / "frames" / f"{k:05d}.png", fio.srgb_encode(shot))
        envmap.write(root / "exr" / f"{k:05d}.exr", shot)
    return Footage(root / "run", root / "frames", root / "exr", root / "cameras", root / "new_light.json",
                   [EXPOSURE * v[0][1] for v in views], [v[1] for v in views], clip)


@pytest.fixture
def blend_inputs():
    """A factory of `shade.combine`'s inputs: `make(seed, h, w, rows, cols)` gives a random
    float32 frame in [0, 1) and old / new renders in [0, 2) zero off the coverage, which is the
    box `rows × cols` (slices)."""
    def make(seed: int, h: int, w: int, rows: slice, cols: slice):
        rng = np.random.default_rng(seed)
        coverage = np.zeros((h, w), bool)
        coverage[rows, cols] = True
        frame = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
        old = rng.uniform(0, 2, (h, w, 3)).astype(np.float32) * coverage[..., None]
        new = rng.uniform(0, 2, (h, w, 3)).astype(np.float32) * coverage[..., None]
        return rng, frame, old, new, coverage

    return make
