"""method="shared": every lobe of a point from one set of rays, against closed forms and rays."""


import pytest
import torch

from relight.visibility import Occluder, lobe_visibility, shared
from tests.visibility.test_lobes import CAP_AXIS, _exact_visibility, _lobes


@pytest.fixture(scope="module")
def scene(ball):
    axes, lams = _lobes()
    exact = torch.tensor([_exact_visibility(a, l) for a, l in zip(axes, lams)], dtype=torch.float64)
    return Occluder.from_mesh(ball), torch.tensor(axes).float(), torch.tensor(lams).float(), exact


def _points(count):
    return torch.zeros(count, 3), torch.tensor([[0.0, 1.0, 0.0]]).expand(count, 3)


@pytest.mark.parametrize("ray_nside, sharp_rays, mae, worst", [(16, 0, 0.02, 0.3), (32, 0, 0.01, 0.15), (8, 16, 0.04, 0.5)])
def test_shared_matches_the_closed_form(scene, ray_nside, sharp_rays, mae, worst):
    """One point seen 32 times (independent jittered grids): error per pair and bias of the mean.
    Measured: nside 16 MAE 0.013, worst 0.24; nside 32 0.006, 0.08 (bias ≤ 0.01 both)."""
    occluder, xi, lam, exact = scene
    p, n = _points(32)
    v = lobe_visibility(occluder, p, n, xi, lam, "shared", ray_nside=ray_nside, sharp_rays=sharp_rays).double()
    assert v.shape == (32, len(xi)) and v.dtype == torch.float64
    assert torch.all((v >= 0) & (v <= 1))
    e = v - exact
    assert e.abs().mean() < mae and e.abs().max() < worst
    assert e.mean(0).abs().max() < max(mae, 0.02)  # no systematic error per lobe


def test_shared_is_deterministic_and_culls_like_the_others(scene):
    occluder, xi, lam, _ = scene
    p = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    n = torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3)
    xi = torch.cat([torch.tensor([[0.0, -1.0, 0.0]]), xi])
    lam = torch.cat([torch.tensor([100.0]), lam])
    a = lobe_visibility(occluder, p, n, xi, lam, "shared", seed=3)
    b = lobe_visibility(occluder, p, n, xi, lam, "shared", seed=3)
    assert torch.equal(a, b) and torch.equal(a[:, 0], torch.ones(2))


def test_sharp_lobes_get_their_own_rays(scene):
    """λ = 1e4 and 1e7 lobes (far sharper than any grid) into the ball and beside it."""
    occluder = scene[0]
    p, n = _points(4)
    into = torch.tensor(CAP_AXIS).float()
    clear = torch.tensor([-0.6, 0.8, 0.0])
    xi = torch.stack([into, clear, into, clear])
    lam = torch.tensor([1e4, 1e4, 1e7, 1e7])
    assert bool(shared.is_sharp(lam, shared.DEFAULT_RAY_NSIDE).all())
    for sharp_rays in (0, 8):
        v = lobe_visibility(occluder, p, n, xi, lam, "shared", sharp_rays=sharp_rays)
        assert torch.all(v[:, [0, 2]] < 0.01) and torch.all(v[:, [1, 3]] > 0.99), sharp_rays


def test_brdf_lobe_weights_the_grid(scene):
    """As test_lobes' BRDF check: a sharp BRDF lobe selects its own direction; a broad one
    (λ_B = 3) gives the grid's product with the light lobe, ≈ the rays' answer."""
    occluder = scene[0]
    p, n = _points(16)
    into = torch.tensor(CAP_AXIS).float()[None].expand(16, 3)
    clear = torch.tensor([[-0.6, 0.8, 0.0]]).expand(16, 3)
    xi, lam = torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([2.0])
    v_ball = lobe_visibility(occluder, p, n, xi, lam, "shared", brdf_xi=into, brdf_lam=1e4)
    v_clear = lobe_visibility(occluder, p, n, xi, lam, "shared", brdf_xi=clear, brdf_lam=1e4)
    assert torch.all(v_ball < 0.05) and torch.all(v_clear > 0.95)
    broad = lobe_visibility(occluder, p, n, xi, lam, "shared", brdf_xi=into, brdf_lam=3.0).mean()
    rays = lobe_visibility(occluder, p, n, xi, lam, "rays", rays=2048, brdf_xi=into, brdf_lam=3.0).mean()
    assert abs(float(broad - rays)) < 0.02 and 0.2 < float(rays) < 0.9


def test_points_on_a_closed_surface_see_nothing_of_their_own_side(ball):
    """Points on the ball's surface with its outward normals: nothing of the ball is above a
    point's horizon (convex), so every lobe is fully visible; with inward normals, none is."""
    occluder = Occluder.from_mesh(ball)
    pts = torch.tensor(ball.vertices[::97]).float()
    normals = torch.tensor(ball.vertex_normals[::97]).float()
    xi = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    lam = torch.tensor([1.0, 50.0, 500.0])
    out = lobe_visibility(occluder, pts, normals, xi, lam, "shared")
    assert torch.all(out > 0.99)
    inside = lobe_visibility(occluder, pts, -normals, xi, lam, "shared")
    traced = inside < 1.0
    assert traced.float().mean() > 0.5 and torch.all(inside[traced] < 0.01)


def test_grazing_normals_and_horizon_lobes_agree_with_rays(scene):
    """Normals within 1e-6 of the lobes' great circle, lobes on the horizon (half above it):
    finite, in [0, 1], and within noise of the per-lobe ray reference."""
    occluder = scene[0]
    p = torch.zeros(8, 3)
    n = torch.nn.functional.normalize(torch.tensor([[0.0, 1.0, 1e-6], [1e-6, 1.0, 0.0]]).repeat(4, 1), dim=-1)
    xi = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [1.0, 1e-4, 0.0]])
    xi = torch.cat([xi, torch.tensor(CAP_AXIS).float()[None]])
    lam = torch.tensor([30.0, 300.0, 5.0, 1e5, 60.0])
    v = lobe_visibility(occluder, p, n, xi, lam, "shared", ray_nside=16, sharp_rays=64)
    ref = lobe_visibility(occluder, p, n, xi, lam, "rays", rays=4096)
    assert torch.all(torch.isfinite(v)) and torch.all((v >= 0) & (v <= 1))
    assert (v - ref).abs().mean() < 0.05


def test_footprints_cover_every_lobe():
    """Each lobe reads a level no finer than the rays; each footprint row is non-empty, even for
    λ = 1e-6 (uniform) and λ = 1e7 (one pixel)."""
    xi = torch.nn.functional.normalize(torch.randn(40, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    lam = torch.logspace(-6, 7, 40)
    prints = shared.Footprints.build(xi, lam, 16)
    seen = torch.cat([level.lobes for level in prints.levels])
    assert sorted(seen.tolist()) == list(range(40))
    for level in prints.levels:
        w = torch.from_numpy(level.weights.toarray())
        assert level.nside <= 16 and w.shape == (len(level.lobes), 12 * level.nside**2)
        assert torch.all(w.amax(1) == 1.0) and torch.all(torch.isfinite(w))
    assert prints.levels[0].nside == 1  # λ = 1e-6 is read on the 12 base pixels


def test_cull_thresholds_match_the_hemisphere_mask():
    from relight.visibility import culling

    generator = torch.Generator().manual_seed(0)
    lam = torch.logspace(-6, 7, 200)
    xi = torch.nn.functional.normalize(torch.randn(200, 3, generator=generator), dim=-1)
    n = torch.nn.functional.normalize(torch.randn(500, 3, generator=generator), dim=-1)
    n[0] = 0.0
    expected = culling.hemisphere_mask(n, xi, lam)
    assert torch.equal(shared.hemisphere_keep(n, xi, shared.cull_cosines(lam)), expected)


def test_bad_arguments_are_value_errors(scene):
    occluder, xi, lam, _ = scene
    p, n = _points(1)
    with pytest.raises(ValueError, match="ray_nside"):
        lobe_visibility(occluder, p, n, xi, lam, "shared", ray_nside=12)
    with pytest.raises(ValueError, match="sharpness"):
        lobe_visibility(occluder, p, n, xi, torch.zeros_like(lam), "shared")
    with pytest.raises(ValueError, match="sharp_rays"):
        lobe_visibility(occluder, p, n, xi, lam, "shared", sharp_rays=-1)
