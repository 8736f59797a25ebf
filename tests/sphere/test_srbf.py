"""Poisson and multiquadric kernels against mpmath, quadrature of products against analytic
references (SG triple products, the Poisson convolution, mpmath in t), and the SG mixtures
against mpmath and brute-force quadrature."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
import torch

from relight.sphere import quadrature, sg, srbf
from relight.sphere.srbf import Kernel

mp.mp.dps = 40

F64 = torch.float64
NON_SG = ["poisson", "multiquadric", "hardy", "inverse_hardy"]
# Parameter ranges drawn for random tests (inverse Hardy avoids its singular λ = 1).
RANGES = {"poisson": (0.0, 0.999), "multiquadric": (0.0, 20.0), "hardy": (0.0, 3.0),
          "inverse_hardy": (1.05, 3.0)}  # fmt: skip


def _mp_profile(kind: str, t, lam):
    """The kernels exactly as the thesis and Hardy write them, in 40-digit arithmetic."""
    lam = mp.mpf(lam)
    if kind == "sg":
        return mp.exp(lam * (t - 1))
    if kind == "poisson":
        return (1 - lam**2) / (1 - 2 * lam * t + lam**2) ** mp.mpf(1.5)
    if kind == "multiquadric":
        return mp.sqrt(1 + (lam * t) ** 2)
    if kind == "hardy":
        return mp.sqrt(1 + lam**2 - 2 * lam * t)
    return 1 / mp.sqrt(1 + lam**2 - 2 * lam * t)


def _mp_cos(a, b):
    """ω·c of the exact values of two float vectors, normalised in high precision."""
    a = [mp.mpf(float(x)) for x in a]
    b = [mp.mpf(float(x)) for x in b]
    dot = sum(x * y for x, y in zip(a, b))
    return dot / mp.sqrt(sum(x * x for x in a) * sum(y * y for y in b))


def _mp_integral(f, lams_near_one=()):
    """2π ∫₋₁¹ f(t) dt with breakpoints that resolve peaks of width (1 − λ)² at t = ±1."""
    points = [-1, 0, 1]
    for lam in lams_near_one:
        w = (1 - mp.mpf(lam)) ** 2
        points += [s * (1 - k * w) for s in (-1, 1) for k in (1, 10, 100, 1000) if k * w < 0.5]
    return 2 * mp.pi * mp.quad(f, sorted(set(points)))


def _unit(rng, n=None):
    v = rng.normal(size=(3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _tilted(axis, angle, rng):
    """A unit vector at `angle` radians from `axis`."""
    t = np.cross(axis, _unit(rng))
    t /= np.linalg.norm(t)
    return math.cos(angle) * axis + math.sin(angle) * t


def _kernel(kind, c, lam, mu=1.0):
    return Kernel(kind, torch.as_tensor(c, dtype=F64), torch.as_tensor(lam, dtype=F64),
                  torch.as_tensor(mu, dtype=F64))  # fmt: skip


# -- evaluation ------------------------------------------------------------------------------


def _stiff_points(kind, rng):
    """(dir, axis, λ) cases at the stiff spots of each kernel."""
    c = _unit(rng)
    near = _tilted(c, 1e-3, rng)
    grazing = _tilted(c, math.pi / 2, rng)
    if kind == "poisson":
        lams = [0.0, 0.5, 0.999, 0.9999, 1 - 1e-7]
    elif kind == "multiquadric":
        lams = [0.0, 1e-8, 1.0, 1e3, 1e7]
    elif kind == "hardy":
        lams = [0.0, 0.5, 1.0, 1 - 1e-7, 1e4]
    else:
        lams = [0.0, 0.5, 0.999, 1 + 1e-6, 1e4]
    return [(d, c, lam) for lam in lams for d in (c, near, grazing, -c)]


@pytest.mark.parametrize("kind", NON_SG)
def test_evaluate_matches_mpmath(kind):
    rng = np.random.default_rng(1)
    lo, hi = RANGES[kind]
    cases = [(_unit(rng), _unit(rng), rng.uniform(lo, hi)) for _ in range(48)]
    cases += _stiff_points(kind, rng)
    if kind == "hardy":  # the cone point (λ = 1, ω = c) has no relative error: it is exactly 0
        cases = [case for case in cases if not (case[2] == 1.0 and case[0] is case[1])]
        c = torch.tensor(cases[0][1], dtype=F64)
        assert Kernel("hardy", c, 1.0, 5.0).evaluate(c).item() == 0.0
    dirs, axes, lams = (torch.tensor(np.array(x), dtype=F64) for x in zip(*cases))
    mu = torch.tensor(rng.uniform(0.5, 2.0, len(cases)), dtype=F64)
    got = Kernel(kind, axes, lams, mu).evaluate(dirs)
    want = [float(m) * _mp_profile(kind, _mp_cos(d, a), lam)
            for d, a, lam, m in zip(dirs, axes, lams.tolist(), mu)]  # fmt: skip
    rel = [abs(mp.mpf(float(g)) - w) / abs(w) for g, w in zip(got, want)]
    assert max(rel) <= 1e-13, max(rel)


def test_poisson_peak_and_constant():
    c = torch.tensor([0.3, -0.2, 0.9], dtype=F64)
    lam = torch.tensor([0.999, 0.9999999, 0.0], dtype=F64)
    got = srbf.poisson_evaluate(c.expand(3, 3), c, lam, 2.0)
    want = 2.0 * (1 + lam) / (1 - lam) ** 2
    torch.testing.assert_close(got, want, rtol=1e-14, atol=0)
    assert got[-1].item() == 2.0  # λ = 0 is the constant μ


@pytest.mark.parametrize("kind", NON_SG)
def test_evaluate_float32_finite_and_accurate(kind):
    rng = np.random.default_rng(2)
    cases = _stiff_points(kind, rng)
    dirs, axes, lams = (torch.tensor(np.array(x), dtype=torch.float32) for x in zip(*cases))
    mu = torch.full((len(cases), 3), 1e30, dtype=torch.float32)  # HDR amplitude, RGB
    got = Kernel(kind, axes, lams, mu).evaluate(dirs)
    assert got.dtype == torch.float32 and got.shape == (len(cases), 3)
    want = Kernel(kind, axes.double(), lams.double(), mu.double()).evaluate(dirs.double())
    fine = want.abs() < torch.finfo(torch.float32).max  # values above it saturate
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got[fine].double(), want[fine], rtol=1e-6, atol=0)
    # half-precision inputs compute in float32 (λ = 0.5: near 1 half rounds Poisson's λ to 1)
    half = Kernel(kind, axes.half(), torch.tensor(0.5).half(), 1.0).evaluate(dirs.half())
    assert half.dtype == torch.float32 and torch.isfinite(half).all()


@pytest.mark.parametrize("kind", NON_SG)
def test_gradients(kind):
    rng = np.random.default_rng(3)
    lo, hi = RANGES[kind]
    if kind == "poisson":
        hi = 0.95  # finite differences need λ away from the spike at 1
    dirs = torch.tensor(_unit(rng, 4), dtype=F64, requires_grad=True)
    axes = torch.tensor(_unit(rng, 4), dtype=F64, requires_grad=True)
    lams = torch.tensor(rng.uniform(lo, hi, 4), dtype=F64, requires_grad=True)
    mu = torch.tensor(rng.uniform(0.5, 2, (4, 3)), dtype=F64, requires_grad=True)

    def fn(d, c, lam, mu):
        return Kernel(kind, c, lam, mu).evaluate(d)

    assert torch.autograd.gradcheck(fn, (dirs, axes, lams, mu))
    # stiff spots (ω = c, ω = −c, grazing, λ = 0, Hardy's cone point): finite gradients
    cases = _stiff_points(kind, rng)
    dirs, axes, lams = (torch.tensor(np.array(x), dtype=F64).requires_grad_() for x in zip(*cases))
    fn(dirs, axes, lams, 1.0).sum().backward()
    for t in (dirs, axes, lams):
        assert torch.isfinite(t.grad).all()


# -- closed-form integrals -------------------------------------------------------------------

INTEGRAL_LAMS = {
    "poisson": [0.0, 0.05, 0.5, 0.9, 0.99, 0.999],
    "multiquadric": [0.0, 1e-6, 0.05, 0.1, 0.3, 1.0, 10.0, 1e3],
    "hardy": [0.0, 1e-3, 0.3, 1.0, 2.5, 10.0],
    "inverse_hardy": [0.0, 0.3, 0.9, 1.0, 1.5, 10.0],
}


@pytest.mark.parametrize("kind", NON_SG)
def test_integrals_match_mpmath(kind):
    lams = INTEGRAL_LAMS[kind]
    got = Kernel(kind, torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.tensor(lams, dtype=F64),
                 torch.tensor(3.0, dtype=F64)).integral()  # fmt: skip
    for g, lam in zip(got.tolist(), lams):
        want = 3 * _mp_integral(lambda t: _mp_profile(kind, t, lam), [lam] if lam < 1 else [])
        assert abs(g - want) <= 1e-12 * abs(want), (lam, g, want)


def test_integral_gradients_and_channels():
    lam = torch.tensor([1e-4, 0.05, 0.3, 2.0, 40.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: srbf.multiquadric_integral(x, 1.0), (lam,))
    assert torch.autograd.gradcheck(lambda x: srbf.hardy_integral(x, 1.0), (lam,))
    assert torch.autograd.gradcheck(lambda x: srbf.hardy_integral(x, 1.0, inverse=True), (lam,))
    rgb = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    assert srbf.poisson_integral(torch.tensor([0.9], dtype=F64), rgb).shape == (1, 3)
    assert srbf.multiquadric_integral(torch.tensor(0.0), 1.0).item() == pytest.approx(4 * math.pi)


# -- Poisson convolution and quadrature of products ------------------------------------------


def test_poisson_inner_product_closed_form():
    rng = np.random.default_rng(4)
    c = _unit(rng)
    # coaxial and antipodal, against mpmath in t (sharp bandwidths included)
    for l1, l2, sign in [(0.3, 0.6, 1), (0.99, 0.999, 1), (0.999, 0.9, -1), (0.0, 0.7, 1)]:
        a, b = _kernel("poisson", c, l1), _kernel("poisson", sign * c, l2)
        got = srbf.poisson_inner_product(a.c, a.lam, 1.0, b.c, b.lam, 1.0)

        def integrand(t, l1=l1, l2=l2, sign=sign):
            return _mp_profile("poisson", t, l1) * _mp_profile("poisson", sign * t, l2)

        want = _mp_integral(integrand, [l1, l2])
        assert abs(got.item() - want) <= 1e-12 * want, (l1, l2, sign)
    # oblique axes, against the independent product rule of `quadrature`
    c2 = _tilted(c, 0.7, rng)
    a, b = _kernel("poisson", c, 0.6), _kernel("poisson", c2, 0.5)
    want = quadrature.integrate(lambda d: a.evaluate(d) * b.evaluate(d), rtol=1e-12)
    got = srbf.poisson_inner_product(a.c, a.lam, 1.0, b.c, b.lam, 1.0)
    assert abs(got.item() / want.item() - 1) <= 1e-11
    # float32 with sharp lobes 1e-4 rad apart stays accurate
    c3 = _tilted(c, 1e-4, rng)
    args = [torch.tensor(c), torch.tensor(0.999), 1.0, torch.tensor(c3), torch.tensor(0.999), 1.0]
    lo = srbf.poisson_inner_product(*[torch.as_tensor(x, dtype=torch.float32) for x in args])
    hi = srbf.poisson_inner_product(*[torch.as_tensor(x, dtype=torch.float32).double()
                                      for x in args])  # fmt: skip
    assert abs(lo.double().item() / hi.item() - 1) <= 1e-6


COAXIAL = [  # (kind, λ, axis sign) triples on one axis: a 1-D integral in t for mpmath
    [("poisson", 0.999, 1), ("sg", 1e3, 1)],
    [("poisson", 0.99, 1), ("multiquadric", 10.0, 1), ("hardy", 0.5, -1)],
    [("sg", 1e6, 1), ("poisson", 0.9, -1), ("multiquadric", 3.0, 1)],
    [("inverse_hardy", 0.95, 1), ("poisson", 0.5, -1), ("sg", 0.0, 1)],
]


@pytest.mark.parametrize("spec", COAXIAL, ids=lambda s: "-".join(k for k, _, _ in s))
def test_product_integral_coaxial_matches_mpmath(spec):
    c = np.array([0.48, -0.6, 0.64])
    kernels = [_kernel(kind, sign * c, lam) for kind, lam, sign in spec]
    got = srbf.product_integral(kernels).item()
    sharp = [lam for kind, lam, _ in spec if kind != "sg" and lam < 1]
    sharp += [1 - 1 / math.sqrt(lam) for kind, lam, _ in spec if kind == "sg" and lam > 1]

    def integrand(t):
        return mp.fprod(_mp_profile(kind, sign * t, lam) for kind, lam, sign in spec)

    want = _mp_integral(integrand, sharp)
    assert abs(got - want) <= 1e-11 * abs(want)


def test_product_integral_oblique_sharp_kernels():
    rng = np.random.default_rng(5)
    c = _unit(rng)
    # three sharp SGs at different axes peak between them: exact Tsai–Shih reference
    for lams, angle in [((1e4, 1e4, 1e2), 0.02), ((1e6, 1e2, 1e6), 2e-3), ((1e2, 1e2, 1e2), 1.0)]:
        axes = [c, _tilted(c, angle, rng), _tilted(c, angle, rng)]
        kernels = [_kernel("sg", a, lam) for a, lam in zip(axes, lams)]
        got = srbf.triple_product(*kernels, n=8).log()
        args = [t for k in kernels for t in (k.c, k.lam, torch.tensor(0.0, dtype=F64))]
        want = sg.log_triple_product(*args)
        assert abs(got - want).item() <= 1e-10, (lams, angle)
    # sharp, heavy-tailed Poisson kernels at different axes: exact convolution reference
    for l1, l2, angle in [(0.99, 0.99, 0.5), (0.999, 0.9, 0.01), (0.5, 0.999, 2.0)]:
        a, b = _kernel("poisson", c, l1), _kernel("poisson", _tilted(c, angle, rng), l2)
        got = srbf.inner_product(a, b, n=8)
        want = srbf.poisson_inner_product(a.c, a.lam, 1.0, b.c, b.lam, 1.0)
        assert abs(got.item() / want.item() - 1) <= 1e-10, (l1, l2, angle)


def test_product_integral_mixed_matches_reference_rule_with_batch_and_channels():
    rng = np.random.default_rng(6)
    axes = torch.tensor(_unit(rng, 3), dtype=F64)
    p = _kernel("poisson", axes[0], [0.6, 0.8], 2.0)  # a batch of two
    g = _kernel("sg", axes[1], 8.0, [1.0, 2.0, 3.0])  # RGB
    m = _kernel("multiquadric", axes[2], 3.0)
    got = srbf.triple_product(p, g, m)
    assert got.shape == (2, 3)
    p1, g1 = _kernel("poisson", axes[0], 0.8), _kernel("sg", axes[1], 8.0)
    want = quadrature.integrate(lambda d: p1.evaluate(d) * g1.evaluate(d) * m.evaluate(d),
                                rtol=1e-11)  # fmt: skip
    torch.testing.assert_close(got[1], 2.0 * want * g.mu, rtol=1e-9, atol=0)
    single = srbf.triple_product(_kernel("poisson", axes[0], 0.6), g1, m)
    torch.testing.assert_close(got[0], 2.0 * single * g.mu, rtol=1e-13, atol=0)
    assert srbf.triple_product(p, g, Kernel("multiquadric", m.c, m.lam, m.mu.float())).dtype == F64
    low = srbf.triple_product(*[Kernel(k.kind, k.c.float(), k.lam.float(), k.mu.float())
                                for k in (p, g, m)])  # fmt: skip
    assert low.dtype == torch.float32
    torch.testing.assert_close(low.double(), got, rtol=1e-6, atol=0)


# -- SG mixtures -----------------------------------------------------------------------------

# Measured maxima of the relative L2 error over the fitted ranges (fit_error_table), × 1.02.
FIT_BOUNDS = {
    "poisson": [1.98e-1, 5.64e-2, 1.94e-2, 7.54e-3, 3.19e-3, 1.44e-3],
    "multiquadric": [1.43e-1, 7.85e-2, 4.59e-2, 2.61e-2, 1.77e-2, 1.39e-2],
}


def test_fit_error_decreases_with_lobes_and_meets_measured_bounds():
    rows = srbf.fit_error_table()
    for kind, bounds in FIT_BOUNDS.items():
        errors = [r["max_rel_error"] for r in rows if r["kind"] == kind]
        assert len(errors) == 6
        assert all(b < a for a, b in zip(errors, errors[1:])), errors
        assert all(e <= b for e, b in zip(errors, bounds)), errors
        medians = [r["median_rel_error"] for r in rows if r["kind"] == kind]
        assert all(m <= e for m, e in zip(medians, errors))
    assert [r["sg_lobes"] for r in rows if r["kind"] == "multiquadric"] == [2, 4, 6, 8, 10, 12]


@pytest.mark.parametrize(
    "kind, lam, n_lobes",
    [("poisson", 0.99, 3), ("poisson", 0.37, 2), ("poisson", 0.9995, 4),
     ("multiquadric", 7.3, 3), ("multiquadric", 0.0, 2), ("multiquadric", 0.42, 5)],
)  # fmt: skip
def test_reported_fit_error_matches_mpmath(kind, lam, n_lobes):
    fit = srbf.to_sg(kind, torch.tensor(lam, dtype=F64), n_lobes)
    lobes = list(zip(fit.lam.tolist(), fit.weight.tolist(), fit.axis_sign.tolist()))

    def mixture(t):
        return mp.fsum(w * mp.exp(s_lam * (sign * t - 1)) for s_lam, w, sign in lobes)

    sharp = [lam] if kind == "poisson" else []
    sharp += [1 - 1 / math.sqrt(s_lam) for s_lam, _, _ in lobes if s_lam > 4]
    with mp.workdps(20):  # ample for a 1e-3 comparison, and fast with peaked integrands
        misfit = _mp_integral(lambda t: (_mp_profile(kind, t, lam) - mixture(t)) ** 2, sharp)
        norm = _mp_integral(lambda t: _mp_profile(kind, t, lam) ** 2, sharp)
        want = mp.sqrt(misfit / norm)
    assert abs(fit.rel_error.item() / float(want) - 1) <= 1e-3, (fit.rel_error.item(), want)


def test_fit_weights_are_well_conditioned_and_differentiable():
    lam = torch.linspace(0.0, 0.999, 64, dtype=F64)
    for n_lobes in range(1, 7):
        fit = srbf.to_sg("poisson", lam, n_lobes)
        assert (fit.weight.abs().sum(-1) <= 1.15 * fit.weight.sum(-1)).all()  # ~no cancellation
        assert (fit.axis_sign == 1).all()
    assert (srbf.to_sg("poisson", lam, 3).weight > 0).all()
    lam = torch.linspace(0.1, 10.0, 64, dtype=F64)
    for n_lobes in range(1, 7):
        fit = srbf.to_sg("multiquadric", lam, n_lobes)
        assert fit.lam.shape == (64, 2 * n_lobes)
        peak = 1 + torch.exp(-2 * fit.lam)  # each lobe's largest value on the sphere
        cancellation = (fit.weight.abs() * peak).sum(-1) / torch.sqrt(1 + lam * lam)
        assert cancellation.max() <= 400, n_lobes
    # beyond the fitted ranges: constants at λ = 0, self-similar Poisson, saturating multiquadric
    assert srbf.to_sg("poisson", torch.tensor([0.0, 1e-4]), 1).rel_error.max() <= 1e-6
    assert srbf.to_sg("poisson", torch.tensor(0.99999, dtype=F64), 3).rel_error <= 1.94e-2
    assert srbf.to_sg("multiquadric", torch.tensor(30.0), 3).rel_error <= 7e-2
    for kind, lam in [("poisson", 0.8), ("multiquadric", 2.0)]:
        x = torch.tensor([lam, lam * 0.9], dtype=F64, requires_grad=True)

        def fn(x, kind=kind):
            fit = srbf.to_sg(kind, x, 3)
            return fit.weight, fit.rel_error

        assert torch.autograd.gradcheck(fn, (x,), atol=1e-5, rtol=1e-4, fast_mode=True)


def _sup(k: Kernel) -> float:
    """max over the sphere of a kernel (amplitude included)."""
    peak = {"poisson": (1 + k.lam) / (1 - k.lam) ** 2, "sg": 1.0,
            "multiquadric": torch.sqrt(1 + k.lam**2)}  # fmt: skip
    return float(k.mu * peak[k.kind])


def test_triple_product_via_sg_matches_quadrature_within_fit_error():
    rng = np.random.default_rng(8)
    c = _unit(rng)
    p = _kernel("poisson", c, 0.9, 1.5)
    g = _kernel("sg", _tilted(c, 0.3, rng), 20.0, 2.0)
    m = _kernel("multiquadric", _tilted(c, 0.5, rng), 3.0, 0.7)
    kernels = [p, g, m]
    reference = srbf.triple_product(p, g, m).item()
    norms = [srbf.inner_product(k, k, n=4).sqrt().item() for k in kernels]
    for n_lobes, measured in [(1, 0.2), (3, 1e-2), (6, 1e-3)]:
        errors = [srbf.to_sg(k.kind, k.lam, n_lobes).rel_error.item() for k in kernels]
        via = srbf.triple_product_via_sg(p, g, m, n_lobes).item()
        # |∫(a−ã)bc + ã(b−b̃)c + ãb̃(c−c̃)| ≤ Σᵢ eᵢ‖kᵢ‖₂ ‖kⱼ‖∞ ‖kₗ‖₂ (Hölder, first order in e)
        bound = sum(
            e * norms[i] * min(_sup(kernels[j]) * norms[l], _sup(kernels[l]) * norms[j])
            for i, e in enumerate(errors)
            for j, l in [[x for x in range(3) if x != i]]
        )
        assert abs(via - reference) <= bound
        # observed: the relative error stays below the sum of the fits' relative errors
        assert abs(via / reference - 1) <= min(measured, sum(errors)), (n_lobes, via, reference)
    assert abs(srbf.triple_product_via_sg(p, g, m, 1).item() / reference - 1) > 0.1  # K = 1 shows
    # the inner product path, and the exact SG passthrough
    torch.testing.assert_close(srbf.inner_product_via_sg(p, g, 5), srbf.inner_product(p, g, n=8),
                               rtol=3e-3, atol=0)  # fmt: skip
    g2 = _kernel("sg", _tilted(c, 0.2, rng), 50.0, 3.0)
    want = sg.triple_product(g.c, g.lam, g.mu, g2.c, g2.lam, g2.mu, g.c, g.lam, g.mu)
    torch.testing.assert_close(srbf.triple_product_via_sg(g, g2, g), want, rtol=1e-14, atol=0)


def test_sg_lobes_shapes_with_batch_and_channels():
    c = torch.tensor(_unit(np.random.default_rng(9), 4), dtype=torch.float32)
    k = Kernel("multiquadric", c, torch.tensor([0.5, 1.0, 2.0, 4.0]), torch.rand(4, 3))
    xi, lam, mu = k.sg_lobes(6)
    assert xi.shape == (4, 12, 3) and lam.shape == (4, 12) and mu.shape == (4, 12, 3)
    torch.testing.assert_close(xi[:, 6], -torch.nn.functional.normalize(c, dim=-1))
    d = torch.nn.functional.normalize(torch.randn(64, 1, 3), dim=-1)
    approx = sg.evaluate(d[..., None, :], xi, lam, mu).sum(-2)
    torch.testing.assert_close(approx, k.evaluate(d), rtol=3e-2, atol=0)  # pointwise; L2 ≤ 2e-3
    ip = srbf.inner_product_via_sg(k, Kernel("sg", c[0], 10.0, 1.0))
    assert ip.shape == (4, 3) and torch.isfinite(ip).all()


def test_invalid_arguments():
    with pytest.raises(ValueError, match="unknown kernel kind 'gauss'"):
        Kernel("gauss", torch.zeros(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="no SG mixture for kernel kind 'hardy'"):
        srbf.to_sg("hardy", torch.tensor(0.5))
    with pytest.raises(ValueError, match="n_lobes must be an int in 1..6"):
        srbf.to_sg("poisson", torch.tensor(0.5), 7)


@pytest.mark.slow
def test_stored_sharpness_table_is_reproduced():
    for kind, n_lobes in [("poisson", 3), ("multiquadric", 2)]:
        fitted = srbf._fit_sharpness_table(kind, n_lobes)
        torch.testing.assert_close(fitted, srbf._sharpness_table(kind, n_lobes), rtol=0, atol=2e-3)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 64, 255, 256, 400])
def test_gauss_legendre_matches_numpy_and_integrates_its_degree(n):
    """`quadrature.gauss_legendre` against numpy's `leggauss` (companion-matrix eigenvalues),
    its end nodes (the smallest weights) against 40-digit Newton on mpmath's P_n, and exactness
    on x^(2n−2) (∫ = 2/(2n−1)). numpy's end weights are the less accurate (1e-12 to 6e-10)."""
    from relight.sphere import quadrature

    x, w = quadrature.gauss_legendre(n)
    x_ref, w_ref = np.polynomial.legendre.leggauss(n)
    assert x.dtype == np.float64 and np.all(np.diff(x) > 0)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=2e-15)
    np.testing.assert_allclose(w, w_ref, rtol=0, atol=5e-14)  # numpy's end weights: 3e-14 off at n = 400
    with mp.workdps(40):
        for i in range(min(n, 3)):
            t = mp.mpf(x_ref[i])
            for _ in range(6):
                p, p1 = mp.legendre(n, t), mp.legendre(n - 1, t)
                t -= p / (n * (t * p - p1) / (t * t - 1) if n > 1 else 1)
            dp = n * (t * mp.legendre(n, t) - mp.legendre(n - 1, t)) / (t * t - 1) if n > 1 else mp.mpf(1)
            assert abs(x[i] - float(t)) <= 2e-16
            assert abs(w[i] / float(2 / ((1 - t * t) * dp * dp)) - 1) < 1e-11
    assert abs(w.sum() - 2.0) < 1e-13
    assert abs((w * x ** (2 * n - 2)).sum() - 2.0 / (2 * n - 1)) < 1e-13
    with pytest.raises(ValueError):
        quadrature.gauss_legendre(0)
