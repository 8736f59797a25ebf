"""Equal-area square parameterisation and lat-long projection round trips."""

from __future__ import annotations

import math

import pytest
import torch

from relight.lighting.envmap import directions, solid_angles
from relight.wavelets import sphere_map



def random_dirs(n: int, seed: int) -> torch.Tensor:
    d = torch.randn(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


def test_direction_square_round_trip():
    d = random_dirs(100_000, 0)
    st = sphere_map.direction_to_square(d)
    assert st.min() >= 0 and st.max() <= 1
    torch.testing.assert_close(sphere_map.square_to_direction(st), d, atol=1e-12, rtol=0)
    st = torch.rand(10_000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(sphere_map.direction_to_square(sphere_map.square_to_direction(st)), st, atol=1e-12, rtol=0)
    # the pole is +Y, the centre of the square
    up = sphere_map.direction_to_square(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(up, torch.tensor([0.5, 0.5], dtype=torch.float64))


def test_equal_area():
    """Uniform directions fall evenly into the pixels of an 8 × 8 square."""
    n, res = 400_000, 8
    st = sphere_map.direction_to_square(random_dirs(n, 2))
    ij = (st * res).floor().long().clamp(0, res - 1)
    counts = torch.bincount(ij[:, 1] * res + ij[:, 0], minlength=res * res).double()
    expected = n / res**2
    assert ((counts - expected).abs() / math.sqrt(expected)).max() < 5


def smooth_map(h: int) -> torch.Tensor:
    d = directions(h, 2 * h)
    base = 1 + 0.5 * d[..., 0] + 0.3 * d[..., 1] ** 2 - 0.2 * d[..., 2]
    return (base[..., None] * torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)).float()


@pytest.mark.parametrize("name", ["haar", "db2"])
def test_projection_preserves_the_integral_and_round_trips(name):
    h, res = 64, 16
    env = smooth_map(h)
    coeffs = sphere_map.project(env, name, res)
    assert coeffs.shape == (res * res, 3)
    integral = (env.double() * solid_angles(h, 2 * h)[..., None]).sum(dim=(0, 1))
    torch.testing.assert_close(4 * math.pi * coeffs[0], integral, rtol=2e-4, atol=0)
    back = sphere_map.unproject(coeffs, name, h)
    assert back.shape == (h, 2 * h, 3)
    # a smooth map is within the pixel-constant approximation error of 16 × 16
    assert (back - env.double()).abs().mean() / env.double().abs().mean() < 0.05
    # the piecewise-constant function projects back onto itself
    again = sphere_map.project(back.float(), name, res, samples=8)
    assert ((again - coeffs).norm() / coeffs.norm()) < 0.02
