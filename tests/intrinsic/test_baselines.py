"""Retinex and constant reflectance on images whose decomposition is known."""

from __future__ import annotations

import numpy as np
import pytest

from relight.intrinsic import baselines, metrics


def _scene(h=40, w=50):
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    shading = 0.3 + 0.7 * np.exp(-((xx - 20) ** 2 + (yy - 15) ** 2) / 600.0)  # smooth
    reflectance = np.where((xx > 25)[..., None], [0.8, 0.3, 0.2], [0.2, 0.5, 0.6])  # one edge
    mask = np.ones((h, w), bool)
    mask[:3] = False
    return reflectance * shading[..., None], mask, reflectance, np.repeat(shading[..., None], 3, 2)


def test_retinex_separates_a_sharp_edge_from_smooth_shading():
    image, mask, r, s = _scene()
    ours = baselines.Retinex(image, mask)
    est_r, est_s = ours(0.2, 0.02)
    got = metrics.score(est_r, est_s, r, s, mask)
    assert got["mean"] < 1e-3
    # R · S is the image on the mask, and nothing off it.
    assert np.allclose((est_r * est_s)[mask], image[mask], rtol=1e-9)
    assert (est_r[~mask] == 0).all()
    # Thresholds no gradient reaches: everything is shading, gray R constant (R keeps the
    # chromaticity, S = the gray image up to scale).
    flat_r, flat_s = ours(1e9, 1e9)
    gray_r = flat_r[mask].mean(-1)
    assert np.allclose(gray_r / gray_r[0], 1.0, atol=1e-5)
    assert np.allclose(flat_s[mask][:, 0] / image[mask].mean(-1), flat_s[mask][0, 0] / image[mask][0].mean(), rtol=1e-5)


def test_constant_reflectance_and_black_pixels():
    image, mask, r, s = _scene()
    image[10:12, 10:30] = 0.0  # black pixels are floored, never NaN
    est_r, est_s = baselines.Retinex(image, mask)(0.2, 0.02)
    assert np.isfinite(est_r).all() and np.isfinite(est_s).all()
    c_r, c_s = baselines.constant_reflectance(image, mask)
    assert np.array_equal(c_s[mask], image[mask]) and (c_r[mask] == 1).all()
    assert metrics.score(c_r, c_s, r, s, mask)["mean"] > 0.01
    assert metrics.local_error(s, c_s, mask) == pytest.approx(metrics.local_error(s, image, mask))
