"""A small run made from known materials (convex pebble, procedural materials, a light fitted
to the procedural sky) and its uncompressed export, shared by the export tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

ENV = (16, 32)


@pytest.fixture(scope="session")
def small_run(tmp_path_factory):
    torch.set_num_threads(1)
    from relight.geometry.atlas import parametrize
    from relight.inverse.rundir import write_run
    from relight.inverse.synthetic import procedural_materials
    from relight.lighting import fit
    from relight.render.scene import demo_cameras, demo_mesh, demo_sky

    root = tmp_path_factory.mktemp("run") / "pebble"
    atlas, _ = parametrize(demo_mesh(2), 32)
    light = fit.fit(torch.from_numpy(demo_sky(32)), levels=2, iterations=100)
    write_run(root, atlas, demo_cameras(2, 20), light, procedural_materials(atlas))
    return root


@pytest.fixture(scope="session")
def exported(small_run, tmp_path_factory):
    from relight.export import onnx_export

    out = tmp_path_factory.mktemp("export")
    info = onnx_export.export(str(small_run), str(small_run / "scene/sparse"), str(out), ENV, nnls_check=False)
    return out, info


@pytest.fixture(scope="session")
def views(small_run):
    from relight.export import onnx_export, transfer
    from relight.inverse.rundir import Run

    run = Run.load(small_run)
    basis = transfer.lobe_basis(run.light)
    return run, basis, onnx_export.build_views(run, run.scene.cameras, basis)


def stiff_maps(h: int, w: int) -> dict[str, np.ndarray]:
    """Typical and stiff lights at h × w: the demo sky (sun 4e4), a sun 1e5 × a dim sky, a
    black map, one hot pixel, a smooth gradient."""
    from relight.export import envio
    from relight.render.scene import demo_sky

    sky = envio.resize(demo_sky(4 * h), h, w)
    dirs = envio.directions(h, w)
    sun = np.full((h, w, 3), 0.2, np.float32)
    sun[h // 4, w // 3] = 1e5
    hot = np.zeros((h, w, 3), np.float32)
    hot[h // 2 + 1, 5] = (3.0, 2.0, 1.0)
    smooth = (1.0 + 0.8 * dirs[..., 1:2] + 0.3 * dirs[..., 0:1] * np.array([1.0, 0.5, 0.2])).astype(np.float32)
    return {"demo_sky": sky, "sun_1e5": sun, "black": np.zeros((h, w, 3), np.float32), "hot_pixel": hot,
            "smooth": smooth}
