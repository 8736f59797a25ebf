"""SG shading: against brute-force quadrature, culling tolerances, visibility, gradients."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from relight.brdf import DEFAULT
from relight.render import shading
from relight.sphere import quadrature, sg
from relight.sphere.directions import normalize

F64 = torch.float64


def _points(P=6, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    n = normalize(torch.randn(P, 3, dtype=F64, generator=g))
    wo = normalize(n + 0.9 * normalize(torch.randn(P, 3, dtype=F64, generator=g)))
    wo = torch.where(((n * wo).sum(-1) > 0.05)[:, None], wo, n)
    albedo = 0.5 * torch.rand(P, 3, dtype=F64, generator=g)
    specular = torch.rand(P, 3, dtype=F64, generator=g)
    alpha = torch.linspace(0.05, 0.8, P, dtype=F64)
    return shading.Surface(*(t.to(dtype) for t in (n, wo, albedo, specular, alpha)))


def _light(J=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    xi = normalize(torch.randn(J, 3, dtype=F64, generator=g))
    lam = torch.logspace(0, 3.5, J, dtype=F64)
    mu = torch.rand(J, 3, dtype=F64, generator=g) + 0.1
    return xi, lam, mu


def _quadrature_sg_model(surface, xi, lam, mu, lobes):
    """The same SG model integrated by quadrature: the light lobes times (albedo/π + the
    to_sg GGX lobes) times the clamped cosine for the diffuse part, over the hemisphere."""
    out = []
    for p in range(len(surface)):
        n = surface.normals[p]
        dirs, w = quadrature.product_rule(160, 320, pole=n, hemisphere=True)
        L = sum(sg.evaluate(dirs, xi[j], lam[j], mu[j]) for j in range(len(lam)))
        cos = (dirs @ n).clamp_min(0)[:, None]
        one = torch.ones(1, 1, dtype=F64)
        bx, bl, bm = shading.GGX.to_sg(n[None], surface.view[p][None], {"specular": one, "alpha": surface.alpha[p][None]}, lobes)
        B = sum(sg.evaluate(dirs, bx[0, k], bl[0, k], bm[0, k, 0]) for k in range(lobes))
        value = L * (surface.albedo[p] / math.pi * cos + surface.specular[p] * B[:, None])
        out.append((value * w[:, None]).sum(0))
    return torch.stack(out)


@pytest.mark.parametrize("preset", ["draft", "high"])
def test_shade_matches_quadrature_of_the_same_sg_model(preset):
    surface, (xi, lam, mu) = _points(), _light()
    q = dataclasses.replace(shading.PRESETS[preset], exact_ratio=math.inf, oblique_cos=None)  # SG products only
    out = shading.shade(surface, xi, lam, mu, quality=q)
    ref = _quadrature_sg_model(surface, xi, lam, mu, q.brdf_lobes)
    # what remains is the clamped-cosine (≤ 0.3 %) and hemisphere (≤ 0.5 % of a lobe) closed forms
    # and, for draft, the culling at 1 % of a lobe's peak
    tol = 0.02 if preset == "draft" else 0.01
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol * float(ref.abs().max()))


def test_diffuse_matches_exact_brdf_quadrature():
    surface, (xi, lam, mu) = _points(8), _light(7)
    surface.specular = torch.zeros_like(surface.specular)
    out = shading.shade(surface, xi, lam, mu)
    ref = []
    for p in range(len(surface)):
        n, wo = surface.normals[p], surface.view[p]
        dirs, w = quadrature.product_rule(160, 320, pole=n, hemisphere=True)
        L = sum(sg.evaluate(dirs, xi[j], lam[j], mu[j]) for j in range(len(lam)))
        params = {"albedo": surface.albedo[p].expand(len(dirs), 3), "specular": torch.zeros(len(dirs), 3, dtype=F64),
                  "alpha": surface.alpha[p].expand(len(dirs))}
        f = DEFAULT.evaluate(n.expand_as(dirs), dirs, wo.expand_as(dirs), params)
        ref.append((L * f * (dirs @ n).clamp_min(0)[:, None] * w[:, None]).sum(0))
    torch.testing.assert_close(out, torch.stack(ref), rtol=5e-3, atol=0.0)


def _exact_brdf_quadrature(surface, xi, lam, mu, rows=400):
    out = []
    for p in range(len(surface)):
        n, wo = surface.normals[p], surface.view[p]
        dirs, w = quadrature.product_rule(rows, 2 * rows, pole=n, hemisphere=True)
        L = sum(sg.evaluate(dirs, xi[j], lam[j], mu[j]) for j in range(len(lam)))
        params = {"albedo": surface.albedo[p].expand(len(dirs), 3), "specular": surface.specular[p].expand(len(dirs), 3),
                  "alpha": surface.alpha[p].expand(len(dirs))}
        f = DEFAULT.evaluate(n.expand_as(dirs), dirs, wo.expand_as(dirs), params)
        out.append((L * f * (dirs @ n).clamp_min(0)[:, None] * w[:, None]).sum(0))
    return torch.stack(out)


def test_sharp_light_lobes_take_the_exact_brdf():
    """A sun (λ 1e4) and a lamp (λ 300) beside glossy lobes: with the exact route the shading
    matches brute-force quadrature of the exact BRDF; SG products alone miss the GGX tail."""
    surface = _points(8)
    surface.alpha = torch.linspace(0.1, 0.5, 8, dtype=F64)
    surface.albedo = torch.zeros_like(surface.albedo)
    from relight.brdf import microfacet as mf

    mirror = normalize(mf.reflect(surface.view, surface.normals))
    # the sun near the first point's highlight, the lamp 40° from its mirror direction (the tail)
    g = torch.Generator().manual_seed(9)
    xi = normalize(torch.stack([mirror[0] + 0.05 * torch.randn(3, dtype=F64, generator=g),
                                normalize(mirror[1] + 0.8 * surface.normals[1])]))
    lam = torch.tensor([1e4, 300.0], dtype=F64)
    mu = torch.tensor([[1e4] * 3, [50.0] * 3], dtype=F64)
    ref = _exact_brdf_quadrature(surface, xi, lam, mu, rows=400)
    hybrid = shading.shade(surface, xi, lam, mu, quality="default")
    sg_only = shading.shade(surface, xi, lam, mu, quality=dataclasses.replace(shading.PRESETS["default"], exact_ratio=math.inf))
    err = lambda v: float(((v - ref).norm(dim=-1) / ref.norm(dim=-1).clamp_min(1e-12)).max())  # noqa: E731
    assert err(hybrid) < 0.01
    assert err(sg_only) > 5 * err(hybrid)


def test_back_facing_view_reflects_nothing():
    surface, (xi, lam, mu) = _points(4), _light()
    surface.view = -surface.view
    assert (shading.shade(surface, xi, lam, mu) == 0).all()


def test_precompute_relight_equals_shade_and_lobe_union_shares_the_grid():
    surface, (xi, lam, mu) = _points(), _light()
    mu2 = mu.flip(0)
    bxi, blam, amps, report = shading.lobe_union([(xi, lam, mu), (xi.clone(), lam.clone(), mu2)])
    assert report["basis_lobes"] == len(lam)
    transfer = shading.precompute(surface, bxi, blam)
    torch.testing.assert_close(shading.relight(transfer, amps[1]), shading.shade(surface, xi, lam, mu2))


def test_culling_reports_savings_and_stays_within_tolerance():
    # many points with coherent normals around +Y, lobes all over the sphere
    g = torch.Generator().manual_seed(3)
    P = 1024
    n = normalize(torch.tensor([0.0, 1.0, 0.0], dtype=F64) + 0.1 * torch.randn(P, 3, dtype=F64, generator=g))
    wo = normalize(n + 0.1 * torch.randn(P, 3, dtype=F64, generator=g))
    wo = torch.where(((n * wo).sum(-1) > 0.1)[:, None], wo, n)
    surface = shading.Surface(n, wo, torch.full((P, 3), 0.5, dtype=F64), torch.full((P, 1), 0.5, dtype=F64),
                              torch.full((P,), 0.1, dtype=F64))
    from relight.lighting import fit

    # three fitted levels plus a sun: sharp, 1e5 × brighter, 30° off the reflection cone's axis
    sun = normalize(torch.tensor([[0.5, 0.8, 0.0]], dtype=F64))
    xi = torch.cat([fit.level_lobes(level)[0] for level in range(3)] + [sun])
    lam = torch.cat([fit.level_lobes(level)[1] for level in range(3)] + [torch.tensor([1e4], dtype=F64)])
    mu = torch.rand(len(lam), 3, dtype=F64, generator=g)
    mu[-1] = 1e5
    exact = shading.precompute(surface, xi, lam, quality=shading.Quality("none", 1e-300, 0, 0, 3))
    culled = shading.precompute(surface, xi, lam, quality=shading.Quality("cull", 1e-3, 0, 0, 3))
    assert culled.report["diffuse_pairs"] < 0.85 * exact.report["diffuse_pairs"]
    assert culled.report["specular_pairs"] < 0.75 * exact.report["specular_pairs"]
    a, b = shading.relight(exact, mu), shading.relight(culled, mu)
    assert float((a - b).norm() / a.norm()) < 2e-3


def test_visibility_scales_each_lobe():
    surface, (xi, lam, mu) = _points(), _light()
    V = torch.ones(len(surface), len(lam), dtype=F64)
    V[:, 1] = 0.0
    V[:, 3] = 0.25
    keep = torch.tensor([0, 2, 4])
    expected = shading.shade(surface, xi[keep], lam[keep], mu[keep]) + 0.25 * shading.shade(
        surface, xi[3:4], lam[3:4], mu[3:4]
    )
    torch.testing.assert_close(shading.shade(surface, xi, lam, mu, visibility=V), expected)
    with pytest.raises(ValueError, match="visibility"):
        shading.shade(surface, xi, lam, mu, visibility=V[:, :2])


def test_float32_matches_float64_on_stiff_lobes():
    surface = _points(16)
    xi, _, mu = _light(6)
    lam = torch.tensor([1e-6, 1.0, 1e2, 1e4, 1e6, 1e7], dtype=F64)
    mu = mu * torch.tensor([1.0, 1.0, 1.0, 1e4, 1e6, 1e7], dtype=F64)[:, None]  # peaks: HDR energies
    ref = shading.shade(surface, xi, lam, mu, quality="high")
    s32 = shading.Surface(*(getattr(surface, f).float() for f in ("normals", "view", "albedo", "specular", "alpha")))
    out = shading.shade(s32, xi, lam, mu, quality="high")
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.double(), ref, rtol=2e-3, atol=1e-5 * float(ref.abs().max()))


@pytest.mark.parametrize("exact_ratio, oblique_cos", [(math.inf, None), (1e-3, None), (4.0, 1.0)])
def test_gradients_match_finite_differences_float64(exact_ratio, oblique_cos):
    surface, (xi, lam, mu) = _points(3), _light(3)
    surface.alpha = surface.alpha.clone().requires_grad_(True)
    surface.albedo = surface.albedo.clone().requires_grad_(True)
    surface.specular = surface.specular.clone().requires_grad_(True)
    xi = xi.clone().requires_grad_(True)
    lam = lam.clone().requires_grad_(True)
    mu = mu.clone().requires_grad_(True)
    V = torch.full((3, 3), 0.7, dtype=F64, requires_grad=True)
    # inf: SG products; 1e-3: exact BRDF; oblique 1: slice-following nodes at every view
    q = shading.Quality("exact", 1e-300, 0.0, 0.0, 2, exact_ratio, oblique_cos)

    def f(xi, lam, mu, albedo, specular, alpha, V):
        s = shading.Surface(surface.normals, surface.view, albedo, specular, alpha)
        return shading.shade(s, xi, lam, mu, visibility=V, quality=q)

    inputs = (xi, lam, mu, surface.albedo, surface.specular, surface.alpha, V)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
    out = f(*inputs).sum()
    out.backward()
    assert all(torch.isfinite(t.grad).all() for t in inputs)


def test_bad_quality_is_a_user_error():
    surface, (xi, lam, mu) = _points(), _light()
    with pytest.raises(ValueError, match="quality"):
        shading.shade(surface, xi, lam, mu, quality="ultra")


def test_a_sun_deep_in_the_glossy_tail_is_not_culled():
    """A sun 10⁴ × brighter than a broad sky, 60° from a glossy point's mirror direction: the
    tail there is ~10⁻⁴ of the slice's peak, yet it carries as much as the sky (on the demo
    sky a 10⁻³ tail cull lost half of such a point's radiance)."""
    from relight.brdf import microfacet as mf
    from relight.lighting import fit

    n = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    wo = normalize(torch.tensor([[0.6428, 0.7660, 0.0]], dtype=F64))  # 40° from n
    surface = shading.Surface(n, wo, torch.zeros(1, 1, dtype=F64), torch.ones(1, 1, dtype=F64), torch.tensor([0.1], dtype=F64))
    mirror = mf.reflect(wo, n)[0]
    sky_xi, sky_lam = fit.level_lobes(0)
    tilt = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    sun = normalize(0.5 * mirror + 0.866 * normalize(tilt - (tilt @ mirror) * mirror))  # 60° from the mirror
    xi = torch.cat([sky_xi, sun[None]])
    lam = torch.cat([sky_lam, torch.tensor([4000.0], dtype=F64)])
    mu = torch.cat([torch.ones(len(sky_lam), 3, dtype=F64), torch.full((1, 3), 1e4, dtype=F64)])
    ref = _exact_brdf_quadrature(surface, xi, lam, mu, rows=600)
    out = shading.shade(surface, xi, lam, mu)
    sg_only = shading.shade(surface, xi, lam, mu, quality=dataclasses.replace(shading.PRESETS["default"], exact_ratio=math.inf))
    assert float((out - ref).abs().max() / ref.abs().max()) < 0.02
    assert float((sg_only - ref).abs().max() / ref.abs().max()) > 0.05  # measured 10 %


def test_grid_lobes_near_the_core_take_the_fine_ring_rule(monkeypatch):
    """Glossy points at a 70° view lit by level-3 grid lobes (λ 490) within 60° of the mirror
    direction: all are ≥ `exact_ratio` × sharper than the α 0.1 slice, but those near its core
    only a few times, where the slice varies across the lobe: the fine rule (`EXACT_FINE`)
    matches brute-force quadrature, the 4-node rule misses by several %."""
    from relight.brdf import microfacet as mf
    from relight.lighting import fit

    g = torch.Generator().manual_seed(4)
    n = torch.tensor([[0.0, 1.0, 0.0]] * 2, dtype=F64)
    wo = normalize(torch.tensor([[0.9397, 0.3420, 0.0], [0.0, 0.3420, 0.9397]], dtype=F64))  # 70° views
    surface = shading.Surface(n, wo, torch.zeros(2, 1, dtype=F64), torch.ones(2, 1, dtype=F64), torch.tensor([0.1, 0.1], dtype=F64))
    xi, lam = fit.level_lobes(3)
    near = ((xi @ mf.reflect(wo, n).T) > 0.5).any(1)
    xi, lam = xi[near], lam[near]
    mu = torch.rand(len(lam), 1, dtype=F64, generator=g).expand(-1, 3)
    ref = _exact_brdf_quadrature(surface, xi, lam, mu, rows=200)
    err = lambda v: float(((v - ref).norm(dim=-1) / ref.norm(dim=-1)).max())  # noqa: E731
    fine = shading.shade(surface, xi, lam, mu, quality="default")
    monkeypatch.setattr(shading, "EXACT_FINE_RATIO", 0.0)
    coarse = shading.shade(surface, xi, lam, mu, quality="default")
    assert err(fine) < 0.01
    assert err(coarse) > 3 * err(fine)


def test_slice_following_nodes_reach_the_tail():
    """Under a uniform light the slice-following nodes give the directional albedo, which
    brute-force quadrature of the exact BRDF fixes: at views 30–80° within 0.5 % at α 0.1 and
    1.2 % at α 0.4–0.8 with the renderer's 8 × 8 nodes, 0.05 % with 64 × 64. Midpoints uniform
    in u₁ stop short of the GGX tail near the stretched horizon, where ωi dips below the
    surface, and overcount the albedo by 1.2–1.8 % at α 0.1."""
    views = torch.tensor([30.0, 60.0, 80.0], dtype=F64).deg2rad()
    alphas = torch.tensor([0.1, 0.4, 0.8], dtype=F64)
    v, a = (t.flatten() for t in torch.meshgrid(views, alphas, indexing="ij"))
    n = torch.tensor([0.0, 1.0, 0.0], dtype=F64).expand(len(v), 3)
    wo = torch.stack([v.sin(), v.cos(), torch.zeros_like(v)], -1)
    surface = shading.Surface(n, wo, torch.zeros(len(v), 1, dtype=F64), torch.ones(len(v), 1, dtype=F64), a)
    xi, lam = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), torch.tensor([1e-9], dtype=F64)
    ref = _exact_brdf_quadrature(surface, xi, lam, torch.ones(1, 3, dtype=F64), rows=400)[:, 0]
    err = lambda side: ((shading._slice_specular(n, wo, a, xi, lam, side)[:, 0] - ref).abs() / ref)  # noqa: E731
    assert float(err(shading.SLICE_SIDE)[a == 0.1].max()) < 5e-3
    assert float(err(shading.SLICE_SIDE).max()) < 1.2e-2
    assert float(err(64).max()) < 5e-4


def test_broad_lobes_at_oblique_views_take_slice_following_nodes():
    """70° views at α 0.1 under a sky of level-0–2 grid lobes (all broader than, or about as
    sharp as, the slice): the isotropic SG lobes miss the squeezed, horizon-clipped slice; the
    `oblique_cos` route (slice-following nodes, `high` preset) matches brute-force quadrature."""
    from relight.lighting import fit

    g = torch.Generator().manual_seed(6)
    n = torch.tensor([[0.0, 1.0, 0.0]] * 2, dtype=F64)
    wo = normalize(torch.tensor([[0.9397, 0.3420, 0.0], [0.0, 0.3420, 0.9397]], dtype=F64))  # 70° views
    surface = shading.Surface(n, wo, torch.zeros(2, 1, dtype=F64), torch.ones(2, 1, dtype=F64), torch.tensor([0.1, 0.2], dtype=F64))
    parts = [fit.level_lobes(level) for level in range(3)]
    xi, lam = torch.cat([a for a, _ in parts]), torch.cat([s for _, s in parts])
    mu = torch.rand(len(lam), 1, dtype=F64, generator=g).expand(-1, 3)
    ref = _exact_brdf_quadrature(surface, xi, lam, mu, rows=200)
    err = lambda v: float(((v - ref).norm(dim=-1) / ref.norm(dim=-1)).max())  # noqa: E731
    oblique = shading.shade(surface, xi, lam, mu, quality=dataclasses.replace(shading.PRESETS["default"], oblique_cos=0.9))
    plain = shading.shade(surface, xi, lam, mu, quality="default")
    assert err(oblique) < 0.01
    assert err(plain) > 3 * err(oblique)


def _raise_on_host_sync(monkeypatch):
    def synced(*_, **__):
        raise AssertionError("host sync")

    for name in ("__bool__", "item", "__float__", "__int__", "tolist", "numpy"):
        monkeypatch.setattr(torch.Tensor, name, synced)


@pytest.mark.parametrize("preset", ["draft", "high"])
def test_evaluate_on_a_plan_does_no_host_sync(monkeypatch, preset):
    """The per-step path (materials change, the plan stays): `evaluate(..., validate=False)`
    never reads a tensor back on the host; the α check is at the boundary (`plan`, or
    `evaluate`'s default), where a bad α is a ValueError."""
    surface, (xi, lam, _) = _points(), _light()
    p = shading.plan(surface, xi, lam, quality=preset)
    step = dataclasses.replace(surface, alpha=(surface.alpha * 0.9).requires_grad_(True))
    with monkeypatch.context() as m:
        _raise_on_host_sync(m)
        transfer = shading.evaluate(p, step, xi, lam, packed=False, validate=False)
        with pytest.raises(AssertionError, match="host sync"):
            shading.evaluate(p, step, xi, lam, packed=False)
    expected = shading.evaluate(p, step, xi, lam, packed=False)
    torch.testing.assert_close(shading.dense(transfer)[1], shading.dense(expected)[1])
    bad = dataclasses.replace(surface, alpha=torch.full_like(surface.alpha, 2.0))
    with pytest.raises(ValueError, match="ggx.alpha: values must lie in"):
        shading.evaluate(p, bad, xi, lam)
    with pytest.raises(ValueError, match="ggx.alpha: values must lie in"):
        shading.plan(bad, xi, lam)
