"""Small generated occluders shared by the visibility tests."""

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)  # tiny batches: thread start-up costs more than it saves


@pytest.fixture(scope="session")
def ball():
    """Icosphere of radius 0.3 centred at (0.3, 0.6, 0): seen from the origin it covers the cap
    of half-angle asin(0.3/√0.45) around (1, 2, 0)/√5, entirely above the horizon of +Y."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    mesh.apply_translation([0.3, 0.6, 0.0])
    return mesh


@pytest.fixture(scope="session")
def sheet():
    """A thin square sheet (two triangles, no thickness) in the plane y = 0.5."""
    import trimesh

    v = np.array([[-1, 0.5, -1], [1, 0.5, -1], [1, 0.5, 1], [-1, 0.5, 1]], float)
    return trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)
