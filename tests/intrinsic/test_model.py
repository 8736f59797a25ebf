"""Height field → normals → SG shading, against analytic shapes and brute-force quadrature."""

from __future__ import annotations

import math

import pytest
import torch

from relight.intrinsic import model, priors
from relight.sphere import quadrature

F64 = torch.float64


def _sphere(n=65, radius=30.0, dtype=F64):
    """Height of a sphere of `radius` pixels centred in an n × n grid, and its pixel (x, y)."""
    coords = torch.arange(n, dtype=dtype) - (n - 1) / 2
    y = -coords[:, None].expand(n, n)  # rows go down, y goes up
    x = coords[None, :].expand(n, n)
    h = torch.sqrt((radius**2 - x * x - y * y).clamp_min(0.0))
    return h, x, y, radius


def test_normals_of_a_sphere():
    h, x, y, r = _sphere()
    n = model.normals(h)
    inside = (x * x + y * y) < (0.8 * r) ** 2
    exact = torch.stack([x, y, h], -1) / r
    # Central differences: O(1/r²) relative error in the gradient, well under 1° here.
    angle = torch.acos((n * exact).sum(-1).clamp(-1, 1))[inside]
    assert float(angle.max()) < math.radians(1.0)
    assert torch.allclose(n.norm(dim=-1), torch.ones_like(h))


def test_mean_curvature_of_a_sphere_and_a_plane():
    h, x, y, r = _sphere(n=129, radius=60.0)
    inside = (x * x + y * y) < (0.6 * r) ** 2
    curvature = model.mean_curvature(model.normals(h))[inside]
    assert float((curvature - 1.0 / r).abs().max()) < 0.02 / r
    ramp = 0.3 * x - 0.7 * y  # a tilted plane has no curvature
    assert float(model.mean_curvature(model.normals(ramp)).abs().max()) < 1e-12


def test_pyramid_sums_levels():
    shapes = model.pyramid_shapes(37, 50, 4)
    assert shapes == [(37, 50), (19, 25), (10, 13), (5, 7)]
    pyramid = [torch.zeros(s, dtype=F64) for s in shapes]
    pyramid[3] += 2.0  # a constant coarse level upsamples to the same constant
    pyramid[0][3, 4] = 1.0
    h = model.height_from_pyramid(pyramid, (37, 50))
    assert h.shape == (37, 50) and float(h[3, 4]) == pytest.approx(3.0) and float(h[10, 10]) == pytest.approx(2.0)


def _lobes():
    prior = priors.LightPrior.load()
    return prior.axes, prior.sharpness


def test_shading_basis_matches_quadrature():
    axes, lam = _lobes()
    normals = torch.nn.functional.normalize(torch.tensor(
        [[0.0, 0.0, 1.0], [0.3, -0.5, 0.8], [1.0, 0.0, 1e-4], [-0.2, 0.9, -0.1]], dtype=F64), dim=-1)
    basis = model.shading_basis(normals, axes, lam)
    for p, n in enumerate(normals):
        def integrand(dirs, n=n):
            cosine = (dirs @ n).clamp_min(0.0)
            return cosine[:, None] * torch.exp(lam * (dirs @ axes.T - 1.0))
        exact = quadrature.integrate(integrand, pole=n, hemisphere=True, rtol=1e-9)
        scale = exact.max()  # the fit's error bound is relative to the lobe's scale
        assert torch.allclose(basis[p], exact, atol=3e-3 * float(scale), rtol=3e-3)


def test_shading_table_matches_direct_form():
    axes, lam = _lobes()
    n = torch.nn.functional.normalize(torch.randn(2000, 3, generator=torch.Generator().manual_seed(0), dtype=F64), dim=-1)
    direct = model.shading_basis(n, axes, lam)
    table = model.ShadingTable(axes, lam)
    assert float(((table(n) - direct).abs() / direct.abs().max()).max()) < 1e-6
    table32 = model.ShadingTable(axes, lam).to(torch.zeros((), dtype=torch.float32))
    assert float(((table32(n.float()).double() - direct).abs() / direct.abs().max()).max()) < 1e-5
    # a NaN normal (a line search can probe one) gives NaN shading, not an indexing error
    probe = table(torch.tensor([[float("nan"), 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=F64))
    assert torch.isnan(probe[0]).all() and torch.isfinite(probe[1]).all()


def test_gradients_finite_for_stiff_heights():
    axes, lam = _lobes()
    table = model.ShadingTable(axes, lam).to(torch.zeros((), dtype=torch.float32))
    h = torch.zeros(8, 9)
    h[:, 4:] = 1e6  # a cliff: grazing normals
    h[0, 0] = -1e30
    h.requires_grad_(True)
    n = model.normals(h)
    s = model.shade(table(n.reshape(-1, 3)), torch.ones(12, 3))
    (s.sum() + model.mean_curvature(n).sum()).backward()
    assert torch.isfinite(s).all() and torch.isfinite(h.grad).all()


def test_shade_of_a_constant_light_is_irradiance_over_pi():
    # A uniform sky of radiance L: ∫ L max(0, n·ω) dω = πL for every normal, so shading = L.
    lam = torch.tensor([1e-6], dtype=F64)
    basis = model.shading_basis(torch.tensor([[0.0, 0.6, 0.8]], dtype=F64), torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), lam)
    shading = model.shade(basis, torch.tensor([[2.0, 1.0, 0.5]], dtype=F64))
    assert torch.allclose(shading, torch.tensor([[2.0, 1.0, 0.5]], dtype=F64), rtol=1e-5)
