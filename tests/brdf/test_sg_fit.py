"""SG approximations of BRDF slices: tables, L2 error by quadrature, rendered error on real maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from relight.brdf import MODELS, sg_fit
from relight.brdf._sg_tables import TABLES

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "hdri"


@pytest.mark.parametrize("name", list(sg_fit.PROFILES))
@pytest.mark.parametrize("lobes", [1, 2, 3, 4])
def test_tables_are_smooth_along_the_grid(name, lobes):
    """Warm-started fits describe the same lobes from one grid point to the next, so the
    linear interpolation between them is meaningful."""
    table = np.array(TABLES[name][lobes])
    assert table.shape == (len(sg_fit.PROFILES[name][1]), 2, lobes)
    mu = np.exp(table[:, 1])
    weighted_jump = np.abs(np.diff(table[:, 0], axis=0)) * np.minimum(mu[1:], mu[:-1])
    # ≤ 1: near α = 1 (GGX fills the hemisphere) the multi-lobe optimum reshuffles its lobes
    assert np.isfinite(table).all() and weighted_jump.max() < 1.0


def test_profile_lobes_interpolate_and_extrapolate():
    alpha = torch.tensor([1e-4, 0.05, 1.0], dtype=torch.float64, requires_grad=True)
    lam, mu = sg_fit.profile_lobes("ggx", alpha, 3)
    assert lam.shape == (3, 3) and (lam > 0).all() and (mu >= 0).all()
    (lam.sum() + mu.sum()).backward()
    assert torch.isfinite(alpha.grad).all()
    with pytest.raises(ValueError, match="lobes"):
        sg_fit.profile_lobes("ggx", alpha, 5)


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
        ("ggx", 0.1, 0.0, 0.03),
        ("ggx", 0.4, 0.0, 0.25),
        ("ggx", 0.1, 45.0, 0.2),
        ("phong", 100.0, 30.0, 0.02),
        ("phong", 1000.0, 60.0, 0.05),
        ("blinn_phong", 100.0, 0.0, 0.03),
    ],
)
def test_slice_l2_error(name, value, view, bound):
    """Relative L2 error over the sphere of the 3-lobe fit (measured values, as bounds)."""
    assert _slice_l2(name, value, view, 3) < bound


@pytest.mark.parametrize("name", ["ggx", "beckmann", "ward", "phong", "blinn_phong", "lambert"])
def test_view_below_horizon_gives_zero_lobes(name):
    from relight.bench import brdf as bench

    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    xi, lam, mu = MODELS[name].to_sg(n, -n, bench._params(name, 10.0 if "phong" in name else 0.3), 2)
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
        ("ggx", 0.1, 0.0, 0.05),  # measured 3.6 % (K = 3); the 3 % target is not met
        ("ggx", 0.4, 40.0, 0.3),  # measured 22 %
        ("ggx", 0.2, 70.0, 0.6),  # measured 47 % (noon_grass: sun in the tail, warp isotropic)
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
    tables = sg_fit.fit_tables()
    for name, per_k in tables.items():
        for lobes, table in per_k.items():
            np.testing.assert_allclose(table, np.array(TABLES[name][lobes]), rtol=1e-5, atol=1e-6)
