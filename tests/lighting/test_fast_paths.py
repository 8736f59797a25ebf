"""The fitter's fast paths against the plain float64 formulas they replace (and stiff cases)."""

from __future__ import annotations

import math

import mpmath as mp
import pytest
import torch

from relight.lighting import envmap, fit
from relight.sphere import sg, sh
from relight.sphere.directions import normalize

F64 = torch.float64


def _lobes(n, lam_range, seed=0):
    g = torch.Generator().manual_seed(seed)
    axes = normalize(torch.randn(n, 3, generator=g, dtype=F64))
    lo, hi = (math.log(v) for v in lam_range)
    lam = torch.exp(lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64))
    mu = torch.rand(n, generator=g, dtype=F64) + 0.1
    return axes, lam, mu


@pytest.mark.parametrize("lam_range", [(1e-6, 1e-2), (0.5, 500.0), (1e4, 1e7)])
def test_gram_matrix_matches_sg_inner_product(lam_range):
    axes, lam, mu = _lobes(40, lam_range)
    # near-coincident axes: the cancellation-prone case of r − λ − λ'
    axes[1] = normalize(axes[0] + 1e-6)
    got = fit.gram_matrix(axes, lam, mu, axes, lam, mu, rows=7)
    ref = sg.inner_product(axes[:, None], lam[:, None], mu[:, None], axes[None], lam[None], mu[None])
    assert got.dtype == torch.float32 and torch.isfinite(got).all()
    scale = ref.abs().max(1, keepdim=True).values
    assert float(((got.double() - ref).abs() / scale).max()) < 1e-5


def test_sh_transform_matches_direct_projection():
    torch.manual_seed(1)
    image = torch.rand(32, 64, 3, dtype=F64)
    ref = sh.project_samples(
        envmap.directions(32, 64).reshape(-1, 3), envmap.solid_angles(32, 64).reshape(-1), image.reshape(-1, 3), 12
    )
    torch.testing.assert_close(fit.sh_transform(image, 12), ref, atol=1e-12 * float(ref.abs().max()), rtol=0)


@pytest.mark.parametrize("lam", [40.0, 399.0, 400.0, 2000.0])
def test_sg_legendre_across_the_method_switch(lam):
    got = fit._sg_legendre(torch.tensor([lam], dtype=F64), 32)[0]
    for l in (1, 9, 31):
        f = lambda t, l=l: mp.exp(lam * (t - 1)) * mp.legendre(l, t)
        with mp.workdps(50):
            ref = 2 * mp.pi * mp.quad(f, [-1, 1 - 50 / lam, 1 - 5 / lam, 1])
        assert float(got[l]) == pytest.approx(float(ref), rel=1e-10, abs=1e-14 * float(got[0]))


def test_render_map_matches_render_with_sharp_and_wide_lobes():
    axes, lam, _ = _lobes(30, (0.1, 3e3), seed=2)
    amps = torch.rand(30, 3, dtype=F64)
    light = fit.Light(
        torch.cat([axes, normalize(torch.tensor([[0.2, 0.9, 0.1]], dtype=F64))]),
        torch.cat([lam, torch.tensor([1e6], dtype=F64)]),  # a sun sharper than a pixel
        torch.cat([amps, torch.tensor([[5e3, 4e3, 3e3]], dtype=F64)]),
    )
    ref = fit.render(light, 32, 64)
    got = fit.render_map(light, 32, 64)
    assert float((got - ref).abs().max()) < 1e-6 * float(ref.abs().max())


@pytest.mark.parametrize("block", [16, 5])
def test_error_quadrature_matches_the_float64_prefilter(block):
    torch.manual_seed(3)
    image = torch.rand(32, 64, 3, dtype=F64) ** 4
    dirs, _ = fit.quadrature.fibonacci(32)
    got = fit._filtered(image.reshape(-1, 3).float(), 32, 64, 32, (0.1, 0.3), block=block)
    for alpha in (0.1, 0.3):
        ref = fit.ggx_prefilter(image, dirs, alpha)
        torch.testing.assert_close(got[f"glossy_{alpha:g}"], ref, rtol=2e-5, atol=0)
    w = envmap.solid_angles(32, 64).reshape(-1)
    ref = ((dirs @ envmap.directions(32, 64).reshape(-1, 3).T).clamp_min(0) * w) @ image.reshape(-1, 3)
    # float32 sums of 2048 pixels, in an order the BLAS kernel picks: ~1e-6 of the maximum
    # (1.25e-6 measured on an AMD EPYC; float32's ε is 1.2e-7); a wrong rule is off by ≫ 1e-3
    torch.testing.assert_close(got["irradiance"], ref, rtol=0, atol=1e-5 * float(ref.max()))


def test_lobe_rhs_matches_the_dense_design():
    torch.manual_seed(5)
    axes, lam = fit.level_lobes(2)
    target = torch.rand(16 * 32, 3)
    dense = fit._design(2, fit.SHARPNESS_C, 80.0, 16, 32)
    got = fit.lobe_rhs(axes, lam, 40.0, 16, 32, target, block=100)
    torch.testing.assert_close(got, dense @ target, rtol=1e-4, atol=1e-6 * float((dense @ target).abs().max()))


def test_batched_nnls_matches_nnls():
    axes, lam = fit.level_lobes(1, 2.0)
    one = torch.ones((), dtype=F64)
    A = sg.inner_product(axes[:, None], lam[:, None], one, axes[None], lam[None], one)
    b = torch.randn(48, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(fit._nnls_rows(A, b, iterations=400), fit.nnls(A, b, iterations=400), rtol=0, atol=1e-9)


def test_sh_synthesis_matches_reconstruct():
    torch.manual_seed(6)
    coeffs = torch.randn(100, 3, dtype=F64)
    dirs = envmap.directions(16, 32).reshape(-1, 3)
    ref = sh.synthesize(coeffs, dirs, 10).reshape(16, 32, 3)
    torch.testing.assert_close(fit.sh_synthesis(coeffs, 16, 32), ref, atol=1e-12, rtol=0)
