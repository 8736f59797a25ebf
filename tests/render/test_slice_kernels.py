"""The exact route's compiled loops (`render._slice_kernels`) against the eager form in float64."""

import math

import pytest
import torch

from relight.render import shading

pytest.importorskip("numba")


def _case(points: int, lobes: int, dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(points, 3, generator=g, dtype=torch.float64), dim=-1)
    # views from the pole to grazing, a few below the horizon
    t = torch.nn.functional.normalize(torch.randn(points, 3, generator=g, dtype=torch.float64), dim=-1)
    t = torch.nn.functional.normalize(t - (t * n).sum(-1, keepdim=True) * n, dim=-1)
    cos = torch.cat([torch.linspace(-0.2, 1.0, points - 2, dtype=torch.float64), torch.tensor([1e-4, 1.0])])
    wo = cos[:, None] * n + (1 - cos * cos).clamp_min(0).sqrt()[:, None] * t
    # α from near-mirror to rough, light lobes from broad to sun-sharp
    alpha = torch.logspace(math.log10(2e-3), 0.0, points, dtype=torch.float64)[torch.randperm(points, generator=g)]
    xi = torch.nn.functional.normalize(torch.randn(lobes, 3, generator=g, dtype=torch.float64), dim=-1)
    lam = torch.logspace(-1, 4, lobes, dtype=torch.float64)
    return [x.to(dtype) for x in (n, wo, alpha)], xi.to(dtype), lam.to(dtype)


def _eager(fn, *args):
    with torch.enable_grad():  # a tensor that needs a gradient keeps the eager form
        probe = args[0].clone().requires_grad_(True)
        return fn(probe, *args[1:]).detach()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("rule", [shading.EXACT_COARSE, shading.EXACT_FINE])
def test_grid_loops_match_the_eager_slice(dtype, rule):
    (n, wo, alpha), xi, lam = _case(97, 41, dtype)
    nodes, weights = shading._ring_nodes(xi, lam, rule)
    assert shading._fused(n, wo, alpha, nodes, weights)
    fused = shading._exact_specular(n, wo, alpha, nodes, weights)
    ref = _eager(shading._exact_specular, *(x.double() for x in (n, wo, alpha, nodes, weights)))
    assert fused.dtype == dtype and fused.shape == (97, 41)
    assert torch.isfinite(fused).all() and (fused >= 0).all()
    assert (fused[(wo * n).sum(-1) <= 0] == 0).all()  # nothing reflected towards a view below the horizon
    scale = ref.abs().amax(1, keepdim=True).clamp_min(1e-30)
    # float64: the same sums; float32: the frames and the result are rounded
    tol = 1e-10 if dtype == torch.float64 else 1e-4  # eager float32 is 3e-5 off here
    assert ((fused.double() - ref).abs() / scale).max() < tol
    assert ref.abs().max() > 0  # not vacuous


def test_paired_loops_match_the_eager_slice():
    (n, wo, alpha), xi, lam = _case(300, 300, torch.float64, seed=1)
    nodes, weights = shading._ring_nodes(xi, lam, shading.EXACT_FINE)
    fused = shading._exact_specular_paired(n, wo, alpha, nodes, weights)
    ref = _eager(shading._exact_specular_paired, n, wo, alpha, nodes, weights)
    assert ((fused - ref).abs() <= 1e-10 * ref.abs().max()).all() and ref.max() > 0


def test_gradients_keep_the_eager_form():
    (n, wo, alpha), xi, lam = _case(16, 8, torch.float64)
    nodes, weights = shading._ring_nodes(xi, lam, shading.EXACT_COARSE)
    alpha = alpha.clone().requires_grad_(True)
    assert not shading._fused(n, wo, alpha, nodes, weights)
    shading._exact_specular(n, wo, alpha, nodes, weights).sum().backward()
    assert torch.isfinite(alpha.grad).all() and alpha.grad.abs().sum() > 0
