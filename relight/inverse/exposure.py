"""Per-view exposure and white-balance gains (`train`'s `data.exposure`).

Real LDR photos differ per view by the camera's auto-exposure and auto-white-balance. With
`data.exposure` "gain" (one scale g_v > 0 per view) or "rgb" (one per view and channel,
exposure × white balance) the model of a pixel p of view v is `g_v ⊙ render(light, materials)_p`
and the data term of the objective (`solve` module notes) becomes

    Σ_p Σ_c ω_p (g_{v(p),c} pred_pc − I_pc)² / P  =  Σ_p Σ_c ω_p g² (pred_pc − I_pc / g)² / P,

so the material, light and reduced steps and the refinement see the observations `I / g`
with the weights `ω g²` (`effective`) and stay unchanged otherwise. Once per round, after
those steps, the gains are solved in closed form given the prediction (`view_gains`):

- per view (and channel for "rgb"; summed over the channels for "gain") the weighted least
  squares `g = Σ ω I pred / Σ ω pred²` (the exact minimiser of the data term for that view;
  `view_gains`), then a Gauss–Newton step of the gains with the materials eliminated per
  texel (`gains_reduced_step`; the closed form alone stalls, as the alternation of light and
  materials does), kept when the materials solved again for it lower the objective;
- Reference: the gauge between the gains and the light's scale is fixed by the *geometric
  mean* of the views' gains = 1 (per channel for "rgb"), and the light absorbs the common
  factor (μ ← μ · f, g ← g / f: the prediction g ⊙ pred does not change). The geometric mean
  rather than the first view: no single view, perhaps a badly exposed one, sets the scale,
  the result does not depend on the views' order, and the recovered light is in the units of
  the average exposure — the neutral gain `relight relight` renders with;
- Clamp: each gain lies within [1/`GAIN_LIMIT`, `GAIN_LIMIT`] of that reference (64: six stops,
  more than auto-exposure spans between views of one object). A view (channel) whose least-
  squares gain falls outside is *left out*: its gain is held at the bound and its weights are
  0 in the material and light steps until a later round brings it back inside (an almost
  black view would otherwise pull the materials towards black with weight ω g²). Views
  outside do not count in the geometric mean (it is taken over the views within the clamp of
  the views' median).
- A view without observed pixels, or whose prediction is 0, has no gain to solve: it keeps
  the neutral gain 1, is not in the geometric mean and contributes nothing.

All in float64 inside; no division by zero (a denominator of 0 makes the view invalid)."""

from __future__ import annotations

import math

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

GAIN_LIMIT = 64.0  # a gain lies in [1/64, 64] × the reference (the views' geometric mean)


def _columns(mode: str) -> int:
    if mode not in ("gain", "rgb"):
        raise ValueError(f"exposure mode {mode!r}: expected 'gain' or 'rgb'")
    return 1 if mode == "gain" else 3


def normalise(log_g: Float[Tensor, "V 3"], valid: Bool[Tensor, "V 3"], limit: float = GAIN_LIMIT,
              members: Bool[Tensor, "V 3"] | None = None, held: Bool[Tensor, "V 3"] | None = None,
              ) -> tuple[Float[Tensor, "V 3"], Float[Tensor, "3"], Bool[Tensor, "V 3"]]:
    """Gains from their logs (float64): divided by the geometric mean (per channel) over
    `members`, by default the `valid` views within the clamp of their median; clamped to
    [1/`limit`, `limit`]; invalid views get 1; `held` ones (left out earlier) stay at the
    bound on their side. Returns (gain, the factor f they were divided by, outside: valid but
    beyond the clamp)."""
    bound = math.log(limit)

    def centre(members: Tensor, fallback: Tensor) -> Tensor:
        count = members.double().sum(0)
        mean = (log_g * members).sum(0) / count.clamp_min(1.0)
        return torch.where(count > 0, mean, fallback)

    # first the median (a black view's log g of −690 must not move it), then the mean of the views
    # within the clamp of it
    first = torch.zeros(3, dtype=torch.float64, device=log_g.device)
    for c in range(3):
        if bool(valid[:, c].any()):
            first[c] = log_g[valid[:, c], c].median()
    if members is None:
        members = valid & ((log_g - first).abs() <= bound)
    ref = centre(members, first)
    x = log_g - ref
    outside = valid & (x.abs() > bound)
    if held is not None:
        x = torch.where(held, torch.where(x < 0, -bound, bound), x)
        outside = outside | (held & valid)
    gain = torch.where(valid, x.clamp(-bound, bound).exp(), torch.ones_like(x))
    return gain, ref.exp(), outside


def view_gains(
    pred: Float[Tensor, "P 3"],
    rgb: Float[Tensor, "P 3"],
    weight: Float[Tensor, "P"],
    view: Int[Tensor, "P"],
    views: int,
    mode: str,
    limit: float = GAIN_LIMIT,
) -> tuple[Float[Tensor, "V 3"], Float[Tensor, "3"], Bool[Tensor, "V 3"]]:
    """The gains in closed form given the model's prediction `pred` of the observations `rgb`
    (weights ω `weight`, view index `view`), normalised (module notes). `mode` "gain" (the
    three columns equal) or "rgb". Returns (gain [V, 3], the common factor f [3] the light
    is to be multiplied by, outside [V, 3]: left out at the clamp). float32 gains and factor."""
    _columns(mode)
    p, obs, w = pred.double(), rgb.double(), weight.double()[:, None]
    num = torch.zeros(views, 3, dtype=torch.float64, device=p.device).index_add_(0, view, w * obs * p)
    den = torch.zeros(views, 3, dtype=torch.float64, device=p.device).index_add_(0, view, w * p * p)
    if mode == "gain":
        num, den = num.sum(1, keepdim=True).expand(views, 3), den.sum(1, keepdim=True).expand(views, 3)
    valid = den > 0
    # num ≤ 0 (a black view, or noise around 0): log g → very negative, outside, left out
    log_g = torch.where(valid, num.clamp_min(1e-300).log() - den.where(valid, torch.ones_like(den)).log(),
                        torch.zeros_like(den))
    gain, factor, outside = normalise(log_g, valid, limit)
    return gain.float(), factor.float(), outside


def gains_reduced_step(
    d: Float[Tensor, "P 3"],
    s: Float[Tensor, "M P 3"],
    albedo: Float[Tensor, "T 3"],
    weights: Float[Tensor, "T M"],
    rgb: Float[Tensor, "P 3"],
    weight: Float[Tensor, "P"],
    view: Int[Tensor, "P"],
    texel: Int[Tensor, "P"],
    gain: Float[Tensor, "V 3"],
    outside: Bool[Tensor, "V 3"],
    mode: str,
    material_ridge: Float[Tensor, "K"],
    upper: Float[Tensor, "K"],
    damping: float,
) -> Float[Tensor, "V 3"]:
    """One Gauss–Newton step of the gains with the materials' response eliminated per texel
    (variable projection, as `solve.light_reduced_step` does for the light), for the light's
    responses `d = D μ`, `s = S_m μ` (`PackedTransfer.responses`) held fixed.

    Gains and materials are bilinear in the model (g_v ⊙ B_p x_t): the closed-form gains
    given the materials and the materials given the gains zig-zag along their valley (a
    texel seen mostly by brighter views takes up part of their gain), and alternation
    stalls. Joint Gauss–Newton on (x, g) has the normal equations [H C; Cᵀ G] with H
    block-diagonal over texels (`solve.texel_normal_equations` of the weights ω g²) and G
    diagonal over the gains (Σ ω pred²); eliminating Δx per texel leaves the small system
    (G − Σ_t C_tᵀ H_t⁻¹ C_t) Δg = g_g − Σ_t C_tᵀ H_t⁻¹ g_x,t in V (gain) or 3V (rgb)
    unknowns, solved with a Levenberg–Marquardt term `damping` × diag G. The material
    priors `material_ridge` (ρ_k ḡ_k) keep H_t definite; materials at a bound (0, `upper`) are
    held there; gains left out (`outside`) or without data do not move. The step is limited
    to a factor of 4 per gain. Returns the new gains [V, 3] (not normalised)."""
    from relight.inverse.solve import spd_solve, texel_normal_equations

    cols = _columns(mode)
    V = gain.shape[0]
    P = rgb.shape[0]
    T, M = albedo.shape[0], weights.shape[1]
    K = 3 + M
    n = V * cols
    d, s = d.double(), s.double()
    a, w = albedo.double(), weights.double()
    pred = a[texel] * d + sum((w[texel, m : m + 1] * s[m] for m in range(M)), torch.zeros_like(d))
    g = gain.double()[view]  # [P, 3]
    om = weight.double()[:, None] * (~outside[view]).double()  # [P, 3]
    r = rgb.double() - g * pred
    w_eff = om * g.square()
    # per texel: the Gram in x of the model g ⊙ B x and its gradient, the material step's
    # normal equations of the residual (observations r / g, weights ω g²)
    H, g_x = texel_normal_equations(d, s, r / g, w_eff, texel, T)
    x = torch.cat([a, w], 1)
    hi = upper.double()[None]
    free = ((x > 1e-6 * hi) & (x < hi * (1 - 1e-6))).double()
    f2 = free[:, :, None] * free[:, None, :]
    eye_k = torch.eye(K, dtype=torch.float64)
    H = H * f2 + eye_k * (1 - free[:, :, None]) + torch.diag_embed(material_ridge.double().expand(T, K) * free)
    g_x = g_x * free
    H_inv = torch.stack([spd_solve(H, eye_k[k].expand(T, K)) for k in range(K)], -1)
    H_inv = torch.nan_to_num(H_inv, nan=0.0, posinf=0.0, neginf=0.0)
    # the gains' own block (diagonal) and gradient, all /P as texel_normal_equations
    col = view[:, None] * cols + (torch.arange(3)[None] if cols == 3 else torch.zeros(1, 3, dtype=torch.long))
    jac = om * pred / P  # ω ∂m/∂g / P per pixel and channel
    G = torch.zeros(n, dtype=torch.float64).index_add_(0, col.reshape(-1), (jac * pred).reshape(-1))
    b = torch.zeros(n, dtype=torch.float64).index_add_(0, col.reshape(-1), (jac * r).reshape(-1))
    S = torch.diag(G)
    # the coupling C_t [K, n]: Σ over the texel's pixels of (ω g ∂m/∂x)ᵀ (∂m/∂g) / P
    couple = jac * g  # [P, 3]
    from relight.inverse.solve import SCHUR_CHUNK  # the light's reduced step's chunk: one knob

    for t0 in range(0, T, SCHUR_CHUNK):
        t1 = min(T, t0 + SCHUR_CHUNK)
        sel = torch.nonzero((texel >= t0) & (texel < t1)).flatten()
        tc = texel[sel] - t0
        C = torch.zeros((t1 - t0) * K * n, dtype=torch.float64)
        for c in range(3):
            base, cc = couple[sel, c], col[sel, c]
            C.index_add_(0, (tc * K + c) * n + cc, base * d[sel, c])
            for m in range(M):
                C.index_add_(0, (tc * K + 3 + m) * n + cc, base * s[m, sel, c])
        C = C.reshape(t1 - t0, K, n) * free[t0:t1, :, None]
        Y = H_inv[t0:t1] @ C  # [Tc, K, n]
        S -= C.reshape(-1, n).T @ Y.reshape(-1, n)
        b -= (Y.transpose(1, 2) @ g_x[t0:t1, :, None])[..., 0].sum(0)
        del C, Y
    S = 0.5 * (S + S.T)
    # gains that do not move: no data, or left out
    held = G <= 1e-30 * float(G.max().clamp_min(1e-300))
    if cols == 3:
        held |= outside.reshape(-1)
    else:
        held |= outside[:, 0]
    keep = (~held).double()
    A = S * (keep[:, None] * keep[None, :]) + torch.diag(damping * G * keep + (1 - keep))
    step = torch.linalg.solve(A + 1e-12 * float(A.diagonal().abs().max()) * torch.eye(n, dtype=torch.float64),
                              b * keep)
    step = torch.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0).reshape(V, cols).expand(V, 3)
    old = gain.double()
    new = (old + step).clamp(old / 4, old * 4)
    return new.float()


def effective(
    rgb: Float[Tensor, "P 3"],
    weight: Float[Tensor, "P"],
    view: Int[Tensor, "P"],
    gain: Float[Tensor, "V 3"],
    outside: Bool[Tensor, "V 3"],
    mode: str,
) -> tuple[Float[Tensor, "P 3"], Float[Tensor, "P"] | Float[Tensor, "P 3"]]:
    """The observations and weights the solvers see: `I / g` and `ω g²` (0 for a view or
    channel left out), per pixel [P] for "gain" (one gain per view), per pixel and channel
    [P, 3] for "rgb". Gains are ≥ 1/`GAIN_LIMIT` (`view_gains`), so nothing divides by 0."""
    g = gain[view]  # [P, 3]
    keep = ~outside[view]
    out = rgb / g
    if mode == "gain":
        return out, weight * g[:, 0].square() * keep[:, 0]
    return out, weight[:, None] * g.square() * keep


def describe(gain: Tensor, outside: Tensor, names: list[str], counts: list[int], mode: str) -> dict:
    """run.json's `exposure` entry: the mode, the reference, per view name its gain (a number
    for "gain", [r, g, b] for "rgb"; null for a view without observed pixels) and the views
    left out at the clamp."""
    gains = {}
    for v, name in enumerate(names):
        if not counts[v]:
            gains[name] = None
        elif mode == "gain":
            gains[name] = round(float(gain[v, 0]), 6)
        else:
            gains[name] = [round(float(x), 6) for x in gain[v]]
    return {"mode": mode, "reference": "geometric mean of the views' gains = 1 (the light holds the scale)",
            "limit": GAIN_LIMIT, "gains": gains,
            "left_out": [name for v, name in enumerate(names) if bool(outside[v].any())]}
