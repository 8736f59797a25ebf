"""Relight one registered frame: the run's object rendered from the frame's pose under the
recovered light (`old`) and the new light (`new`) — by `footage.fast` (`renderer="fast"`, the
default: per-light tables built once, a G-buffer and gathers per frame) or by
`relighting.render_run` (`"per-pixel"`: the renderer's transfer per frame, the reference; a
run with per-texel visibility takes either, the fast one with per-texel shadowing factors)
— then

- `ratio`: out = frame × R, R = (new + ε) / (old + ε), clamped to [0, `max_ratio`], so the
  footage's own texture, fine geometry and noise survive and only the shading changes;
- `replace`: out = k · new, the render itself at the frame's exposure k;

blended into the frame by a soft mask m (out = (1 − m)·frame + m·relit) and, with
`background="env"`, the new map (at exposure k) put behind the object.

The stable division, and why each part is there:
- floor ε = `floor` × the mean of `old` over the mask, per channel: where the recovered
  light leaves a pixel dark (attached shadow, black albedo) old → 0 and a bare ratio blows up
  the footage's noise and the model's small errors; with ε the ratio tends to 1 there (the
  footage is kept) instead of to infinity, and it is scale-free (ε follows the render).
- clamp `max_ratio`: a bound on the gain for what the floor leaves (a pixel the model has
  much darker than the new light makes it), so a model error cannot turn into a white spot.
- soft mask: the render's coverage eroded by `edge` pixels and blurred (Gaussian, σ = `edge`),
  so m = 0 on the rendered outline and 1 a few pixels inside. The rendered silhouette never
  sits exactly on the footage's (pose error, mesh error, the footage's anti-aliased edge
  pixels are part background): a hard switch shows a halo that crawls along the outline
  from frame to frame, which is flicker.

Exposure k (LDR footage has an unknown one): the least-squares scale of the sRGB-decoded
frame against `old` over the eroded mask, k = Σ f·old / Σ old², leaving out clipped
pixels (any channel ≥ `SATURATED`); `ratio` does not need it (a ratio is scale-free), it sets
`replace`'s render and the background map. EXR frames are relit the same way, in linear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SATURATED = 0.98  # sRGB-decoded values at or above this count as clipped


@dataclass
class Options:
    mode: str = "ratio"  # ratio | replace
    background: str = "keep"  # keep | env
    floor: float = 0.05
    max_ratio: float = 8.0
    edge: float | None = None  # soft-edge width in pixels; None: max(1, min(H, W) / 270)
    quality: str = "default"
    renderer: str = "fast"  # fast (`footage.fast`, per-light tables) | per-pixel (`relighting.render_run`)


@dataclass
class Relit:
    """One frame's result: `image` linear [H, W, 3] float32, soft `mask` [H, W] in [0, 1],
    the hard coverage `coverage` [H, W] bool, exposure `k`."""

    image: np.ndarray
    mask: np.ndarray
    coverage: np.ndarray
    k: float


def soft_mask(coverage: np.ndarray, edge: float) -> np.ndarray:
    """Coverage [H, W] bool → [H, W] float32 in [0, 1]: eroded by `edge` px, blurred by σ = edge."""
    import cv2

    m = coverage.astype(np.uint8)
    r = max(1, int(round(edge)))
    m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)), borderValue=0)
    soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigmaX=edge, borderType=cv2.BORDER_CONSTANT)
    return np.clip(soft, 0.0, 1.0) * coverage


def exposure(frame: np.ndarray, old: np.ndarray, coverage: np.ndarray, ldr: bool) -> float:
    """Least-squares scale k of `frame` ≈ k · `old` over the eroded coverage (module notes);
    1 when nothing is left to fit."""
    from relight.inverse.metrics import erode

    from relight.footage import _kernels

    num, den = _kernels.exposure_sums(_f32(frame), _f32(old), erode(coverage, 3), SATURATED if ldr else np.inf)
    return float(num / den) if den > 0 else 1.0


def _f32(image: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(image, np.float32)


def background_env(env: np.ndarray, camera) -> np.ndarray:
    """The lat-long map `env` [He, We, 3] seen through `camera`'s pixels: [H, W, 3] float32."""
    import torch

    from relight.lighting import envmap

    _, d = camera.pixel_rays()
    return envmap.lookup(torch.from_numpy(env), torch.from_numpy(d)).numpy().astype(np.float32)


def combine(frame: np.ndarray, old: np.ndarray, new: np.ndarray, coverage: np.ndarray, ldr: bool,
            options: Options, env_view: np.ndarray | None = None) -> Relit:
    """The relit frame from the frame [H, W, 3] (linear), the renders `old` / `new` [H, W, 3]
    and the coverage [H, W] bool (module notes). `env_view`: the new map through the camera,
    for `background="env"`."""
    from relight.footage import _kernels

    h, w = coverage.shape
    edge = options.edge if options.edge is not None else max(1.0, min(h, w) / 270.0)
    coverage = np.ascontiguousarray(coverage, bool)
    frame, old, new = _f32(frame), _f32(old), _f32(new)
    m = _f32(soft_mask(coverage, edge))
    k = exposure(frame, old, coverage, ldr)
    eps = np.maximum(options.floor * _kernels.coverage_mean(old, coverage), 1e-12).astype(np.float32)
    env = _f32(env_view) if options.background == "env" and env_view is not None else np.zeros((0, 0, 3), np.float32)
    out = np.empty_like(frame)
    # one pass over the image (float32, the arithmetic of the numpy form in the tests)
    _kernels.blend(frame, old, new, m, coverage, eps, float(options.max_ratio), k, options.mode == "ratio", env, out)
    return Relit(out, m, coverage, k)
