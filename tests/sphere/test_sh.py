"""Real spherical harmonics against independent references: scipy's complex SH, 50-digit mpmath
closed forms, sympy's (complex) Gaunt coefficients and brute-force quadrature."""

from __future__ import annotations

import itertools
import math

import mpmath
import numpy as np
import pytest
import scipy.special as scipy_special
import torch

from relight.sphere import sh
from relight.sphere.quadrature import product_rule


TILTED_POLE = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)


def random_dirs(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)).to(dtype)


def local_axes(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The documented SH frame: local (x, y, z) = (d.x, −d.z, d.y)."""
    return d[..., 0], -d[..., 2], d[..., 1]


def scipy_real_sh(l: int, m: int, d: np.ndarray) -> np.ndarray:
    """Real SH from scipy's complex, Condon–Shortley-phased Y_l^m (the documented relation)."""
    x, y, z = local_axes(d)
    theta, phi = np.arccos(np.clip(z, -1.0, 1.0)), np.arctan2(y, x)
    if hasattr(scipy_special, "sph_harm_y"):
        c = scipy_special.sph_harm_y(l, abs(m), theta, phi)
    else:  # scipy < 1.15: sph_harm(m, l, azimuth, polar)
        c = scipy_special.sph_harm(abs(m), l, phi, theta)
    if m == 0:
        return c.real
    return math.sqrt(2.0) * (-1) ** m * (c.real if m > 0 else c.imag)


def mp_real_sh(l: int, m: int, d) -> float:
    """Closed form at 50 digits: P_l^|m| / sin^|m| θ = d^|m| P_l / dz^|m| from the explicit sum of
    P_l, times (x + iy)^|m| = sin^|m| θ e^{i|m|φ}, with factorial normalisation."""
    with mpmath.workdps(50):
        x, y, z = (mpmath.mpf(float(v)) for v in (d[0], -d[2], d[1]))
        norm = mpmath.sqrt(x * x + y * y + z * z)
        x, y, z = x / norm, y / norm, z / norm
        am = abs(m)
        deriv = mpmath.mpf(0)
        for k in range((l - am) // 2 + 1):
            power = l - 2 * k
            coeff = (-1) ** k * math.comb(l, k) * math.comb(2 * l - 2 * k, l)
            coeff *= math.perm(power, am)  # d^am/dz^am of z^power
            deriv += coeff * z ** (power - am)
        deriv /= mpmath.mpf(2) ** l
        n_lm = mpmath.sqrt(
            (2 * l + 1) / (4 * mpmath.pi) * mpmath.factorial(l - am) / mpmath.factorial(l + am)
        )
        w = mpmath.mpc(x, y) ** am
        if m == 0:
            return float(n_lm * deriv)
        return float(mpmath.sqrt(2) * n_lm * deriv * (w.real if m > 0 else w.imag))


def brute_force(f, n: int = 48) -> torch.Tensor:
    """∫ f dω on a product rule around a tilted pole (its nodes share nothing with sh.py's)."""
    dirs, w = product_rule(n, 2 * n, pole=TILTED_POLE)
    return torch.einsum("n,n...->...", w, f(dirs))


def test_num_coeffs_and_bad_bands():
    assert [sh.num_coeffs(b) for b in (1, 2, 16)] == [1, 4, 256]
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="bands"):
            sh.evaluate(torch.zeros(3), bad)
    with pytest.raises(ValueError, match="leading dim"):
        sh.synthesize(torch.zeros(5), torch.zeros(3), 2)
    with pytest.raises(ValueError, match="leading dim"):
        sh.triple_product(torch.zeros(4), torch.zeros(9), torch.zeros(4))


def test_shape_index_order_and_low_order_closed_forms():
    d = random_dirs(10, 0).reshape(2, 5, 3)
    y = sh.evaluate(d, 3)
    assert y.shape == (2, 5, 9) and y.dtype == torch.float64
    x_, y_, z_ = d[..., 0], -d[..., 2], d[..., 1]  # documented local axes
    c1 = math.sqrt(3 / (4 * math.pi))
    c2 = 0.5 * math.sqrt(15 / math.pi)
    expected = [
        torch.full_like(x_, 0.5 / math.sqrt(math.pi)),
        c1 * y_,  # Y_1,−1 ∝ −d.z
        c1 * z_,  # Y_1,0 ∝ d.y
        c1 * x_,  # Y_1,1 ∝ d.x
        c2 * x_ * y_,
        c2 * y_ * z_,
        0.25 * math.sqrt(5 / math.pi) * (3 * z_ * z_ - 1),
        c2 * x_ * z_,
        0.5 * c2 * (x_ * x_ - y_ * y_),
    ]
    torch.testing.assert_close(y, torch.stack(expected, -1), rtol=0, atol=1e-15)


def test_matches_scipy_up_to_l15():
    bands = 16
    d = torch.cat([random_dirs(200, 1), torch.eye(3, dtype=torch.float64), -torch.eye(3)])
    y = sh.evaluate(d, bands).numpy()
    for l in range(bands):
        for m in range(-l, l + 1):
            np.testing.assert_allclose(
                y[:, l * (l + 1) + m], scipy_real_sh(l, m, d.numpy()), rtol=0, atol=1e-12
            )


def test_matches_mpmath_closed_form_up_to_l20():
    bands = 21
    d = random_dirs(3, 2)
    y = sh.evaluate(d, bands)
    for p in range(d.shape[0]):
        ref = [mp_real_sh(l, m, d[p]) for l in range(bands) for m in range(-l, l + 1)]
        np.testing.assert_allclose(y[p].numpy(), np.array(ref), rtol=0, atol=1e-13)


def test_orthonormal_gram_matrix():
    bands = 16
    dirs, w = product_rule(20, 40, pole=TILTED_POLE)  # exact for degree 2·15 < 40
    basis = sh.evaluate(dirs, bands)
    gram = (basis * w[:, None]).T @ basis
    eye = torch.eye(bands * bands, dtype=torch.float64)
    torch.testing.assert_close(gram, eye, rtol=0, atol=1e-12)


def test_addition_theorem():
    bands = 21
    a, b = random_dirs(64, 3), random_dirs(64, 4)
    ya, yb = sh.evaluate(a, bands), sh.evaluate(b, bands)
    cos = (a * b).sum(-1).numpy()
    for l in range(bands):
        band = slice(l * l, (l + 1) * (l + 1))
        lhs = (ya[:, band] * yb[:, band]).sum(-1).numpy()
        rhs = (2 * l + 1) / (4 * math.pi) * scipy_special.eval_legendre(l, cos)
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-12)


def test_stiff_high_bands_at_and_next_to_the_poles():
    bands = 21
    dirs = [torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.0, -1.0, 0.0])]
    for sign, eps, azimuth in itertools.product((1.0, -1.0), (1e-12, 1e-8), (0.3, 2.0, -2.5)):
        dirs.append(torch.tensor([eps * math.cos(azimuth), sign, eps * math.sin(azimuth)]))
    d = torch.stack(dirs).double()
    y = sh.evaluate(d, bands)
    assert torch.isfinite(y).all()
    for p in range(d.shape[0]):
        ref = np.array([mp_real_sh(l, m, d[p]) for l in range(bands) for m in range(-l, l + 1)])
        # Relative accuracy even for the tiny sin^|m| θ terms (down to ~1e-240).
        high = slice(15 * 15, bands * bands)
        np.testing.assert_allclose(y[p, high].numpy(), ref[high], rtol=1e-12, atol=0)
    # Exactly at the poles only the zonal terms survive: sqrt((2l+1)/4π) (±1)^l.
    for l in range(bands):
        zonal = math.sqrt((2 * l + 1) / (4 * math.pi))
        assert y[0, l * (l + 1)].item() == pytest.approx(zonal, rel=1e-13)
        assert y[1, l * (l + 1)].item() == pytest.approx((-1) ** l * zonal, rel=1e-13)


def test_float32_agrees_with_float64():
    d = random_dirs(500, 5)
    y64 = sh.evaluate(d, 16)
    y32 = sh.evaluate(d.float(), 16)
    assert y32.dtype == torch.float32
    torch.testing.assert_close(y32.double(), y64, rtol=0, atol=1e-5)
    assert sh.evaluate(d.half(), 4).dtype == torch.float32


def test_gradients_finite_and_correct():
    d = random_dirs(6, 6).requires_grad_()
    assert torch.autograd.gradcheck(lambda v: sh.evaluate(v, 5), (d,))
    # At and next to the poles, in both precisions (no atan2, no division by sin θ).
    for dtype in (torch.float32, torch.float64):
        poles = torch.tensor(
            [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1e-12, 1.0, 0.0], [0.0, -1.0, 1e-30]], dtype=dtype
        ).requires_grad_()
        (grad,) = torch.autograd.grad(sh.evaluate(poles, 21).square().sum(), poles)
        assert torch.isfinite(grad).all()


def test_project_reconstruct_band_limited_polynomial():
    # A degree-3 polynomial in the world coordinates is band-limited to l ≤ 3, with two channels.
    def f(d):
        x, y, z = d.unbind(-1)
        return torch.stack([1 + 2 * x - y * z + 3 * x * x * y, z**3 - 0.5 * y], -1)

    coeffs = sh.project(f, 4)
    assert coeffs.shape == (16, 2)
    d = random_dirs(100, 7)
    torch.testing.assert_close(sh.synthesize(coeffs, d, 4), f(d), rtol=0, atol=1e-12)
    # With one band less the cubic part is lost, so the round trip must fail there.
    truncated = sh.synthesize(sh.project(f, 3), d, 3)
    assert (truncated - f(d)).abs().max() > 0.1


def test_project_recovers_coefficients_and_samples_on_lat_long():
    bands = 6
    coeffs = torch.randn(bands * bands, generator=torch.Generator().manual_seed(8)).double()

    def f(d):
        return sh.synthesize(coeffs, d, bands)

    torch.testing.assert_close(sh.project(f, bands), coeffs, rtol=0, atol=1e-12)
    # Lat-long map of DESIGN.md (pixel centres, solid-angle weights): midpoint rule, O(h²).
    h, w = 128, 256
    v = (torch.arange(h, dtype=torch.float64) + 0.5) / h
    u = (torch.arange(w, dtype=torch.float64) + 0.5) / w
    theta, phi = torch.meshgrid(v * math.pi, u * 2 * math.pi, indexing="ij")
    d = torch.stack(
        [theta.sin() * phi.sin(), theta.cos(), -theta.sin() * phi.cos()], -1
    ).reshape(-1, 3)
    weights = (theta.sin() * (math.pi / h) * (2 * math.pi / w)).reshape(-1)
    estimate = sh.project_samples(d, weights, f(d), bands)
    torch.testing.assert_close(estimate, coeffs, rtol=0, atol=2e-3)


def _complex_to_real(m: int) -> dict[int, complex]:
    """Rows of the documented relation: real Y_lm = Σ_m' U[m, m'] Y_l^{m'} (complex, CS phase)."""
    s = 1 / math.sqrt(2)
    if m == 0:
        return {0: 1.0}
    mu = abs(m)
    if m > 0:
        return {mu: (-1) ** mu * s, -mu: s}
    return {mu: -1j * (-1) ** mu * s, -mu: 1j * s}


def test_gaunt_matches_sympy():
    from sympy.physics import wigner

    bands = 4
    lm = [(l, m) for l in range(bands) for m in range(-l, l + 1)]
    dense = sh.gaunt(bands).to_dense().numpy()
    for i, j, k in itertools.combinations_with_replacement(range(len(lm)), 3):
        (l1, m1), (l2, m2), (l3, m3) = lm[i], lm[j], lm[k]
        value = 0j
        for (a, ua), (b, ub), (c, uc) in itertools.product(
            _complex_to_real(m1).items(), _complex_to_real(m2).items(), _complex_to_real(m3).items()
        ):
            if a + b + c == 0:
                value += ua * ub * uc * float(wigner.gaunt(l1, l2, l3, a, b, c))
        assert abs(value.imag) < 1e-15
        for p in set(itertools.permutations((i, j, k))):
            assert dense[p] == pytest.approx(value.real, abs=1e-14)


def test_gaunt_dense_brute_force_and_structure():
    bands = 5
    C = sh.gaunt(bands)
    assert C.is_sparse and C.is_coalesced() and C.dtype == torch.float64
    dense = C.to_dense()
    # Every entry, zero or not, against brute-force quadrature: no non-zero is missed.
    ref = brute_force(lambda d: torch.einsum("ni,nj,nk->nijk", *[sh.evaluate(d, bands)] * 3), 24)
    torch.testing.assert_close(dense, ref, rtol=0, atol=1e-13)
    torch.testing.assert_close(dense, dense.permute(1, 0, 2), rtol=0, atol=0)
    torch.testing.assert_close(dense, dense.permute(2, 1, 0), rtol=0, atol=0)
    eye = torch.eye(bands * bands, dtype=torch.float64) / math.sqrt(4 * math.pi)
    torch.testing.assert_close(dense[0], eye, rtol=0, atol=1e-15)
    assert C._nnz() == int((ref.abs() > 1e-12).sum())
    assert sh.gaunt(bands, dtype=torch.float32).dtype == torch.float32


def test_triple_product_against_quadrature():
    bands = 8
    g = torch.Generator().manual_seed(9)
    a, b, c = (torch.randn(bands * bands, 3, generator=g, dtype=torch.float64) for _ in range(3))
    got = sh.triple_product(a, b, c)
    assert got.shape == (3,)

    def integrand(d):
        y = sh.evaluate(d, bands)
        return (y @ a) * (y @ b) * (y @ c)

    ref = brute_force(integrand, 24)  # exact for degree 3·7 < 48
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=0)
    # Trailing dims broadcast right-aligned: one channel of b and c against RGB a.
    torch.testing.assert_close(
        sh.triple_product(a, b[:, 0], c[:, 0]),
        sh.triple_product(a, b[:, :1].expand(-1, 3), c[:, :1].expand(-1, 3)),
        rtol=1e-14,
        atol=0,
    )
    # float32 coefficients run in float32.
    got32 = sh.triple_product(a.float(), b.float(), c.float())
    assert got32.dtype == torch.float32
    torch.testing.assert_close(got32.double(), ref, rtol=1e-4, atol=1e-4)


def test_product_matrix_against_quadrature():
    bands = 6
    n = bands * bands
    g = torch.Generator().manual_seed(10)
    a, b, c = (torch.randn(n, generator=g, dtype=torch.float64) for _ in range(3))
    C = sh.gaunt(bands)
    M = sh.product_matrix(a, C)
    assert M.shape == (n, n)
    torch.testing.assert_close(M, M.T, rtol=0, atol=0)

    def integrand(d):
        y = sh.evaluate(d, bands)
        return (y @ a)[:, None, None] * y[:, :, None] * y[:, None, :]

    torch.testing.assert_close(M, brute_force(integrand, 24), rtol=0, atol=1e-12)
    torch.testing.assert_close(c @ M @ b, sh.triple_product(a, b, c, C), rtol=1e-12, atol=0)
    # With channels: one matrix per channel.
    M2 = sh.product_matrix(torch.stack([a, 2 * a], -1), C)
    torch.testing.assert_close(M2[..., 1], 2 * M, rtol=1e-15, atol=0)


def test_triple_product_gradients():
    bands = 3
    g = torch.Generator().manual_seed(11)
    args = [
        torch.randn(bands * bands, generator=g, dtype=torch.float64).requires_grad_()
        for _ in range(3)
    ]
    assert torch.autograd.gradcheck(sh.triple_product, args)
    assert torch.autograd.gradcheck(sh.product_matrix, args[:1])
