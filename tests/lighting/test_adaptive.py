"""Adaptive SRBF lights: budget, tolerance, where the lobes go, halo capture, free lobes."""

from __future__ import annotations

import math

import pytest
import torch

from relight.lighting import adaptive, envmap, fit
from relight.sphere import healpix, sg
from relight.sphere.directions import normalize

F64 = torch.float64


def _lobe_map(h, w, axes, lam, amps, base=(0.05, 0.05, 0.05)):
    dirs = envmap.directions(h, w).to(F64)
    out = torch.tensor(base, dtype=F64).expand(h, w, 3).clone()
    for a, l, m in zip(axes, lam, amps):
        out += torch.exp(l * (dirs @ normalize(a) - 1.0))[..., None] * m
    return out


BRIGHT = normalize(torch.tensor([0.6, 0.5, -0.62], dtype=F64))


def _bright_spot_map(h=64, w=128):
    # a narrow bright lobe (finer than level 2) on a dim sky
    return _lobe_map(h, w, [BRIGHT], torch.tensor([400.0], dtype=F64), [torch.tensor([3.0, 2.5, 2.0], dtype=F64)])


def test_budget_is_kept_and_lobes_go_where_the_residual_is():
    image = _bright_spot_map()
    light = adaptive.fit_adaptive(image, budget=400, peaks="off", start_level=1, max_level=4, coarse=True)
    assert len(light) <= 400 and light.meta["stopped"] == "budget"
    assert (light.amplitudes >= 0).all()
    finest = light.sharpness > 1500.0  # level 4: λ ≈ 1963
    assert int(finest.sum()) > 0
    angle = torch.acos((light.axes[finest] @ BRIGHT).clamp(-1, 1))
    # the finest lobes cluster around the bright spot (a random placement would put the
    # median at ~90°; the spot's lobe has a 1/e half-width of 0.07 rad)
    assert float(angle.median()) < 0.2
    # with 400 lobes, the error of the fixed grid with 1020 (levels 0–3), and half that of
    # the fixed grid with 252 (levels 0–2)
    ref = fit.metric_grid(image, 128)

    def error(l):
        return fit.errors(ref, fit.render_map(l, *ref.shape[:2]), n_directions=64)["glossy_rel_err_0.1"]

    e_adapt = error(light)
    assert e_adapt < 1.25 * error(fit.fit(image, levels=4, peaks="off"))
    assert e_adapt < 0.5 * error(fit.fit(image, levels=3, peaks="off"))


def test_a_smooth_map_stops_early_on_the_tolerance():
    dirs = envmap.directions(32, 64).to(F64)
    smooth = (1.0 + 0.3 * dirs[..., 1:2]).expand(32, 64, 3).clone()
    # positive lobes on a grid ripple at its spacing: ~18 % relative L2 at levels 0–1
    light = adaptive.fit_adaptive(smooth, budget=1000, tolerance=0.2, peaks="off", start_level=1, max_level=3, coarse=True)
    assert light.meta["stopped"] == "tolerance" and light.meta["residual"] <= 0.2
    assert len(light) == 60
    detailed = adaptive.fit_adaptive(
        _bright_spot_map(32, 64), budget=1000, tolerance=0.2, peaks="off", start_level=1, max_level=3, coarse=True)
    assert len(detailed) > 60


def test_full_refinement_reproduces_the_fixed_grid_fit():
    torch.manual_seed(0)
    image = _bright_spot_map() + 0.2 * torch.rand(64, 128, 3, dtype=F64)
    light = adaptive.fit_adaptive(image, budget=252, peaks="off", start_level=1, max_level=2, coarse=True)
    assert light.meta["lobes_per_level"] == {"0": 12, "1": 48, "2": 192}
    fixed = fit.fit(image, levels=3, peaks="off")
    ref = fit.metric_grid(image)
    a = fit.render_map(light, *ref.shape[:2])
    b = fit.render_map(fixed, *ref.shape[:2])
    err = fit.errors(b, a, n_directions=64)
    assert err["irradiance_rel_err"] < 2e-3 and err["glossy_rel_err_0.3"] < 5e-3


def test_halo_capture_puts_fine_lobes_around_a_peak():
    h, w = 128, 256
    sun = normalize(torch.tensor([0.3, 0.8, 0.5], dtype=F64))
    image = _lobe_map(h, w, [sun], torch.tensor([150.0], dtype=F64), [torch.tensor([2.0, 2.0, 2.0], dtype=F64)])
    # a compact sun on top of its glow
    dirs = envmap.directions(h, w)
    image[(dirs @ sun) > math.cos(0.012)] += 5e4
    light = adaptive.fit_adaptive(image, budget=400, peaks="on", halo=True, start_level=1, max_level=4, coarse=True)
    assert len(light.meta["peaks"]) == 1
    level4 = light.sharpness[: light.meta["grid_lobes"]] > 1000  # level 4: λ ≈ 1963
    assert int(level4.sum()) >= 9  # the peak's cell and its 8 neighbours at least
    near = torch.acos((light.axes[: light.meta["grid_lobes"]][level4] @ sun).clamp(-1, 1))
    assert float(near.min()) < healpix.angular_spacing(16)


def test_budget_below_the_start_levels_is_refused():
    with pytest.raises(ValueError, match="budget"):
        adaptive.fit_adaptive(_bright_spot_map(32, 64), budget=50, peaks="off", start_level=1, coarse=True)
    with pytest.raises(ValueError, match="budget"):
        adaptive.fit_adaptive(_bright_spot_map(32, 64), budget=150, peaks="off", start_level=2)


# --- free lobes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("lam", [1e-6, 1e-2, 3.0, 5e3, 1e7])
def test_gram_stable_values_and_gradients_are_finite_and_exact(lam):
    axes = normalize(torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1e-9, 0.0]], dtype=F64))
    lams = torch.tensor([lam, lam, lam, 2 * lam], dtype=F64)
    v = axes.clone().requires_grad_(True)
    log_l = lams.log().clone().requires_grad_(True)
    got = adaptive.gram_stable(v / v.norm(dim=-1, keepdim=True), log_l.exp(), axes, lams)
    ref = sg.inner_product(axes[:, None], lams[:, None], torch.ones((), dtype=F64), axes[None], lams[None], torch.ones((), dtype=F64))
    torch.testing.assert_close(got.detach(), ref, rtol=1e-10, atol=1e-300)
    got.sum().backward()
    assert torch.isfinite(v.grad).all() and torch.isfinite(log_l.grad).all()


def test_gram_stable_gradient_matches_finite_differences():
    torch.manual_seed(1)
    axes = normalize(torch.randn(4, 3, dtype=F64)).requires_grad_(True)
    lam = torch.tensor([0.5, 20.0, 300.0, 4e3], dtype=F64).requires_grad_(True)
    torch.autograd.gradcheck(lambda a, l: adaptive.gram_stable(a, l, a, l), (axes, lam), eps=1e-7, atol=1e-5, rtol=1e-4)


def test_free_lobes_move_towards_off_grid_truth_and_lower_the_objective():
    h, w = 64, 128
    truth_axes = normalize(torch.tensor([[0.31, 0.72, 0.2], [-0.5, 0.1, 0.7]], dtype=F64))
    image = _lobe_map(h, w, truth_axes, torch.tensor([60.0, 25.0], dtype=F64),
                      [torch.tensor([1.0, 0.8, 0.6], dtype=F64), torch.tensor([0.5, 0.6, 0.9], dtype=F64)], base=(0.0, 0.0, 0.0))
    base = adaptive.fit_adaptive(image, budget=60, peaks="off", start_level=1, max_level=1, coarse=True)
    free = adaptive.refine_free(base, image, steps=40, lr=0.03, grid_rows=64, spectral_weight=0.0)
    first, last = free.meta["objective"]
    assert last < first
    assert (free.amplitudes >= 0).all() and torch.isfinite(free.axes).all() and torch.isfinite(free.sharpness).all()
    ref = fit.metric_grid(image)
    e_base = fit.errors(ref, fit.render_map(base, *ref.shape[:2]), n_directions=64)
    e_free = fit.errors(ref, fit.render_map(free, *ref.shape[:2]), n_directions=64)
    assert e_free["glossy_rel_err_0.1"] < e_base["glossy_rel_err_0.1"]
    assert adaptive.stored_floats(free) == 6 * len(free)


def test_stored_floats_counts_grid_and_peak_lobes():
    light = fit.Light(torch.zeros(5, 3, dtype=F64), torch.ones(5, dtype=F64), torch.zeros(5, 3, dtype=F64), {"grid_lobes": 4})
    assert adaptive.stored_floats(light) == 3 * 4 + 6


def test_a_halo_cell_does_not_close_its_parent_to_refinement():
    tree = adaptive._Tree(1, fit.SHARPNESS_C)
    tree.add_cell(3, 4 * (4 * 5) + 1, budget=1000)  # a level-3 cell: adds its level-2 parent
    parent = tree.members[(2, 4 * 5)]
    assert not tree.has_children[parent]  # 1 of 4 children present: still a leaf
    tree.refine(parent, budget=1000)
    assert tree.has_children[parent] and all((3, c) in tree.members for c in range(80, 84))
    assert len(tree) == 60 + 1 + 4


def test_peaks_beyond_the_budget_are_left_out_brightest_kept():
    image = torch.full((64, 128, 3), 0.5, dtype=F64)
    image[20, 40] = 1e6
    image[44, 90] = 3e5
    light = adaptive.fit_adaptive(image, budget=61, peaks="on", start_level=1, max_level=2, coarse=True)
    assert len(light) == 61 and len(light.meta["peaks"]) == 1
    assert light.meta["peaks"][0]["energy"][0] == pytest.approx(
        max(p.energy[0] for p in fit.detect_peaks(image, "on")[0]).item(), rel=1e-12)


# --- the base level (one complete fine level chosen from the budget) -----------------------------


def _random_lobes_map(h, w, n, lam, seed, base=0.05):
    g = torch.Generator().manual_seed(seed)
    axes = normalize(torch.randn(n, 3, generator=g, dtype=F64))
    amps = torch.rand(n, 3, generator=g, dtype=F64)
    dirs = envmap.directions(h, w).to(F64)
    return torch.exp(lam * (dirs @ axes.T - 1.0)) @ amps + base


@pytest.mark.parametrize("budget", [12, 47, 64, 100, 256, 1000, 1024, 3000, 4096, 50000])
def test_base_level_is_the_finest_complete_level_within_its_share(budget):
    level = adaptive.base_level(budget)
    assert level == 0 or 12 * 4**level <= adaptive.BASE_FRACTION * budget
    assert 12 * 4 ** (level + 1) > adaptive.BASE_FRACTION * budget


def test_default_fit_starts_from_the_base_level_and_refines_one_level():
    image = _random_lobes_map(64, 128, 100, 150.0, seed=3)
    light = adaptive.fit_adaptive(image, budget=64, peaks="off")
    # level 1 complete (48 ≤ 0.75 · 64), the rest of the budget one level finer, nothing coarser
    assert light.meta["lobes_per_level"] == {"1": 48, "2": 16}
    assert light.meta["start_level"] == 1 and light.meta["max_level"] == 2 and not light.meta["coarse"]
    assert (light.amplitudes >= 0).all()


def test_base_level_beats_coarse_levels_at_equal_lobes_on_detail_everywhere():
    # detail finer than level 1 all over the sphere: the coarse scheme spends 12 of its 64
    # lobes on level 0 and has 4 left for level 2; the base-level fit puts 16 there
    image = _random_lobes_map(64, 128, 100, 150.0, seed=3)
    ref = fit.metric_grid(image)

    def error(light):
        return fit.errors(ref, fit.render_map(light, *ref.shape[:2]), n_directions=64)

    base = error(adaptive.fit_adaptive(image, budget=64, peaks="off"))
    coarse = error(adaptive.fit_adaptive(image, budget=64, peaks="off", start_level=1, max_level=2, coarse=True))
    assert base["glossy_rel_err_0.1"] < coarse["glossy_rel_err_0.1"]
    assert base["glossy_rel_err_0.3"] < coarse["glossy_rel_err_0.3"]


def test_a_light_on_the_base_level_grid_is_recovered():
    # the map is exactly a non-negative sum of level-2 lobes (a third of them off): the fit's
    # objective (blurred L2 + spectral term) has its minimum there
    axes, lam = adaptive._Tree(2, fit.SHARPNESS_C, coarse=False).lobes()
    g = torch.Generator().manual_seed(3)
    amps = torch.rand(192, 3, generator=g, dtype=F64) * (torch.rand(192, 1, generator=g, dtype=F64) > 0.3)
    dirs = envmap.directions(64, 128).to(F64)
    image = torch.exp(lam * (dirs @ axes.T - 1.0)) @ amps
    light = adaptive.fit_adaptive(image, budget=192, peaks="off", start_level=2)
    assert light.meta["lobes_per_level"] == {"2": 192}
    torch.testing.assert_close(light.axes, axes)
    assert float((light.amplitudes - amps).abs().max()) < 0.01 * float(amps.max())
    assert (light.amplitudes >= 0).all()


def test_stiff_maps_give_finite_non_negative_lights_and_free_lobe_gradients():
    # a black hemisphere, a one-pixel source 1e7 brighter than the sky (huge sharpness) and a
    # nearly constant glow (tiny sharpness): the base-level fit and the free lobes stay finite
    h, w = 64, 128
    dirs = envmap.directions(h, w).to(F64)
    image = (0.02 * (1.0 + 1e-3 * dirs[..., :1])).expand(h, w, 3).clone()
    image[dirs[..., 1] < 0] = 0.0
    image[10, 30] = 2e5
    light = adaptive.fit_adaptive(image, budget=80, peaks="on")
    assert len(light.meta["peaks"]) == 1 and light.sharpness[-1] > 1e3  # one pixel of ~1e-3 sr
    assert torch.isfinite(light.amplitudes).all() and (light.amplitudes >= 0).all()
    energy = (image * envmap.solid_angles(h, w)[..., None]).sum((0, 1))
    carried = sg.integral(light.sharpness[:, None], light.amplitudes).sum(0)
    torch.testing.assert_close(carried, energy, rtol=1e-6, atol=0.0)
    free = adaptive.refine_free(light, image, steps=3, grid_rows=32)
    assert torch.isfinite(free.axes).all() and torch.isfinite(free.sharpness).all()
    assert (free.amplitudes >= 0).all() and all(math.isfinite(v) for v in free.meta["objective"])
    # the variable-projection gradient itself, at huge and tiny sharpness
    for scale in (1e-6, 1e6):
        v = light.axes[:20].clone().requires_grad_(True)
        log_l = (light.sharpness[:20] * scale).log().clone().requires_grad_(True)
        normal, rhs = adaptive._free_objective_parts(
            v / v.norm(dim=-1, keepdim=True), log_l.exp(), 100.0, 16, 32,
            torch.rand(512, 3, dtype=F64), None, 0.0, 8)
        a = torch.rand(20, 3, dtype=F64)
        (0.5 * (a * (normal @ a)).sum() - (a * rhs).sum()).backward()
        assert torch.isfinite(v.grad).all() and torch.isfinite(log_l.grad).all()
