import math

import numpy as np
import pytest
import torch

from relight.geometry.rays import RayCaster
from relight.visibility.voxels import Grid, Pyramid, voxelize


def _sphere(radius=0.8, subdivisions=4):
    import trimesh

    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)


def test_closed_sphere_volume_between_true_and_half_voxel_inflated():
    mesh = _sphere()
    grid, solid = voxelize(mesh, RayCaster.from_mesh(mesh), 64)
    volume = solid.sum() * grid.voxel_size**3
    r, v = 0.8, grid.voxel_size
    assert 4 / 3 * math.pi * (r - v / 2) ** 3 < volume < 4 / 3 * math.pi * (r + v) ** 3
    centre = np.floor((np.zeros(3) - grid.origin) / v).astype(int)
    assert solid[tuple(centre)]
    assert not solid[0, 0, 0] and not solid[-1, -1, -1]  # the margin stays empty


def test_open_mesh_is_still_filled():
    """A sphere with a cap cut away (like the bunny's open bottom) fills like the closed one."""
    import trimesh

    closed = _sphere()
    keep = closed.triangles_center[:, 1] > -0.7  # drop the faces of the bottom cap
    open_mesh = trimesh.Trimesh(closed.vertices, closed.faces[keep], process=False)
    _, full = voxelize(closed, RayCaster.from_mesh(closed), 64)
    _, leaky = voxelize(open_mesh, RayCaster.from_mesh(open_mesh), 64)
    assert abs(int(leaky.sum()) - int(full.sum())) < 0.03 * full.sum()


def test_grid_rejects_bad_resolution():
    with pytest.raises(ValueError, match="power of two"):
        Grid.around(np.zeros(3), np.ones(3), 100)


def test_pyramid_levels_conserve_mass_and_sample_exactly():
    rng = np.random.default_rng(0)
    solid = rng.random((16, 16, 16)) < 0.3
    grid = Grid((0.0, 0.0, 0.0), 0.5, 16)
    pyramid = Pyramid.build(grid, solid)
    assert pyramid.levels == 5
    for level in range(5):
        n = 16 >> level
        start = int(pyramid.offsets[level])
        block = pyramid.buffer[start : start + n**3].float()
        assert abs(block.mean().item() - solid.mean()) < 1e-3
    # At voxel centres of level 0 the trilinear lookup returns the voxel itself.
    idx = torch.from_numpy(rng.integers(0, 16, (200, 3)))
    centres = (idx.float() + 0.5) * 0.5
    values = pyramid.sample(centres, torch.zeros(200))
    assert torch.equal(values, torch.from_numpy(solid[idx[:, 0], idx[:, 1], idx[:, 2]]).float())
    # Between levels: linear in the level.
    mid = pyramid.sample(centres, torch.full((200,), 0.5))
    lo, hi = pyramid.sample(centres, torch.zeros(200)), pyramid.sample(centres, torch.ones(200))
    assert torch.allclose(mid, 0.5 * (lo + hi), atol=1e-6)
    # Outside the grid: nothing.
    far = pyramid.sample(torch.tensor([[-5.0, 1, 1], [100.0, 1, 1]]), torch.zeros(2))
    assert torch.equal(far, torch.zeros(2))
