"""SIRFS-style decomposition of one image: `I = R · S(h, L)`, found by minimising the priors.

Unknowns: the height pyramid `h` and the log-amplitudes `θ` of the 12-lobe light
(`priors.LightPrior`); reflectance is not an unknown but what the image leaves,
`log R = log I − log S(n(h), L)` (SIRFS does the same), so the decomposition explains the
image exactly and the optimisation is over the priors alone:

    E = w_rs·smoothness(R) + w_p·parsimony(R) + w_a·absolute(R)
      + w_c·curvature_smoothness(h) + w_f·flatness(h) + w_o·contour(h) + w_l·light(θ).

Working resolution: the mask's bounding box (plus a margin) is downscaled so its longer
side is at most `max_size` pixels (area averaging inside the mask; never upscaled), as SIRFS
downscales the MIT images. Coarse to fine: stage 0 fits the light alone to the initial
shape, stage s ≥ 1 frees the s coarsest pyramid levels too; each stage runs L-BFGS (strong
Wolfe line search) for `iterations` iterations from where the last one stopped, and logs its
energy on stderr. Deterministic: fixed initialisation (a balloon inflated from the mask,
`_balloon`, times `balloon`; the prior's mean light scaled to the image) and a seeded choice
of parsimony samples.

Accuracy is measured by `relight bench intrinsic` (LMSE on the MIT intrinsic images,
experiments/results/intrinsic.md); the defaults were chosen there, and the experiments behind
them are in experiments/results/intrinsic_notes.md.

Outputs at the input size: the working-resolution normals are upsampled (mask-normalised
bilinear) and shaded at every input pixel. That rendered shading is smooth at the working
scale, so the image's fine colourless detail (small folds, shadows, interreflections: what
a 96-pixel height field and 12 lobes cannot render) would all land in the reflectance.
`refine` (on by default) hands it to the shading: a Retinex split of the residual
`log I − log S` (`baselines.Retinex` with the model as its prior) keeps the rendered
shading's gradient across reflectance edges (a chromaticity change above `refine_color`,
or a residual log-gray step above `refine_gray`) and takes the image's gradient everywhere
else. Plain Retinex is the same split with constant shading as the model. Finally
`R = I / S`, so `R · S = I` on the mask exactly; off the mask everything is 0.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from relight.intrinsic import model, priors

log = logging.getLogger(__name__)


@dataclass
class Weights:
    """Weight of each prior in the energy (module notes)."""

    reflectance_smoothness: float = 1.0
    parsimony: float = 1.0
    absolute: float = 0.05
    curvature: float = 0.1
    flatness: float = 0.05
    contour: float = 1.0
    light: float = 0.1


@dataclass
class IntrinsicConfig:
    """Settings of `relight intrinsic` (configs/intrinsic.yaml documents every key)."""

    max_size: int = 96
    margin: int = 2
    levels: int = 4
    iterations: int = 50
    history: int = 20
    smoothness_sigma: float = 0.1
    chroma_weight: float = 4.0
    parsimony_sigma: float = 0.1
    parsimony_samples: int = 512
    typical_reflectance: float = 0.5
    curvature_sigma: float = 0.01
    image_floor: float = 1e-4
    balloon: float = 0.25
    refine: bool = True
    refine_gray: float = 1e9
    refine_color: float = 0.02
    weights: Weights = field(default_factory=Weights)
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 1


@dataclass
class Decomposition:
    """Input-size results (float32 numpy, 0 off the mask) and the light (float64)."""

    reflectance: Float[np.ndarray, "H W 3"]
    shading: Float[np.ndarray, "H W 3"]
    model_shading: Float[np.ndarray, "H W 3"]  # the rendered S(h, L), before `refine`
    normals: Float[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    light: object  # relight.lighting.light.Light
    meta: dict


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _crop_and_scale(mask: np.ndarray, max_size: int, margin: int) -> tuple[tuple[slice, slice], float]:
    """The crop (mask bounding box + margin working pixels, clipped to the image) and the scale."""
    rows, cols = np.nonzero(mask)
    top, bottom, left, right = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    scale = min(1.0, max_size / max(bottom - top, right - left))
    pad = math.ceil(margin / scale)
    h, w = mask.shape
    return (slice(max(0, top - pad), min(h, bottom + pad)), slice(max(0, left - pad), min(w, right + pad))), scale


def _working(image: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Area-downscaled image (averaged over mask pixels only) and mask (≥ half covered)."""
    import cv2

    m = mask.astype(np.float32)
    cover = cv2.resize(m, size[::-1], interpolation=cv2.INTER_AREA)
    summed = cv2.resize(image * m[..., None], size[::-1], interpolation=cv2.INTER_AREA)
    small = summed / np.maximum(cover, 1e-12)[..., None]
    # A tiny mask may cover no working pixel by half: keep its best-covered pixels.
    work_mask = cover >= min(0.5, float(cover.max()))
    return small, work_mask


def _contour(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contour pixels (mask pixels with a 4-neighbour off the mask, not at the crop's edge) and
    their outward unit normals `(x, y, 0)` in the camera frame (x = column, y = −row)."""
    import cv2

    padded = np.pad(mask, 1, mode="edge")  # the crop's edge (maybe the image's) is no contour
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    boundary = mask & ~inner
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5)
    g_row, g_col = np.gradient(soft)
    outward = np.stack([-g_col, g_row, np.zeros_like(g_col)], axis=-1)
    norm = np.linalg.norm(outward, axis=-1)
    boundary &= norm > 1e-6
    return boundary, outward / np.maximum(norm, 1e-12)[..., None]


def _balloon(mask: np.ndarray) -> np.ndarray:
    """Initial height: `√(d (2D − d))`, d the distance to the contour and D its maximum — the
    height of a sphere over a disc mask. It starts the contour normals out of the image plane,
    which a flat start reaches only after many iterations."""
    import cv2

    d = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    return np.sqrt(d * (2.0 * d.max() - d)).astype(np.float32)


class _Problem:
    """The energy over (height pyramid, θ) for one working-resolution image."""

    def __init__(self, image: np.ndarray, mask: np.ndarray, config: IntrinsicConfig, device: torch.device):
        self.config = config
        dtype = torch.float32
        gray_max = max(float(image.mean(2)[mask].max()), np.finfo(np.float32).tiny)
        floor = config.image_floor * gray_max  # black pixels: finite logs
        self.mask = torch.from_numpy(mask).to(device)
        self.index = torch.nonzero(self.mask.reshape(-1)).squeeze(1)
        self.log_i = torch.from_numpy(np.log(np.maximum(image, floor))).to(device, dtype).reshape(-1, 3)[self.index]
        boundary, outward = _contour(mask)
        self.contour_index = torch.from_numpy(np.flatnonzero(boundary[mask])).to(device)
        self.outward = torch.from_numpy(outward[boundary]).to(device, dtype)
        generator = torch.Generator().manual_seed(config.seed)
        count = len(self.index)
        self.samples = torch.randperm(count, generator=generator)[: config.parsimony_samples].to(device)
        self.prior = priors.LightPrior.load()
        like = torch.empty((), device=device, dtype=dtype)
        self.table = model.ShadingTable(self.prior.axes, self.prior.sharpness).to(like)
        self.size = mask.shape

    def initial_theta(self) -> Tensor:
        """The prior's mean light, scaled so a flat shape gives the typical reflectance."""
        theta = self.prior.mean.to(self.log_i).reshape(-1, 3)
        flat = torch.tensor([[0.0, 0.0, 1.0]]).to(self.log_i)
        s = model.shade(self.table(flat), theta.exp())
        offset = self.log_i.mean() - s.log().mean() - math.log(self.config.typical_reflectance)
        return theta + offset

    def terms(self, pyramid: list[Tensor], theta: Tensor) -> dict[str, Tensor]:
        c = self.config
        h = model.height_from_pyramid(pyramid, self.size)
        n_grid = model.normals(h)
        n = n_grid.reshape(-1, 3)[self.index]
        s = model.shade(self.table(n), theta.exp())
        log_r = self.log_i - torch.log(s.clamp_min(torch.finfo(s.dtype).tiny))
        grid = torch.zeros(self.size[0] * self.size[1], 3, dtype=log_r.dtype, device=log_r.device)
        grid = grid.index_put((self.index,), log_r).reshape(*self.size, 3)
        return {
            "reflectance_smoothness": priors.reflectance_smoothness(grid, self.mask, c.smoothness_sigma, c.chroma_weight),
            "parsimony": priors.parsimony(log_r[self.samples], c.parsimony_sigma, c.chroma_weight),
            "absolute": priors.absolute_reflectance(log_r, c.typical_reflectance),
            "curvature": priors.curvature_smoothness(model.mean_curvature(n_grid), self.mask, c.curvature_sigma),
            "flatness": priors.flatness(n),
            "contour": priors.contour(n[self.contour_index], self.outward),
            "light": self.prior(theta),
        }

    def energy(self, pyramid: list[Tensor], theta: Tensor) -> Tensor:
        terms = self.terms(pyramid, theta)
        weights = self.config.weights
        return sum(getattr(weights, name) * value for name, value in terms.items())


def _upsample_normals(n: Tensor, mask: Tensor, size: tuple[int, int]) -> Tensor:
    """Mask-normalised bilinear upsampling of unit normals `[h, w, 3]` → `[H, W, 3]`."""
    m = mask.to(n.dtype)[None, None]
    num = F.interpolate((n * m[0, 0, ..., None]).permute(2, 0, 1)[None], size=size, mode="bilinear", align_corners=False)
    den = F.interpolate(m, size=size, mode="bilinear", align_corners=False)
    up = (num / den.clamp_min(1e-6))[0].permute(1, 2, 0)
    # Input pixels no working object pixel reaches face the viewer.
    up = torch.where(den[0, 0, ..., None] > 1e-6, up, torch.tensor([0.0, 0.0, 1.0]).to(up))
    return torch.nn.functional.normalize(up, dim=-1)


def decompose(
    image: Float[np.ndarray, "H W 3"],
    mask: Bool[np.ndarray, "H W"],
    config: IntrinsicConfig | None = None,
) -> Decomposition:
    """Decompose a linear RGB image (float32 `[H, W, 3]`) inside `mask` (module notes).

    Sets torch's CPU thread count to `config.threads` (when > 0).
    """
    from relight.lighting.light import Light

    config = config or IntrinsicConfig()
    start = time.perf_counter()
    torch.manual_seed(config.seed)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    device = _device(config.device)
    image = np.asarray(image, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    (rows, cols), scale = _crop_and_scale(mask, config.max_size, config.margin)
    crop_image, crop_mask = image[rows, cols], mask[rows, cols]
    ch, cw = crop_mask.shape
    size = (max(3, round(ch * scale)), max(3, round(cw * scale)))
    work_image, work_mask = _working(crop_image, crop_mask, size)
    problem = _Problem(work_image, work_mask, config, device)

    shapes = model.pyramid_shapes(*size, config.levels)
    pyramid = [torch.zeros(s, device=device) for s in shapes]
    pyramid[0] = torch.from_numpy(_balloon(work_mask)).to(device) * config.balloon
    for level in pyramid:
        level.requires_grad_(True)
    theta = problem.initial_theta().detach().requires_grad_(True)
    iterations = 0
    # Stage 0 fits the light alone to the initial shape: from the prior's near-ambient mean,
    # the joint steps would otherwise bend the shape before the light has a direction.
    for stage in range(config.levels + 1):
        free = pyramid[config.levels - stage :] + [theta]
        optimizer = torch.optim.LBFGS(
            free, lr=1.0, max_iter=config.iterations, history_size=config.history,
            tolerance_grad=1e-7, tolerance_change=1e-9, line_search_fn="strong_wolfe",
        )

        def closure(optimizer=optimizer):
            optimizer.zero_grad()
            value = problem.energy(pyramid, theta)
            value.backward()
            return value

        optimizer.step(closure)
        iterations += optimizer.state[optimizer._params[0]].get("n_iter", 0)
        with torch.no_grad():
            value = float(problem.energy(pyramid, theta))
        log.info(
            "intrinsic: stage %d/%d (light and %d coarsest levels free) energy %.5f, %d iterations, %.1f s",
            stage, config.levels, stage, value, iterations, time.perf_counter() - start,
        )

    with torch.no_grad():
        terms = {name: float(v) for name, v in problem.terms(pyramid, theta).items()}
        h = model.height_from_pyramid(pyramid, size)
        n_work = model.normals(h)
        n = _upsample_normals(n_work, problem.mask, (ch, cw))
        amplitudes = theta.exp()
        full_mask = torch.from_numpy(crop_mask).to(device)
        s = torch.zeros(ch, cw, 3, device=device)
        s[full_mask] = model.shade(problem.table(n[full_mask]), amplitudes)
        s = s.clamp_min(0.0)
        height = F.interpolate(h[None, None], size=(ch, cw), mode="bilinear", align_corners=False)[0, 0] / scale

    model_s = s
    if config.refine:
        s = torch.from_numpy(refine(crop_image, crop_mask, s.cpu().numpy(), config.refine_gray, config.refine_color)).to(s)
    i_crop = torch.from_numpy(crop_image).to(device)
    tiny = torch.finfo(torch.float32).tiny
    r = torch.where(full_mask[..., None], i_crop / s.clamp_min(tiny), torch.zeros_like(i_crop))
    depth = torch.where(full_mask, height[full_mask].max() - height, torch.zeros_like(height))
    n = torch.where(full_mask[..., None], n, torch.zeros_like(n))

    def place(crop: Tensor, channels: int | None) -> np.ndarray:
        out = np.zeros(mask.shape + ((channels,) if channels else ()), dtype=np.float32)
        out[rows, cols] = crop.detach().cpu().numpy()
        return out

    light = Light(
        problem.prior.axes.clone(), problem.prior.sharpness.clone(), amplitudes.detach().cpu().to(torch.float64),
        {"frame": "camera: x right, y up, z towards the viewer (a level camera looking along -Z)",
         "source": "relight intrinsic"},
    )
    meta = {
        "time_s": time.perf_counter() - start,
        "iterations": int(iterations),
        "energy": sum(getattr(config.weights, k) * v for k, v in terms.items()),
        "terms": terms,
        "working_size": list(size),
        "scale": float(scale),
        "crop": [int(rows.start), int(rows.stop), int(cols.start), int(cols.stop)],
        "device": str(device),
    }
    return Decomposition(place(r, 3), place(s, 3), place(model_s, 3), place(n, 3), place(depth, None), light, meta)


def refine(
    image: Float[np.ndarray, "H W 3"],
    mask: Bool[np.ndarray, "H W"],
    shading: Float[np.ndarray, "H W 3"],
    threshold_gray: float,
    threshold_color: float,
    retinex=None,
) -> Float[np.ndarray, "H W 3"]:
    """The rendered shading refined with the image's colourless detail (module notes).

    Gray shading from `baselines.Retinex(...)(threshold_gray, threshold_color, log S_gray)`:
    the model's gradient across reflectance edges, the image's elsewhere; the model's colour
    (`S / gray(S)`) is kept. float32 `[H, W, 3]`, 0 off the mask. `retinex`: a
    `Retinex(image, mask)` to reuse (its factorisation) across calls.
    """
    from relight.intrinsic.baselines import Retinex

    gray = shading.mean(2).astype(np.float64)
    floor = max(float(gray[mask].max()), np.finfo(np.float32).tiny) * 1e-6
    log_gray = np.log(np.maximum(gray, floor))
    retinex = retinex or Retinex(image, mask)
    _, refined = retinex(threshold_gray, threshold_color, log_gray)
    colour = shading / np.maximum(gray, floor)[..., None]
    return (refined * colour * mask[..., None]).astype(np.float32)
