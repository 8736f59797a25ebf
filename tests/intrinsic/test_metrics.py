"""Grosse's LMSE against a loop-by-loop float64 reference of the published definition."""

from __future__ import annotations

import numpy as np
import pytest

from relight.intrinsic import metrics


def _reference(correct, estimate, mask, window, step):
    """Grosse et al.'s `local_error`, written as their loops (α = 0 for an all-zero estimate)."""
    ssq = total = 0.0
    h, w = correct.shape[:2]
    channels = [None] if correct.ndim == 2 else range(correct.shape[2])
    for i in range(0, h - window + 1, step):
        for j in range(0, w - window + 1, step):
            m = mask[i : i + window, j : j + window].astype(float)
            for c in channels:
                cc = correct[i : i + window, j : j + window] if c is None else correct[i : i + window, j : j + window, c]
                ee = estimate[i : i + window, j : j + window] if c is None else estimate[i : i + window, j : j + window, c]
                den = float(np.sum(m * ee * ee))
                alpha = float(np.sum(m * cc * ee)) / den if den > 0 else 0.0
                ssq += float(np.sum(m * (cc - alpha * ee) ** 2))
                total += float(np.sum(m * cc * cc))
    return ssq / total


@pytest.mark.parametrize("shape", [(47, 61), (47, 61, 3), (20, 20), (25, 33, 3)])
def test_matches_loop_reference(shape):
    rng = np.random.default_rng(1)
    correct = rng.uniform(0.1, 1.0, shape)
    estimate = correct * rng.uniform(0.5, 1.5, shape)
    mask = rng.uniform(size=shape[:2]) > 0.3
    mask[:5] = False  # windows with no mask pixel contribute nothing
    for window, step in ((20, 10), (7, 3)):
        got = metrics.local_error(correct, estimate, mask, window, step)
        assert got == pytest.approx(_reference(correct, estimate, mask, window, step), rel=1e-12)


def test_scale_invariant_per_window():
    rng = np.random.default_rng(2)
    correct = rng.uniform(0.1, 1.0, (40, 40))
    mask = np.ones((40, 40), bool)
    # Disjoint windows (step = window): a different scale in each is still a perfect estimate.
    scales = np.kron(rng.uniform(0.01, 100.0, (4, 4)), np.ones((10, 10)))
    assert metrics.local_error(correct, correct * scales, mask, 10, 10) == pytest.approx(0.0, abs=1e-24)
    # With overlapping windows only a global scale is free; a per-window one is not.
    assert metrics.local_error(correct, correct * 7.5, mask) == pytest.approx(0.0, abs=1e-24)
    assert metrics.local_error(correct, correct * scales, mask, 10, 5) > 1e-3


def test_mask_handling():
    rng = np.random.default_rng(3)
    correct = rng.uniform(0.1, 1.0, (30, 30, 3))
    estimate = rng.uniform(0.1, 1.0, (30, 30, 3))
    mask = np.zeros((30, 30), bool)
    mask[5:25, 3:28] = True
    changed = estimate.copy()
    changed[~mask] = rng.uniform(0, 1e6, changed[~mask].shape)  # off-mask values do not count
    a = metrics.local_error(correct, estimate, mask)
    assert metrics.local_error(correct, changed, mask) == pytest.approx(a, rel=1e-12)
    # The zero estimate scores exactly 1 (α = 0: the whole energy is the error).
    assert metrics.local_error(correct, np.zeros_like(correct), mask) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        metrics.local_error(correct, estimate, np.zeros((30, 30), bool))


def test_score_gray_and_colour():
    rng = np.random.default_rng(4)
    r = rng.uniform(0.1, 1.0, (30, 40, 3))
    s = rng.uniform(0.1, 1.0, (30, 40, 1)).repeat(3, 2)
    mask = np.ones((30, 40), bool)
    perfect = metrics.score(r * 3.0, s * 0.2, r, s, mask)
    assert all(v == pytest.approx(0.0, abs=1e-20) for v in perfect.values())
    noisy = metrics.score(r * rng.uniform(0.8, 1.2, r.shape), s, r, s, mask)
    assert noisy["mean"] == pytest.approx(0.5 * noisy["reflectance"])
    assert noisy["reflectance_color"] > noisy["reflectance"] > 0.0  # channel noise averages out in gray
