"""Relighting and albedo scores as the Stanford-ORB benchmark computes them (DESIGN.md,
"Evaluation protocol for relighting"), plus the stricter masked-only PSNR.

Inputs are numpy images `[H, W, 3]` (float, linear RGB; converted to float64 here) and an object
mask `[H, W]` bool (True = object, e.g. `masks/NAME.png` nonzero). The steps:

1. `erode(mask)`: the mask eroded by a 5 × 5 square (pixels outside the image count as
   background, so the eroded mask stays off the image border).
2. `channel_scale`: the per-channel least-squares scale `s_c = Σ gt_c·pred_c / Σ pred_c²` over
   the eroded mask, in linear HDR (unclipped values); 0 for a channel whose prediction is 0 there.
   Every score compares `gt` with `s·pred`: the albedo × light scale ambiguity is left out.
3. The background (outside the original `mask`) is zeroed in both images.
4. Scores (all in dB except SSIM):
   - `psnr_h`: both images × k, k = mean(sRGB(clip(gt, 0, 1))) / mean(clip(gt, 0, 1)) (means
     over the mask; the background holds zeros and adds to neither), clipped to [0, 4],
     PSNR with peak 4, MSE over all pixels;
   - `psnr_l`: clipped to [0, 1], sRGB-encoded, PSNR with peak 1, MSE over all pixels;
   - `ssim`: `kornia.metrics.ssim` (11 × 11 Gaussian window, σ 1.5, max 1, 'same' padding) of
     the `psnr_l` images, the mean over all pixels and channels;
   - `albedo_psnr` (`albedo_scores`): linear, clipped to [0, 1], peak 1, MSE over all pixels;
   - `*_masked`: the same images with the MSE over the mask's pixels only (stricter: the zeroed
     background no longer dilutes the error).
   MSE = mean over pixels and channels.
5. Each score is floored at the score of a constant 0.5 prediction put through the same steps
   (so after step 2 it is the best constant colour). A PSNR is capped at `MAX_PSNR` when the
   MSE is 0 (a perfect prediction), so scores stay finite numbers for JSON.

`photo_psnr` is the plainest comparison with a photograph, for real captures: no scale
alignment, both images clipped to [0, 1] and sRGB-encoded (an 8-bit photo decoded to linear
comes back to its own values), MSE over the mask's pixels, peak 1 — it charges the light's
and the exposure's overall level as well as the shading.

An empty mask, or one with nothing left after erosion, raises ValueError; so do shapes that
differ or non-finite values.
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Bool, Float

__all__ = ["MAX_PSNR", "albedo_scores", "channel_scale", "erode", "photo_psnr", "psnr", "relit_scores", "srgb"]

MAX_PSNR = 100.0  # dB, the score of a zero MSE
ERODE = 5  # the mask erosion's square size (Stanford-ORB)
HDR_PEAK = 4.0


def srgb(x: np.ndarray) -> np.ndarray:
    """sRGB encoding of linear values in [0, 1] (IEC 61966-2-1)."""
    from relight.colour import linear_to_srgb

    return linear_to_srgb(x)


def erode(mask: Bool[np.ndarray, "H W"], size: int = ERODE) -> Bool[np.ndarray, "H W"]:
    """`mask` eroded by a `size` × `size` square; outside the image counts as background."""
    mask = np.asarray(mask, bool)
    r = size // 2
    padded = np.pad(mask, r, constant_values=False)
    h, w = mask.shape
    out = np.ones_like(mask)
    for dy in range(size):
        for dx in range(size):
            out &= padded[dy:dy + h, dx:dx + w]
    return out


def _check(gt, pred, mask, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    gt = np.asarray(gt, np.float64)
    pred = np.asarray(pred, np.float64)
    mask = np.asarray(mask, bool)
    if gt.ndim != 3 or gt.shape[-1] != 3 or pred.shape != gt.shape or mask.shape != gt.shape[:2]:
        raise ValueError(f"{what}: expected gt and pred [H, W, 3] and mask [H, W], got "
                         f"{gt.shape}, {pred.shape}, {mask.shape}")
    if not (np.isfinite(gt).all() and np.isfinite(pred).all()):
        raise ValueError(f"{what}: images contain NaN or Inf")
    if not mask.any():
        raise ValueError(f"{what}: the mask is empty")
    eroded = erode(mask)
    if not eroded.any():
        raise ValueError(f"{what}: nothing of the mask is left after the {ERODE} × {ERODE} erosion")
    return gt, pred, mask, eroded


def channel_scale(gt: Float[np.ndarray, "H W 3"], pred: Float[np.ndarray, "H W 3"],
                  where: Bool[np.ndarray, "H W"]) -> Float[np.ndarray, "3"]:
    """Per-channel least-squares scale `Σ gt·pred / Σ pred²` over the pixels `where` (float64
    [3]); 0 for a channel whose prediction is 0 there."""
    g, p = np.asarray(gt, np.float64)[where], np.asarray(pred, np.float64)[where]
    num, den = (g * p).sum(0), (p * p).sum(0)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def psnr(a: np.ndarray, b: np.ndarray, peak: float, where: np.ndarray | None = None) -> float:
    """10 log10(peak² / MSE) of images `[H, W, C]`, the MSE over all pixels or the pixels
    `where` [H, W] (and the channels); `MAX_PSNR` when the MSE is 0."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    mse = float(d.mean() if where is None else d[where].mean())
    return MAX_PSNR if mse <= peak * peak * 10.0 ** (-MAX_PSNR / 10.0) else 10.0 * math.log10(peak * peak / mse)


def _ssim(a: np.ndarray, b: np.ndarray) -> float:
    import kornia
    import torch

    ta = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)[None]))
    tb = torch.from_numpy(np.ascontiguousarray(b.transpose(2, 0, 1)[None]))
    return float(kornia.metrics.ssim(ta, tb, window_size=11, max_val=1.0).mean())


def _relit(gt, pred, mask, eroded) -> dict[str, float]:
    pred = pred * channel_scale(gt, pred, eroded)
    bg = ~mask
    gt, pred = gt.copy(), pred.copy()
    gt[bg] = 0.0
    pred[bg] = 0.0
    clipped = np.clip(gt[mask], 0.0, 1.0)
    k = float(srgb(clipped).mean() / clipped.mean()) if clipped.mean() > 0 else 1.0
    gh, ph = np.clip(k * gt, 0.0, HDR_PEAK), np.clip(k * pred, 0.0, HDR_PEAK)
    gl, pl = srgb(gt), srgb(pred)
    return {
        "psnr_h": psnr(gh, ph, HDR_PEAK), "psnr_l": psnr(gl, pl, 1.0), "ssim": _ssim(gl, pl),
        "psnr_h_masked": psnr(gh, ph, HDR_PEAK, mask), "psnr_l_masked": psnr(gl, pl, 1.0, mask),
    }


def _albedo(gt, pred, mask, eroded) -> dict[str, float]:
    pred = pred * channel_scale(gt, pred, eroded)
    bg = ~mask
    gt, pred = np.clip(gt, 0.0, 1.0), np.clip(pred, 0.0, 1.0)
    gt[bg] = 0.0
    pred[bg] = 0.0
    return {"albedo_psnr": psnr(gt, pred, 1.0), "albedo_psnr_masked": psnr(gt, pred, 1.0, mask)}


def _floored(score, gt, pred, mask, eroded) -> dict[str, float]:
    own = score(gt, pred, mask, eroded)
    floor = score(gt, np.full_like(gt, 0.5), mask, eroded)
    return {k: max(v, floor[k]) for k, v in own.items()}


def relit_scores(gt: Float[np.ndarray, "H W 3"], pred: Float[np.ndarray, "H W 3"],
                 mask: Bool[np.ndarray, "H W"]) -> dict[str, float]:
    """Scores of a relit image `pred` against the truth `gt` (linear HDR [H, W, 3]) on the
    object `mask` [H, W]: {psnr_h, psnr_l, ssim, psnr_h_masked, psnr_l_masked} (module notes)."""
    return _floored(_relit, *_check(gt, pred, mask, "relit_scores"))


def albedo_scores(gt: Float[np.ndarray, "H W 3"], pred: Float[np.ndarray, "H W 3"],
                  mask: Bool[np.ndarray, "H W"]) -> dict[str, float]:
    """Scores of an albedo image `pred` against the truth `gt` (linear [H, W, 3]) on `mask`:
    {albedo_psnr, albedo_psnr_masked} (module notes)."""
    return _floored(_albedo, *_check(gt, pred, mask, "albedo_scores"))


def photo_psnr(gt: Float[np.ndarray, "H W 3"], pred: Float[np.ndarray, "H W 3"],
               mask: Bool[np.ndarray, "H W"]) -> float:
    """PSNR (dB) of `pred` against the photo `gt` (both linear [H, W, 3]) in sRGB without any
    scale alignment, clipped to [0, 1], MSE over the pixels of `mask` [H, W] (module notes)."""
    gt, pred, mask, _ = _check(gt, pred, mask, "photo_psnr")
    return psnr(srgb(np.clip(gt, 0.0, 1.0)), srgb(np.clip(pred, 0.0, 1.0)), 1.0, mask)
