import math

import numpy as np
import pytest
import torch

from relight.sphere import quadrature
from relight.visibility import Occluder, lobe_visibility

CAP_AXIS = np.array([1.0, 2.0, 0.0]) / math.sqrt(5.0)
CAP_HALF_ANGLE = math.asin(0.3 / math.sqrt(0.45))


def _cap_integral(lam: float, cos_axis: float, cos_alpha: float) -> float:
    """∫ over the cap {ω·c ≥ cos α} of e^{λ(ω·ξ − 1)}, c·ξ = cos_axis, float64 quadrature
    (azimuth done analytically with a scaled Bessel I0, as quadrature.sg_hemisphere_reference)."""
    from scipy import integrate, special

    s = math.sqrt(max(0.0, 1.0 - cos_axis**2))

    def f(z):
        x = lam * s * math.sqrt(max(0.0, 1.0 - z * z))
        return math.exp(lam * (cos_axis * z - 1.0) + x) * special.i0e(x)

    return 2 * math.pi * integrate.quad(f, cos_alpha, 1.0, limit=400, epsrel=1e-12)[0]


def _exact_visibility(xi: np.ndarray, lam: float) -> float:
    """Visible fraction, from the origin with normal +Y, of a lobe behind the ball fixture."""
    hemi = quadrature.sg_hemisphere_reference(lam, float(xi[1]), cosine_weighted=False)
    return 1.0 - _cap_integral(lam, float(xi @ CAP_AXIS), math.cos(CAP_HALF_ANGLE)) / hemi


def _lobes():
    rng = np.random.default_rng(3)
    axes, lams = [], []
    for lam in (4.0, 16.0, 60.0, 250.0):
        for _ in range(3):
            # Axes scattered around the ball, all above the horizon.
            a = CAP_AXIS + rng.normal(size=3) * 0.35
            a[1] = abs(a[1]) + 0.2
            axes.append(a / np.linalg.norm(a))
            lams.append(lam)
    return np.array(axes), np.array(lams)


@pytest.fixture(scope="module")
def scene(ball):
    axes, lams = _lobes()
    exact = torch.tensor([_exact_visibility(a, l) for a, l in zip(axes, lams)], dtype=torch.float64)
    return Occluder.from_mesh(ball, resolution=64), axes, lams, exact


def _run(scene, method, **options):
    occluder, axes, lams, _ = scene
    p, n = torch.zeros(1, 3), torch.tensor([[0.0, 1.0, 0.0]])
    return lobe_visibility(occluder, p, n, torch.tensor(axes).float(), torch.tensor(lams).float(), method, **options)[0]


def test_rays_match_the_closed_form(scene):
    exact = scene[3]
    assert exact.min() < 0.5 < exact.max()  # the scene has real shadows
    v = _run(scene, "rays", rays=4096).double()
    # Randomly shifted lattice: unbiased; the icosphere is within 0.2 % of the sphere's radius.
    assert torch.allclose(v, exact, atol=0.02)
    assert (v - exact).abs().mean() < 0.006


def test_cones_match_the_closed_form(scene):
    exact = scene[3]
    v = _run(scene, "cones", nside=4).double()
    assert torch.all((v >= 0) & (v <= 1))
    # Measured at 64³, nside 4: mean 0.058, worst 0.28 (a λ = 250 lobe on the ball's rim);
    # nside 8 measured 0.078 here (the coarse grid of this test), 0.047 on the bunny at 128³.
    assert (v - exact).abs().mean() < 0.07
    assert (v - exact).abs().max() < 0.35


def test_ray_reference_converges_at_least_as_monte_carlo(ball):
    """RMSE over independent shifts falls at least as N^-1/2 (a stratified lattice: faster)."""
    occluder = Occluder.from_mesh(ball)
    xi = torch.tensor(CAP_AXIS + [0.1, 0.0, 0.2]).float()[None]
    xi = xi / xi.norm()
    lam = torch.tensor([20.0])
    exact = _exact_visibility(xi[0].double().numpy(), 20.0)
    p, n = torch.zeros(48, 3), torch.tensor([[0.0, 1.0, 0.0]]).expand(48, 3)
    rmse = []
    for rays in (16, 256):
        v = lobe_visibility(occluder, p, n, xi, lam, "rays", rays=rays, seed=rays)[:, 0].double()
        rmse.append(float(((v - exact) ** 2).mean().sqrt()))
        assert abs(float(v.mean()) - exact) < 4 * rmse[-1] / math.sqrt(48) + 2e-3  # unbiased
    assert rmse[1] < rmse[0] / 4 * 1.3  # 16× the rays: at least 4× smaller


def test_degenerate_inputs_stay_finite_in_unit_interval(sheet):
    """Points on a zero-thickness sheet (both sides, at its edge, beyond its corner), zero and
    NaN normals, lobes from λ = 1e-6 to 1e7 and below the horizon."""
    occluder = Occluder.from_mesh(sheet, resolution=32)
    points = torch.tensor([[0.0, 0.5, 0.0], [0.0, 0.5, 0.0], [1.0, 0.5, 0.3], [1.0, 0.5, 1.0],
                           [0.2, 0.0, 0.1], [0.2, 0.0, 0.1], [0.0, 0.5, 0.0]])  # fmt: skip
    normals = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0],
                            [0.0, 0.0, 0.0], [float("nan"), 1.0, 0.0], [1e-30, 1e-30, 0.0]])  # fmt: skip
    axes = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.0, 1.0, 0.0]])
    lams = torch.tensor([1e-6, 5.0, 30.0, 1e7, 300.0])
    for method in ("cones", "rays", "shared"):
        v = lobe_visibility(occluder, points, normals, axes, lams, method, rays=64, sharp_rays=16)
        assert v.shape == (7, 5) and v.dtype == torch.float32
        assert torch.all(torch.isfinite(v)) and torch.all((v >= 0) & (v <= 1)), method
        # Under the sheet, looking up: blocked; above it, looking up: free.
        # Uniform lobe with no horizon under the sheet: it hides 3.7 sr of 4π (visible 0.71).
        assert 0.6 < v[4, 0] < 0.9 and v[4, 4] < 0.2 and v[0, 4] > 0.9, method  # cones: 0.13 leaks
        assert v[1, 1] > 0.9, method  # below-sheet side, lobe pointing down: nothing there


def test_culled_lobes_are_one_and_chunking_does_not_change_results(scene):
    occluder = scene[0]
    p = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    n = torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3)
    xi = torch.tensor(np.concatenate([[[0.0, -1.0, 0.0]], scene[1]])).float()
    lam = torch.tensor([100.0, *scene[2]]).float()
    whole = lobe_visibility(occluder, p, n, xi, lam)
    assert torch.equal(whole[:, 0], torch.ones(2))  # entirely below the horizon
    pieces = lobe_visibility(occluder, p, n, xi, lam, max_cones=1)
    assert torch.allclose(whole, pieces, atol=1e-6)


def test_brdf_lobe_selects_and_culls(scene):
    """A very sharp BRDF lobe turns the weighting lobe into itself: the visibility is that of a
    sharp lobe along the BRDF axis; a BRDF lobe far from a light lobe culls it (→ 1)."""
    occluder = scene[0]
    p, n = torch.zeros(1, 3), torch.tensor([[0.0, 1.0, 0.0]])
    into_ball = torch.tensor(CAP_AXIS).float()[None]
    clear = torch.tensor([[-0.6, 0.8, 0.0]])
    wide = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]), torch.tensor([2.0, 2.0])
    v_ball = lobe_visibility(occluder, p, n, wide[0][:1], wide[1][:1], "rays", rays=2048, brdf_xi=into_ball, brdf_lam=1e4)
    v_clear = lobe_visibility(occluder, p, n, wide[0][:1], wide[1][:1], "rays", rays=2048, brdf_xi=clear, brdf_lam=1e4)
    assert v_ball.item() < 0.02 and v_clear.item() > 0.98
    far = lobe_visibility(occluder, p, n, into_ball, torch.tensor([1e4]), brdf_xi=clear, brdf_lam=1e4)
    assert far.item() == 1.0
    cones = lobe_visibility(occluder, p, n, wide[0][:1], wide[1][:1], brdf_xi=into_ball, brdf_lam=1e4)
    assert cones.item() < 0.1


def test_is_unoccluded_on_a_convex_ball_but_not_under_it(ball):
    occluder = Occluder.from_mesh(ball)
    pts = torch.tensor(ball.vertices[::50]).float()
    report = occluder.is_unoccluded(pts, torch.tensor(ball.vertex_normals[::50]).float())
    assert report and report.occluded_fraction == 0.0 and "skipped" in report.message
    below = occluder.is_unoccluded(torch.zeros(4, 3), torch.tensor([[0.0, 1.0, 0.0]]).expand(4, 3))
    assert not below and below.occluded_fraction > 0.05


def test_bad_arguments():
    import trimesh

    with pytest.raises(ValueError, match="power of two"):
        Occluder.from_mesh(trimesh.creation.box(), resolution=100)
    occluder = Occluder.from_mesh(trimesh.creation.box())
    with pytest.raises(ValueError, match="method"):
        lobe_visibility(occluder, torch.zeros(1, 3), torch.ones(1, 3), torch.ones(1, 3), torch.ones(1), "magic")
    with pytest.raises(ValueError, match="finite"):
        lobe_visibility(occluder, torch.full((1, 3), float("nan")), torch.ones(1, 3), torch.ones(1, 3), torch.ones(1))
