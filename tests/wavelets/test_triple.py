"""Triple products and shading through the sparse tensor against pixel-domain integration."""

from __future__ import annotations

import math

import pytest
import torch

from relight.wavelets import bases
from relight.wavelets.binding import binding_tensor
from relight.wavelets.triple import product_matrix, shade, triple_product



def random_images(n: int, res: int, seed: int) -> torch.Tensor:
    return torch.randn(n, res, res, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def pixel_integral(f, g, h) -> torch.Tensor:
    """∫ f g h over the unit square for pixel-constant images `[..., r, r]`."""
    return (f * g * h).mean(dim=(-2, -1))


@pytest.mark.parametrize(
    "fams", ["haar", "db2", "db3", "coif1", ("haar", "db2", "db2"), ("coif1", "haar", "db3")]
)
@pytest.mark.parametrize("symmetry", [True, False])
def test_triple_product_against_pixels(fams, symmetry):
    res = 8
    t = binding_tensor(fams, res, symmetry=symmetry)
    images = random_images(3, res, seed=2).unsqueeze(1).expand(3, 2, res, res) * torch.tensor(
        [1.0, -3.0], dtype=torch.float64
    ).view(1, 2, 1, 1)
    coeffs = [bases.forward(images[n], t.families[n]).T for n in range(3)]  # [N, 2]
    got = triple_product(t, *coeffs)
    want = pixel_integral(*images)
    assert got.shape == (2,)
    assert ((got - want).abs() / want.abs()).max() < 1e-10


@pytest.mark.parametrize("res", [16, pytest.param(32, marks=pytest.mark.slow)])
def test_triple_product_with_d4(res):
    t = binding_tensor("db2", res)
    images = random_images(3, res, seed=3)
    coeffs = [bases.forward(x, "db2") for x in images]
    got = triple_product(t, *coeffs)
    want = pixel_integral(*images)
    assert abs(got - want) / abs(want) < 1e-10


def test_product_matrix_and_shading():
    res, points = 8, 5
    fams = ("haar", "db2", "db2")
    t = binding_tensor(fams, res)
    light = random_images(3, res, seed=4)  # RGB lighting
    vis = random_images(points, res, seed=5).gt(0).double()  # binary visibility
    brdf = random_images(points, res, seed=6).abs()
    l_c = bases.forward(light, "haar").T  # [N, 3]
    v_c = bases.forward(vis, "db2")  # [P, N]
    b_c = bases.forward(brdf, "db2")
    m = product_matrix(t, l_c[:, 0])
    torch.testing.assert_close(
        v_c[0] @ (m @ b_c[0]), pixel_integral(light[0], vis[0], brdf[0]), rtol=1e-10, atol=0
    )
    got = shade(t, v_c, l_c, b_c)
    want = 4 * math.pi * pixel_integral(light[None], vis[:, None], brdf[:, None])  # [P, 3]
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_rejects_wrong_sizes_and_counted_tensors():
    t = binding_tensor("haar", 4)
    with pytest.raises(ValueError, match="N = 16"):
        triple_product(t, torch.zeros(8), torch.zeros(16), torch.zeros(16))
    counted = binding_tensor("haar", 4, materialize=False)
    with pytest.raises(ValueError, match="only counted"):
        triple_product(counted, *[torch.zeros(16, dtype=torch.float64)] * 3)
