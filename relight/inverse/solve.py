"""The inverse problem's solvers: the thesis's alternation of linear solves, and the joint
first-order refinement through the same (differentiable) model.

Model (per training pixel p, texel t(p)): `I_p ≈ a_t ⊙ (D μ)_p + Σ_m w_{t,m} (S_m μ)_p`, with the
packed transfer (`transfer.PackedTransfer`), lobe amplitudes μ [J, 3] ≥ 0, per-texel albedo
a [T, 3] ∈ [0, albedo_max] and basis-lobe weights w [T, M] ∈ [0, weight_max].

Objective (what both solvers minimise; `objective` returns each term):

    E = Σ_p ω_p ‖r_p‖² / P                               data (ω: `pixel_weights`)
      + Σ_t Σ_k ρ_k ḡ_k (x_tk − x̄_k(group of t))²         materials prior, x = [a, w]
      + ρ_L d̄ ‖μ − μ₀‖² + ρ_c d̄ Σ_j ‖μ_j − mean_c μ_j‖²    light ridge and chroma (white balance)

`ω_p = 1/(lum(I_p) + ε)²`, normalised so that Σ ω‖I‖²/P = 1: the residual is measured relative
to the pixel's brightness (close to a log-space loss, but quadratic), so a sun's highlight does
not outweigh the rest of the object. Every solver also takes per-channel weights `ω [P, 3]`
(the data term then Σ_p Σ_c ω_pc r_pc² / P): per-view white-balance gains g enter as
observations I/g with weights ω g² (`train`, `data.exposure: rgb`). ḡ_k is the median over texels of their data Gram's
diagonal and d̄ the light step's mean Gram diagonal, so every ρ is relative to the data: ρ = 1
weighs a prior like one typical texel's (or lobe's) data. Groups are 3-D cells that follow the
surface (`texel_groups`), so atlas seams and chart borders do not matter.

Gauge. Albedo × light is ambiguous up to a scale (and weakly, up to a colour the white
specular pins down). The initial light μ₀'s level is set from the images' brightness at
albedo 0.5; the optional ridge towards it (off by default), the reduced step's damping and
the upper bound `albedo_max` keep the scale from drifting. Scores are scale-aligned anyway.

Alternation (`light_step`, `material_step`): the light given the materials is one
non-negative least-squares problem in J × 3 unknowns (normal equations from a random subsample
of pixels, `relight.lighting.fit.nnls`); the materials given the light are T box-constrained
problems in 3 + M unknowns, solved exactly (`box_qp`), coarse to fine over the groups.
Alternation alone stalls far from the optimum along the albedo × light valley (each step holds
one factor fixed); `light_reduced_step` is the Gauss–Newton step of the reduced problem
min_μ min_x E that moves both (variable projection, as Wiberg's algorithm for factorisations).
Where it breaks down: a texel seen by one or two pixels is under-determined in albedo versus
specular; a light prior that pulls against the data moves the albedo a lot (measured in
`experiments/results/inverse_diagnosis.md`).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from relight.inverse.transfer import PackedTransfer, _csr
from relight.lighting.fit import LUMINANCE

PixelWeight = Float[Tensor, "P"] | Float[Tensor, "P 3"]  # ω per pixel, or per pixel and channel


def pixel_weights(rgb: Float[Tensor, "P 3"], eps_fraction: float = 0.05) -> Float[Tensor, "P"]:
    """ω_p = 1/(lum_p + ε)², ε = `eps_fraction` × the mean luminance, normalised so that
    Σ ω ‖I‖² / P = 1 (module notes)."""
    lum = rgb @ torch.tensor(LUMINANCE, dtype=rgb.dtype)
    eps = eps_fraction * float(lum.mean().clamp_min(1e-12))
    w = 1.0 / (lum.clamp_min(0.0) + eps) ** 2
    norm = float((w * rgb.square().sum(-1)).mean())
    if not norm > 0:  # black images: nothing to be relative to
        return torch.ones_like(lum)
    return w / norm


# --- the light given the materials ---------------------------------------------------------------


ROW_CHUNK = 8192  # pixel rows per chunk of the light steps' [rows, lobes] design rows (bounds their memory)


def channel_weight(weight: PixelWeight, c: int) -> Float[Tensor, "P"]:
    """Channel c's pixel weights: `weight` itself when it is shared by the channels ([P]),
    else its column c ([P, 3])."""
    return weight if weight.ndim == 1 else weight[:, c]


def _light_rows(d: Float[Tensor, "N n"], spec: list[Tensor], albedo: Float[Tensor, "N 3"],
                weights: Float[Tensor, "N M"], c: int) -> Float[Tensor, "N n"]:
    """The light's design rows for channel c at N pixels: a_c D + Σ_m w_m S_m (the pixels'
    texels' materials `albedo`, `weights`)."""
    rows = albedo[:, c : c + 1] * d
    for m, s in enumerate(spec):
        rows = rows + weights[:, m : m + 1] * s
    return rows


def _light_priors(n: int, ridge: float, chroma: float) -> Float[Tensor, "3n 3n"]:
    """The Gram of the light priors on μ flattened channel-major ([μ_R; μ_G; μ_B], n lobes
    each): ridge · I + chroma · (I₃ − 11ᵀ/3) ⊗ I_n (each lobe's colour towards its grey)."""
    eye = torch.eye(n, dtype=torch.float64)
    centre = torch.eye(3, dtype=torch.float64) - 1.0 / 3.0
    return ridge * torch.eye(3 * n, dtype=torch.float64) + chroma * torch.kron(centre, eye)


def light_step(
    transfer: PackedTransfer,
    rgb: Float[Tensor, "P 3"],
    weight: PixelWeight,
    texel: Int[Tensor, "P"],
    albedo: Float[Tensor, "T 3"],
    weights: Float[Tensor, "T M"],
    mu0: Float[Tensor, "J 3"],
    ridge: float,
    chroma: float,
    rows: int,
    generator: torch.Generator,
    mu_start: Float[Tensor, "J 3"] | None = None,
    iterations: int = 300,
    active: Tensor | None = None,
) -> tuple[Float[Tensor, "J 3"], float]:
    """argmin_{μ ≥ 0} of the data term on `rows` random pixels + the ridge towards μ₀ + the
    chroma prior ρ_c d̄ Σ_j ‖μ_j − mean_c μ_j‖² (module notes), all three channels in one
    NNLS (the chroma prior couples them). `active [J]` bool: lobes allowed to be non-zero
    (coarse to fine); the others stay 0. Returns μ and d̄ (the data Gram's mean diagonal)."""
    from relight.lighting.fit import nnls

    P = transfer.points
    J = transfer.lobes
    cols = torch.arange(J) if active is None else torch.nonzero(active).flatten()
    n = len(cols)
    index = torch.randperm(P, generator=generator)[: min(rows, P)].sort().values
    t = texel[index]
    grams = [torch.zeros(n, n, dtype=torch.float64) for _ in range(3)]
    rhss = [torch.zeros(n, dtype=torch.float64) for _ in range(3)]
    for r0 in range(0, len(index), ROW_CHUNK):  # row chunks bound the [rows, n] design rows
        part = index[r0 : r0 + ROW_CHUNK]
        d = transfer.diffuse.rows(part)[:, cols]  # [N, n]
        spec = [m.rows(part)[:, cols] for m in transfer.specular]
        tp = t[r0 : r0 + ROW_CHUNK]
        for c in range(3):
            root = channel_weight(weight, c)[part].sqrt()[:, None]
            A = _light_rows(d, spec, albedo[tp], weights[tp], c) * root
            grams[c] += (A.T @ A).double()
            rhss[c] += (A.T @ (rgb[part, c] * root[:, 0])).double()
        del d, spec
    grams = [g / len(index) for g in grams]
    rhss = [b / len(index) for b in rhss]
    level = float(sum(g.diagonal().mean() for g in grams) / 3)
    level = max(level, 1e-30)
    r, q = ridge * level, chroma * level
    gram = torch.block_diag(*grams) + _light_priors(n, r, q)
    rhs = torch.cat(rhss) + r * mu0[cols].double().T.reshape(-1)
    start = None if mu_start is None else mu_start[cols].T.reshape(-1, 1)
    # the chroma prior's null space holds the all-ones vector: seed the power iteration elsewhere
    seed = torch.rand(3 * n, generator=torch.Generator().manual_seed(3 * n), dtype=torch.float64) + 0.5
    x = nnls(gram, rhs[:, None], start, iterations, eigen_start=seed)[:, 0].reshape(3, n).T
    mu = torch.zeros(J, 3)
    mu[cols] = x.float()
    return mu, level


def _projected_newton(gram: Float[Tensor, "N N"], rhs: Float[Tensor, "N"], x: Float[Tensor, "N"],
                      rounds: int = 6) -> Float[Tensor, "N"]:
    """argmin_{x ≥ 0} ½ xᵀAx − bᵀx approximately by an active set (Bertsekas' projected Newton):
    variables at 0 whose gradient points outward are held at 0, the others solved directly
    (Cholesky), negatives clipped and held; a few rounds. float64."""
    x = x.double().clamp_min(0.0)
    held = torch.zeros_like(x, dtype=torch.bool)
    for _ in range(rounds):
        grad = gram @ x - rhs
        held = held | ((x <= 0) & (grad > 0))
        free = ~held
        if not bool(free.any()):
            break
        sub = gram[free][:, free]
        jitter = 1e-12 * float(sub.diagonal().abs().max().clamp_min(1e-300))
        solution = torch.linalg.solve(sub + jitter * torch.eye(len(sub), dtype=sub.dtype), rhs[free])
        x = torch.zeros_like(x)
        x[free] = solution
        negative = x < 0
        if not bool(negative.any()):
            break
        held = held | negative
        x = x.clamp_min(0.0)
    return x


SCHUR_CHUNK = 2048  # texels per chunk of the reduced step's Schur complement (bounds its memory)


def light_reduced_step(
    transfer: PackedTransfer,
    rgb: Float[Tensor, "P 3"],
    weight: PixelWeight,
    texel: Int[Tensor, "P"],
    texels: int,
    albedo: Float[Tensor, "T 3"],
    weights: Float[Tensor, "T M"],
    mu: Float[Tensor, "J 3"],
    mu0: Float[Tensor, "J 3"],
    ridge: float,
    chroma: float,
    material_ridge: Float[Tensor, "K"],
    upper: Float[Tensor, "K"],
    rows: int,
    generator: torch.Generator,
    damping: float,
    level: float,
    active: Tensor | None = None,
) -> Float[Tensor, "J 3"]:
    """One Gauss–Newton step of the reduced problem min_μ min_x E(μ, x) (variable projection):
    the light's step with the materials' first-order response to it eliminated per texel.

    Joint Gauss–Newton on (x, μ) has the normal equations [H C; Cᵀ G][Δx; Δμ] = [g_x; g_μ]
    with H block-diagonal over texels (each texel's K × K data Gram in x = [a, w]); eliminating
    Δx gives (G − Σ_t C_tᵀ H_t⁻¹ C_t) Δμ = g_μ − Σ_t C_tᵀ H_t⁻¹ g_{x,t}, the Schur complement
    (as bundle adjustment eliminates points). Unlike the alternation's light step (`light_step`,
    which holds x fixed and so cannot move along the albedo × light valley), this step moves
    the light and, implicitly, the materials together. Solved with μ + Δμ ≥ 0, with the
    ridge and chroma priors of `light_step` and a Levenberg–Marquardt term `damping` × the
    data Gram's mean diagonal on Δμ. Materials at a bound (0, `upper`) are held there.

    Rows: all pixels of random texels, until `rows` pixels (per texel the Gram needs all its
    pixels). `material_ridge [K]` (ρ_k ḡ_k of `material_step`) keeps each H_t positive
    definite. The reduced Gram is ill-conditioned along the very directions this step is for
    (a first-order NNLS barely moves along them), so it is solved directly, with the bound by
    a few rounds of projected Newton (`_projected_newton`). `level` is the d̄ the priors are
    relative to (`light_step`'s, kept fixed so that the objective does not change between
    steps). Returns μ_new [J, 3] (inactive lobes 0)."""
    P, J = transfer.points, transfer.lobes
    M = weights.shape[1]
    K = 3 + M
    cols = torch.arange(J) if active is None else torch.nonzero(active).flatten()
    n = len(cols)
    # random texels, all their pixels
    order = torch.randperm(texels, generator=generator)
    counts = torch.bincount(texel, minlength=texels)
    take = order[: int(torch.searchsorted(counts[order].cumsum(0), min(rows, P))) + 1]
    chosen = torch.zeros(texels, dtype=torch.bool)
    chosen[take] = True
    index = torch.nonzero(chosen[texel]).flatten()
    N = len(index)
    local = torch.full((texels,), -1, dtype=torch.long)
    local[take] = torch.arange(len(take))
    t = local[texel[index]]
    T = len(take)
    # rows sorted by texel, so that a chunk of texels is a contiguous range of rows
    order_rows = torch.argsort(t, stable=True)
    index, t = index[order_rows], t[order_rows]
    bounds = torch.searchsorted(t, torch.arange(0, T + SCHUR_CHUNK, SCHUR_CHUNK)).tolist()

    def design(r0: int, r1: int) -> tuple[Tensor, list[Tensor]]:
        part = index[r0:r1]
        return (transfer.diffuse.rows(part)[:, cols].double(),  # [N, n]
                [m.rows(part)[:, cols].double() for m in transfer.specular])

    mu_c = mu[cols].double()
    a, w = albedo[take].double(), weights[take].double()
    om = weight[index].double() / N
    # the materials' Jacobians: dm [N, 3] of the albedo, sm M × [N, 3] of the weights
    dm = torch.zeros(N, 3, dtype=torch.float64)
    sm = [torch.zeros(N, 3, dtype=torch.float64) for _ in range(M)]
    for r0 in range(0, N, ROW_CHUNK):
        r1 = min(N, r0 + ROW_CHUNK)
        d, spec = design(r0, r1)
        dm[r0:r1] = d @ mu_c
        for m in range(M):
            sm[m][r0:r1] = spec[m] @ mu_c
        del d, spec
    pred = a[t] * dm + sum((w[t, m : m + 1] * sm[m] for m in range(M)), torch.zeros_like(dm))
    r = rgb[index].double() - pred
    # which material variables move (those at a bound stay)
    x = torch.cat([a, w], 1)
    hi = upper.double()[None]
    free = ((x > 1e-6 * hi) & (x < hi * (1 - 1e-6))).double()  # [T, K]
    # per texel the x-block H_t and gradient g_x (the material step's normal equations, of the residual)
    s_x = torch.stack(sm) if M else dm.new_zeros(0, N, 3)
    H, g_x = texel_normal_equations(dm, s_x, r, weight[index].double(), t, T)
    # held variables: identity rows in H, no coupling, no gradient
    f2 = free[:, :, None] * free[:, None, :]
    eye_k = torch.eye(K, dtype=torch.float64)
    H = H * f2 + eye_k * (1 - free[:, :, None]) + torch.diag_embed(material_ridge.double().expand(T, K) * free)
    g_x = g_x * free
    H_inv = torch.stack([spd_solve(H, eye_k[k].expand(T, K)) for k in range(K)], -1)  # [T, K, K]
    H_inv = torch.nan_to_num(H_inv, nan=0.0, posinf=0.0, neginf=0.0)
    # per chunk of texels (their rows): the Schur complement S = G − Σ_t C_tᵀ H_t⁻¹ C_t of the
    # light's data Gram G, and the reduced gradient b = g_μ − Σ_t C_tᵀ H_t⁻¹ g_{x,t}, with the
    # coupling C_t [K, 3n] = Σ_{p ∈ t, c} u_pc ⊗ (R_pc in channel c's block): pixel p's design
    # row R_pc (`_light_rows`) times u_pc [K], its weight times its x-Jacobian in channel c
    # (albedo c and every weight; held variables 0). So C_tᵀ H_t⁻¹ C_t pairs the pixels of a
    # texel: with W_pc,qc' = u_pcᵀ H_t⁻¹ u_qc' (p, q of the same texel), the channel blocks are
    # S_cc' = R_cᵀ (δ_cc' Ω_c R_c − W_cc' R_c'), W_cc' [rows, rows] block-diagonal over the
    # texels (a CSR matrix): one [n, N] × [N, n] product per block pair (six: S is symmetric).
    # Forming C_t and CᵀH⁻¹C ([3n, K·T] × [K·T, 3n]) instead costs 8× the operations at K = 6
    # and about one pixel a texel, and two [T, K, 3n] temporaries.
    S = torch.zeros(3 * n, 3 * n, dtype=torch.float64)
    b = torch.zeros(3 * n, dtype=torch.float64)
    g_diag = torch.zeros(3 * n, dtype=torch.float64)  # G's diagonal (the LM term's scale)
    for chunk in range(len(bounds) - 1):
        r0, r1 = bounds[chunk], bounds[chunk + 1]
        if r1 == r0:
            continue
        tl = t[r0:r1]
        rows_c = r1 - r0
        # the pairs (p, q) of rows of one texel (rows are sorted by texel), row-major: W's CSR layout
        count = torch.bincount(tl - tl[0])[tl - tl[0]]  # [Nc] the pixels of each row's texel
        crow = torch.cat([count.new_zeros(1), count.cumsum(0)])
        p_of = torch.repeat_interleave(torch.arange(rows_c), count)
        q_of = torch.searchsorted(tl, tl)[p_of] + torch.arange(len(p_of)) - crow[:-1][p_of]
        d, spec = design(r0, r1)
        R = [_light_rows(d, spec, a[tl], w[tl], c) for c in range(3)]  # [Nc, n] each
        del d, spec
        u = torch.zeros(rows_c, 3, K, dtype=torch.float64)
        for c in range(3):
            u[:, c, c] = dm[r0:r1, c]
            for m in range(M):
                u[:, c, 3 + m] = sm[m][r0:r1, c]
            om_c = channel_weight(om[r0:r1], c)
            u[:, c] *= om_c[:, None] * free[tl]
            Rw = R[c] * om_c[:, None]
            b[c * n : (c + 1) * n] += Rw.T @ r[r0:r1, c]
            g_diag[c * n : (c + 1) * n] += (R[c] * Rw).sum(0)
            del Rw
        v = u @ H_inv[tl].transpose(1, 2)  # [Nc, 3, K]: v_pc = H_t⁻¹ u_pc
        W = u[p_of] @ v[q_of].transpose(1, 2)  # [pairs, 3 (c), 3 (c')]
        beta = (v @ g_x[tl][:, :, None])[..., 0]  # [Nc, 3]: u_pcᵀ H_t⁻¹ g_{x,t}
        for c in range(3):
            b[c * n : (c + 1) * n] -= R[c].T @ beta[:, c]
            Q = torch.cat([_csr(crow, q_of, W[:, c, c2].contiguous(), (rows_c, rows_c)) @ R[c2]
                           for c2 in range(c, 3)], 1)  # blocks c' ≥ c
            Q.neg_()
            Q[:, :n] += R[c] * channel_weight(om[r0:r1], c)[:, None]
            S[c * n : (c + 1) * n, c * n :] += R[c].T @ Q
            del Q
        del R, u, v, W
    for c in range(3):  # the blocks below the diagonal
        for c2 in range(c):
            S[c * n : (c + 1) * n, c2 * n : (c2 + 1) * n] = S[c2 * n : (c2 + 1) * n, c * n : (c + 1) * n].T
    S = 0.5 * (S + S.T)
    # priors (as light_step) and the LM term, in μ_new = μ + Δμ
    rr, q = ridge * level, chroma * level
    lm = damping * max(float(g_diag.mean()), 1e-30)
    gram = S + _light_priors(n, rr + lm, q)
    flat_mu = mu_c.T.reshape(-1)
    rhs = S @ flat_mu + b + rr * mu0[cols].double().T.reshape(-1) + lm * flat_mu
    new = _projected_newton(gram, rhs, flat_mu).reshape(3, n).T
    out = torch.zeros(J, 3)
    out[cols] = new.float()
    return out


# --- the materials given the light ---------------------------------------------------------------


def texel_normal_equations(
    d: Float[Tensor, "P 3"],
    s: Float[Tensor, "M P 3"],
    rgb: Float[Tensor, "P 3"],
    weight: PixelWeight,
    texel: Int[Tensor, "P"],
    texels: int,
) -> tuple[Float[Tensor, "T K K"], Float[Tensor, "T K"]]:
    """Per-texel Gram G_t and right-hand side b_t of the data term in x = [a (3), w (M)],
    divided by P; `weight` [P] or per channel [P, 3]. The albedo block is diagonal (channels
    are independent)."""
    P = d.shape[0]
    M = s.shape[0]
    K = 3 + M
    # per pixel the design rows for the three channels: [P, 3 (channel), K]
    rows = torch.zeros(P, 3, K, dtype=d.dtype)
    rows[:, [0, 1, 2], [0, 1, 2]] = d
    if M:
        rows[:, :, 3:] = s.permute(1, 2, 0)
    gram = torch.zeros(texels, K, K, dtype=d.dtype)
    rhs = torch.zeros(texels, K, dtype=d.dtype)
    if weight.ndim == 2:  # per channel: Σ_c w_c rows_cᵀ rows_c
        w = (weight / P).to(d.dtype)[:, :, None]
        gram.index_add_(0, texel, rows.transpose(1, 2) @ (rows * w))
        rhs.index_add_(0, texel, (rows.transpose(1, 2) @ (rgb * w[..., 0])[:, :, None])[..., 0])
        return gram, rhs
    w = (weight / P)[:, None, None]
    gram.index_add_(0, texel, (rows.transpose(1, 2) @ rows) * w)
    rhs.index_add_(0, texel, (rows.transpose(1, 2) @ rgb[:, :, None])[..., 0] * w[..., 0])
    return gram, rhs


def spd_solve(A: Float[Tensor, "T K K"], b: Float[Tensor, "T K"]) -> Float[Tensor, "T K"]:
    """Solve symmetric positive-definite systems by Cholesky written as vector operations over
    the batch (LAPACK's per-matrix call costs ~35 µs for a 5 × 5 system; this, K³ operations on
    [T]-vectors). Non-finite where A is not positive definite."""
    T, K = b.shape
    L = [[None] * K for _ in range(K)]
    for j in range(K):
        d = A[:, j, j] - sum((L[j][k] * L[j][k] for k in range(j)), torch.zeros_like(b[:, 0]))
        L[j][j] = d.clamp_min(0.0).sqrt()
        for i in range(j + 1, K):
            off = A[:, i, j] - sum((L[i][k] * L[j][k] for k in range(j)), torch.zeros_like(b[:, 0]))
            L[i][j] = off / L[j][j]
    y = [None] * K
    for i in range(K):
        y[i] = (b[:, i] - sum((L[i][k] * y[k] for k in range(i)), torch.zeros_like(b[:, 0]))) / L[i][i]
    x = [None] * K
    for i in reversed(range(K)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, K)), torch.zeros_like(b[:, 0]))) / L[i][i]
    return torch.stack(x, -1)


@functools.cache
def _qp_kernels():
    """The compiled per-texel loops (`_qp_kernels`), imported on first use (numba is heavy);
    None without numba."""
    try:
        from relight.inverse import _qp_kernels as kernels
    except ImportError:  # numba missing or broken: the batched torch form serves
        return None
    return kernels


def box_qp(
    gram: Float[Tensor, "T K K"], rhs: Float[Tensor, "T K"], upper: Float[Tensor, "K"],
) -> Float[Tensor, "T K"]:
    """argmin_{x ≥ 0} ½ xᵀGx − bᵀx for each texel exactly (G positive definite), then clipped
    to `upper`, K ≤ 8; float64 inside, returned in `rhs`'s dtype. `box_qp_reference`'s
    enumeration, compiled texel by texel (`_qp_kernels`) for CPU tensors when numba imports
    (the same result to float64 rounding, ≈ 12× faster at K = 6), else that batched form.
    Texels with a non-finite G or b get 0."""
    T, K = rhs.shape
    if K > 8:
        raise ValueError(f"box_qp enumerates free sets: K ≤ 8, got {K}")
    kernels = _qp_kernels() if gram.device.type == "cpu" and not (gram.requires_grad or rhs.requires_grad) else None
    if kernels is None:
        return box_qp_reference(gram, rhs, upper)
    x = kernels.box_qp(gram.detach().double().numpy(), rhs.detach().double().numpy(),
                       upper.detach().double().cpu().numpy())
    return torch.from_numpy(x).to(rhs.dtype)


def box_qp_reference(
    gram: Float[Tensor, "T K K"], rhs: Float[Tensor, "T K"], upper: Float[Tensor, "K"],
) -> Float[Tensor, "T K"]:
    """`box_qp` as batched tensor operations (the test oracle of its compiled form, and its
    fallback): every one of the 2^K free sets is solved in one batched solve (`spd_solve`) and
    the KKT point kept (x_F ≥ 0, gradient ≥ 0 on the fixed variables; the lowest value if
    rounding admits several), K ≤ 8. float64 inside."""
    T, K = rhs.shape
    if K > 8:
        raise ValueError(f"box_qp enumerates free sets: K ≤ 8, got {K}")
    G, b = gram.double(), rhs.double()
    subsets = torch.tensor([[(s >> k) & 1 for k in range(K)] for s in range(1, 1 << K)], dtype=torch.bool)  # [S, K]
    eye = torch.eye(K, dtype=torch.float64)
    best = torch.zeros(T, K, dtype=torch.float64)
    best_value = torch.zeros(T, dtype=torch.float64)  # x = 0 is feasible with value 0
    tol = 1e-9 * G.diagonal(dim1=1, dim2=2).abs().amax(-1).clamp_min(1e-300)
    for free in subsets:
        f = free.double()
        # rows/columns of the fixed variables replaced by the identity, their rhs by 0
        A = G * (f[:, None] * f[None, :]) + eye * (1 - f)
        x = spd_solve(A, b * f)
        x = torch.nan_to_num(x, nan=-1.0, posinf=-1.0, neginf=-1.0)
        grad = (G @ x[..., None])[..., 0] - b
        feasible = (x >= -1e-12).all(-1) & ((grad >= -tol[:, None] * 1e3) | free).all(-1)
        value = 0.5 * (x * (G @ x[..., None])[..., 0]).sum(-1) - (b * x).sum(-1)
        better = feasible & (value < best_value)
        best = torch.where(better[:, None], x.clamp_min(0.0), best)
        best_value = torch.where(better, value, best_value)
    return best.clamp(max=upper.double()).to(rhs.dtype)


def texel_groups(position: Float[np.ndarray, "T 3"], spacing: float, levels: int) -> list[Int[Tensor, "T"]]:
    """Group ids of the texel samples on `levels` nested 3-D voxel grids, coarse to fine: cell
    size `spacing` × 2^(levels − ℓ) for ℓ = 0 .. levels−1 (the finest cells hold ~2 × 2 texels).
    Groups follow the surface in 3-D, so atlas seams and chart borders do not matter."""
    out = []
    lo = position.min(0)
    for level in range(levels):
        size = spacing * 2.0 ** (levels - level)
        cell = np.floor((position - lo) / size).astype(np.int64)
        _, ids = np.unique(cell, axis=0, return_inverse=True)
        out.append(torch.from_numpy(ids.reshape(-1)).long())
    return out


def data_scale(gram: Float[Tensor, "T K K"]) -> Float[Tensor, "K"]:
    """ḡ: the median diagonal of the texels' data Grams over the texels that have data (the
    median: a specular lobe's response is orders of magnitude larger at the few texels in a
    highlight than at a typical texel, and the mean would be theirs)."""
    diag = gram.diagonal(dim1=1, dim2=2)
    seen = diag.sum(-1) > 0
    return diag[seen].median(0).values.clamp_min(1e-30) if bool(seen.any()) else torch.ones(diag.shape[1], dtype=diag.dtype)


def group_means(x: Float[Tensor, "T K"], groups: Int[Tensor, "T"]) -> Float[Tensor, "T K"]:
    """Each texel's group mean of x."""
    n = int(groups.max()) + 1 if len(groups) else 0
    total = torch.zeros(n, x.shape[1], dtype=x.dtype).index_add(0, groups, x)
    count = torch.zeros(n, dtype=x.dtype).index_add(0, groups, torch.ones_like(x[:, 0]))
    return (total / count.clamp_min(1)[:, None])[groups]


def material_step(
    transfer: PackedTransfer,
    mu: Float[Tensor, "J 3"],
    rgb: Float[Tensor, "P 3"],
    weight: PixelWeight,
    texel: Int[Tensor, "P"],
    texels: int,
    groups: list[Int[Tensor, "T"]],
    rho: Float[Tensor, "K"],
    upper: Float[Tensor, "K"],
    responses: tuple[Float[Tensor, "P 3"], Float[Tensor, "M P 3"]] | None = None,
) -> tuple[Float[Tensor, "T K"], Float[Tensor, "K"]]:
    """The materials x = [albedo (3), weights (M)] per texel given the light (module notes);
    `responses`: `transfer.responses(mu)` when the caller has them (else one pass here).

    1. Specular weights coarse to fine: on each level of `groups` (the whole object first) one
       weight vector per group, from the group's summed normal equations with each texel's
       albedo profiled out (the Schur complement of its diagonal albedo block: texels of
       different colours share a group without biasing its weights), plus a ridge
       ρ_w ḡ_w n_g towards the parent group's weights.
    2. Per texel, albedo and weights jointly (`box_qp`), with ridges ρ_w ḡ_w towards the finest
       group's weights and ρ_a ḡ_a towards the finest group's mean albedo (from step 1's
       weights). Texels without data take their group's values.
    Returns x [T, K] and ḡ [K] (`data_scale`)."""
    if responses is None:
        with torch.no_grad():
            responses = transfer.responses(mu)
    d, s = responses
    gram, rhs = texel_normal_equations(d, s, rgb, weight, texel, texels)
    gram, rhs = gram.double(), rhs.double()
    gbar = data_scale(gram)
    ridge = rho.double() * gbar
    K = rhs.shape[1]
    M = K - 3
    tiny = 1e-9 * gbar
    # the albedo block is diagonal: profile it out of each texel's system
    g_aa = gram[:, [0, 1, 2], [0, 1, 2]]  # [T, 3]
    inv = torch.where(g_aa > tiny[None, :3], 1.0 / g_aa.clamp_min(1e-300), torch.zeros_like(g_aa))
    g_aw, g_ww = gram[:, :3, 3:], gram[:, 3:, 3:]
    reduced = g_ww - g_aw.transpose(1, 2) @ (inv[:, :, None] * g_aw)
    reduced_b = rhs[:, 3:] - (g_aw.transpose(1, 2) @ (inv * rhs[:, :3])[..., None])[..., 0]
    parent = torch.zeros(texels, M, dtype=torch.float64)
    ones = torch.ones(texels, dtype=torch.float64)
    for level, ids in enumerate([torch.zeros(texels, dtype=torch.long), *groups]):
        if M == 0:
            break
        n = int(ids.max()) + 1
        G = torch.zeros(n, M, M, dtype=torch.float64).index_add(0, ids, reduced)
        b = torch.zeros(n, M, dtype=torch.float64).index_add(0, ids, reduced_b)
        count = torch.zeros(n, dtype=torch.float64).index_add(0, ids, ones)
        target = torch.zeros(n, M, dtype=torch.float64).index_add(0, ids, parent) / count[:, None]
        r = (ridge[None, 3:] if level else tiny[None, 3:]) * count[:, None] + tiny[None, 3:]
        w = box_qp(G + torch.diag_embed(r), b + r * target, upper[3:].double())
        parent = w[ids]
    # the finest group's mean albedo given those weights (texels with data only)
    albedo = (inv * (rhs[:, :3] - (g_aw @ parent[..., None])[..., 0])).clamp(0.0, float(upper[0]))
    seen = (g_aa > tiny[None, :3]).all(-1).double()
    fine = groups[-1] if groups else torch.zeros(texels, dtype=torch.long)
    n = int(fine.max()) + 1
    total = torch.zeros(n, 3, dtype=torch.float64).index_add(0, fine, albedo * seen[:, None])
    count = torch.zeros(n, dtype=torch.float64).index_add(0, fine, seen)
    albedo_target = torch.where(count[:, None] > 0, total / count.clamp_min(1)[:, None],
                                torch.full_like(total, 0.5))[fine]
    target = torch.cat([albedo_target, parent], 1)
    r = ridge[None].expand(texels, K) + tiny[None]
    x = box_qp(gram + torch.diag_embed(r), rhs + r * target, upper.double())
    return x.float(), gbar.float()


# --- the objective, for logging and for the joint refinement --------------------------------------


def objective(
    pred: Tensor,
    mu: Tensor,
    albedo: Tensor,
    weights: Tensor,
    rgb: Tensor,
    weight: Tensor,
    groups: Tensor,
    rho_gbar: Tensor,
    mu0: Tensor,
    ridge: float,
    chroma: float,
    ridge_level: float,
) -> dict[str, Tensor]:
    """Each term of E (module notes) and their sum `loss` for the model's prediction `pred
    [P, 3]` (`PackedTransfer.radiance(mu, albedo[texel], weights[texel])`, which the caller
    keeps); differentiable in μ, albedo, w. The material prior is
    Σ_t Σ_k ρ_k ḡ_k (x_tk − mean of x_k over t's finest group)². `weight` [P] or per channel
    [P, 3]."""
    if weight.ndim == 2:
        data = (weight * (pred - rgb).square()).sum(-1).mean()
    else:
        data = (weight * (pred - rgb).square().sum(-1)).mean()
    # the priors in float64: weights up to 1e6 on squared radiances overflow float32
    x = torch.cat([albedo, weights], 1).double()
    spread = (x - group_means(x, groups)).square()
    rho_gbar, mu, mu0 = rho_gbar.double(), mu.double(), mu0.double()
    terms = {
        "data": data.double(),
        "prior_albedo": (spread[:, :3] * rho_gbar[:3]).sum(),
        "prior_weights": (spread[:, 3:] * rho_gbar[3:]).sum(),
        "light_ridge": ridge * ridge_level * (mu - mu0).square().sum(),
        "light_chroma": chroma * ridge_level * (mu - mu.mean(-1, keepdim=True)).square().sum(),
    }
    terms["loss"] = sum(terms.values())
    return terms
