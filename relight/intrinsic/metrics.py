"""Grosse et al. 2009's local scale-invariant MSE (LMSE), grayscale and per-channel colour.

For windows of `window × window` pixels at a `step` (20 and 10 in the benchmark; windows start
at 0, step, … while they fit, as in Grosse's `local_error`), each window's estimate is scaled
by the least-squares factor `α = Σ m·c·e / Σ m·e²` (0 when the estimate is zero there), and
`LMSE = Σ_windows Σ m (c − α e)² / Σ_windows Σ m c²` — normalised by the ground truth's energy
over the same windows. The reported score of an image is the mean of the reflectance and the
shading LMSE. Colour: each channel gets its own α per window; sums run over the channels.
Everything is float64 numpy.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

WINDOW = 20
STEP = 10


def _windows(a: np.ndarray, window: int, step: int) -> np.ndarray:
    """`[H, W, ...]` → `[I, J, ..., window, window]`, windows starting at multiples of `step`."""
    view = np.lib.stride_tricks.sliding_window_view(a, (window, window), axis=(0, 1))
    return view[::step, ::step]


def local_error(
    correct: Float[np.ndarray, "H W *C"],
    estimate: Float[np.ndarray, "H W *C"],
    mask: Bool[np.ndarray, "H W"],
    window: int = WINDOW,
    step: int = STEP,
) -> float:
    """Grosse's LMSE of `estimate` against `correct` over the mask (see the module notes).

    Raises ValueError when the ground truth has no energy in any window (the score is 0/0).
    """
    correct = np.asarray(correct, dtype=np.float64)
    estimate = np.asarray(estimate, dtype=np.float64)
    if correct.shape != estimate.shape or correct.shape[:2] != mask.shape:
        raise ValueError(f"shapes differ: {correct.shape}, {estimate.shape}, mask {mask.shape}")
    m = mask.astype(np.float64)
    if correct.ndim == 3:
        m = np.repeat(m[..., None], correct.shape[2], axis=2)
    c, e, m = (_windows(a, window, step) for a in (correct, estimate, m))
    ce = (m * c * e).sum(axis=(-2, -1))
    ee = (m * e * e).sum(axis=(-2, -1))
    alpha = np.divide(ce, ee, out=np.zeros_like(ce), where=ee > 0)
    ssq = (m * (c - alpha[..., None, None] * e) ** 2).sum()
    total = (m * c * c).sum()
    if not total > 0:
        raise ValueError("the ground truth has no energy inside the mask's windows")
    return float(ssq / total)


def score(
    reflectance: Float[np.ndarray, "H W 3"],
    shading: Float[np.ndarray, "H W 3"],
    true_reflectance: Float[np.ndarray, "H W 3"],
    true_shading: Float[np.ndarray, "H W 3"],
    mask: Bool[np.ndarray, "H W"],
    true_shading_gray: Float[np.ndarray, "H W"] | None = None,
) -> dict[str, float]:
    """LMSE of reflectance and shading and their mean, grayscale and colour.

    Grayscale is the channel mean of each image, as in Grosse's benchmark; `true_shading_gray`
    (the dataset's grayscale `shading.png`) replaces the channel mean of `true_shading` when
    given. Keys: `reflectance`, `shading`, `mean` (grayscale), and the same with `_color`.
    """
    gray_true_shading = true_shading.mean(2) if true_shading_gray is None else true_shading_gray
    out = {
        "reflectance": local_error(true_reflectance.mean(2), reflectance.mean(2), mask),
        "shading": local_error(gray_true_shading, shading.mean(2), mask),
        "reflectance_color": local_error(true_reflectance, reflectance, mask),
        "shading_color": local_error(true_shading, shading, mask),
    }
    out["mean"] = 0.5 * (out["reflectance"] + out["shading"])
    out["mean_color"] = 0.5 * (out["reflectance_color"] + out["shading_color"])
    return out
