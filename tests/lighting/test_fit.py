"""SRBF light fitting: NNLS, recovery of known lobes, peak detection, stiff maps, light.json."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
import scipy.optimize as so
import torch

from relight.errors import UserError
from relight.lighting import envmap, fit
from relight.sphere import healpix, sg
from relight.sphere.directions import normalize

F64 = torch.float64


def _sky(h=128, w=256, value=(0.5, 0.6, 0.8)):
    return torch.tensor(value, dtype=F64).expand(h, w, 3).clone()


def _angle(a, b):
    return math.acos(min(1.0, float(torch.dot(a / a.norm(), b / b.norm()))))


def test_nnls_matches_scipy():
    rng = np.random.default_rng(0)
    axes, lam = fit.level_lobes(1, 2.0)  # a well-conditioned Gram
    one = torch.ones((), dtype=F64)
    from relight.sphere import sg

    A = sg.inner_product(axes[:, None], lam[:, None], one, axes[None], lam[None], one)
    b = torch.from_numpy(rng.normal(size=(48, 2)))
    x = fit.nnls(A, b, iterations=3000)
    L = np.linalg.cholesky(A.numpy())
    for j in range(2):
        ref, _ = so.nnls(L.T, np.linalg.solve(L, b[:, j].numpy()))
        np.testing.assert_allclose(x[:, j].numpy(), ref, atol=1e-6 * np.abs(ref).max())
    assert (x >= 0).all()


def test_fit_recovers_a_map_made_of_grid_lobes():
    torch.manual_seed(0)
    axes, lam = fit.level_lobes(1, fit.SHARPNESS_C)
    amplitudes = torch.rand(len(axes), 3, dtype=F64) * (torch.rand(len(axes), 1, dtype=F64) > 0.5)
    truth = fit.Light(axes, lam, amplitudes)
    image = fit.render(truth, 64, 128)
    # Plain L2: the map is in the span, so the fit reproduces it.
    exact = fit.fit(image, levels=2, peaks="off", blur=None, iterations=3000)
    err = fit.errors(image, fit.render(exact, 64, 128), n_directions=256, alphas=(0.3,))
    assert err["rel_l2"] < 0.01 and err["irradiance_rel_err"] < 0.001
    # The default (blurred) objective trades the finest detail for unbiased integrals: with two
    # levels its kernel is broad and leaves nearly flat directions (measured 0.59 % / 1.4 % at
    # blur 0.25, 0.20 % / 0.43 % at 0.5; converged — 3000 iterations change the third digit).
    light = fit.fit(image, levels=2, peaks="off")
    err = fit.errors(image, fit.render(light, 64, 128), n_directions=256, alphas=(0.3,))
    assert err["irradiance_rel_err"] < 0.01 and err["glossy_rel_err_0.3"] < 0.025


def _sun_map(h, w, axis, radius, radiance, sky=1.0):
    dirs = envmap.directions(h, w)
    cos = dirs @ (axis / axis.norm())
    image = torch.full((h, w, 3), sky, dtype=F64)
    image[cos > math.cos(radius)] = torch.tensor(radiance, dtype=F64)
    return image


@pytest.mark.parametrize("axis", [(0.3, 0.8, -0.5), (-0.9, 0.1, 0.4), (0.05, 0.99, 0.1)])
def test_peak_direction_within_a_pixel_and_energy_within_one_percent(axis):
    h, w = 256, 512
    axis = torch.tensor(axis, dtype=F64)
    radius = math.radians(2.0)
    image = _sun_map(h, w, axis, radius, (4e4, 3e4, 2e4))
    peaks, residual = fit.detect_peaks(image, "auto")
    assert len(peaks) == 1
    peak = peaks[0]
    assert _angle(peak.axis, axis) < math.pi / h
    omega = envmap.solid_angles(h, w)[..., None]
    sun_energy = ((image - 1.0) * omega).sum((0, 1))  # everything above the sky
    torch.testing.assert_close(peak.energy, sun_energy, rtol=0.01, atol=0)
    # The lobe integrates to the energy taken out of the map, exactly.
    from relight.sphere import sg

    lobe = sg.integral(torch.tensor(peak.sharpness, dtype=F64), peak.amplitude)
    torch.testing.assert_close(lobe, ((image - residual) * omega).sum((0, 1)), rtol=1e-10, atol=0)
    assert float(residual.max()) < 1.5  # the sun left the residual


def test_single_pixel_sun_and_seam():
    h, w = 64, 128
    for col in (40, 0, w - 1):
        image = _sky(h, w, (1.0, 1.0, 1.0))
        image[20, col] = 1e7
        light = fit.fit(image, levels=2, peaks="auto")
        assert len(light.meta["peaks"]) == 1, col
        axis = light.axes[-1]
        assert _angle(axis, envmap.directions(h, w)[20, col]) < 1e-6
        assert math.isfinite(float(light.sharpness[-1])) and float(light.sharpness[-1]) > 1e3
        assert torch.isfinite(light.amplitudes).all()
    # Two halves of one sun across the u seam are one peak.
    image = _sky(2 * h, 2 * w, (1.0, 1.0, 1.0))
    image[60, 0] = 1e6
    image[60, -1] = 1e6
    found, residual = fit.detect_peaks(image, "on")
    assert len(found) == 1 and found[0].pixels == 2
    # The ring around it wraps too: the halves drop to the sky's level, the energy is kept.
    assert float(residual[60, 0, 0]) == pytest.approx(1.0) and float(residual[60, -1, 0]) == pytest.approx(1.0)
    omega = envmap.solid_angles(2 * h, 2 * w)[..., None]
    total = float((image * omega).sum())
    assert float((residual * omega).sum() + found[0].energy.sum()) == pytest.approx(total, rel=1e-12)


@pytest.mark.parametrize("spectral_weight", [0.0, fit.SPECTRAL_WEIGHT])
def test_nnls_reaches_the_optimum_on_the_multilevel_gram(spectral_weight):
    """Default iterations reach scipy's optimum, also with the spectral term, whose normal
    matrix (entries of both signs, nearly redundant directions) converges slowest."""
    gram = fit._grid_lobes(3, fit.SHARPNESS_C, 100.0, spectral_weight)[2]
    A = gram.double()
    rng = np.random.default_rng(1)
    b = A @ torch.from_numpy(rng.exponential(size=(len(A), 1))) * torch.from_numpy(
        rng.uniform(0.5, 1.5, size=(len(A), 1))
    )
    x = fit.nnls(A, b)
    L = np.linalg.cholesky(A.numpy() + 1e-12 * np.eye(len(A)))
    ref, _ = so.nnls(L.T, np.linalg.solve(L, b[:, 0].numpy()), maxiter=50 * len(A))
    objective = lambda v: 0.5 * v @ A.numpy() @ v - b[:, 0].numpy() @ v
    assert objective(x[:, 0].numpy()) - objective(ref) < 1e-8 * abs(objective(ref))  # 100 iterations: 3e-6


def test_fit_conserves_energy():
    image = _sun_map(64, 128, torch.tensor([0.3, 0.8, 0.5], dtype=F64), 0.03, 2e3, sky=0.2)
    image[:20] *= 3.0
    light = fit.fit(image, levels=3, peaks="auto")
    assert len(light.meta["peaks"]) == 1
    omega = envmap.solid_angles(64, 128)[..., None]
    carried = sg.integral(light.sharpness[:, None], light.amplitudes).sum(0)
    torch.testing.assert_close(carried, (image * omega).sum((0, 1)), rtol=1e-9, atol=0)
    unscaled = fit.fit(image, levels=3, peaks="auto", conserve_energy=False)
    assert unscaled.meta["energy_scale"] == [1.0, 1.0, 1.0] and light.meta["energy_scale"] != [1.0] * 3


def test_auto_leaves_out_peaks_on_a_smooth_map():
    image = 1.0 + fit.render(fit.Light(*fit.level_lobes(0, 1.0), torch.rand(12, 3, dtype=F64)), 64, 128)
    light = fit.fit(image, levels=2, peaks="auto")
    assert light.meta["peaks"] == [] and "no compact peak" in light.meta["left_out"][0]
    assert len(light) == 60


@pytest.mark.parametrize(
    "case", ["black", "ratio_1e7", "single_pixel_1e30", "tiny_values"]
)
def test_stiff_maps_give_finite_lights_and_errors(case):
    h, w = 64, 128
    image = _sky(h, w, (1.0, 1.0, 1.0))
    if case == "black":
        image.zero_()
    elif case == "ratio_1e7":
        image[10:12, 50:52] = 1e7
    elif case == "single_pixel_1e30":
        image.zero_()
        image[33, 7] = 1e30
    else:
        image *= 1e-30
    for peaks in ("auto", "off"):
        light = fit.fit(image.float(), levels=3, peaks=peaks)
        for t in (light.axes, light.sharpness, light.amplitudes):
            assert torch.isfinite(t).all(), (case, peaks)
        assert (light.amplitudes >= 0).all(), (case, peaks)
        approx = fit.render(light, h, w)
        assert torch.isfinite(approx).all()
        err = fit.errors(image, approx, n_directions=64, alphas=(0.3,))
        assert all(math.isfinite(v) for v in err.values()), (case, peaks, err)


def test_sun_map_peaks_on_beat_off():
    h, w = 128, 256
    image = _sun_map(h, w, torch.tensor([0.4, 0.6, 0.3], dtype=F64), math.radians(1.0), (5e4,) * 3)
    on = fit.fit(image, levels=3, peaks="on")
    off = fit.fit(image, levels=3, peaks="off")
    e_on = fit.errors(image, fit.render(on, h, w), n_directions=256, alphas=(0.1,))
    e_off = fit.errors(image, fit.render(off, h, w), n_directions=256, alphas=(0.1,))
    assert e_on["glossy_rel_err_0.1"] * 2 < e_off["glossy_rel_err_0.1"]
    assert e_on["irradiance_rel_err"] < e_off["irradiance_rel_err"]


def test_rotate_light_matches_rotated_map():
    light = fit.Light(*fit.level_lobes(1, 2.0), torch.rand(48, 3, dtype=F64))
    c, s = math.cos(0.9), math.sin(0.9)
    R = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)
    rotated = fit.render(fit.rotate(light, R), 64, 128)
    expected = envmap.rotate(fit.render(light, 64, 128), R)
    assert float((rotated - expected).abs().max() / rotated.max()) < 0.01


def test_light_json_round_trip_and_errors(tmp_path):
    light = fit.fit(_sky(32, 64), levels=2, peaks="off")
    fit.save(tmp_path / "light.json", light)
    back = fit.load(tmp_path / "light.json")
    torch.testing.assert_close(back.axes, light.axes)
    torch.testing.assert_close(back.amplitudes, light.amplitudes)
    assert back.meta["levels"] == 2
    (tmp_path / "bad.json").write_text('{"lobes": [{"axis": [0, 1, 0]}]}')
    with pytest.raises(UserError, match="bad.json: not a light"):
        fit.load(tmp_path / "bad.json")
    (tmp_path / "neg.json").write_text(
        '{"lobes": [{"axis": [0, 1, 0], "sharpness": 1, "amplitude": [-1, 0, 0]}]}'
    )
    with pytest.raises(UserError, match="amplitudes ≥ 0"):
        fit.load(tmp_path / "neg.json")


def test_grid_sharpness_is_tied_to_spacing():
    for level in range(4):
        axes, lam = fit.level_lobes(level, 3.0)
        assert len(axes) == 12 * 4**level
        assert float(lam[0]) == pytest.approx(3.0 / healpix.angular_spacing(2**level) ** 2)


def test_warm_start_reproduces_the_cold_fit():
    torch.manual_seed(1)
    truth = fit.Light(*fit.level_lobes(1, 4.0), torch.rand(48, 3, dtype=F64))
    image = fit.render(truth, 64, 128)
    cold = fit.fit(image, levels=2, peaks="off")
    warm = fit.fit(image * 1.001, levels=2, peaks="off", warm_start=cold, iterations=50)
    assert warm.meta["warm_start"] and not cold.meta["warm_start"]
    ref = fit.render(cold, 64, 128) * 1.001
    # Both reach the optimum of the blurred objective in what shading sees (Jacobi-scaled
    # NNLS); detail finer than the blur lies in nearly flat directions and may differ more.
    err = fit.errors(ref, fit.render(warm, 64, 128), n_directions=256, alphas=(0.3,))
    assert err["irradiance_rel_err"] < 1e-3 and err["glossy_rel_err_0.3"] < 1e-3


# --- spectral term ------------------------------------------------------------------------------


@pytest.mark.parametrize("lam", [0.01, 1.0, 7.6, 489.0, 1e5])
def test_sg_legendre_matches_mpmath(lam):
    degrees = [0, 1, 2, 5, 17, 31]
    got = fit._sg_legendre(torch.tensor([lam], dtype=F64), 32)[0]
    for l in degrees:
        f = lambda t, l=l: mp.exp(lam * (t - 1)) * mp.legendre(l, t)
        with mp.workdps(60):  # P_l against a nearly flat lobe cancels to ~λ^l/(2l+1)!!
            ref = 2 * mp.pi * mp.quad(f, [-1, max(-1, 1 - 50 / lam), max(-1, 1 - 5 / lam), 1])
        assert float(got[l]) == pytest.approx(float(ref), rel=1e-9, abs=1e-14 * float(got[0])), (lam, l)
    # l = 0 is the SG's integral.
    assert float(got[0]) == pytest.approx(float(sg.integral(torch.tensor(lam, dtype=F64), torch.tensor(1.0, dtype=F64))), rel=1e-12)


def test_legendre_spectrum_of_the_clamped_cosine():
    # Ramamoorthi & Hanrahan 2001: A_l / π = 1, 2/3, 1/4, 0, −1/24, 0, 1/64.
    g = fit._legendre_spectrum(lambda t: t.clamp_min(0.0), 7)
    torch.testing.assert_close(g, torch.tensor([1, 2 / 3, 1 / 4, 0, -1 / 24, 0, 1 / 64], dtype=F64), atol=1e-12, rtol=0)
    # A GGX lobe: unit mass, and its spectrum falls with the degree (narrower lobe: slower).
    sharp = fit._legendre_spectrum(lambda t: fit._ggx_distribution(t, 0.1), 16)
    broad = fit._legendre_spectrum(lambda t: fit._ggx_distribution(t, 0.3), 16)
    assert float(sharp[0]) == float(broad[0]) == 1.0
    assert bool((sharp[1:12] > broad[1:12]).all()) and bool((broad[1:12].diff() < 0).all())


def test_spectral_rows_are_the_sh_coefficients_of_the_lobes():
    from relight.sphere import quadrature, sh

    torch.manual_seed(3)
    axes = normalize(torch.randn(4, 3, dtype=F64))
    lam = torch.tensor([0.5, 3.0, 40.0, 300.0], dtype=F64)
    rows = fit._spectral_rows(axes, lam, 12)
    dirs, weights = quadrature.product_rule(400, 800)
    values = torch.exp(lam * (dirs @ axes.T - 1.0))
    torch.testing.assert_close(rows, sh.project_samples(dirs, weights, values, 12).T, atol=1e-9, rtol=0)


def test_map_spectrum_matches_sh_projection():
    from relight.sphere import sh

    torch.manual_seed(4)
    image = torch.rand(64, 128, 3, dtype=F64)
    ref = sh.project_samples(
        envmap.directions(64, 128).reshape(-1, 3), envmap.solid_angles(64, 128).reshape(-1), image.reshape(-1, 3), 16
    )
    torch.testing.assert_close(fit._map_spectrum(image, 16).double(), ref, atol=1e-5 * float(ref.abs().max()), rtol=0)


def _band_limited_map(h, w):
    """A positive map with SH content up to degree 4 only: 1 + 0.6 (ω·a) + 0.5 (ω·b)⁴."""
    dirs = envmap.directions(h, w)
    a = normalize(torch.tensor([0.3, 0.9, -0.2], dtype=F64))
    b = normalize(torch.tensor([-0.7, 0.1, 0.6], dtype=F64))
    scalar = 1.0 + 0.6 * (dirs @ a) + 0.5 * (dirs @ b) ** 4
    return scalar[..., None] * torch.tensor([1.0, 0.8, 0.5], dtype=F64)


def test_spectral_term_reproduces_the_low_order_sh_of_a_band_limited_map():
    from relight.sphere import sh

    h, w = 64, 128
    image = _band_limited_map(h, w)
    bands = 6
    truth = sh.project_samples(
        envmap.directions(h, w).reshape(-1, 3), envmap.solid_angles(h, w).reshape(-1), image.reshape(-1, 3), bands
    )

    def low_band_error(light):
        got = fit._spectral_rows(light.axes, light.sharpness, bands).T @ light.amplitudes
        return float((got - truth).norm() / truth[0].norm())

    with_term = fit.fit(image, levels=3, peaks="off")
    without = fit.fit(image, levels=3, peaks="off", spectral_weight=0.0)
    assert (with_term.amplitudes >= 0).all() and (without.amplitudes >= 0).all()
    assert low_band_error(with_term) < 2e-3
    assert low_band_error(with_term) * 3 < low_band_error(without)
    err = fit.errors(image, fit.render(with_term, h, w), n_directions=256, alphas=(0.3,))
    assert err["irradiance_rel_err"] < 1e-3 and err["glossy_rel_err_0.3"] < 2e-3


def test_nnls_with_a_mixed_sign_gram_matches_scipy():
    rng = np.random.default_rng(5)
    B = rng.normal(size=(40, 60))
    A = torch.from_numpy(B @ B.T)  # PSD with entries of both signs, as Gram + spectral term
    assert bool((A < 0).any())
    b = torch.from_numpy(rng.normal(size=(40, 1)))
    x = fit.nnls(A, b, iterations=20000)
    # ½xᵀAx − bᵀx = ½‖Bᵀx − y‖² + const with B y = b, y = Bᵀ A⁻¹ b.
    ref, _ = so.nnls(B.T, B.T @ np.linalg.solve(A.numpy(), b[:, 0].numpy()))
    objective = lambda v: 0.5 * v @ A.numpy() @ v - b[:, 0].numpy() @ v
    assert (x >= 0).all()
    assert objective(x[:, 0].numpy()) - objective(ref) < 1e-6 * abs(objective(ref))
