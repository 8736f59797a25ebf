"""Reference BRDFs: Mitsuba 3 agreement, energy, reciprocity, sampling, validation, stiff cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relight.brdf import DEFAULT, MODELS, CookTorrance, lambert_radiance
from relight.sphere import quadrature, sg
from relight.sphere.directions import frame, normalize

F64 = torch.float64
SINGLE = ["lambert", "phong", "blinn_phong", "ward", "ggx", "beckmann", "ggx_schlick"]


def params_for(name, value=0.3, shape=(), dtype=F64, colour=(1.0,)):
    """Parameters of model `name`: colour parameters `colour`, scalar ones `value`
    (an exponent is taken as 1/value², the usual Phong–Beckmann correspondence)."""
    out = {}
    for p in MODELS[name].parameters:
        if p.colour:
            out[p.name] = torch.tensor(colour, dtype=dtype).expand(*shape, len(colour))
        elif p.name == "exponent":
            out[p.name] = torch.full(shape, min(max(2.0 / value**2 - 2.0, 1.0), 1e6), dtype=dtype)
        else:
            out[p.name] = torch.full(shape, value, dtype=dtype)
    return out


def random_dirs(n, seed, upper=None):
    g = torch.Generator().manual_seed(seed)
    d = normalize(torch.randn(n, 3, generator=g, dtype=F64))
    if upper is not None:
        c = (d * upper).sum(-1, keepdim=True)
        d = torch.where(c < 0, d - 2 * c * upper, d)
    return d


def view_at(theta_deg, n=None):
    n = torch.tensor([0.0, 1.0, 0.0], dtype=F64) if n is None else n
    t = math.radians(theta_deg)
    local = torch.tensor([math.sin(t), 0.0, math.cos(t)], dtype=F64)
    return n, frame(n) @ local


# -- Mitsuba 3 ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mi():
    import mitsuba

    mitsuba.set_variant("scalar_rgb")
    return mitsuba


@pytest.mark.parametrize("kind", ["diffuse", "roughconductor"])
def test_matches_mitsuba_eval_and_pdf(mi, kind):
    """Mitsuba's eval is f·cosθ of its `wo` (our ωi, the light); its `si.wi` is our ωo."""
    rng = np.random.default_rng(1)
    count = 150
    n_world = normalize(torch.tensor([0.3, 1.0, -0.2], dtype=F64))
    basis = frame(n_world)
    ours_f, ours_p, ref_f, ref_p = [], [], [], []
    for k in range(count):
        wo_l, wi_l = rng.normal(size=(2, 3))
        wo_l[2], wi_l[2] = abs(wo_l[2]) + 0.02, abs(wi_l[2]) + 0.02
        wo_l, wi_l = wo_l / np.linalg.norm(wo_l), wi_l / np.linalg.norm(wi_l)
        alpha = float(np.exp(rng.uniform(math.log(0.01), 0.0)))
        if kind == "diffuse":
            bsdf = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.7}})
            model, params = MODELS["lambert"], {"albedo": torch.tensor([0.7], dtype=F64)}
        else:
            bsdf = mi.load_dict(
                {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": alpha}
            )
            model = MODELS["ggx"]
            params = {"specular": torch.ones(1, dtype=F64), "alpha": torch.tensor(alpha, dtype=F64)}
        si = mi.SurfaceInteraction3f()
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        si.wi = mi.Vector3f(*wo_l)
        ctx = mi.BSDFContext()
        ref_f.append(bsdf.eval(ctx, si, mi.Vector3f(*wi_l))[0])
        ref_p.append(bsdf.pdf(ctx, si, mi.Vector3f(*wi_l)))
        wi = basis @ torch.tensor(wi_l, dtype=F64)
        wo = basis @ torch.tensor(wo_l, dtype=F64)
        ours_f.append(float(model.evaluate(n_world, wi, wo, params)[0] * (wi @ n_world)))
        ours_p.append(float(model.pdf(n_world, wi, wo, params)))
    np.testing.assert_allclose(ours_f, ref_f, rtol=1e-4)
    np.testing.assert_allclose(ours_p, ref_p, rtol=1e-4)


def test_default_is_diffuse_plus_ggx():
    n, wo = view_at(30.0)
    wi = random_dirs(64, 2, n)
    p = {"albedo": torch.tensor([0.5, 0.2, 0.1], dtype=F64), "specular": torch.tensor([0.04], dtype=F64),
         "alpha": torch.full((64,), 0.2, dtype=F64)}
    total = DEFAULT.evaluate(n, wi, wo, p)
    parts = MODELS["lambert"].evaluate(n, wi, wo, {"albedo": p["albedo"]}) + MODELS["ggx"].evaluate(
        n, wi, wo, {"specular": p["specular"], "alpha": p["alpha"]}
    )
    torch.testing.assert_close(total, parts)


# -- energy, reciprocity, non-negativity ----------------------------------------------------------


def albedo_by_quadrature(name, value, view_deg, n_theta=160):
    """∫ f cos dωi over the upper hemisphere, nodes concentrated around the mirror direction."""
    n, wo = view_at(view_deg)
    params = params_for(name, value)
    r = 2 * (n @ wo) * n - wo
    if name == "lambert":
        dirs, w = quadrature.product_rule(n_theta, 2 * n_theta, pole=n, hemisphere=True)
    else:
        dirs, w = quadrature.product_rule(n_theta, 2 * n_theta, pole=r, lam=0.005 / value**2)  # GGX tails are heavy
    f = MODELS[name].evaluate(n, dirs, wo, params)[..., 0] * (dirs @ n).clamp_min(0)
    return float((w * f).sum())


def test_lambert_white_furnace_is_albedo():
    assert abs(albedo_by_quadrature("lambert", 0.3, 40.0) - 1.0) < 1e-6


@pytest.mark.parametrize("name", ["phong", "blinn_phong", "ggx", "beckmann", "ward"])
@pytest.mark.parametrize("value", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("view", [0.0, 60.0, 85.0])
def test_white_furnace_at_most_one(name, value, view):
    if name == "ward" and value == 1.0 and view == 85.0:
        pytest.skip("isotropic Ward gains energy at grazing view for broad lobes (its known flaw)")
    e = albedo_by_quadrature(name, value, view)
    assert 0.0 < e <= 1.0 + 2e-3, e
    if name in ("ggx", "beckmann") and value == 0.05 and view == 0.0:
        assert e > 0.99  # little masking for a smooth surface at normal view


@pytest.mark.parametrize("name", SINGLE)
def test_reciprocity_and_non_negativity(name):
    n = normalize(torch.tensor([0.2, 1.0, 0.1], dtype=F64))
    wi, wo = random_dirs(500, 3), random_dirs(500, 4)  # both hemispheres included
    params = params_for(name, 0.25, (500,), colour=(0.9, 0.5, 0.1))
    model = MODELS[name]
    f, f_swapped = model.evaluate(n, wi, wo, params), model.evaluate(n, wo, wi, params)
    assert torch.isfinite(f).all() and (f >= 0).all()
    torch.testing.assert_close(f, f_swapped, rtol=1e-10, atol=0.0)
    below = ((wi @ n) <= 0) | ((wo @ n) <= 0)
    assert (f[below] == 0).all()


# -- sampling ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SINGLE + ["lambert+ggx"])
def test_sampling_matches_pdf(name, view=60.0):
    """Sample means of smooth test functions equal their pdf-weighted quadrature, and
    f cos/pdf averages to the quadrature albedo."""
    n, wo = view_at(view)
    value = 0.3
    params = params_for(name, value)
    if name == "lambert+ggx":
        params = {"albedo": torch.tensor([0.3], dtype=F64), "specular": torch.tensor([0.7], dtype=F64),
                  "alpha": torch.tensor(value, dtype=F64)}
    model = MODELS[name]
    count = 20_000
    u = torch.rand(count, 2, generator=torch.Generator().manual_seed(5), dtype=F64)
    wi, pdf = model.sample(n, wo, params, u)
    valid = pdf > 0
    torch.testing.assert_close(pdf, model.pdf(n, wi, wo, params))
    axes = normalize(torch.tensor([[0.0, 1.0, 0.0], [0.6, 0.5, 0.2], [-0.5, 0.7, 0.3]], dtype=F64))
    g = torch.exp(2.0 * (wi @ axes.T) - 2.0) * valid[:, None]
    dirs, w = quadrature.product_rule(128, 256)
    want = (w[:, None] * model.pdf(n, dirs, wo, params)[:, None] * torch.exp(2.0 * (dirs @ axes.T) - 2.0)).sum(0)
    stderr = g.std(0) / math.sqrt(count)
    assert ((g.mean(0) - want).abs() <= 4 * stderr + 1e-4).all(), (g.mean(0), want)
    f_cos = model.evaluate(n, wi, wo, params)[..., 0] * (wi @ n).clamp_min(0)
    weight = torch.where(valid, f_cos / torch.where(valid, pdf, torch.ones_like(pdf)), torch.zeros_like(pdf))
    albedo = float((w * model.evaluate(n, dirs, wo, params)[..., 0] * (dirs @ n).clamp_min(0)).sum())
    assert abs(weight.mean().item() - albedo) <= 4 * weight.std().item() / math.sqrt(count) + 2e-3


def test_ggx_visible_sampling_weight_is_at_most_one():
    """With visible-normal sampling f cos/pdf = G1(ωi) ≤ 1 for every sample (Fresnel 1)."""
    n, wo = view_at(75.0)
    params = {"specular": torch.ones(1, dtype=F64), "alpha": torch.tensor(0.6, dtype=F64)}
    u = torch.rand(20_000, 2, generator=torch.Generator().manual_seed(6), dtype=F64)
    wi, pdf = MODELS["ggx"].sample(n, wo, params, u)
    ok = pdf > 0
    weight = MODELS["ggx"].evaluate(n, wi, wo, params)[ok, 0] * (wi[ok] @ n) / pdf[ok]
    assert (weight <= 1 + 1e-9).all() and (weight > 0).all()


# -- validation ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "params, error, message",
    [
        ({"specular": torch.ones(1)}, ValueError, "ggx.alpha: missing"),
        ({"specular": torch.ones(1), "alpha": torch.tensor(0.1), "rough": torch.tensor(1.0)}, ValueError,
         "ggx.rough: unknown"),
        ({"specular": torch.ones(1), "alpha": torch.tensor(0.0)}, ValueError, "ggx.alpha: values must lie in"),
        ({"specular": torch.ones(1), "alpha": torch.tensor(1.5)}, ValueError, "ggx.alpha: values must lie in"),
        ({"specular": torch.tensor([float("nan")]), "alpha": torch.tensor(0.1)}, ValueError, "ggx.specular: contains NaN"),
        ({"specular": torch.tensor(1.0), "alpha": torch.tensor(0.1)}, ValueError, "ggx.specular: a colour needs"),
        ({"specular": -torch.ones(1), "alpha": torch.tensor(0.1)}, ValueError, "ggx.specular: values must lie in"),
        ({"specular": torch.ones(1), "alpha": 0.1}, TypeError, "ggx.alpha: expected a tensor"),
        ({"specular": torch.ones(1, dtype=torch.int64), "alpha": torch.tensor(0.1)}, TypeError,
         "ggx.specular: expected a floating-point"),
    ],
)
def test_bad_parameters_are_value_or_type_errors(params, error, message):
    """The core's errors are ValueError/TypeError (the commands turn the user's into UserError)."""
    n = torch.tensor([0.0, 1.0, 0.0])
    for call in (lambda: MODELS["ggx"].evaluate(n, n, n, params), lambda: MODELS["ggx"].to_sg(n, n, params, 2),
                 lambda: DEFAULT.evaluate(n, n, n, {"albedo": torch.ones(3), **params})):
        with pytest.raises(error, match=message.replace("(", r"\(")):
            call()


def test_bad_model_options():
    with pytest.raises(ValueError, match="cook_torrance.ndf"):
        CookTorrance("phong")


@pytest.fixture
def no_host_sync(monkeypatch):
    """Inside the block, reading a tensor back on the host (`bool`, `item`, `float`, `tolist`,
    `numpy`) raises: what waits for the device on every call in an optimiser step."""

    def synced(*_, **__):
        raise AssertionError("host sync")

    def patch():
        for name in ("__bool__", "item", "__float__", "__int__", "tolist", "numpy"):
            monkeypatch.setattr(torch.Tensor, name, synced)

    return patch


@pytest.mark.parametrize("name", ["lambert", "phong", "blinn_phong", "ward", "ggx", "beckmann", "ggx_schlick",
                                  "lambert+ggx"])
def test_evaluation_without_validate_does_no_host_sync(name, no_host_sync):
    """With validate=False nothing reads tensors back on the host (the checks stay at the
    boundary); with the default it does, and an out-of-range α is still a ValueError there."""
    gen = torch.Generator().manual_seed(0)
    n = normalize(torch.randn(16, 3, generator=gen, dtype=F64))
    wi, wo = normalize(n + torch.randn(16, 3, generator=gen, dtype=F64)), normalize(n + 0.5 * torch.randn(16, 3, generator=gen, dtype=F64))
    model = MODELS[name]
    params = {p.name: torch.full((16, 3) if p.colour else (16,), 0.3 if p.high <= 1 else 20.0, dtype=F64)
              for p in model.parameters}
    u = torch.rand(16, 2, generator=gen, dtype=F64)
    checked = model.validate(params)  # the boundary: once, before the loop
    no_host_sync()
    for _ in range(2):  # an inner loop
        model.evaluate(n, wi, wo, checked, validate=False)
        model.pdf(n, wi, wo, checked, validate=False)
        model.sample(n, wo, checked, u, validate=False)
        model.to_sg(n, wo, checked, 2, validate=False)
    with pytest.raises(AssertionError, match="host sync"):
        model.evaluate(n, wi, wo, checked)


def test_lambert_radiance_without_validate_does_no_host_sync(no_host_sync):
    n = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    xi, lam, mu = n[:, None], torch.ones(1, 1, dtype=F64), torch.ones(1, 1, 3, dtype=F64)
    no_host_sync()
    lambert_radiance(n, torch.ones(1, 3, dtype=F64), xi, lam, mu, validate=False)
    with pytest.raises(AssertionError, match="host sync"):
        lambert_radiance(n, torch.ones(1, 3, dtype=F64), xi, lam, mu)


def test_validate_false_still_checks_structure():
    """Keys and types cost no sync and are checked in the inner loop too."""
    n = torch.tensor([0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="ggx.alpha: missing"):
        MODELS["ggx"].evaluate(n, n, n, {"specular": torch.ones(1)}, validate=False)
    with pytest.raises(TypeError, match="ggx.alpha: expected a tensor"):
        MODELS["ggx"].to_sg(n, n, {"specular": torch.ones(1), "alpha": 0.1}, validate=False)


# -- stiff cases ---------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [1e-4, 1e-3, 1.0])
@pytest.mark.parametrize("name", ["ggx", "beckmann", "ward"])
def test_extreme_roughness_float32_matches_float64(name, alpha):
    n = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    _, wo = view_at(40.0)
    r = 2 * (n @ wo) * n - wo
    # directions within a few lobe widths of the mirror direction, where f is large
    g = torch.Generator().manual_seed(7)
    wi = normalize(r + 2 * alpha * torch.randn(200, 3, generator=g, dtype=F64))
    p64 = params_for(name, alpha, (200,))
    f64 = MODELS[name].evaluate(n, wi, wo, p64)
    p32 = {k: v.float() for k, v in p64.items()}
    f32 = MODELS[name].evaluate(n.float(), wi.float(), wo.float(), p32)
    assert torch.isfinite(f32).all()
    big = f64 > 1e-6 * f64.max()
    # float32 directions carry 6e-8 rad of rounding; the lobe width is ~α, so the relative
    # sensitivity of f is ~ 6e-8/α² at α = 1e-4 (≈ 6): compare where f is resolvable.
    tol = 1e-3 if alpha >= 1e-3 else 0.5
    assert ((f32.double() - f64).abs()[big] <= tol * f64[big]).all()


def test_mirror_like_ggx_keeps_its_energy():
    assert abs(albedo_by_quadrature("ggx", 1e-3, 30.0, n_theta=200) - 1.0) < 2e-3


@pytest.mark.parametrize("name", SINGLE)
def test_grazing_and_unnormalised_inputs(name):
    n = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    grazing = normalize(torch.tensor([1.0, 1e-7, 0.0], dtype=F64))
    wi = random_dirs(100, 8, n)
    params = params_for(name, 0.2, (100,))
    model = MODELS[name]
    for wo in (grazing, n):
        f = model.evaluate(n, wi, wo, params)
        assert torch.isfinite(f).all()
        torch.testing.assert_close(model.evaluate(3.7 * n, 0.5 * wi, 2 * wo, params), f)
        xi, lam, mu = model.to_sg(2.0 * n, wo, params, 2)
        assert torch.isfinite(xi).all() and torch.isfinite(lam).all() and torch.isfinite(mu).all()
        torch.testing.assert_close((xi * xi).sum(-1), torch.ones_like(lam))


@pytest.mark.parametrize("name", SINGLE)
def test_gradients_finite_and_correct(name):
    n = normalize(torch.tensor([0.1, 1.0, 0.0], dtype=F64))
    _, wo = view_at(50.0, n)
    wi = random_dirs(6, 9, n)
    scalar = [p.name for p in MODELS[name].parameters if not p.colour]
    params = params_for(name, 0.3, (6,))

    def fn(*values):
        p = dict(params)
        for key, v in zip(scalar, values):
            p[key] = v
        f = MODELS[name].evaluate(n, wi, wo, p)
        xi, lam, mu = MODELS[name].to_sg(n, wo, p, 2)
        return f, lam, mu

    inputs = [params[k].clone().requires_grad_(True) for k in scalar]
    if inputs:
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
    # gradients w.r.t. directions, also at the stiff end (α = 1e-3, grazing view)
    stiff = params_for(name, 1e-3 if name != "lambert" else 0.3, (6,))
    wo_g = normalize(torch.tensor([1.0, 1e-4, 0.0], dtype=F64)).requires_grad_(True)
    wi_g = wi.clone().requires_grad_(True)
    xi, lam, mu = MODELS[name].to_sg(n, wo_g, stiff, 3)
    total = MODELS[name].evaluate(n, wi_g, wo_g, stiff).sum() + (xi.sum() + lam.sum() + mu.sum())
    if not total.requires_grad:  # Lambert: nothing depends on the directions but the mask
        return
    grads = torch.autograd.grad(total, [wi_g, wo_g], allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)


def test_lambert_radiance_is_clamped_cosine_integral():
    n = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    xi = normalize(torch.tensor([[0.3, 1.0, 0.1], [1.0, 0.05, 0.0]], dtype=F64))
    lam = torch.tensor([5.0, 200.0], dtype=F64)
    mu = torch.tensor([[1.0, 2.0, 3.0], [10.0, 10.0, 10.0]], dtype=F64)
    albedo = torch.tensor([0.5, 0.5, 0.25], dtype=F64)
    got = lambert_radiance(n, albedo, xi, lam, mu)
    exact = 0.0
    for k in range(2):
        dirs, w = quadrature.product_rule(200, 400, pole=xi[k], lam=float(lam[k]))
        lobe = sg.evaluate(dirs, xi[k], lam[k], mu[k]) * (dirs @ n).clamp_min(0)[:, None]
        exact = exact + (w[:, None] * lobe).sum(0) * albedo / math.pi
    torch.testing.assert_close(got, exact, rtol=7e-3, atol=0.0)


@pytest.mark.parametrize("alpha", [1e-3, 0.1, 0.8])
def test_ggx_cosine_slice_matches_evaluate(alpha):
    """The renderer's batched slice from frame components equals f·(n·ωi)⁺ of the model,
    float64 near the mirror direction (tiny α), at grazing angles and below the horizon."""
    from relight.brdf import microfacet as mf

    g = torch.Generator().manual_seed(5)
    N = 4000
    n = normalize(torch.randn(N, 3, dtype=torch.float64, generator=g))
    wo = normalize(torch.randn(N, 3, dtype=torch.float64, generator=g))
    wi = normalize(torch.randn(N, 3, dtype=torch.float64, generator=g))
    # a quarter near the mirror direction, a quarter grazing
    near = normalize(mf.reflect(wo, n) + alpha * torch.randn(N, 3, dtype=torch.float64, generator=g))
    wi[: N // 4] = near[: N // 4]
    wi[N // 4 : N // 2] = normalize(wi[N // 4 : N // 2] - (wi[N // 4 : N // 2] * n[N // 4 : N // 2]).sum(-1, keepdim=True) * n[N // 4 : N // 2] * 0.999)
    ggx = CookTorrance("ggx")
    a = torch.full((N,), alpha, dtype=torch.float64)
    expected = ggx.evaluate(n, wi, wo, {"specular": torch.ones(N, 1, dtype=torch.float64), "alpha": a})[:, 0]
    expected = expected * (n * wi).sum(-1).clamp_min(0)
    F = frame(n).transpose(-1, -2)
    li, lo = (F @ wi[:, :, None])[..., 0], (F @ wo[:, :, None])[..., 0]
    got = mf.ggx_cosine_slice(li.unbind(-1), lo.unbind(-1), a)
    assert (expected > 0).sum() > N // 4 and (expected == 0).sum() > N // 8
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=0.0)
