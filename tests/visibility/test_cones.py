import math

import numpy as np
import pytest
import torch

from relight.geometry.rays import RayCaster
from relight.visibility.cones import lambert_radius, lobe_aperture, trace
from relight.visibility.voxels import Grid, Pyramid, voxelize


@pytest.mark.parametrize("c, largest, mean", [(math.sqrt(2), 0.083, 0.025), (1.8, 0.037, 0.011), (1.9, 0.030, 0.012)])
def test_disc_model_error_of_a_straight_horizon(c, largest, mean):
    """The cone-vs-lobe errors quoted in the module notes, by quadrature in float64: a planar
    Gaussian (σ = 1) cut at offset s against a disc of radius c."""
    from scipy import integrate, stats

    s = np.linspace(-4, 4, 8001)
    gauss = stats.norm.cdf(s)
    # Visible part of the disc: ∫ over x < s of the chord length 2√(c² − x²), by quadrature.

    def chord(x):
        return 2 * math.sqrt(max(c * c - x * x, 0.0))

    disc = np.array([integrate.quad(chord, -c, min(max(x, -c), c))[0] for x in s[::20]]) / (math.pi * c * c)
    error = np.abs(disc - gauss[::20])
    assert abs(error.max() - largest) < 2e-3
    assert abs(error.mean() - mean) < 2e-3


def test_lobe_aperture_is_lambert_radius_c_sigma():
    lam = torch.tensor([1e-6, 0.5, 2.0, 30.0, 1e4, 1e7], dtype=torch.float64)
    theta = lobe_aperture(lam)
    assert torch.all(theta > 0) and torch.all(theta < math.pi / 2) and torch.all(theta[1:] <= theta[:-1])
    sharp = lam >= 2
    assert torch.allclose(lambert_radius(theta[sharp]), math.sqrt(2) / lam[sharp].sqrt(), rtol=1e-12)


def _slab_pyramid():
    """A 32³ grid whose lower half (y < 0) is solid."""
    solid = np.zeros((32, 32, 32), bool)
    solid[:, :16, :] = True
    return Pyramid.build(Grid((-1.0, -1.0, -1.0), 2 / 32, 32), solid)


def test_trace_empty_space_and_solid():
    pyramid = _slab_pyramid()
    up = torch.tensor([[0.0, 1.0, 0.0]]).expand(4, 3)
    origins = torch.tensor([[0.0, 0.1, 0.0]]).expand(4, 3)
    apertures = torch.tensor([0.01, 0.1, 0.3, 0.6])
    free = trace(pyramid, origins, up, apertures)
    assert torch.allclose(free[:3], torch.ones(3), atol=1e-6)
    assert free[3] > 0.95  # a wide cone's coarse lookups blur the slab below into its footprint
    assert torch.allclose(trace(pyramid, origins, -up, apertures), torch.zeros(4), atol=0.02)
    # Far outside the grid, cones miss it entirely.
    assert torch.equal(trace(pyramid, origins + 10, up, apertures), torch.ones(4))


def test_narrow_cones_agree_with_rays(ball):
    """Near-zero apertures from points around a sphere agree with Embree's shadow rays."""
    caster = RayCaster.from_mesh(ball)
    grid, solid = voxelize(ball, caster, 64)
    pyramid = Pyramid.build(grid, solid)
    rng = np.random.default_rng(1)
    origins = np.array([0.3, 0.6, 0.0]) + rng.normal(size=(400, 3)) * 0.25
    origins = origins[np.linalg.norm(origins - [0.3, 0.6, 0.0], axis=1) > 0.35]
    d = rng.normal(size=origins.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    truth = ~caster.occluded(origins, d)
    v = trace(pyramid, torch.tensor(origins, dtype=torch.float32), torch.tensor(d, dtype=torch.float32),
              torch.full((len(d),), 1e-3))  # fmt: skip
    assert ((v.numpy() > 0.5) == truth).mean() > 0.97
    assert torch.all((v >= 0) & (v <= 1))
