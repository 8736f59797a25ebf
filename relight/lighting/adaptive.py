"""Adaptive SRBF lights: lobes where the light needs them, and free-lobe refinement.

`fit_adaptive` starts from one complete HEALPix level of `relight.lighting.fit`, the finest
whose 12·4^ℓ lobes take at most BASE_FRACTION of the budget (`base_level`: level 3, 768 lobes,
at B = 1024), and refines, round by round, the lobes under the largest residual into their
four HEALPix children (NESTED quad-tree, one level finer: λ × 4), up to REFINE_LEVELS below it,
until the lobe budget or the tolerance is reached, whichever comes first; a sun map spends its
refinement around the sun. `coarse=True` (with `start_level`) starts from all the levels
0..`start_level` instead, the coarse-to-fine scheme that lets a smooth map stop early on the
tolerance: at equal lobes it spends ~250 of 1024 on levels 0–2, which the GGX α = 0.1 error
pays for (experiments/results/light_notes.md: 8 → 16 of 20 maps beat SH32 there with the
single base level). Each round solves the fitter's objective (module notes of
`relight.lighting.fit`: the blurred L2 `‖K ⊛ (light − map)‖²` plus the spectral term, K of
sharpness FIT_BLUR × the finest level present, the spectral term weighted SPECTRAL_WEIGHT, 3×
the fixed grid's) by the same Jacobi-scaled NNLS, warm-started,
so the amplitudes stay ≥ 0.

- Refinement score of a leaf lobe k (one without children, below `max_level`), from the
  residual energy under it `P_k = Σ_p G_k(ω_p) ‖R_p‖² ΔΩ_p` and the map's `M_k = Σ_p G_k(ω_p)
  ‖L_p‖² ΔΩ_p` (R = map − light, L the map, on a grid of SCORE_ROWS rows, box-filtered):
  `√P_k · (∫G_k / √M_k)^(1−γ)`. γ = 1 ranks by residual energy (bright regions first, best for
  irradiance), γ = 0 by relative residual times solid angle (the GGX errors are means over
  directions of relative errors, where a dim region counts as much as a bright one);
  SCORE_GAMMA = 0.5 (the choice is measured in experiments/results/light_notes.md). A round refines the best-scoring leaves, enough to grow the lobe count by
  about GROWTH×, never past the budget.
- Tolerance: the relative L2 of R on that grid; the fit stops once it is below `tolerance`.
- Halo capture (`halo=True`): the peak lobes of `detect_peaks` remove the compact core of a
  sun, its glow stays in the map; the cells around each peak (the peak's cell and its HEALPix
  neighbours at every level down to `max_level`) are refined first, so the glow gets lobes of
  its own size instead of being left to the coarse levels.
- Budget: lobes counted are the grid lobes plus the peak lobes; where the budget cannot hold
  the start levels and all the peaks, only the brightest peaks that fit are kept.

`refine_free` then frees the lobes: their axes and sharpness are optimised (Adam on
`(v, log λ)`, ξ = v/‖v‖) on the same objective, the amplitudes re-solved by NNLS at every step
(variable projection: at the NNLS optimum the gradient in the geometry is that of the
objective with the amplitudes fixed), so they stay ≥ 0 exactly. The Gram is the stable
`4π μμ' e^{d} (1 − e^{−2r})/(2r)`, `d = −λλ'‖ξ − ξ'‖²/(r + λ + λ')` ≤ 0, differentiable with
finite gradients for any λ > 0 (tests: λ from 1e-6 to 1e7, coincident and opposite axes).
A free lobe stores 6 floats (axis, sharpness, RGB), a grid lobe 3 (its axis and sharpness are
implied by its cell).
"""

from __future__ import annotations

import math
import time

import torch
from jaxtyping import Float
from torch import Tensor

from relight.lighting import envmap
from relight.lighting import fit as F
from relight.lighting.light import SHARPNESS_C, Light
from relight.sphere import healpix, sg
from relight.sphere.directions import normalize
from relight.sphere.numerics import EXP_NEG_MAX

__all__ = ["fit_adaptive", "refine_free", "stored_floats", "gram_stable"]

GROWTH = 1.5
SCORE_GAMMA = 0.5
BLUR_LEVEL = None
SCORE_ROWS = 128
ROUND_ITERATIONS = 200
FREE_STEPS = 30
FREE_LR = 0.02


# the spectral term's weight for adaptive fits: 3× the fixed grid's F.SPECTRAL_WEIGHT (on the
# base level at B = 1024, 100 → 300 took the GGX α = 0.1 wins over SH32 from 16 to 18 of the 20
# shared maps, α = 0.3 stayed at 17; light_notes.md)
SPECTRAL_WEIGHT = 300.0

# the base level's share of the budget, and how many levels below it the refinement may go
# (at B = 1024 a second refined level was never reached, and its fit grid costs 3×)
BASE_FRACTION = 0.75
REFINE_LEVELS = 1


def base_level(budget: int) -> int:
    """The finest level whose complete grid takes at most BASE_FRACTION of `budget` (≥ 0)."""
    level = 0
    while 12 * 4 ** (level + 1) <= BASE_FRACTION * budget:
        level += 1
    return level


def _level_lam(level: int, c: float) -> float:
    return c / healpix.angular_spacing(healpix.nside_for_level(level)) ** 2


def _cell_of(level: int, dirs: Tensor) -> Tensor:
    """NESTED index of the level-ℓ cell whose centre is nearest each direction `[N, 3]`."""
    centres = healpix.centers(healpix.nside_for_level(level), nest=True)
    return (dirs.to(torch.float64) @ centres.T).argmax(1)


class _Tree:
    """The lobe set: (level, NESTED index) pairs, their axes and sharpness."""

    def __init__(self, start_level: int, c: float, coarse: bool = True):
        self.c = c
        self.level: list[int] = []
        self.index: list[int] = []
        self.has_children: list[bool] = []
        self.members: dict[tuple[int, int], int] = {}
        for level in range(0 if coarse else start_level, start_level + 1):
            for p in range(healpix.npix(healpix.nside_for_level(level))):
                self._add(level, p)

    def _add(self, level: int, p: int) -> bool:
        if (level, p) in self.members:
            return False
        self.members[(level, p)] = len(self.level)
        self.level.append(level)
        self.index.append(p)
        self.has_children.append(False)
        # a parent counts as refined once all four children are in (a halo cell alone must
        # not stop its parent's other children from being added)
        parent = self.members.get((level - 1, p // 4))
        if parent is not None:
            q = 4 * (p // 4)
            self.has_children[parent] = all((level, c) in self.members for c in range(q, q + 4))
        return True

    def refine(self, k: int, budget: int) -> int:
        """Add lobe k's children that are missing, while the count stays ≤ budget; returns added."""
        added = 0
        level, p = self.level[k], self.index[k]
        for child in range(4 * p, 4 * p + 4):
            if len(self) >= budget:
                break
            added += self._add(level + 1, child)
        return added

    def add_cell(self, level: int, p: int, budget: int) -> None:
        """Add cell (level, p) and its missing ancestors (coarse first), within the budget."""
        chain = []
        while level >= 0 and (level, p) not in self.members:
            chain.append((level, p))
            level, p = level - 1, p // 4
        for lv, q in reversed(chain):
            if len(self) >= budget:
                return
            self._add(lv, q)

    def __len__(self) -> int:
        return len(self.level)

    def lobes(self) -> tuple[Tensor, Tensor]:
        axes = torch.empty(len(self), 3, dtype=torch.float64)
        lam = torch.empty(len(self), dtype=torch.float64)
        levels = torch.tensor(self.level)
        index = torch.tensor(self.index)
        for level in sorted(set(self.level)):
            sel = levels == level
            centres = healpix.centers(healpix.nside_for_level(level), nest=True)
            axes[sel] = centres[index[sel]]
            lam[sel] = _level_lam(level, self.c)
        return axes, lam


def stored_floats(light: Light) -> int:
    """Floats a light stores: 3 per grid lobe (cell implied), 6 per free or peak lobe."""
    grid = int(light.meta.get("grid_lobes", len(light)))
    if light.meta.get("free_lobes"):
        grid = 0
    return 3 * grid + 6 * (len(light) - grid)


def _normal_equations(axes, lam, lam_blur, spectral_weight, bands):
    lam_b, mu_b = F._blurred(lam, lam_blur)
    normal = F.gram_matrix(axes, lam_b, mu_b, axes, lam_b, mu_b)
    projector = None
    if spectral_weight > 0.0:
        rows = F._spectral_rows(axes, lam, bands).to(torch.float32)
        weights = F._band_weights(bands, F.SPECTRAL_ALPHAS)[F._degrees(bands)].to(torch.float32)
        projector = spectral_weight * rows * weights
        normal = normal + projector @ rows.T
    return normal, projector


def _render_grid(axes, lam, amps, h, w) -> Tensor:
    """The lobes sampled at an h × w grid's pixel centres `[h·w, 3]` float32."""
    dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
    a32, l32, m32 = axes.to(torch.float32), lam.to(torch.float32), amps.to(torch.float32)
    out = torch.empty(dirs.shape[0], 3)
    for s in range(0, dirs.shape[0], 2048):
        e = torch.addmm(-l32[None], dirs[s : s + 2048], (l32[:, None] * a32).T)
        out[s : s + 2048] = e.clamp_min_(-EXP_NEG_MAX).exp_() @ m32
    return out


def fit_adaptive(
    image: Float[Tensor, "H W 3"],
    budget: int = 1024,
    tolerance: float | None = None,
    peaks: str = "auto",
    halo: bool = True,
    start_level: int | None = None,
    max_level: int | None = None,
    coarse: bool = False,
    c: float = SHARPNESS_C,
    blur: float = F.FIT_BLUR,
    spectral_weight: float = SPECTRAL_WEIGHT,
    spectral_bands: int = F.SPECTRAL_BANDS,
    iterations: int = F.NNLS_ITERATIONS,
    conserve_energy: bool = True,
) -> Light:
    """Fit an adaptive SRBF light (module notes) with at most `budget` lobes (peaks included).

    `image` is `[H, W, 3]` linear radiance. The fit starts from the complete level
    `start_level` (None: `base_level(budget)`), with the coarser levels too when `coarse`, and
    refines up to `max_level` (None: `start_level + REFINE_LEVELS`, at most 6). The light is
    float64, its `meta` reports `grid_lobes`, `lobes_per_level`, `rounds`, `stopped` ("budget",
    "tolerance" or "levels"), `residual` (the tolerance's measure) and `time_s`.
    """
    if start_level is None:
        start_level = base_level(budget)
    if max_level is None:
        max_level = min(start_level + REFINE_LEVELS, 6)
    if not 0 <= start_level <= max_level <= 6:
        raise ValueError(f"need 0 ≤ start_level ≤ max_level ≤ 6, got {start_level}, {max_level}")
    start = time.perf_counter()
    first_level = 0 if coarse else start_level
    start_lobes = sum(12 * 4**level for level in range(first_level, start_level + 1))
    if budget < start_lobes:
        levels = f"levels 0..{start_level}" if coarse else f"level {start_level}"
        raise ValueError(f"budget {budget} is below the {start_lobes} lobes of {levels}")
    # peaks count against the budget: the brightest that fit beside the start levels
    found, residual_map = F.detect_peaks(
        image, peaks, finest_level=3, max_peaks=min(F.MAX_PEAKS, budget - start_lobes)
    ) if budget > start_lobes else F.detect_peaks(image, "off")
    grid_budget = budget - len(found)
    factor = F._fit_grid(image.shape[0], max_level + 1)
    grid = envmap.downsample(residual_map, factor)
    gh, gw = grid.shape[:2]
    omega = envmap.solid_angles(gh, gw).reshape(-1, 1)
    target64 = grid.reshape(-1, 3) * omega
    energy = target64.sum(0)
    target = target64.to(torch.float32)
    spectrum = F._map_spectrum(grid, spectral_bands) if spectral_weight > 0 else None
    tree = _Tree(start_level, c, coarse)
    if halo:
        for p in found:
            for level in range(start_level + 1, max_level + 1):
                nside = healpix.nside_for_level(level)
                cell = int(_cell_of(level, p.axis[None])[0])
                around = healpix.neighbours(nside, nest=True)[cell]
                for q in [cell] + [int(n) for n in around if int(n) >= 0]:
                    tree.add_cell(level, q, grid_budget)
    # the residual is scored (and the tolerance measured) on a coarser grid of SCORE_ROWS rows
    sf = 1
    while gh // (2 * sf) >= SCORE_ROWS and gh % (2 * sf) == 0:
        sf *= 2
    small = envmap.downsample(grid, sf)
    sh_, sw = small.shape[:2]
    small_omega = envmap.solid_angles(sh_, sw).reshape(-1, 1)
    small_pixels = small.reshape(-1, 3).to(torch.float32)
    brightness = (small.square().sum(-1).reshape(-1, 1) * small_omega).to(torch.float32)
    brightness = brightness + 1e-6 * brightness.mean()
    map_norm = float(brightness.sum().sqrt())
    amplitudes, rhs_cache = None, {}
    rounds, stopped, rel = 0, "levels", float("nan")
    while True:
        axes, lam = tree.lobes()
        finest = max(tree.level)
        lam_blur = blur * _level_lam(finest if BLUR_LEVEL is None else min(finest, BLUR_LEVEL), c)
        normal, projector = _normal_equations(axes, lam, lam_blur, spectral_weight, spectral_bands)
        # right-hand sides of the lobes added since the last round (all of them when the
        # finest level, hence the blur, changed)
        if rhs_cache.get("blur") != lam_blur:
            rhs_cache = {"blur": lam_blur, "rows": torch.zeros(0, 3)}
        known = rhs_cache["rows"].shape[0]
        new = F.lobe_rhs(axes[known:], lam[known:], lam_blur / 2, gh, gw, target)
        rhs_cache["rows"] = torch.cat([rhs_cache["rows"], new])
        rhs = rhs_cache["rows"]
        if projector is not None:
            rhs = rhs + F._times(projector, spectrum)
        x0 = None
        if amplitudes is not None:
            x0 = torch.zeros(len(tree), 3)
            x0[: amplitudes.shape[0]] = amplitudes
        amplitudes = F._nnls_rows(normal, rhs, x0, ROUND_ITERATIONS)
        rounds += 1
        model = _render_grid(axes, lam, amplitudes, sh_, sw)
        res = small_pixels - model
        power = res.square().sum(-1, keepdim=True) * small_omega.to(torch.float32)
        rel = float(power.sum().sqrt()) / max(map_norm, 1e-300)
        if tolerance is not None and rel <= tolerance:
            stopped = "tolerance"
            break
        if len(tree) >= grid_budget:
            stopped = "budget"
            break
        leaves = [k for k in range(len(tree)) if not tree.has_children[k] and tree.level[k] < max_level]
        if not leaves:
            stopped = "levels"
            break
        leaf = torch.tensor(leaves)
        # relative residual under the lobe × its solid angle (the errors are means over
        # directions of relative errors: a dim region counts as much as a bright one)
        under = F.lobe_rhs(axes[leaf], lam[leaf], math.inf, sh_, sw, torch.cat([power, brightness], 1))
        area = sg.integral(lam[leaf], torch.ones_like(lam[leaf])).to(torch.float32)
        # γ = 1: the residual energy (bright regions first); γ = 0: relative residual × area
        score = under[:, 0].sqrt() * (area / under[:, 1].clamp_min(1e-30).sqrt()) ** (1.0 - SCORE_GAMMA)
        order = leaf[torch.argsort(score, descending=True)].tolist()
        # grow by about GROWTH × the lobe count per round (4 children per refined leaf)
        count = max(1, min(len(leaves), math.ceil((GROWTH - 1.0) * len(tree) / 4)))
        for k in order[:count]:
            if len(tree) >= grid_budget:
                break
            tree.refine(k, grid_budget)
    # the last solve to convergence, from the last round's amplitudes
    amplitudes = F._nnls_rows(normal, rhs, amplitudes, iterations).to(torch.float64)
    amplitudes, scale = F.energy_scaled(lam, amplitudes, energy) if conserve_energy else (
        amplitudes, torch.ones(3, dtype=torch.float64))
    light = Light(axes, lam, amplitudes)
    grid_lobes = len(light)
    if found:
        light = light.cat(Light(
            torch.stack([p.axis for p in found]),
            torch.tensor([p.sharpness for p in found], dtype=torch.float64),
            torch.stack([p.amplitude for p in found]),
        ))
    per_level = {str(level): tree.level.count(level) for level in sorted(set(tree.level))}
    light.meta = {
        "adaptive": True, "budget": budget, "tolerance": tolerance, "start_level": start_level,
        "coarse": coarse, "max_level": max_level, "sharpness_c": c, "fit_blur": blur, "spectral_weight": spectral_weight,
        "spectral_bands": spectral_bands, "grid_lobes": grid_lobes, "lobes_per_level": per_level,
        "rounds": rounds, "stopped": stopped, "residual": rel, "halo": halo,
        "energy_scale": scale.tolist(), "peaks_mode": peaks,
        "peaks": [{"pixels": p.pixels, "solid_angle_sr": p.solid_angle, "energy": p.energy.tolist()} for p in found],
        "left_out": [] if found or peaks == "off" else ["peaks: no compact peak in this map"],
        "fit_grid": [gh, gw], "time_s": time.perf_counter() - start,
    }
    return light


# --- free lobes ---------------------------------------------------------------------------------


def gram_stable(
    axes1: Float[Tensor, "K 3"], lam1: Float[Tensor, "K"], axes2: Float[Tensor, "M 3"], lam2: Float[Tensor, "M"]
) -> Float[Tensor, "K M"]:
    """Differentiable `∫ G_k G_m dω` of unit-amplitude SGs (module notes), in the inputs' dtype.

    `‖ξ − ξ'‖²` is formed from the difference (not 2 − 2ξ·ξ'), `r` from `(λ + λ')² − λλ'‖ξ − ξ'‖²`
    floored at the dtype's tiny before the square root, so values and gradients stay finite
    for any λ > 0, coincident (d = 0) and opposite (r → |λ − λ'|) axes alike.
    """
    dist2 = (axes1[:, None, :] - axes2[None, :, :]).square().sum(-1)
    total = lam1[:, None] + lam2[None, :]
    prod = lam1[:, None] * lam2[None, :]
    tiny = torch.finfo(total.dtype).tiny
    r = ((total.square() - prod * dist2).clamp_min(tiny)).sqrt()
    d = -(prod * dist2) / (r + total)
    return 4.0 * math.pi * torch.exp(d) * sg.one_minus_exp_neg_over_x(2.0 * r)


def _free_objective_parts(axes, lam, lam_blur, h, w, target, spectrum, spectral_weight, bands):
    """(normal matrix, right-hand side) of the fitter's objective for free lobes, differentiable."""
    lam_b = lam * lam_blur / (lam + lam_blur)
    mu_b = sg.one_minus_exp_neg_over_x(2 * lam) / sg.one_minus_exp_neg_over_x(2 * lam_b)
    normal = gram_stable(axes, lam_b, axes, lam_b) * (mu_b[:, None] * mu_b[None, :])
    lam_r = lam * (lam_blur / 2) / (lam + lam_blur / 2)
    mu_r = sg.one_minus_exp_neg_over_x(2 * lam) / sg.one_minus_exp_neg_over_x(2 * lam_r)
    # the pixel sums in float32 (float64 exp is ~40× slower here), −λ'(1 − ξ·ω) floored at
    # −EXP_NEG_MAX; the products and the Gram in float64
    dirs = envmap.directions(h, w).reshape(-1, 3).to(torch.float32)
    l32 = lam_r.to(torch.float32)[:, None]
    exponent = (l32 * (axes.to(torch.float32) @ dirs.T) - l32).clamp_min(-EXP_NEG_MAX)
    rhs = (torch.exp(exponent) @ target.to(torch.float32)).to(axes.dtype) * mu_r[:, None]
    if spectral_weight > 0.0:
        from relight.sphere import sh

        s_rows = F._sg_legendre(lam, bands)[:, F._degrees(bands)] * sh.evaluate(axes, bands)
        weights = F._band_weights(bands, F.SPECTRAL_ALPHAS)[F._degrees(bands)].to(axes.dtype)
        projector = spectral_weight * s_rows * weights
        normal = normal + projector @ s_rows.T
        rhs = rhs + projector @ spectrum.to(axes.dtype)
    return normal, rhs


def refine_free(
    light: Light,
    image: Float[Tensor, "H W 3"],
    steps: int = FREE_STEPS,
    lr: float = FREE_LR,
    blur: float = F.FIT_BLUR,
    spectral_weight: float | None = None,
    spectral_bands: int = F.SPECTRAL_BANDS,
    grid_rows: int = 128,
    conserve_energy: bool = True,
    keep: int | None = None,
) -> Light:
    """Free the grid lobes of a fitted light (module notes): `steps` Adam steps on their axes
    and log-sharpness with NNLS amplitudes; peak lobes (after `meta["grid_lobes"]`) are kept
    as they are and their energy stays out of the map. `grid_rows` sets the fit grid. Lobes
    with zero amplitude are dropped; `keep` keeps at most that many, those carrying the most
    energy (luminance), so a free light can be sized to a float budget. `spectral_weight`
    None: the weight the light was fitted with (`meta["spectral_weight"]`).

    Returns a light whose `meta` has `free_lobes` (count), `free_steps`, `objective`
    (first and last value) and `time_s` added. float64 throughout.
    """
    start = time.perf_counter()
    if spectral_weight is None:
        spectral_weight = float(light.meta.get("spectral_weight", F.SPECTRAL_WEIGHT))
    grid_lobes = int(light.meta.get("grid_lobes", len(light)))
    peaks_light = Light(light.axes[grid_lobes:], light.sharpness[grid_lobes:], light.amplitudes[grid_lobes:])
    # the map less the peaks' energy, as the fit saw it: render the peaks and subtract
    # the fixed-grid fit finds peaks against its finest level, the adaptive one against level 3
    finest = int(light.meta["levels"]) - 1 if "levels" in light.meta else 3
    _, residual_map = F.detect_peaks(image, light.meta.get("peaks_mode", "off"), finest_level=max(finest, 0))
    factor = 1
    while image.shape[0] // (2 * factor) >= grid_rows and image.shape[0] % (2 * factor) == 0:
        factor *= 2
    grid = envmap.downsample(residual_map, factor)
    gh, gw = grid.shape[:2]
    target = (grid.reshape(-1, 3) * envmap.solid_angles(gh, gw).reshape(-1, 1)).to(torch.float64)
    energy = target.sum(0)
    spectrum = F._map_spectrum(grid, spectral_bands).double() if spectral_weight > 0 else None
    from relight.colour import LUMINANCE

    carried = sg.integral(light.sharpness[:grid_lobes, None], light.amplitudes[:grid_lobes])
    carried = carried @ torch.tensor(LUMINANCE, dtype=torch.float64)
    chosen = carried > 0
    if keep is not None and int(chosen.sum()) > keep:
        chosen = torch.zeros_like(chosen)
        chosen[torch.argsort(carried, descending=True)[:keep]] = True
    keep = chosen
    v = light.axes[:grid_lobes][keep].clone().requires_grad_(True)
    log_lam = light.sharpness[:grid_lobes][keep].log().clone().requires_grad_(True)
    amps = light.amplitudes[:grid_lobes][keep].clone()
    lam_blur = blur * float(light.sharpness[:grid_lobes].max())
    optimiser = torch.optim.Adam([v, log_lam], lr=lr)
    history = []
    for step in range(steps + 1):
        axes = v / v.norm(dim=-1, keepdim=True)
        lam = log_lam.exp()
        normal, rhs = _free_objective_parts(axes, lam, lam_blur, gh, gw, target, spectrum, spectral_weight, spectral_bands)
        with torch.no_grad():
            amps = F._nnls_rows(normal.detach().float(), rhs.detach().float(), amps.float(), 100).double()
        a = amps.detach()
        objective = 0.5 * (a * (normal @ a)).sum() - (a * rhs).sum()
        history.append(float(objective.detach()))
        if step == steps:
            break
        optimiser.zero_grad()
        objective.backward()
        optimiser.step()
    with torch.no_grad():
        axes = normalize(v.detach())
        lam = log_lam.detach().exp()
        amps = amps.clamp_min(0.0)
        if conserve_energy:
            amps = F.energy_scaled(lam, amps, energy)[0]
    out = Light(axes, lam, amps).cat(peaks_light)
    out.meta = {
        **light.meta, "grid_lobes": int(keep.sum()), "free_lobes": int(keep.sum()), "free_steps": steps,
        "objective": [history[0], history[-1]], "time_s": light.meta.get("time_s", 0.0) + time.perf_counter() - start,
    }
    return out
