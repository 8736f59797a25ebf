"""Spherical Gaussians against mpmath (40 digits) on the stiff grid, and against quadrature."""

from __future__ import annotations

import itertools
import math

import mpmath as mp
import numpy as np
import pytest
import torch

from relight.sphere import quadrature, sg

mp.mp.dps = 40

LAMBDAS = [1e-6, 1e-3, 0.1, 1.0, 10.0, 88.0, 1e3, 1e5, 1e7]
DTYPES = [torch.float32, torch.float64]


def _axes(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes: identical, opposite, 1e-4 rad apart or random (float64 numpy)."""
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    if kind == "identical":
        return a, a.copy()
    if kind == "opposite":
        return a, -a
    if kind == "close":
        t = np.cross(a, [0.3, 0.5, 0.8])
        t /= np.linalg.norm(t)
        return a, math.cos(1e-4) * a + math.sin(1e-4) * t
    b = rng.normal(size=3)
    return a, b / np.linalg.norm(b)


def _mp_vec(x) -> list:
    """Exact mpmath copy of a tensor's values, normalised in high precision."""
    v = [mp.mpf(float(c)) for c in x]
    n = mp.sqrt(sum(c * c for c in v))
    return [c / n for c in v]


def _mp_log_multi(xis, lams, log_mus=None):
    """log ∫ Π exp(λᵢ(ω·ξᵢ − 1)) dω + Σ log μᵢ, directly in 40-digit arithmetic."""
    lams = [mp.mpf(float(x)) for x in lams]
    vs = [_mp_vec(x) for x in xis]
    v = [sum(lam * u[k] for lam, u in zip(lams, vs)) for k in range(3)]
    r = mp.sqrt(sum(c * c for c in v))
    shape = 2 if r == 0 else (1 - mp.exp(-2 * r)) / r
    out = mp.log(2 * mp.pi) + (r - sum(lams)) + mp.log(shape)
    if log_mus is not None:
        out += sum(mp.mpf(float(m)) for m in log_mus)
    return out


def _grid(n_lobes: int):
    """Every combination of λ per lobe (n_lobes ≤ 2), or a λ diagonal sweep (3 lobes), × axes."""
    rng = np.random.default_rng(7)
    kinds = ["identical", "opposite", "close", "random"]
    if n_lobes == 2:
        lam_sets = list(itertools.product(LAMBDAS, LAMBDAS))
    else:  # 3 lobes: all pairs for the first two and each λ for the third (729 → 243 cases)
        lam_sets = [(a, b, c) for a, b in itertools.product(LAMBDAS, LAMBDAS) for c in LAMBDAS[::3]]
    cases = []
    for lams in lam_sets:
        for kind in kinds:
            a, b = _axes(kind, rng)
            axes = [a, b] if n_lobes == 2 else [a, b, _axes(kind, rng)[1] if kind == "random" else b]
            cases.append((lams, axes))
    return cases


def _tensors(cases, dtype):
    n = len(cases[0][0])
    lams = [torch.tensor([c[0][i] for c in cases], dtype=dtype) for i in range(n)]
    xis = [torch.tensor(np.array([c[1][i] for c in cases]), dtype=dtype) for i in range(n)]
    return xis, lams


def _log_tolerance(dtype, result, log_mus):
    scale = abs(result) + sum(abs(float(m)) for m in log_mus)
    if dtype == torch.float32:
        return max(1e-5, 2e-6 * scale)
    return max(1e-10, 1e-13 * scale)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n_lobes", [2, 3])
def test_log_products_match_mpmath_on_stiff_grid(dtype, n_lobes):
    cases = _grid(n_lobes)
    xis, lams = _tensors(cases, dtype)
    rng = np.random.default_rng(1)
    log_mus = [torch.tensor(rng.uniform(-1e3, 1e3, len(cases)), dtype=dtype) for _ in lams]
    args = [t for triple in zip(xis, lams, log_mus) for t in triple]
    fn = sg.log_inner_product if n_lobes == 2 else sg.log_triple_product
    got = fn(*args)
    assert torch.isfinite(got).all()
    for i in range(len(cases)):
        mus_i = [m[i] for m in log_mus]
        want = _mp_log_multi([x[i] for x in xis], [lam[i] for lam in lams], mus_i)
        tol = _log_tolerance(dtype, float(want), mus_i)
        assert abs(float(got[i]) - float(want)) <= tol, (cases[i], float(got[i]), float(want))


@pytest.mark.parametrize("dtype", DTYPES)
def test_triple_product_values_on_stiff_grid_with_extreme_amplitudes(dtype):
    cases = _grid(3)
    xis, lams = _tensors(cases, dtype)
    # Amplitude triples spanning 1e-30..1e30 whose product stays in float32's range; the
    # partial product μ1μ2 = 1e60 of the last pattern overflows a naive float32 evaluation.
    patterns = [(1.0, 1.0, 1.0), (1e30, 1e-30, 3.0), (1e-30, 1e-30, 1e30), (1e30, 1e30, 1e-30)]
    mus = [
        torch.tensor([patterns[i % 4][k] for i in range(len(cases))], dtype=dtype)
        for k in range(3)
    ]
    got = sg.triple_product(*[t for triple in zip(xis, lams, mus) for t in triple])
    assert torch.isfinite(got).all()
    finfo = torch.finfo(dtype)
    checked = 0
    for i in range(len(cases)):
        log_mu = [mp.log(mp.mpf(float(m[i]))) for m in mus]
        want = mp.exp(_mp_log_multi([x[i] for x in xis], [lam[i] for lam in lams], log_mu))
        if want < finfo.tiny:  # underflows the dtype: 0 or a subnormal is the right answer
            assert 0.0 <= float(got[i]) < 2 * finfo.tiny
            continue
        checked += 1
        assert abs(float(got[i]) / float(want) - 1.0) <= 1e-5, (cases[i], float(got[i]), want)
    assert checked > len(cases) // 4


@pytest.mark.parametrize("dtype", DTYPES)
def test_product_matches_mpmath_and_pointwise_product(dtype):
    cases = _grid(2)
    (xi1, xi2), (lam1, lam2) = _tensors(cases, dtype)
    rng = np.random.default_rng(3)
    log_mu1 = torch.tensor(rng.uniform(-1e3, 1e3, len(cases)), dtype=dtype)
    log_mu2 = torch.tensor(rng.uniform(-1e3, 1e3, len(cases)), dtype=dtype)
    xi, lam, log_mu = sg.log_product(xi1, lam1, log_mu1, xi2, lam2, log_mu2)
    assert torch.isfinite(xi).all() and torch.isfinite(lam).all() and torch.isfinite(log_mu).all()
    for i in range(len(cases)):
        a, b = _mp_vec(xi1[i]), _mp_vec(xi2[i])
        l1, l2 = mp.mpf(float(lam1[i])), mp.mpf(float(lam2[i]))
        v = [l1 * a[k] + l2 * b[k] for k in range(3)]
        r = mp.sqrt(sum(c * c for c in v))
        want = r - l1 - l2 + mp.mpf(float(log_mu1[i])) + mp.mpf(float(log_mu2[i]))
        tol = _log_tolerance(dtype, float(want), [log_mu1[i], log_mu2[i]])
        assert abs(float(log_mu[i]) - float(want)) <= tol
        assert abs(float(lam[i]) - float(r)) <= 1e-6 * float(r) + 1e-30
        if r > 1e-3 * (l1 + l2):  # the axis is defined (not a cancelled constant lobe)
            axis_err = max(abs(float(xi[i, k]) - float(v[k] / r)) for k in range(3))
            assert axis_err <= (2e-6 if dtype == torch.float32 else 1e-12)
    # the product SG equals the pointwise product (moderate λ, float64)
    if dtype == torch.float64:
        dirs = quadrature.fibonacci(64)[0]
        sel = (lam1 <= 10) & (lam2 <= 10)
        xi_p, lam_p, mu_p = sg.product(xi1[sel], lam1[sel], 2.0, xi2[sel], lam2[sel], 0.5)
        lhs = sg.evaluate(dirs[:, None], xi_p, lam_p, mu_p)
        rhs = sg.evaluate(dirs[:, None], xi1[sel], lam1[sel], 2.0) * sg.evaluate(
            dirs[:, None], xi2[sel], lam2[sel], 0.5
        )
        torch.testing.assert_close(lhs, rhs, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("dtype", DTYPES)
def test_integral_matches_mpmath(dtype):
    lam = torch.tensor(LAMBDAS + [0.0], dtype=dtype)
    log_mu = torch.linspace(-1e3, 1e3, len(lam), dtype=dtype)
    got_log = sg.log_integral(lam, log_mu)
    got = sg.integral(lam, torch.full_like(lam, 3.0))
    for i, x in enumerate(LAMBDAS + [0.0]):
        x = mp.mpf(float(lam[i]))
        shape = 4 * mp.pi if x == 0 else 2 * mp.pi * (1 - mp.exp(-2 * x)) / x
        want = mp.log(shape) + mp.mpf(float(log_mu[i]))
        assert abs(float(got_log[i]) - float(want)) <= _log_tolerance(dtype, float(want), [log_mu[i]])
        assert abs(float(got[i]) / float(3 * shape) - 1) <= 1e-6


def test_inner_and_triple_products_match_quadrature_with_rgb_amplitudes():
    torch.manual_seed(0)
    xi = torch.nn.functional.normalize(torch.randn(3, 3, dtype=torch.float64), dim=-1)
    lam = torch.tensor([5.0, 40.0, 0.7], dtype=torch.float64)
    mu = torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5], [2.0, 1.0, 0.1]], dtype=torch.float64)

    def lobe(i):
        return lambda d: sg.evaluate(d, xi[i], lam[i], mu[i])

    want2 = quadrature.integrate(lambda d: lobe(0)(d) * lobe(1)(d))
    got2 = sg.inner_product(xi[0], lam[0], mu[0], xi[1], lam[1], mu[1])
    torch.testing.assert_close(got2, want2, rtol=1e-9, atol=0)
    want3 = quadrature.integrate(lambda d: lobe(0)(d) * lobe(1)(d) * lobe(2)(d))
    got3 = sg.triple_product(xi[0], lam[0], mu[0], xi[1], lam[1], mu[1], xi[2], lam[2], mu[2])
    assert got3.shape == (3,)
    torch.testing.assert_close(got3, want3, rtol=1e-9, atol=0)
    # broadcasting: one lighting lobe set against many points, scalar BRDF amplitude
    many = sg.inner_product(xi[:, None], lam[:, None], mu[:, None], xi[None], lam[None], 1.0)
    assert many.shape == (3, 3, 3)


def test_naive_formula_fails_where_stable_one_does_not():
    # Λ ≳ 88 in float32: e^{−Λ} underflows while sinh(r) overflows; the product is NaN/Inf.
    xi = torch.tensor([0.0, 1.0, 0.0])
    lam = torch.tensor(100.0)
    naive = 4 * math.pi * torch.exp(-3 * lam) * torch.sinh(3 * lam) / (3 * lam)
    assert not torch.isfinite(naive)
    stable = sg.triple_product(xi, lam, 1.0, xi, lam, 1.0, xi, lam, 1.0)
    assert abs(float(stable) - 2 * math.pi / 300) / (2 * math.pi / 300) < 1e-6


@pytest.mark.parametrize("dtype", DTYPES)
def test_gradients_finite_on_whole_grid_with_unnormalised_axes(dtype):
    cases = _grid(3)
    xis, lams = _tensors(cases, dtype)
    scale = torch.tensor([0.5, 1.0, 3.0], dtype=dtype)
    xis = [(x * scale[i]).requires_grad_(True) for i, x in enumerate(xis)]
    lams = [lam.clone().requires_grad_(True) for lam in lams]
    mus = [torch.full_like(lams[0], 0.7, requires_grad=True) for _ in range(3)]
    log_mus = [torch.full_like(lams[0], -2.0, requires_grad=True) for _ in range(3)]
    leaves = xis + lams + mus + log_mus
    value = sg.triple_product(*[t for tr in zip(xis, lams, mus) for t in tr]).sum()
    log_value = sg.log_triple_product(*[t for tr in zip(xis, lams, log_mus) for t in tr]).sum()
    inner = sg.inner_product(xis[0], lams[0], mus[0], xis[1], lams[1], mus[1]).sum()
    xi_p, lam_p, mu_p = sg.product(xis[0], lams[0], mus[0], xis[1], lams[1], mus[1])
    prod = (xi_p.sum() + lam_p.sum() + mu_p.sum())
    n = torch.tensor([0.0, 2.0, 0.0], dtype=dtype)
    diffuse = sg.clamped_cosine_integral(xis[0], lams[0], mus[0], n).sum()
    hemi = sg.hemisphere_integral(xis[0], lams[0], mus[0], n).sum()
    for total in (value, log_value, inner, prod, diffuse, hemi):
        grads = torch.autograd.grad(total, leaves, allow_unused=True)
        for g in grads:
            assert g is None or torch.isfinite(g).all()


def test_gradcheck_float64():
    torch.manual_seed(1)

    def leaf(*shape, scale=1.0, offset=0.0):
        return (torch.rand(*shape, dtype=torch.float64) * scale + offset).requires_grad_(True)

    xi = [(torch.randn(4, 3, dtype=torch.float64) * 1.5).requires_grad_(True) for _ in range(3)]
    lam = [leaf(4, scale=30.0, offset=0.01) for _ in range(3)]
    mu = [leaf(4, offset=0.1) for _ in range(3)]
    n = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda *a: sg.triple_product(*a), tuple(sum(zip(xi, lam, mu), ())))
    assert torch.autograd.gradcheck(lambda *a: sg.log_triple_product(*a), tuple(sum(zip(xi, lam, mu), ())))
    assert torch.autograd.gradcheck(lambda *a: sg.product(*a), tuple(sum(zip(xi[:2], lam[:2], mu[:2]), ())))
    assert torch.autograd.gradcheck(sg.clamped_cosine_integral, (xi[0], lam[0], mu[0], n))
    assert torch.autograd.gradcheck(sg.hemisphere_integral, (xi[0], lam[0], mu[0], n))
    dirs = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sg.evaluate, (dirs, xi[0], lam[0], mu[0]))
    # stiff sharpness, close axes: finite differences with a step the curvature allows
    xs = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    xc = torch.tensor([[1e-4, 1.0, 0.0]], dtype=torch.float64, requires_grad=True)
    big = torch.tensor([1e7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, lam_: sg.log_inner_product(xs, lam_, 0.0, a, lam_, 0.0), (xc, big), eps=1e-10
    )


def test_float16_inputs_are_upcast_not_nan():
    xi = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float16)
    lam = torch.tensor([1e4], dtype=torch.float16)
    mu = torch.tensor([6e4], dtype=torch.float16)  # near float16's max
    got = sg.triple_product(xi, lam, mu, xi, lam, mu, xi, lam, mu)
    assert got.dtype == torch.float32
    want = 6e4**3 * 2 * math.pi / 3e4 * (1 - math.exp(-6e4))
    assert abs(float(got) / want - 1) < 1e-3
    assert torch.isfinite(sg.evaluate(xi, xi, lam, mu))


def test_rotation_commutes_with_evaluation():
    torch.manual_seed(2)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    R = q * torch.sign(torch.det(q))
    xi = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
    dirs = torch.nn.functional.normalize(torch.randn(7, 1, 3, dtype=torch.float64), dim=-1)
    lam = torch.rand(5, dtype=torch.float64) * 50
    before = sg.evaluate(dirs, xi, lam, 1.0)
    after = sg.evaluate(sg.rotate(dirs, R[None]), sg.rotate(xi, R), lam, 1.0)
    torch.testing.assert_close(before, after, rtol=1e-12, atol=1e-300)


# -- hemisphere and clamped cosine ---------------------------------------------------------


def _mp_hemisphere(lam: float, c: float, cosine: bool) -> float:
    """Exact ∫_{z>0} z^{cosine} G dω: azimuth done analytically (Bessel I0), polar by mpmath."""
    lam, c = mp.mpf(lam), mp.mpf(c)
    s = mp.sqrt(max(0, 1 - c * c))

    def f(z):
        x = lam * s * mp.sqrt(1 - z * z)
        return (z if cosine else 1) * mp.exp(lam * (c * z - 1)) * mp.besseli(0, x)

    cuts = [mp.mpf(0), mp.mpf(1)]
    if 0 < c < 1:
        w = s / mp.sqrt(lam) if lam > 1 else 0.5
        cuts = sorted({mp.mpf(0), mp.mpf(1), *(p for p in (c - 8 * w, c, c + 8 * w) if 0 < p < 1)})
    return float(2 * mp.pi * mp.quad(f, cuts))


HEMI_LAMBDAS = [0.01, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1e3, 1e4]
HEMI_ANGLES = [0.0, 30.0, 60.0, 80.0, 89.0, 90.0, 91.0, 100.0, 135.0, 180.0]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "fn,cosine,rel_tol,abs_tol",
    [(sg.clamped_cosine_integral, True, 3.1e-3, 1.5e-3), (sg.hemisphere_integral, False, 5.2e-3, 5.0e-3)],
)
def test_hemispherical_approximations_within_stated_error(dtype, fn, cosine, rel_tol, abs_tol):
    normal = torch.tensor([0.0, 1.0, 0.0], dtype=dtype)
    for lam in HEMI_LAMBDAS:
        theta = torch.tensor(HEMI_ANGLES, dtype=torch.float64) * math.pi / 180
        xi = torch.stack([torch.sin(theta), torch.cos(theta), torch.zeros_like(theta)], -1).to(dtype)
        got = fn(xi, torch.full((len(theta),), lam, dtype=dtype), 1.0, normal)
        total = 2 * math.pi * (1 - math.exp(-2 * lam)) / lam
        for angle, g in zip(HEMI_ANGLES, got.tolist()):
            c = math.cos(math.radians(angle))
            want = _mp_hemisphere(lam, c, cosine)
            assert abs(g - want) <= abs_tol * total, (lam, angle, g, want)
            if c >= 0:
                assert abs(g - want) <= rel_tol * want, (lam, angle, g, want)


def test_clamped_cosine_limits_and_stiff_cases():
    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    # exact at the pole for every sharpness, including λ → 0 (π) and λ = 1e7 (2π/λ)
    for lam in [1e-8, 1e-3, 0.05, 0.2, 5.0, 1e7]:
        want = 2 * math.pi * (lam - 1 + math.exp(-lam)) / lam**2 if lam > 1e-3 else math.pi * (1 - lam / 3 + lam**2 / 12)
        got = float(sg.clamped_cosine_integral(up, torch.tensor(lam, dtype=torch.float64), 1.0, n))
        assert abs(got / want - 1) < 1e-9
    # float32 at huge sharpness and grazing: finite, non-negative, continuous across the horizon
    lam = torch.full((201,), 1e7)
    theta = torch.linspace(89.99, 90.01, 201) * math.pi / 180
    xi = torch.stack([torch.sin(theta), torch.cos(theta), torch.zeros_like(theta)], -1)
    vals = sg.clamped_cosine_integral(xi, lam, 1.0, n.float())
    assert torch.isfinite(vals).all() and (vals >= 0).all()
    assert (vals[1:] <= vals[:-1] + 1e-12).all()  # monotone as the lobe sinks
