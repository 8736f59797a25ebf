"""The decomposition on rendered scenes with a known answer, and on hostile inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relight.intrinsic import baselines, metrics, model, priors
from relight.intrinsic.optimise import IntrinsicConfig, decompose, refine

# Small and quick: a 40-pixel working grid, three pyramid levels.
FAST = IntrinsicConfig(max_size=40, levels=3, iterations=15, parsimony_samples=256)


def render_sphere(n: int = 48, two_tone: bool = True):
    """A sphere (radius 0.4 n) under the prior's mean light, reflectance with one vertical edge.

    Returns image, mask, reflectance, shading (float32 `[n, n, 3]` / bool `[n, n]`).
    """
    coords = np.arange(n) - (n - 1) / 2
    x, y = coords[None, :].repeat(n, 0), -coords[:, None].repeat(n, 1)
    r = 0.4 * n
    mask = x * x + y * y < r * r
    z = np.sqrt(np.clip(r * r - x * x - y * y, 0.0, None))
    normals = torch.from_numpy(np.stack([x, y, z], -1) / r)
    prior = priors.LightPrior.load()
    light = prior.mean.reshape(12, 3).exp()
    shading = model.shade(model.ShadingTable(prior.axes, prior.sharpness)(normals), light).numpy()
    shading /= shading[mask].max()
    colours = np.array([[0.8, 0.5, 0.3], [0.2, 0.25, 0.4]])
    reflectance = colours[(x > 0.2 * n).astype(int)] if two_tone else np.full((n, n, 3), 0.5)
    m = mask[..., None]
    image = reflectance * shading * m
    return (image.astype(np.float32), mask, (reflectance * m).astype(np.float32), (shading * m).astype(np.float32))


def _finite(result):
    return all(np.isfinite(a).all() for a in (result.reflectance, result.shading, result.normals, result.depth))


def test_recovers_a_two_tone_sphere():
    image, mask, r, s = render_sphere()
    result = decompose(image, mask, FAST)
    ours = metrics.score(result.reflectance, result.shading, r, s, mask)
    constant = metrics.score(*baselines.constant_reflectance(image, mask), r, s, mask)
    # The rendered shading alone (no refinement) already recovers the scene: 20× better than
    # constant reflectance here (measured 0.00095 vs 0.019).
    model_r = image / np.maximum(result.model_shading, 1e-30) * mask[..., None]
    alone = metrics.score(model_r, result.model_shading, r, s, mask)
    assert alone["mean"] < 0.1 * constant["mean"], (alone, constant)
    assert ours["mean"] < 0.01 * constant["mean"], (ours, constant)
    # R · S is the image on the mask; every output is 0 off it.
    assert np.allclose((result.reflectance * result.shading)[mask], image[mask], rtol=1e-4, atol=1e-7)
    assert not result.reflectance[~mask].any() and not result.depth[~mask].any()
    # The recovered shape bulges towards the viewer: normals point outwards on the contour.
    row = mask.shape[0] // 2
    cols = np.flatnonzero(mask[row])
    n = result.normals[row]
    assert n[cols[0], 0] < -0.3 and n[cols[-1], 0] > 0.3 and n[mask.shape[1] // 2, 2] > 0.8, n[cols]
    assert result.meta["iterations"] > 0 and math.isfinite(result.meta["energy"])


def test_refine_keeps_a_true_model_and_repairs_a_blurred_one():
    image, mask, r, s = render_sphere()
    s = np.repeat(s.mean(2, keepdims=True), 3, 2)  # gray shading: gray(R·S) = gray(R)·S exactly
    image = r * s
    tinted = s * np.array([1.0, 0.9, 0.8], np.float32)  # the model's colour is kept
    kept = refine(r * tinted, mask, tinted, 1e9, 0.02)
    ratio = kept[mask] / tinted[mask]
    assert np.allclose(ratio, ratio[0, 0], rtol=1e-4)
    # A model that is right at the coarse scale only: refinement restores the fine shading.
    import cv2

    blurred = cv2.GaussianBlur(s, (0, 0), 4.0) * mask[..., None] + 1e-3 * mask[..., None]
    before = metrics.local_error(s, blurred, mask)
    after = metrics.local_error(s, refine(image, mask, blurred, 1e9, 0.02), mask)
    assert after < 0.1 * before, (before, after)


@pytest.mark.parametrize("case", ["border", "tiny", "black", "saturated", "single_pixel"])
def test_no_nan_on_hostile_inputs(case):
    image, mask, _, _ = render_sphere(32)
    if case == "border":  # the object cut by the frame on two sides
        image, mask = image[10:, 12:], mask[10:, 12:]
    elif case == "tiny":
        mask = np.zeros_like(mask)
        mask[15:18, 14:16] = True
    elif case == "single_pixel":
        mask = np.zeros_like(mask)
        mask[16, 16] = True
    elif case == "black":
        image[8:20] = 0.0
    elif case == "saturated":
        image = np.minimum(image * 4.0, 1.0)
    result = decompose(image, mask, IntrinsicConfig(max_size=24, levels=2, iterations=5, parsimony_samples=64))
    assert _finite(result), case
    assert math.isfinite(result.meta["energy"])
    assert (result.shading[mask] > 0).all()


def test_documented_config_is_the_default():
    from pathlib import Path

    from relight import config

    path = Path(__file__).resolve().parents[2] / "configs" / "intrinsic.yaml"
    assert config.load(IntrinsicConfig, path) == IntrinsicConfig()
