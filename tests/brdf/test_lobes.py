"""SG approximations of BRDF slices: tables, L2 error by quadrature, rendered error on real maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from relight.brdf import MODELS
from relight.brdf import lobes as sg_lobes
from relight.brdf._sg_tables import SLICE_TABLES, TABLES
from relight.files import shared_data

DATA = shared_data("hdri")


def _fitter():
    """tools/fit_brdf_lobes.py (a script, not part of the package)."""
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "tools" / "fit_brdf_lobes.py"
    spec = importlib.util.spec_from_file_location("fit_brdf_lobes", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", list(sg_lobes.PROFILES))
@pytest.mark.parametrize("lobes", [1, 2, 3, 4])
def test_tables_are_smooth_along_the_grid(name, lobes):
    """Warm-started fits describe the same lobes from one grid point to the next, so the
    linear interpolation between them is meaningful."""
    table = np.array(TABLES[name][lobes])
    assert table.shape == (len(sg_lobes.PROFILES[name][1]), 2, lobes)
    mu = np.exp(table[:, 1])
    weighted_jump = np.abs(np.diff(table[:, 0], axis=0)) * np.minimum(mu[1:], mu[:-1])
    # ≤ 1: near α = 1 (GGX fills the hemisphere) the multi-lobe optimum reshuffles its lobes
    assert np.isfinite(table).all() and weighted_jump.max() < 1.0


def test_profile_lobes_interpolate_and_extrapolate():
    alpha = torch.tensor([1e-4, 0.05, 1.0], dtype=torch.float64, requires_grad=True)
    lam, mu = sg_lobes.profile_lobes("ggx", alpha, 3)
    assert lam.shape == (3, 3) and (lam > 0).all() and (mu >= 0).all()
    (lam.sum() + mu.sum()).backward()
    assert torch.isfinite(alpha.grad).all()
    with pytest.raises(ValueError, match="lobes"):
        sg_lobes.profile_lobes("ggx", alpha, 5)


def _slice_l2(name, value, view_deg, lobes):
    from relight.bench import brdf as bench
    from relight.sphere import quadrature, sg

    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    wo = bench._view(view_deg, 0.0)
    params = bench._params(name, value)
    xi, lam, mu = MODELS[name].to_sg(n, wo, params, lobes)
    r = 2 * (n @ wo) * n - wo
    dirs, w = quadrature.product_rule(160, 320, pole=r, lam=float(lam.min()))
    exact = MODELS[name].evaluate(n, dirs, wo, params)[..., 0] * (dirs @ n).clamp_min(0)
    approx = sg.evaluate(dirs[:, None], xi, lam, mu[..., 0]).sum(-1)
    return float(torch.sqrt((w * (approx - exact) ** 2).sum() / (w * exact**2).sum()))


@pytest.mark.parametrize(
    "name, value, view, bound",
    [
        ("ggx", 0.1, 0.0, 0.02),  # measured 1.3 % (the warp construction: 2.1 %)
        ("ggx", 0.4, 0.0, 0.1),  # 7.2 % (warp: 21 %)
        ("ggx", 0.1, 45.0, 0.15),  # 11.7 % (warp: ~16 %)
        ("ggx", 0.3, 65.0, 0.16),  # 12.2 %
        ("phong", 100.0, 30.0, 0.02),
        ("phong", 1000.0, 60.0, 0.05),
        ("blinn_phong", 100.0, 0.0, 0.03),
    ],
)
def test_slice_l2_error(name, value, view, bound):
    """Relative L2 error over the sphere of the 3-lobe fit (measured values, as bounds), by a
    product rule unrelated to the fit's quadrature, at points on and off the table grid."""
    assert _slice_l2(name, value, view, 3) < bound


@pytest.mark.parametrize("lobes", [1, 2, 3, 4])
def test_slice_tables_are_finite_and_smooth(lobes):
    """Neighbouring grid entries describe the same lobes (what the interpolation needs): along
    both axes, the jumps of log λ and of the offset of lobes that carry energy stay small."""
    table = np.array(SLICE_TABLES["ggx"][lobes])
    assert table.shape == (len(sg_lobes.SLICE_ALPHAS), len(sg_lobes.SLICE_VIEWS), 3, lobes)
    assert np.isfinite(table).all()
    assert (table[:, 0, 0] == 0).all()  # normal view: the slice is symmetric about n
    weight = np.exp(table[:, :, 2] - table[:, :, 2].max(-1, keepdims=True))  # amplitude share
    for axis in (0, 1):
        jump = np.abs(np.diff(table[:, :, :2], axis=axis)).max(2)
        w = np.minimum(np.take(weight, range(1, weight.shape[axis]), axis),
                       np.take(weight, range(weight.shape[axis] - 1), axis))
        assert (jump * w).max() < 3.0


def test_slice_interpolation_between_grid_points():
    """Half-way between grid points (in log α and θo) the interpolated lobes are about as
    accurate as at the grid points around them (L2 by quadrature)."""
    a0, a1 = sg_lobes.SLICE_ALPHAS[6], sg_lobes.SLICE_ALPHAS[7]
    v0, v1 = np.degrees(sg_lobes.SLICE_VIEWS[4]), np.degrees(sg_lobes.SLICE_VIEWS[5])
    corners = max(_slice_l2("ggx", a, v, 3) for a in (a0, a1) for v in (v0, v1))
    middle = _slice_l2("ggx", float(np.sqrt(a0 * a1)), 0.5 * (v0 + v1), 3)
    assert middle < 1.3 * corners + 0.01, (middle, corners)


def test_slice_lobes_stiff_and_differentiable():
    """α from 1e-4 to 1, views 0..90°, float32: finite lobes, and finite gradients in α and θo
    (Catmull-Rom is C¹; the grid's ends hold the entries constant)."""
    alpha = torch.tensor([1e-4, 1e-3, 0.01, 0.1, 0.5, 1.0], dtype=torch.float64)
    theta = torch.tensor([0.0, 0.3, 1.2, 1.47, 1.5, 0.5 * np.pi], dtype=torch.float64)
    a, t = torch.meshgrid(alpha, theta, indexing="ij")
    for dtype in (torch.float32, torch.float64):
        ag = a.to(dtype).clone().requires_grad_(True)
        tg = t.to(dtype).clone().requires_grad_(True)
        angle, lam, mu = sg_lobes.slice_lobes("ggx", ag, tg, 3)
        assert torch.isfinite(angle).all() and torch.isfinite(lam).all() and torch.isfinite(mu).all()
        assert (lam > 0).all() and (mu >= 0).all()
        assert (mu[:, -1] <= 1e-12 * mu.amax(-1)[:, :1]).all()  # 90°: the view is on the horizon
        (angle.sum() + lam.log().sum() + mu.sum()).backward()
        assert torch.isfinite(ag.grad).all() and torch.isfinite(tg.grad).all()
    ag = torch.tensor([0.13, 0.3], dtype=torch.float64, requires_grad=True)
    tg = torch.tensor([0.4, 1.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: sg_lobes.slice_lobes("ggx", x, y, 2), (ag, tg))


def test_ggx_to_sg_fresnel_at_each_lobe():
    """With Schlick's Fresnel the lobes carry F at their own half vector. At 60° view with
    F0 = 0.04, F changes by ~2× across the lobe, which a constant per lobe cannot follow:
    measured 22 % L2 against 12.6 % with Fresnel 1 (a regression guard, not a target)."""
    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    from relight.bench import brdf as bench
    from relight.brdf import CookTorrance
    from relight.sphere import quadrature, sg

    wo = bench._view(60.0, 0.0)
    params = {"specular": torch.tensor([0.04], dtype=torch.float64), "alpha": torch.tensor(0.2, dtype=torch.float64)}
    model = CookTorrance("ggx", "schlick")
    xi, lam, mu = model.to_sg(n, wo, params, 3)
    dirs, w = quadrature.product_rule(200, 200, pole=xi[0], lam=float(lam.min()))
    exact = model.evaluate(n, dirs, wo, params)[..., 0] * (dirs @ n).clamp_min(0)
    approx = sg.evaluate(dirs[:, None], xi, lam, mu[..., 0]).sum(-1)
    err = float(torch.sqrt((w * (approx - exact) ** 2).sum() / (w * exact**2).sum()))
    assert err < 0.25


@pytest.mark.parametrize("name", ["ggx", "beckmann", "ward", "phong", "blinn_phong", "lambert"])
def test_view_below_horizon_gives_zero_lobes(name):
    from relight.bench import brdf as bench

    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    _, lam, mu = MODELS[name].to_sg(n, -n, bench._params(name, 10.0 if "phong" in name else 0.3), 2)
    if name != "lambert":
        assert (mu == 0).all()
    assert torch.isfinite(lam).all()


@pytest.fixture(scope="module")
def renderer():
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not found (shared test data)")
    from relight.bench import brdf as bench

    names, maps = bench.load_maps(DATA, 0, 8)
    keep = [names.index(n) for n in ("noon_grass_1k", "brown_photostudio_02_1k")]
    return bench.Renderer(maps[:, :, keep])


@pytest.mark.parametrize(
    "name, value, view, bound",
    [
        ("ggx", 0.1, 0.0, 0.02),  # measured 1.0 % (K = 3)
        ("ggx", 0.4, 40.0, 0.15),  # measured 10.4 %: the 3 % target is not met
        ("ggx", 0.2, 70.0, 0.5),  # measured 41 % (noon_grass: the sun deep in the tail)
        ("phong", 100.0, 40.0, 0.005),  # measured 0.2 %
    ],
)
def test_rendered_error_on_real_maps(renderer, name, value, view, bound):
    """The slice integrated against two real maps (reduced bench sweep). The bounds are the
    measured errors with margin, regression guards rather than the issue's targets: the full
    sweep and where the approximation breaks down are in `relight bench brdf`."""
    from relight.bench import brdf as bench

    errors = bench.slice_errors(renderer, name, value, view, 0.0, [3])["rendered"]
    assert torch.isfinite(errors).all() and errors.max() < bound, errors


def test_lambert_radiance_on_real_maps(renderer):
    """The diffuse term through the clamped-cosine integral, each map cell an SG light: ≤ 1 %."""
    from relight.bench import brdf as bench

    h, w = renderer.h, renderer.w
    maps = renderer.light.reshape(h, w, -1, 3)
    normals = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    assert bench.lambert_radiance_errors(maps, normals).max() < 0.01


@pytest.mark.slow
def test_tables_are_reproducible():
    tables = _fitter().fit_tables()
    for name, per_k in tables.items():
        for lobes, table in per_k.items():
            np.testing.assert_allclose(table, np.array(TABLES[name][lobes]), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_slice_tables_are_reproducible():
    """`tools/fit_brdf_lobes.py --only slices` regenerates the committed GGX slice table
    (checked for K = 1, the quickest; thread counts may move the last digits of L-BFGS)."""
    table = _fitter().fit_slice_table("ggx", 1)
    np.testing.assert_allclose(table, np.array(SLICE_TABLES["ggx"][1]), atol=1e-3)


def test_renderer_route_on_a_fitted_sky():
    """The renderer's GGX route (SG lobes + the exact slice for sharp light lobes) against the
    exact slice under the same fitted light: the procedural sky with its sun. Bound: measured
    with margin (a regression guard; the per-map figures are in `relight bench brdf`)."""
    from relight.bench import brdf as bench
    from relight.render import scene as sc

    sky = torch.from_numpy(sc.demo_sky(128)).double()[:, :, None]
    route = bench.renderer_route(sky, [0.1, 0.4], [0.0, 40.0, 70.0], 2, [1, 3])["error"]
    assert route.shape == (2, 2, 3, 1) and torch.isfinite(route).all()
    # measured: K = 3 ≤ 0.92 %; K = 1 ≤ 0.9 % except 13.3 % at α 0.1, view 70° (one lobe)
    assert route[1].max() < 0.02 and route[0].max() < 0.2, route
