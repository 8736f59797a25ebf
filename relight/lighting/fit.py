"""Environment map → SRBF light: peak detection, multi-scale residual SG fit, error metrics.

The light (`Light`, a sum of SGs in float64) and light.json are `relight.lighting.light`.
Maps are float `[H, W, 3]` linear radiance in the lat-long mapping of DESIGN.md.

Fit (`fit`, Michiels' multi-scale residual transform on a fixed grid):
1. Peaks (optional). Connected components (OpenCV, 8-connected, wrapping in u) of the pixels
   whose luminance exceeds `T = max(PEAK_MEDIAN_FACTOR · median, PEAK_MAX_FRACTION · max)`. A
   component is a peak when it is compact — smaller than a quarter of a finest-level HEALPix
   cell, so the grid cannot resolve it — and, with `peaks="auto"`, holds ≥ PEAK_MIN_ENERGY of
   the map's energy (at most MAX_PEAKS). Each peak becomes one SG that conserves the energy
   taken out of the map exactly (per channel) and its energy-weighted direction; its sharpness
   matches the component's angular spread (`λ = 1/(1 − ‖m‖)`, m the energy-weighted mean
   direction, the von Mises–Fisher moment relation, plus the spread inside the pixels so a
   one-pixel sun stays finite). The peak's pixels are lowered to the mean luminance of the ring
   around it, keeping their colour; the energy removed is what the lobe carries.
2. Levels ℓ = 0 .. levels−1, coarse to fine: lobes on the HEALPix centres of `nside = 2^ℓ`
   with `λ_ℓ = c / spacing_ℓ²` (`level_lobes`). Each level is the non-negative least-squares
   fit of the residual left by the coarser ones: normal equations `A μ = b` with the analytic
   Gram matrix `A_kl = ∫ G_k G_l` (`sg.inner_product`) and `b_k = Σ_p R(ω_p) G_k(ω_p) ΔΩ_p`
   over the pixels of the map box-filtered (energy-preserving) to a grid with ≥ 5 rows per
   spacing of the finest level (256 × 128 for levels 0–3). The map is read once: the
   residual's right-hand side is `b − A_{ℓ,<ℓ} μ_{<ℓ}`.
3. Joint refinement (optional, on by default): the same NNLS over all grid lobes at once,
   warm-started from step 2 (non-negative finer lobes cannot take back a coarse level's
   overshoot).
4. Energy (optional, on by default): the grid amplitudes are scaled per channel so that the
   lobes carry exactly the energy of the map less its peaks.

Objective: not the plain L2 of the map but `‖K ⊛ (light − map)‖²`, K a unit-mass SG blur of
sharpness `FIT_BLUR · λ_finest` (a plain L2 fit of details narrower than the lobes overshoots
their energy); convolving SGs uses `1/λ' = 1/λ + 1/λ_K` with the integral kept, so the Gram
stays analytic. Plus the spectral term (`spectral_weight`, default SPECTRAL_WEIGHT):
`β Σ_{l<B} w_l Σ_m ((S μ)_lm − L_lm)²`, the lobes' SH coefficients `S_k,lm = 4π e^{−λ_k}
i_l(λ_k) Y_lm(ξ_k)` (Funk–Hecke, `_sg_legendre`) against the map's by pixel quadrature
(`_map_spectrum`), `w_l` the mean squared Legendre spectrum of the kernels that shade with the
light — clamped cosine and GGX α in SPECTRAL_ALPHAS (`_band_weights`) — and B =
SPECTRAL_BANDS: the L2 error of the prefiltered maps those kernels see. It is quadratic, so
the normal matrix stays analytic, `A + β Sᵀ diag(w) S`.

NNLS (`nnls`): accelerated projected gradient (FISTA with adaptive restart) with a Jacobi
scaling `D = diag(A)` and the step `1/λ_max(D^-½ A D^-½)` (power iteration); the joint
refinement runs NNLS_ITERATIONS, the coarse-to-fine pass a tenth of that. A warm start (video)
lands where a cold fit does; the fit iterates all three channels at once (`_nnls_rows`, one
row-vector product `Yᵀ A` per step). The Gram and right-hand sides are float32, lights float64;
large sharpness is safe throughout (exponents are formed as `λ(ω·ξ − 1) ≤ 0`).

Cost (a command fits one map per process, so the grid is built every time): every
exponential is taken in float32 (on this CPU torch's float64 `exp` is ~40× slower, and
exponents below −EXP_NEG_MAX are floored, as exp's underflow path is ~20× slower still): the
Gram (`gram_matrix`, geometry in float64), the right-hand sides (`lobe_rhs`, streamed over
pixel blocks, no design matrix kept), the rendered light (`render_map`) and the error rows.
The map's SH coefficients come from a separable transform (`sh_transform`), the lobes'
Legendre spectra from a continued fraction or Gauss–Laguerre (`_sg_legendre`, no scipy).

Where it breaks down: degrees l ≳ 12 of the map cannot be matched by non-negative lobes on a
fixed grid, and the grid's ripple (at its spacing) reaches sharp GGX kernels through their
horizon clip. The errors over the 20 shared maps are measured by `relight bench light`
(experiments/results/light.md); why each default is what it is, with the measurements, is in
experiments/results/light_notes.md.

Errors (`errors`), all by quadrature over the pixels of a metric grid (the map box-filtered to
at most 512 × 256; the light is rendered there as pixel averages by `render_map` — lobes
sharper than a pixel are deposited into the pixel of their axis with their exact integral): (a) the solid-angle-
weighted relative L2 of the map, (b) diffuse irradiance `E(n) = ∫ L max(0, n·ω) dω`, (c) the
map prefiltered with a GGX lobe (`ggx_prefilter`), over 256 Fibonacci directions. (b) and (c)
report the mean over directions of `‖ΔE(n)‖ / ‖E(n)‖` (RGB norms; denominators floored at 1e-3
of their mean so black directions do not divide by zero) and the worst direction.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.colour import LUMINANCE
from relight.lighting import envmap

# The light type, its lobe grid, evaluation and light.json live in relight.lighting.light;
# re-exported here for the callers that import them from the fitter.
from relight.lighting.light import (  # noqa: F401
    SHARPNESS_C,
    Light,
    from_dict,
    level_lobes,
    load,
    radiance,
    render,
    rotate,
    save,
    to_dict,
)
from relight.sphere import healpix, quadrature, sg
from relight.sphere.directions import normalize
from relight.sphere.numerics import EXP_NEG_MAX, exp_neg

__all__ = [
    "LUMINANCE",
    "SHARPNESS_C",
    "Light",
    "Peak",
    "level_lobes",
    "detect_peaks",
    "nnls",
    "fit",
    "radiance",
    "render",
    "rotate",
    "to_dict",
    "save",
    "load",
    "from_dict",
    "ggx_prefilter",
    "metric_grid",
    "render_map",
    "errors",
]

# Peak threshold max(PEAK_MEDIAN_FACTOR · median, PEAK_MAX_FRACTION · max) (light_notes.md).
PEAK_MEDIAN_FACTOR = 1000.0
PEAK_MAX_FRACTION = 0.01
PEAK_MIN_ENERGY = 0.01
MAX_PEAKS = 8
NNLS_ITERATIONS = 1000
# The fit minimises ‖K ⊛ (light − map)‖ with K an SG kernel of sharpness FIT_BLUR × the finest
# level's λ (None: plain L2); see the module notes.
FIT_BLUR = 0.25
# The spectral term (module notes): degrees l < SPECTRAL_BANDS of the light match those of the
# map, weighted by SPECTRAL_WEIGHT × the squared Legendre spectra of the shading kernels.
SPECTRAL_BANDS = 32
SPECTRAL_WEIGHT = 100.0
SPECTRAL_ALPHAS = (0.1, 0.3)
SPECTRAL_GRID_ROWS = 128
# The lobes' Legendre spectra (`_sg_legendre`): continued fraction below, quadrature above.
SG_LAGUERRE_FROM = 400.0
LAGUERRE_NODES = 96


@dataclass
class Peak:
    """One detected peak: its lobe, the energy it carries (RGB, W·sr-units) and its pixels."""

    axis: Float[Tensor, "3"]
    sharpness: float
    amplitude: Float[Tensor, "3"]
    energy: Float[Tensor, "3"]
    pixels: int
    solid_angle: float


# --- peaks ------------------------------------------------------------------------------------


def _components(mask: np.ndarray) -> tuple[int, np.ndarray]:
    """8-connected components of a lat-long mask, merged across the u = 0/1 seam."""
    import cv2

    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    # Union the labels that touch across the seam (column 0 next to column W−1, rows ±1).
    parent = list(range(n))

    def root(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    left, right = labels[:, 0], labels[:, -1]
    for shift in (-1, 0, 1):
        r = np.roll(right, shift)
        if shift == -1:
            r[-1] = 0
        elif shift == 1:
            r[0] = 0
        for a, b in zip(left[(left > 0) & (r > 0)], r[(left > 0) & (r > 0)]):
            parent[root(a)] = root(b)
    roots = np.array([root(a) for a in range(n)])
    return n, roots[labels]


def detect_peaks(
    image: Float[Tensor, "H W 3"],
    peaks: str = "auto",
    finest_level: int = 3,
    max_peaks: int = MAX_PEAKS,
) -> tuple[list[Peak], Float[Tensor, "H W 3"]]:
    """Find compact bright regions (module notes); returns them and the map without them.

    `peaks="on"` keeps every compact component above the threshold (the brightest first, at
    most `max_peaks`); `"auto"` keeps only those with ≥ 1 % of the energy; `"off"` none.
    """
    if peaks not in ("auto", "on", "off"):
        raise ValueError(f"peaks must be 'auto', 'on' or 'off', got {peaks!r}")
    h, w = image.shape[:2]
    rgb = image.to(torch.float64)
    if peaks == "off":
        return [], rgb
    lum = rgb @ torch.tensor(LUMINANCE, dtype=torch.float64)
    omega = envmap.solid_angles(h, w)
    weighted = lum * omega
    total = float(weighted.sum())
    peak_lum = float(lum.max())
    if total <= 0.0:
        return [], rgb
    threshold = max(PEAK_MEDIAN_FACTOR * float(lum.median()), PEAK_MAX_FRACTION * peak_lum)
    mask = (lum > threshold).numpy()
    if not mask.any():
        return [], rgb
    n, labels = _components(mask)
    max_area = healpix.pixel_solid_angle(healpix.nside_for_level(finest_level)) / 4.0
    # Area, energy and row span of every component at once; each peak is then worked on in
    # the slab of rows it spans (full width, so wrapping in u needs no special case) — a
    # full-resolution pass per component cost ~0.2 s, 1.5 s on a map with 8 peaks.
    rows, cols = np.nonzero(labels)
    ids = labels[rows, cols]
    omega_np, energy_np = omega.numpy(), weighted.numpy()
    area = np.bincount(ids, omega_np[rows, cols], minlength=n)
    energy = np.bincount(ids, energy_np[rows, cols], minlength=n)
    first = np.full(n, h, np.int64)
    last = np.full(n, -1, np.int64)
    np.minimum.at(first, ids, rows)
    np.maximum.at(last, ids, rows)
    keep = (area > 0) & (area <= max_area)
    if peaks == "auto":
        keep &= energy >= PEAK_MIN_ENERGY * total
    candidates = sorted(np.nonzero(keep)[0].tolist(), key=lambda label: -energy[label])[:max_peaks]
    theta = math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    # Spread of the energy inside one pixel cell (a uniform a × b cell has mean squared
    # angle (a² + b²)/12; 1 − cos ≈ angle²/2).
    cell_var = ((math.pi / h) ** 2 + (2 * math.pi / w * torch.sin(theta)) ** 2) / 24.0
    dirs = envmap.directions(h, w)
    residual = rgb.clone()
    found = []
    for label in candidates:
        slab = slice(max(int(first[label]) - 1, 0), min(int(last[label]) + 2, h))
        inside = torch.from_numpy(labels[slab] == label)
        found.append(
            _take_peak(residual[slab], lum[slab], inside, omega[slab], dirs[slab], cell_var[slab])
        )
    return found, residual


def _take_peak(residual, lum, inside, omega, dirs, cell_var) -> Peak:
    """Lower the peak's pixels to the ring's luminance in `residual` (in place); return its lobe.

    All arguments are the rows of the map around the peak (full width), `residual` a view.
    """
    import cv2

    # The 3 × 3 ring wraps in u: dilate a copy padded by one column on each side.
    padded = np.pad(inside.numpy().astype(np.uint8), ((0, 0), (1, 1)), mode="wrap")
    ring = cv2.dilate(padded, np.ones((3, 3), np.uint8))[:, 1:-1]
    ring = torch.from_numpy(ring.astype(bool)) & ~inside
    background = float(lum[ring].mean()) if bool(ring.any()) else 0.0
    scale = torch.where(
        lum > background, background / lum.clamp_min(1e-300), torch.ones_like(lum)
    )
    scale = torch.where(inside, scale, torch.ones_like(scale))
    removed = residual * (1.0 - scale)[..., None]
    residual.mul_(scale[..., None])
    energy_rgb = (removed * omega[..., None]).sum((0, 1))
    weight = (removed @ torch.tensor(LUMINANCE, dtype=torch.float64)) * omega
    total = weight.sum()
    m = (weight[..., None] * dirs).sum((0, 1)) / total
    within = (weight * cell_var[:, None]).sum() / total
    spread = (1.0 - torch.linalg.vector_norm(m)).clamp_min(0.0) + within
    lam = float(1.0 / spread)
    amplitude = energy_rgb / sg.integral(torch.tensor(lam, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
    return Peak(normalize(m), lam, amplitude, energy_rgb, int(inside.sum()), float(omega[inside].sum()))


# --- least squares ----------------------------------------------------------------------------


def _columns(M: Tensor, X: Tensor) -> Tensor:
    """M @ X one column at a time: matrix-vector products stay fast on few, shared cores,
    where this torch build's multi-threaded GEMM with 2–16 columns runs up to 50× slower."""
    return torch.stack([M @ X[:, j] for j in range(X.shape[1])], dim=1)


def _times(M: Tensor, X: Tensor) -> Tensor:
    """M @ X `[K, C]` as `(Xᵀ Mᵀ)ᵀ`: with one thread, the row-vector product reads M once for
    all C columns (3 matrix-vector products read it C times; 2.7× slower at K = 1020)."""
    return (X.T @ M.T).T


def _nnls_rows(
    A: Float[Tensor, "K K"],
    b: Float[Tensor, "K C"],
    x0: Float[Tensor, "K C"] | None = None,
    iterations: int = NNLS_ITERATIONS,
) -> Float[Tensor, "K C"]:
    """`nnls` for all columns at once (the same Jacobi-scaled FISTA with per-column restart),
    iterating on the rows `Xᵀ` so that each step is one product `Yᵀ A` (A symmetric)."""
    tiny = torch.finfo(A.dtype).tiny
    scale = A.diagonal().clamp_min(tiny).rsqrt()
    A = scale[:, None] * A * scale[None, :]
    step = 1.0 / _largest_eigenvalue(A)
    A = A * step
    B = b.T.to(A.dtype) * (scale * step)[None, :]
    X = torch.zeros_like(B) if x0 is None else x0.T.to(A.dtype).clamp_min(0.0) / scale[None, :]
    Y, t = X, torch.ones(B.shape[0], 1, dtype=A.dtype)
    for _ in range(iterations):
        gradient = Y @ A - B
        X_new = (Y - gradient).clamp_min(0.0)
        t_new = 0.5 * (1.0 + torch.sqrt(1.0 + 4.0 * t * t))
        # Restart a column's momentum when it points uphill (O'Donoghue & Candès 2015).
        restart = ((X_new - X) * gradient).sum(1, keepdim=True) > 0.0
        t_new = torch.where(restart, torch.ones_like(t_new), t_new)
        Y = torch.where(restart, X_new, X_new + ((t - 1.0) / t_new) * (X_new - X))
        X, t = X_new, t_new
    return (X * scale[None, :]).T.to(b.dtype)


def nnls(
    A: Float[Tensor, "K K"],
    b: Float[Tensor, "K C"],
    x0: Float[Tensor, "K C"] | None = None,
    iterations: int = NNLS_ITERATIONS,
    eigen_start: Float[Tensor, "K"] | None = None,
) -> Float[Tensor, "K C"]:
    """argmin_{x ≥ 0} ½ xᵀAx − bᵀx for each column of b, by Jacobi-scaled FISTA with restart.

    `A` must be symmetric positive semi-definite. FISTA runs on `z = D^½ x` (the same
    orthant), `D = diag(A)`, with the step `1/λ_max(D^-½ A D^-½)` from power iteration: every
    lobe steps by its own curvature (one step for all is set by the broadest lobes; module
    notes). Runs in A's dtype; returns b's dtype. `eigen_start` seeds the power iteration (default
    all ones; a matrix with a null space containing that vector, such as a prior on the colour
    of lobes, needs another start, or the step comes out too long and FISTA diverges).
    """
    tiny = torch.finfo(A.dtype).tiny
    scale = A.diagonal().clamp_min(tiny).rsqrt()
    A = scale[:, None] * A * scale[None, :]
    step = 1.0 / _largest_eigenvalue(A, start=eigen_start)
    A = A * step
    out = []
    for j in range(b.shape[1]):
        bj = b[:, j].to(A.dtype) * (scale * step)
        x = torch.zeros_like(bj) if x0 is None else x0[:, j].to(A.dtype).clamp_min(0.0) / scale
        y, t = x, 1.0
        for _ in range(iterations):
            gradient = A @ y - bj
            x_new = (y - gradient).clamp_min(0.0)
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            # Restart the momentum when it points uphill (O'Donoghue & Candès 2015).
            if float(torch.dot(x_new - x, gradient)) > 0.0:
                t_new, y = 1.0, x_new
            else:
                y = x_new + ((t - 1.0) / t_new) * (x_new - x)
            x, t = x_new, t_new
        out.append(x * scale)
    return torch.stack(out, dim=1).to(b.dtype)


def _largest_eigenvalue(A: Float[Tensor, "K K"], iterations: int = 30, start: Tensor | None = None) -> float:
    """λ_max of a symmetric PSD matrix by power iteration, padded by 2 % (a step of 1/λ must
    not exceed the true 1/λ_max, and 30 iterations from the all-ones start under-estimate)."""
    v = torch.ones(A.shape[0], dtype=A.dtype) if start is None else start.to(A.dtype)
    for _ in range(iterations):
        v = A @ v
        v = v / torch.linalg.vector_norm(v).clamp_min(torch.finfo(A.dtype).tiny)
    return 1.02 * float(torch.dot(v, A @ v)) + torch.finfo(A.dtype).tiny


def _blurred(lam: Tensor, blur: float) -> tuple[Tensor, Tensor]:
    """Sharpness and amplitude of G(λ, μ=1) convolved with a unit-mass SG kernel of sharpness
    `blur` (∞: no blur): 1/λ' = 1/λ + 1/blur (variances add), μ' keeps the integral."""
    if math.isinf(blur):
        return lam, torch.ones_like(lam)
    lam_b = lam * blur / (lam + blur)
    return lam_b, sg.one_minus_exp_neg_over_x(2 * lam) / sg.one_minus_exp_neg_over_x(2 * lam_b)


def _ggx_distribution(cos: Tensor, alpha: float) -> Tensor:
    """GGX `D(h)` at `(n·h)² = (1 + ω·r)/2`, h the half vector of ω and r (0 below r's horizon)."""
    from relight.brdf import microfacet

    nh2 = (0.5 * (1.0 + cos)).clamp_min(0.0)
    d = microfacet.ggx_d(nh2.sqrt(), 1.0 - nh2, torch.full_like(cos, alpha))
    return torch.where(cos > 0.0, d, torch.zeros_like(d))


@functools.lru_cache(maxsize=4)
def _gauss_legendre(nodes: int) -> tuple[Tensor, Tensor]:
    return tuple(torch.from_numpy(a) for a in quadrature.gauss_legendre(nodes))


def _legendre_spectrum(profile, bands: int, nodes: int = 256) -> Tensor:
    """Funk–Hecke coefficients `g_l = 2π ∫ f(t) P_l(t) dt / ∫ f` (l < bands) of a zonal f(t).

    Convolving a map with the unit-mass kernel f multiplies its degree-l SH coefficients by
    g_l. Gauss–Legendre with `nodes` nodes on each of t ∈ [−1, 0] and [0, 1], so the horizon
    (a kink of the clamped cosine, a jump of the clipped GGX lobe) is a node boundary; float64.
    """
    x, weights = _gauss_legendre(nodes)
    t = torch.cat([(x - 1.0) / 2.0, (x + 1.0) / 2.0])
    f = profile(t) * torch.cat([weights, weights]) / 2.0
    p_prev, p = torch.zeros_like(t), torch.ones_like(t)
    out = []
    for l in range(bands):
        out.append(float((f * p).sum()))
        p, p_prev = ((2 * l + 1) * t * p - l * p_prev) / (l + 1), p
    return torch.tensor(out, dtype=torch.float64) / out[0]


@functools.lru_cache(maxsize=4)
def _band_weights(bands: int, alphas: tuple[float, ...]) -> Tensor:
    """`[bands]` mean squared spectrum of the clamped cosine and the GGX kernels of `alphas`."""
    profiles = [lambda t: t.clamp_min(0.0)] + [functools.partial(_ggx_distribution, alpha=a) for a in alphas]
    return torch.stack([_legendre_spectrum(f, bands) ** 2 for f in profiles]).mean(0)


def _sg_legendre(lam: Float[Tensor, "K"], bands: int) -> Float[Tensor, "K L"]:
    """Funk–Hecke coefficients `4π e^{−λ} i_l(λ) = 2π ∫ exp(λ(t − 1)) P_l(t) dt`, l < bands, float64.

    `i_l` is the modified spherical Bessel function; no special-function library (scipy's
    `ive` cost a 0.3–0.5 s import per process). l = 0 is the SG's integral `2π(1 − e^{−2λ})/λ`.
    For λ < SG_LAGUERRE_FROM the ratios `i_l / i_{l−1} = 1 / ((2l + 1)/λ + i_{l+1}/i_l)` by
    their continued fraction from far above (Miller's backward recurrence, in ratios so
    nothing overflows; it converges once the terms (2l + 1)/λ dominate). For sharper lobes,
    Gauss–Laguerre in `s = λ(1 − t)`: `(2π/λ) ∫_0^∞ e^{−s} P_l(1 − s/λ) ds`, exact for the
    polynomial P_l but for the tail t < −1, whose weight is below e^{−2λ + l²/2λ} (≤ 1e-19 at
    λ ≥ 400, l < 32). Both agree with 60-digit quadrature to ~1e-13 (tests).
    """
    lam = lam.double()
    out = torch.empty(lam.shape[0], bands, dtype=torch.float64)
    out[:, 0] = sg.integral(lam, torch.ones_like(lam))
    small = lam < SG_LAGUERRE_FROM
    if bool(small.any()) and bands > 1:
        x = lam[small]
        start = bands + 60 + int(2.0 * float(x.detach().max()))
        ratio = torch.zeros_like(x)
        ratios = [None] * bands
        for l in range(start, 0, -1):
            ratio = 1.0 / ((2 * l + 1) / x + ratio)
            if l < bands:
                ratios[l] = ratio
        out[small, 1:] = out[small, :1] * torch.cumprod(torch.stack(ratios[1:], dim=-1), dim=-1)
    if bool((~small).any()):
        s, weights = _gauss_laguerre(LAGUERRE_NODES)
        l_big = lam[~small, None]
        t = 1.0 - s[None] / l_big
        out[~small] = (2.0 * math.pi / l_big) * _legendre_moments(weights[None].expand_as(t), t, bands)
    return out


def _legendre_moments(f: Tensor, t: Tensor, bands: int) -> Tensor:
    """`[K, bands]` Σ_n f_kn P_l(t_kn), P_l by the three-term recurrence."""
    p_prev, p = torch.zeros_like(t), torch.ones_like(t)
    out = []
    for l in range(bands):
        out.append((f * p).sum(-1))
        p, p_prev = ((2 * l + 1) * t * p - l * p_prev) / (l + 1), p
    return torch.stack(out, dim=-1)


@functools.lru_cache(maxsize=2)
def _gauss_laguerre(nodes: int) -> tuple[Tensor, Tensor]:
    return tuple(torch.from_numpy(a) for a in np.polynomial.laguerre.laggauss(nodes))


def _degrees(bands: int) -> Tensor:
    """`[bands²]` the degree l of each SH coefficient (index l(l+1) + m, `sphere.sh`)."""
    return torch.arange(bands).repeat_interleave(torch.arange(1, 2 * bands, 2))


def _spectral_rows(axes: Tensor, lam: Tensor, bands: int) -> Float[Tensor, "K N"]:
    """`[K, bands²]` SH coefficients of the unit-amplitude lobes: `4π e^{−λ} i_l(λ) Y_lm(ξ)`."""
    from relight.sphere import sh

    return _sg_legendre(lam, bands)[:, _degrees(bands)] * sh.evaluate(axes, bands)


def gram_matrix(
    axes1: Float[Tensor, "K 3"], lam1: Float[Tensor, "K"], mu1: Float[Tensor, "K"],
    axes2: Float[Tensor, "M 3"], lam2: Float[Tensor, "M"], mu2: Float[Tensor, "M"],
    rows: int = 512,
) -> Float[Tensor, "K M"]:
    """`[K, M]` float32 inner products `∫ G_k G_m dω` of unit-norm-axis SGs (float64 inputs).

    The stable form of `sg.inner_product`: `4π μμ' e^{d} (1 − e^{−2r})/(2r)` with
    `r = ‖λξ + λ'ξ'‖` and `d = r − λ − λ' = −λλ'‖ξ − ξ'‖² / (r + λ + λ')` ≤ 0, the geometry in
    float64 and the exponentials in float32 (on this CPU float64 `exp` is ~40× slower); blocks
    of `rows` rows bound the memory.
    """
    out = []
    for s in range(0, axes1.shape[0], rows):
        a, l1, m1 = axes1[s : s + rows], lam1[s : s + rows, None], mu1[s : s + rows, None]
        dist2 = (2.0 - 2.0 * (a @ axes2.T)).clamp_min(0.0)
        total = l1 + lam2[None]
        r = (total.square() - l1 * lam2[None] * dist2).clamp_min(0.0).sqrt()
        d = -(l1 * lam2[None] * dist2) / (r + total).clamp_min(torch.finfo(torch.float64).tiny)
        value = exp_neg((-d).float()) * sg.one_minus_exp_neg_over_x((2.0 * r).float())
        out.append((4.0 * math.pi) * (m1 * mu2[None]).float() * value)
    return torch.cat(out) if out else torch.zeros(0, axes2.shape[0])


@functools.lru_cache(maxsize=8)
def _grid_lobes(
    levels: int, c: float, blur: float, spectral_weight: float = 0.0, bands: int = SPECTRAL_BANDS
) -> tuple[Tensor, Tensor, Tensor, Tensor | None, list[int]]:
    """Axes, sharpness, float32 normal matrix of levels 0..levels−1, the spectral projector
    `[K, bands²]` (None without the term) and the level sizes.

    The normal matrix is the Gram of the blurred lobes K ⊛ G_k (`_blurred`, the analytic
    `sg.inner_product`) plus the spectral term's `β Sᵀ diag(w) S` (S the lobes' SH
    coefficients, `_spectral_rows`); the projector is `β Sᵀ diag(w)`, which maps the map's
    SH coefficients to the term's right-hand side. Cached: the grid is fixed, so a video or a
    benchmark builds it once (8 entries hold L = 1..5 at once: at L = 5 the spectral product
    alone is 17 GFLOP, and evicting it made a sweep over L rebuild it for every map).
    """
    parts = [level_lobes(level, c) for level in range(levels)]
    axes = torch.cat([a for a, _ in parts]) if parts else torch.zeros(0, 3, dtype=torch.float64)
    lam = torch.cat([s for _, s in parts]) if parts else torch.zeros(0, dtype=torch.float64)
    lam_b, mu_b = _blurred(lam, blur)
    normal = gram_matrix(axes, lam_b, mu_b, axes, lam_b, mu_b).double()
    projector = None
    if spectral_weight > 0.0:
        rows = _spectral_rows(axes, lam, bands)
        projector = spectral_weight * rows * _band_weights(bands, SPECTRAL_ALPHAS)[_degrees(bands)]
        normal = normal + projector @ rows.T
        projector = projector.to(torch.float32)
    return axes, lam, normal.to(torch.float32), projector, [a.shape[0] for a, _ in parts]


@functools.lru_cache(maxsize=8)
def _sh_rows(h: int, w: int, bands: int) -> tuple[Tensor, Tensor, Tensor]:
    """Separable factors of the real SH on an h × w lat-long grid (cached), float64.

    On a lat-long grid `Y_l,±m(θ_i, φ_j) = A_l|m|(θ_i) · {cos, sin}(|m| φ_j)` (`sphere.sh`'s
    convention), `A` being `sh.evaluate` at azimuth 0 of each row. Returns `A [h, bands²]`
    (each coefficient's row factor), the column factors `[2, bands, w]` (cos mφ_j, sin mφ_j)
    and the rows' pixel solid angles `[h]`.
    """
    from relight.sphere import sh

    dirs = envmap.directions(h, w).to(torch.float64)
    cos_theta = dirs[:, 0, 1]
    sin_theta = torch.linalg.vector_norm(dirs[:, 0, [0, 2]], dim=-1)
    # local axes (d.x, −d.z, d.y): azimuth 0 is world +X, in the plane of the row
    row_dirs = torch.stack([sin_theta, cos_theta, torch.zeros_like(cos_theta)], dim=-1)
    degrees = _degrees(bands)
    order = torch.arange(bands * bands) - degrees * (degrees + 1)
    row = sh.evaluate(row_dirs, bands)[:, degrees * (degrees + 1) + order.abs()]
    phi = torch.atan2(-dirs[h // 2, :, 2], dirs[h // 2, :, 0])
    angle = torch.arange(bands, dtype=torch.float64)[:, None] * phi[None, :]
    omega = envmap.solid_angles(h, w)[:, 0].to(torch.float64)
    return row, torch.stack([torch.cos(angle), torch.sin(angle)]), omega


def _orders(bands: int) -> Tensor:
    degrees = _degrees(bands)
    return torch.arange(bands * bands) - degrees * (degrees + 1)


def sh_transform(image: Float[Tensor, "H W 3"], bands: int) -> Float[Tensor, "N 3"]:
    """SH coefficients `[bands², 3]` of a lat-long map by pixel quadrature, float64.

    `Σ_p Y_i(ω_p) L(ω_p) ΔΩ_p` over the pixel centres, computed separably (a sum over each row's
    azimuths, then over rows: O(H·W·bands + H·bands²) instead of O(H·W·bands²)); equal to
    `sh.project_samples` on the pixel directions and solid angles to rounding.
    """
    h, w = image.shape[:2]
    row, trig, omega = _sh_rows(h, w, bands)
    order = _orders(bands)
    # Σ_j {cos, sin}(mφ_j) L_ij per row and order: [2, h, bands, 3]
    parts = torch.einsum("smw,hwc->shmc", trig, image.to(torch.float64))
    per_row = parts[(order < 0).long(), :, order.abs()]  # [bands², h, 3]
    return torch.einsum("hi,ihc->ic", row * omega[:, None], per_row)


def sh_synthesis(coeffs: Float[Tensor, "N 3"], h: int, w: int) -> Float[Tensor, "H W 3"]:
    """The SH expansion `Σ_i c_i Y_i(ω)` at the pixel centres of an h × w lat-long grid, float64
    (separably, as `sh_transform`; equal to `sh.synthesize` there to rounding)."""
    bands = math.isqrt(coeffs.shape[0])
    row, trig, _ = _sh_rows(h, w, bands)
    order = _orders(bands)
    per_row = row[:, :, None] * coeffs.to(torch.float64)[None]  # [h, bands², 3]
    parts = torch.zeros(2, h, bands, coeffs.shape[1], dtype=torch.float64)
    for s_ in (0, 1):
        sel = (order < 0) if s_ else (order >= 0)
        parts[s_].index_add_(1, order.abs()[sel], per_row[:, sel])
    return torch.einsum("shmc,smw->hwc", parts, trig)


def _map_spectrum(grid: Float[Tensor, "H W 3"], bands: int) -> Float[Tensor, "N 3"]:
    """SH coefficients `[bands², 3]` of a map by pixel quadrature, on ≤ SPECTRAL_GRID_ROWS rows."""
    factor = 1
    while grid.shape[0] // factor > SPECTRAL_GRID_ROWS and grid.shape[0] % (2 * factor) == 0:
        factor *= 2
    return sh_transform(envmap.downsample(grid, factor), bands).to(torch.float32)


def _design_rows(level: int, c: float, blur: float, h: int, w: int, rows: slice) -> Tensor:
    """(K ⊛ K ⊛ G_k)(ω_p) `[k, P]` float32 for lobes `rows` of level ℓ at an h × w grid's pixels.

    ∫ (K⊛G_k)(K⊛L) = ∫ (K⊛K⊛G_k) L, and K ⊛ K is the kernel of sharpness blur/2. λ(ξ·ω − 1)
    through one product is accurate here (grid lobes have λ ≲ 1e5).
    """
    axes, lam = level_lobes(level, c)
    axes, lam = axes[rows], lam[rows]
    return _lobe_rows(axes, lam, blur / 2, h, w)


def _lobe_rows(axes: Tensor, lam: Tensor, blur: float, h: int, w: int) -> Float[Tensor, "K P"]:
    """(K' ⊛ G_k)(ω_p) `[K, P]` float32 at an h × w grid's pixels, K' the unit-mass SG kernel of
    sharpness `blur` (∞: none), for unit-amplitude lobes (axes float64 `[K, 3]`, sharpness `[K]`).

    The exponent `λ'ξ·ω − λ'` is one matrix product (float32; its rounding is λ'·6e-8, nothing
    for grid lobes, λ ≲ 1e5); exponents below −EXP_NEG_MAX are floored there (exp's
    underflow path is slow and most pixels are far out in a fine lobe's tail).
    """
    lam_b, mu_b = _blurred(lam, blur)
    dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
    lam32 = lam_b.to(torch.float32)[:, None]
    out = torch.addmm(-lam32, lam32 * axes.to(torch.float32), dirs.T)
    return out.clamp_min_(-EXP_NEG_MAX).exp_().mul_(mu_b.to(torch.float32)[:, None])


@functools.lru_cache(maxsize=16)
def _design(level: int, c: float, blur: float, h: int, w: int) -> Tensor:
    """All of level ℓ's `_design_rows`, cached (≤ 130 MB: levels 0–3 on 256 × 128).

    Entries depend on the level count (the blur and the grid do): 16 hold L = 1..5 at once,
    so a sweep over L does not evict and rebuild them (8 did: 1.8 s instead of 0.6 s at L = 4).
    """
    return _design_rows(level, c, blur, h, w, slice(None))


def lobe_rhs(
    axes: Float[Tensor, "K 3"], lam: Float[Tensor, "K"], blur: float, h: int, w: int,
    target: Float[Tensor, "P C"], block: int = 1024,
) -> Float[Tensor, "K C"]:
    """`Σ_p (K'⊛G_k)(ω_p) target_p` float32 over an h × w grid's pixels (`_lobe_rows`, kernel
    sharpness `blur`), streamed over blocks of pixels so no `[K, P]` matrix is kept: each
    block's rows are formed and used while they are in cache."""
    dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
    lam_b, mu_b = _blurred(lam, blur)
    lam32 = lam_b.to(torch.float32)[:, None]
    scaled_axes = lam32 * axes.to(torch.float32)
    out = torch.zeros(axes.shape[0], target.shape[1], dtype=torch.float32)
    target = target.to(torch.float32)
    for s in range(0, dirs.shape[0], block):
        rows = torch.addmm(-lam32, scaled_axes, dirs[s : s + block].T)
        out.addmm_(rows.clamp_min_(-EXP_NEG_MAX).exp_(), target[s : s + block])
    return out * mu_b.to(torch.float32)[:, None]


def _fit_grid(h: int, levels: int) -> int:
    """Box-filter factor leaving ≥ 16·2^(levels−1) rows: ≥ 5 rows per finest-level spacing."""
    rows = max(32, 16 * 2 ** max(levels - 1, 0))
    factor = 1
    while h % (2 * factor) == 0 and h // (2 * factor) >= rows:
        factor *= 2
    return factor


def energy_scaled(lam: Float[Tensor, "K"], amplitudes: Float[Tensor, "K 3"], energy: Float[Tensor, "3"]
                  ) -> tuple[Float[Tensor, "K 3"], Float[Tensor, "3"]]:
    """The amplitudes rescaled per channel so the lobes carry the map's `energy` (∫ L dω), and
    the scale (1 for a channel whose lobes carry nothing)."""
    carried = sg.integral(lam[:, None], amplitudes).sum(0)
    scale = torch.where(carried > 0, energy / carried.clamp_min(torch.finfo(torch.float64).tiny),
                        torch.ones(3, dtype=torch.float64))
    return amplitudes * scale, scale


def fit(
    image: Float[Tensor, "H W 3"],
    levels: int = 4,
    peaks: str = "auto",
    refine: bool = True,
    c: float = SHARPNESS_C,
    blur: float | None = FIT_BLUR,
    warm_start: Light | None = None,
    iterations: int = NNLS_ITERATIONS,
    conserve_energy: bool = True,
    spectral_weight: float = SPECTRAL_WEIGHT,
    spectral_bands: int = SPECTRAL_BANDS,
) -> Light:
    """Fit an SRBF light to a lat-long map (module notes). `levels=4` gives levels 0–3.

    `c` sets the grid sharpness `λ_ℓ = c / spacing_ℓ²`, `blur` the fit's blur relative to the
    finest level's λ (None: plain L2), `iterations` the NNLS iterations per solve,
    `spectral_weight` (β, 0: off) and `spectral_bands` the spectral term (module notes).

    `image` is `[H, W, 3]` linear radiance (any float dtype, CPU); the light is float64.
    `warm_start` (a light fitted with the same `levels`, `c`, e.g. the previous video frame)
    seeds the joint refinement, which converges to the same optimum as a cold fit (the NNLS
    converges) in fewer iterations. `conserve_energy` rescales the grid amplitudes per channel
    so that they carry the energy of the map less its peaks (module notes, step 4).
    `meta` reports the levels, the peaks found and left out, and the fit time.
    """
    if not 1 <= levels <= 7:
        raise ValueError(f"levels must be in 1..7, got {levels}")
    start = time.perf_counter()
    h = image.shape[0]
    found, residual = detect_peaks(image, peaks, finest_level=max(levels - 1, 0))
    factor = _fit_grid(h, levels)
    grid = envmap.downsample(residual, factor)
    gh, gw = grid.shape[:2]
    target = grid.reshape(-1, 3) * envmap.solid_angles(gh, gw).reshape(-1, 1)
    energy = target.sum(0)  # float64; box filtering kept the residual's energy
    target = target.to(torch.float32)
    finest = c / healpix.angular_spacing(2 ** (levels - 1)) ** 2
    lam_blur = math.inf if blur is None else blur * finest
    axes, lam, gram, projector, sizes = _grid_lobes(levels, c, lam_blur, spectral_weight, spectral_bands)
    # b_k = ∫ (K⊛G_k)(K⊛L); the residual of the coarser levels enters through the Gram
    # (b − A_{ℓ,<ℓ} μ_{<ℓ} is the right-hand side of the residual), so the map is read once.
    rhs = lobe_rhs(axes, lam, lam_blur / 2, gh, gw, target)
    if projector is not None:
        rhs = rhs + _times(projector, _map_spectrum(grid, spectral_bands))
    warm = warm_start is not None and warm_start.meta.get("grid_lobes") == len(axes)
    if warm:
        amplitudes = warm_start.amplitudes[: len(axes)].to(torch.float32)
    else:
        amplitudes, offset = torch.zeros_like(rhs), 0
        # With the joint refinement after it, the coarse-to-fine pass is only its start.
        level_iterations = max(iterations // 10, 1) if refine and levels > 1 else iterations
        for size in sizes:
            level = slice(offset, offset + size)
            b = rhs[level] - _times(gram[level, :offset], amplitudes[:offset])
            amplitudes[level] = _nnls_rows(gram[level, level], b, iterations=level_iterations)
            offset += size
    if refine and (levels > 1 or warm):
        amplitudes = _nnls_rows(gram, rhs, amplitudes, iterations)
    amplitudes = amplitudes.to(torch.float64)
    amplitudes, scale = energy_scaled(lam, amplitudes, energy) if conserve_energy else (
        amplitudes, torch.ones(3, dtype=torch.float64))
    light = Light(axes, lam, amplitudes)
    grid_lobes = len(light)
    if found:
        light = light.cat(
            Light(
                torch.stack([p.axis for p in found]),
                torch.tensor([p.sharpness for p in found], dtype=torch.float64),
                torch.stack([p.amplitude for p in found]),
            )
        )
    light.meta = {
        "levels": levels,
        "sharpness_c": c,
        "fit_blur": blur,
        "spectral_weight": spectral_weight,
        "spectral_bands": spectral_bands,
        "grid_lobes": grid_lobes,
        "refine": refine,
        "warm_start": warm,
        "energy_scale": scale.tolist(),
        "peaks_mode": peaks,
        "peaks": [
            {"pixels": p.pixels, "solid_angle_sr": p.solid_angle, "energy": p.energy.tolist()}
            for p in found
        ],
        "left_out": [] if found or peaks == "off" else ["peaks: no compact peak in this map"],
        "fit_grid": [gh, gw],
        "time_s": time.perf_counter() - start,
    }
    return light


# --- errors -----------------------------------------------------------------------------------


def _ggx_kernel(directions: Tensor, dirs: Tensor, weights: Tensor, alpha: float) -> Tensor:
    """Rows `p(ω_p | r) ΔΩ_p` of `ggx_prefilter`, normalised to sum to 1."""
    kernel = _ggx_distribution(directions @ dirs.T, alpha) * weights
    return kernel / kernel.sum(1, keepdim=True)


def ggx_prefilter(
    image: Float[Tensor, "H W 3"], directions: Float[Tensor, "N 3"], alpha: float
) -> Float[Tensor, "N 3"]:
    """The map filtered with a GGX lobe around each direction r, by quadrature over pixels.

    The kernel is the distribution of GGX-reflected directions for normal = view = r,
    `p(ω) = D(h)/4` with `h = normalize(ω + r)` on the hemisphere r·ω > 0 (the pdf of
    `D(h)(n·h)` sampling mapped to ω), normalised by its own quadrature — the "prefiltered
    environment map" of split-sum rendering. A minimal stand-in until the BRDF library exists.
    """
    h, w = image.shape[:2]
    dirs = envmap.directions(h, w).reshape(-1, 3)
    weights = envmap.solid_angles(h, w).reshape(-1)
    values = image.reshape(-1, 3).to(torch.float64)
    return torch.cat(
        [_columns(_ggx_kernel(r, dirs, weights, alpha), values) for r in directions.to(torch.float64).split(64)]
    )


def _filtered(values: Float[Tensor, "P C"], h: int, w: int, n_directions: int, alphas: tuple[float, ...],
              block: int = 16) -> dict[str, Tensor]:
    """The quadrature of (b) and (c) applied to `values` (an h × w grid's pixels, float32):
    `irradiance` `[n_directions, C]` = Σ_p max(0, n·ω_p) ΔΩ_p v_p and `glossy_{α}` the GGX
    prefilter's normalised rows times v, float64 out.

    Rows formed in float32 from closed forms (`max(0, n·ω) ΔΩ`; GGX `D = α²/(π(α² c² + s²)²)`
    with `c² = (1 + ω·r)/2`, `s² = ‖ω − r‖²/4`, no cancellation near r) `block` directions at a
    time and used while in cache: as fast as one product with all rows kept, without building
    them (0.15 s at 256 × 128: most of a one-shot error report).
    """
    normals, _ = quadrature.fibonacci(n_directions)
    normals = normals.to(torch.float32)
    dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
    weights = envmap.solid_angles(h, w).reshape(-1).to(torch.float32)
    weighted = values * weights[:, None]
    names = ["irradiance"] + [f"glossy_{alpha:g}" for alpha in alphas]
    out: dict[str, list[Tensor]] = {name: [] for name in names}
    for n in normals.split(block):
        cos = n @ dirs.T
        out["irradiance"].append(cos.clamp_min(0.0) @ weighted)
        for alpha, name in zip(alphas, names[1:]):
            a2 = alpha * alpha
            d = (1.0 - cos).mul_(0.5).add_((1.0 + cos).mul_(0.5 * a2)).square_().reciprocal_().mul_(a2 / math.pi)
            d = d.masked_fill_(cos <= 0.0, 0.0)
            out[name].append((d @ weighted).double() / (d @ weights).double()[:, None])
    return {name: torch.cat(parts).double() for name, parts in out.items()}


def render_map(light: Light, h: int, w: int) -> Float[Tensor, "H W 3"]:
    """`render` (pixel averages, float64 out) with the lobes wider than a pixel evaluated in
    float32 — the exponent in the cancellation-free form `−λ‖ω − ξ‖²/2` — and summed in float64.

    Relative differences from `render` are ~1e-7 of the map's scale; on this CPU float64 `exp`
    is ~40× slower than float32's, and this is what the error report and the benches render.
    """
    omega = envmap.solid_angles(h, w)
    sharp = light.sharpness * omega[h // 2, 0] > 0.5
    image = render(Light(light.axes[sharp], light.sharpness[sharp], light.amplitudes[sharp]), h, w)
    wide = ~sharp
    if bool(wide.any()):
        axes = normalize(light.axes[wide]).to(torch.float32)
        lam = light.sharpness[wide].to(torch.float32)
        amps = light.amplitudes[wide].to(torch.float32)
        dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
        out = image.reshape(-1, 3)
        # ‖ω − ξ‖² = 2 − 2ω·ξ: blocks of pixels, each one product; (−λ/2)·‖ω − ξ‖²
        for start in range(0, dirs.shape[0], 4096):
            d = dirs[start : start + 4096]
            dist2 = torch.addmm(torch.full((1,), 2.0), d, axes.T, alpha=-2.0).clamp_min_(0.0)
            # exponents floored at −EXP_NEG_MAX (exp's underflow path is ~20× slower)
            values = dist2.mul_(-0.5 * lam).clamp_min_(-EXP_NEG_MAX).exp_() @ amps
            out[start : start + 4096] += values.double()
    return image


def _relative(estimate: Tensor, reference: Tensor) -> tuple[float, float]:
    num = torch.linalg.vector_norm(estimate - reference, dim=-1)
    den = torch.linalg.vector_norm(reference, dim=-1)
    den = den.clamp_min(max(1e-3 * float(den.mean()), torch.finfo(den.dtype).tiny))
    rel = num / den
    return float(rel.mean()), float(rel.max())


def metric_grid(image: Float[Tensor, "H W 3"], max_width: int = 512) -> Tensor:
    """The map box-filtered (energy-preserving) to at most `max_width` columns, float64."""
    factor = 1
    while image.shape[1] // factor > max_width and image.shape[0] % (2 * factor) == 0:
        factor *= 2
    return envmap.downsample(image.to(torch.float64), factor)


def errors(
    reference: Float[Tensor, "H W 3"],
    approximation: Float[Tensor, "H W 3"],
    n_directions: int = 256,
    alphas: tuple[float, ...] = (0.1, 0.3),
) -> dict:
    """Errors (a)–(c) of the module notes between two maps on the same metric grid.

    The quadrature rows are float32 (`_filtered`); values are summed in float64 after a
    per-map scale, so maps up to float32's range are measured without overflow.
    """
    h, w = reference.shape[:2]
    omega = envmap.solid_angles(h, w)[..., None]
    ref, approx = reference.to(torch.float64), approximation.to(torch.float64)
    scale = float(ref.abs().max().clamp_min(torch.finfo(torch.float64).tiny))
    num = float((((approx - ref) / scale) ** 2 * omega).sum().sqrt())
    den = float(((ref / scale) ** 2 * omega).sum().sqrt())
    result = {"rel_l2": num / den if den > 0 else 0.0}
    ref32 = (ref / scale).reshape(-1, 3).float()
    approx32 = (approx / scale).reshape(-1, 3).float()
    both = torch.cat([approx32, ref32], dim=1)
    for name, values in _filtered(both, h, w, n_directions, tuple(alphas)).items():
        mean, worst = _relative(values[:, :3], values[:, 3:])
        key = "irradiance" if name == "irradiance" else "glossy"
        suffix = "" if name == "irradiance" else name[len("glossy") :]
        result[f"{key}_rel_err{suffix}"], result[f"{key}_max_err{suffix}"] = mean, worst
    return result
