"""Stanford-ORB metrics against an independent plain-numpy computation of DESIGN.md's protocol."""

import math

import numpy as np
import pytest

from relight.inverse import metrics


def _srgb(x):
    x = np.minimum(np.maximum(x, 0.0), 1.0)
    out = np.empty_like(x)
    low = x <= 0.0031308
    out[low] = 12.92 * x[low]
    out[~low] = 1.055 * x[~low] ** (1 / 2.4) - 0.055
    return out


def _erode(mask):
    h, w = mask.shape
    out = np.zeros_like(mask)
    for i in range(h):
        for j in range(w):
            if i >= 2 and j >= 2 and i + 2 < h and j + 2 < w:
                out[i, j] = mask[i - 2:i + 3, j - 2:j + 3].all()
    return out


def _psnr(a, b, peak, where=None):
    d = (a - b) ** 2
    mse = d[where].mean() if where is not None else d.mean()
    return 10 * math.log10(peak**2 / mse)


def _gauss():
    x = np.arange(11) - 5.0
    g = np.exp(-x**2 / (2 * 1.5**2))
    return g / g.sum()


def _blur(img):
    g = _gauss()
    p = np.pad(img, ((5, 5), (5, 5), (0, 0)), mode="reflect")
    h, w = img.shape[:2]
    rows = sum(g[k] * p[k:k + h, :, :] for k in range(11))
    return sum(g[k] * rows[:, k:k + w, :] for k in range(11))


def _ssim(a, b):
    c1, c2 = 0.01**2, 0.03**2
    m1, m2 = _blur(a), _blur(b)
    s1, s2, s12 = _blur(a * a) - m1**2, _blur(b * b) - m2**2, _blur(a * b) - m1 * m2
    return (((2 * m1 * m2 + c1) * (2 * s12 + c2)) / ((m1**2 + m2**2 + c1) * (s1 + s2 + c2) + 1e-12)).mean()


def _reference(gt, pred, mask):
    """DESIGN.md's steps written out again, without the module's helpers (unfloored)."""
    e = _erode(mask)
    s = np.array([(gt[..., c][e] * pred[..., c][e]).sum() / (pred[..., c][e] ** 2).sum() for c in range(3)])
    p = pred * s
    g = gt * mask[..., None]
    p = p * mask[..., None]
    k = _srgb(np.clip(g[mask], 0, 1)).mean() / np.clip(g[mask], 0, 1).mean()
    gh, ph = np.clip(g * k, 0, 4), np.clip(p * k, 0, 4)
    gl, pl = _srgb(g), _srgb(p)
    ga, pa = np.clip(g, 0, 1), np.clip(p, 0, 1)
    return {"psnr_h": _psnr(gh, ph, 4), "psnr_l": _psnr(gl, pl, 1), "ssim": _ssim(gl, pl),
            "psnr_h_masked": _psnr(gh, ph, 4, mask), "psnr_l_masked": _psnr(gl, pl, 1, mask),
            "albedo_psnr": _psnr(ga, pa, 1), "albedo_psnr_masked": _psnr(ga, pa, 1, mask)}


def _case(seed=0, h=40, w=48):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    mask = (yy - h / 2) ** 2 / (h * 0.4) ** 2 + (xx - w / 2) ** 2 / (w * 0.35) ** 2 < 1
    gt = rng.uniform(0.0, 1.6, (h, w, 3)) * np.array([1.0, 0.7, 0.4])  # HDR: some values > 1
    gt[5, 5] = 30.0  # a background highlight: zeroed, never scored
    pred = 0.6 * gt * np.exp(rng.normal(0, 0.25, gt.shape)) + rng.normal(0, 0.05, gt.shape)
    return gt.astype(np.float32), pred.astype(np.float32), mask


@pytest.mark.parametrize("seed", [0, 1])
def test_against_plain_numpy(seed):
    gt, pred, mask = _case(seed)
    ref = _reference(gt.astype(np.float64), pred.astype(np.float64), mask)
    got = {**metrics.relit_scores(gt, pred, mask), **metrics.albedo_scores(gt, pred, mask)}
    assert set(got) == set(ref)
    for key in ref:
        assert got[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-9), key
    # the masked variant is the stricter one; sanity of the values
    assert got["psnr_h_masked"] < got["psnr_h"] and got["psnr_l_masked"] < got["psnr_l"]
    assert 0 < got["ssim"] < 1


def test_erode_matches_loop():
    _, _, mask = _case()
    mask[10, 20] = False
    assert (metrics.erode(mask) == _erode(mask)).all()


def test_perfect_prediction_is_capped_finite():
    gt, _, mask = _case()
    s = {**metrics.relit_scores(gt, gt, mask), **metrics.albedo_scores(gt, gt, mask)}
    assert s["psnr_h"] == metrics.MAX_PSNR and s["psnr_l_masked"] == metrics.MAX_PSNR
    assert s["albedo_psnr"] == metrics.MAX_PSNR and s["ssim"] == pytest.approx(1.0, abs=1e-4)  # kornia eps in the denominator
    assert all(math.isfinite(v) for v in s.values())


def test_scale_invariance_per_channel():
    gt, pred, mask = _case(3)
    a = metrics.relit_scores(gt, pred, mask)
    b = metrics.relit_scores(gt, pred * np.array([3.0, 0.2, 17.0], np.float32), mask)
    for key in a:
        assert b[key] == pytest.approx(a[key], rel=1e-6), key
    # the truth scaled the same way is a perfect prediction
    assert metrics.albedo_scores(gt, 0.25 * gt, mask)["albedo_psnr"] == metrics.MAX_PSNR


def test_black_prediction_gets_the_constant_floor():
    gt, _, mask = _case(4)
    black = metrics.relit_scores(gt, np.zeros_like(gt), mask)
    floor = metrics.relit_scores(gt, np.full_like(gt, 0.5), mask)
    assert black == floor
    assert all(math.isfinite(v) for v in black.values())
    # the floor is the best constant colour (scaled), so any constant scores the same
    assert metrics.relit_scores(gt, np.full_like(gt, 7.0), mask) == pytest.approx(floor)
    # and a real prediction beats it
    _, pred, _ = _case(4)
    assert metrics.relit_scores(gt, pred, mask)["psnr_h"] > floor["psnr_h"]


def test_bad_inputs():
    gt, pred, mask = _case()
    with pytest.raises(ValueError, match="empty"):
        metrics.relit_scores(gt, pred, np.zeros_like(mask))
    thin = np.zeros_like(mask)
    thin[10:13, 10:30] = True  # 3 rows: nothing survives a 5 × 5 erosion
    with pytest.raises(ValueError, match="erosion"):
        metrics.albedo_scores(gt, pred, thin)
    with pytest.raises(ValueError, match="expected"):
        metrics.relit_scores(gt, pred[:, :-1], mask)
    bad = pred.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        metrics.relit_scores(gt, bad, mask)


def test_photo_psnr_is_unaligned_srgb_over_the_mask():
    from relight.colour import srgb_to_linear

    rng = np.random.default_rng(5)
    codes = rng.integers(0, 256, (12, 10, 3))
    photo = srgb_to_linear(codes / 255.0)  # an 8-bit photo, decoded
    mask = np.zeros((12, 10), bool)
    mask[2:10, 2:9] = True
    off = np.clip(codes + np.where(mask[..., None], 4, 100), 0, 255)  # 4 codes off on the mask only
    pred = srgb_to_linear(off / 255.0)
    expected = 10 * math.log10(1.0 / np.mean(((off - codes)[mask] / 255.0) ** 2))
    assert metrics.photo_psnr(photo, pred, mask) == pytest.approx(expected, rel=1e-9)
    # no alignment: a prediction off by a factor loses what relit_scores' scale gives back
    assert metrics.photo_psnr(photo, 0.5 * photo, mask) < 20.0
    assert metrics.relit_scores(photo, 0.5 * photo, mask)["psnr_l_masked"] == metrics.MAX_PSNR
    with pytest.raises(ValueError, match="photo_psnr"):
        metrics.photo_psnr(photo, photo[:-1], mask)
