"""Triple-product shading at surface points: lighting × visibility × BRDF as analytic SG sums.

Outgoing radiance at a point (normal n, view ωo) under an SG light `L = Σ_j G(ξ_j, λ_j, μ_j)`:

    L_r = albedo/π · Σ_j V_j ∫ G_j (n·ω)⁺ dω  +  specular · Σ_j V_j Σ_k ∫_{n·ω>0} G_j B_k dω

- Diffuse: Tokuyoshi's clamped-cosine integral per light lobe (`sg.clamped_cosine_integral`,
  ≤ 0.3 % relative above the horizon) — exact in the cosine, not a cosine lobe fit.
- Specular: the GGX slice `D·G/(4 n·ωi n·ωo)·(n·ωi)⁺` as K warped SG lobes B_k
  (`brdf.CookTorrance("ggx").to_sg`); each product `G_j B_k` is an SG (`sg.product`) whose
  integral is clipped at the horizon (`sg.hemisphere_integral`): the warped lobe of a grazing
  view leaks half its mass below the horizon, where the ground of an outdoor map is bright.
- Exact route where SG products fail: GGX's power-law tail and its core are what 2–4
  Gaussians miss most, and a bright compact light — the sun, a lamp — shows exactly that
  error as a highlight. A (point, light lobe) pair whose light lobe is much sharper than the
  slice is there takes the *exact* GGX slice, integrated over the light lobe by a ring rule
  on the light lobe: 4 nodes, or 4 × 8 where the lobe is less than `EXACT_FINE_RATIO` ×
  sharper than the slice (`_sharpness_ratio`). "Much sharper": λ_j ≥ `exact_ratio` × the
  slice's local sharpness at the lobe (1/α² at the mirror direction, falling as 4/θ² into
  the tail). Exact pairs are culled only below the horizon, not by the tail: a sun deep in it
  still counts. The SG lobes still carry the pairs near the slice's core.
  Where nothing needs a gradient (CPU, float32/64), the ring sums run as compiled loops
  (`_slice_kernels`, numba; the same arithmetic in float64), 3.5× faster than the eager form.
- Oblique views (`Quality.oblique_cos`, on in `high`): beyond it the isotropic SG lobes miss
  the slice, squeezed by cos θo across the plane of incidence and clipped at the horizon. The
  pairs left to them (light lobes broader than `exact_ratio` × the slice) are integrated on
  nodes that follow the slice instead (`_slice_specular`: 8 × 8 visible-normal samples per
  point, where the slice over the density is Smith's G1, at midpoints in √(1 − u₁) so that
  they reach the tail), and the fine-rule ratio of the exact pairs counts the squeeze
  (× cos²θo). Only in `high`: it costs about twice the precompute.
- Visibility `V [P, J]` is the visible fraction of light lobe j at each point (from
  `relight.visibility`), i.e. the triple product in the per-lobe form; None means unoccluded.
The measurements behind these choices (errors against quadrature and Monte Carlo, costs) are
in experiments/results/render_shading_notes.md and the `relight bench brdf` / `render` results.

Plan and evaluation. Everything except the light amplitudes and the albedo/specular weights —
BRDF lobes, visibility, the per-pair integrals — depends only on the geometry, the view, α and
the light's lobe *basis* (axes, sharpness). `plan` makes the detached choices once (blocks,
culling, exact and oblique routes, which blocks need the visibility multiply: a `Plan`);
`evaluate(plan, surface, xi, lam, V)` computes the differentiable unit-amplitude responses on
it (a `Transfer`), for per-point α `[P]`, so materials can change every step without a new
plan; `precompute` is the two in one call. `relight(transfer, mu, albedo, specular)` then
costs one batched product per term on the packed transfer (`relight.render.packed`):
`albedo ⊙ (D μ) + specular ⊙ (S μ)`, with per-point albedo `[P, C]` and specular `[P]` or
`[P, C]` (default: the surface's). Fitted lights share their HEALPix grid, so many maps
relight one precompute (`lobe_union`). `shade` is precompute + relight in one call and is
differentiable in everything: light axes, sharpness and amplitudes, albedo, specular, α and
visibility.

Adaptivity (all governed by the tolerances of a `Quality` preset, all reported in
`Transfer.report`):
- The diffuse and the specular term are separate lists of blocks: points sorted along a
  Z-order curve of their normal (diffuse) or of their first BRDF lobe axis (specular), so a
  block's directions span a narrow cone. Per block, a light lobe is culled from the diffuse
  term when it lies entirely below the horizon of every normal in the block (beyond the angle
  where the lobe falls to `cull_tol` of its peak), and, per BRDF lobe k, from the specular
  term when its product with every lobe k of the block is below `cull_tol` of that product's
  own peak (a bound on the product's exponent; relative to the pair, not to other lobes, so a
  faint broad lobe never pushes out a bright sun lobe, whose amplitude is unknown here).
- Lobes that carry less than `energy_tol` of a light's energy in every light are left out of
  the basis (`lobe_union`); fitted lights have many exact zeros from the non-negative fit.
- Lighting levels too fine for the BRDF lobe are not dropped: the fitted levels are
  non-negative, so dropping one loses its energy, and folding it into a coarser level changes
  the light at the scale of that level's own lobes. Their pairs far from the BRDF lobe are
  culled as above, which is where the saving is; near it they are needed.
- The specular term is skipped where specular = 0 everywhere, the diffuse term where albedo = 0; the visibility multiply is skipped in
  blocks where V ≥ 1 − `visibility_tol`.

Chunking bounds memory: a block holds at most `BLOCK_PAIRS` point × lobe pairs in flight.
Tensors: float32 or float64 (the sg routines keep the stable forms in both), any device.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from relight.brdf import DEFAULT_SPECULAR
from relight.colour import LUMINANCE
from relight.brdf import microfacet as mf
from relight.render.packed import pack_blocks
from relight.sphere import sg
from relight.sphere.directions import frame, normalize
from relight.sphere.numerics import exp_neg

__all__ = [
    "PRESETS",
    "Plan",
    "Quality",
    "Surface",
    "Transfer",
    "dense",
    "evaluate",
    "lobe_union",
    "plan",
    "precompute",
    "relight",
    "shade",
]

GGX = DEFAULT_SPECULAR
# A block evaluates at most this many point × lobe products at once (per BRDF lobe; float64
# intermediates inside `sg`: ~100 bytes each), so memory stays bounded for 1M+ points.
BLOCK_PAIRS = 1 << 21
BLOCK_POINTS = 128
# Points are sorted along a Z-order curve over lat-long bins of their normal (diffuse) or of
# their first BRDF lobe axis (specular), this many rows (a power of 2) and twice as many
# columns, so that a block's directions span a narrow cone and the culling tests bite.
SORT_ROWS = 64


@dataclass(frozen=True)
class Quality:
    """Tolerances of one quality preset (module notes); nothing else differs between them."""

    name: str
    cull_tol: float  # a lobe is culled where it is below this fraction of its peak
    energy_tol: float  # lobes below this fraction of the light's energy are left out
    visibility_tol: float  # V ≥ 1 − tol counts as fully visible
    brdf_lobes: int  # SG lobes for the specular slice (1..4)
    # pairs whose light lobe is this many times sharper than the BRDF slice at the lobe take
    # the exact BRDF (module notes); inf: SG products only
    exact_ratio: float = math.inf
    # points viewed beyond this n·ωo (None: off) replace SG products by the exact slice on
    # slice-following nodes, and their exact pairs count the slice as squeezed (module notes)
    oblique_cos: float | None = None


PRESETS: dict[str, Quality] = {
    "draft": Quality("draft", cull_tol=1e-2, energy_tol=1e-4, visibility_tol=1e-2, brdf_lobes=1, exact_ratio=16.0),
    "default": Quality("default", cull_tol=1e-3, energy_tol=1e-6, visibility_tol=1e-3, brdf_lobes=3, exact_ratio=4.0),
    "high": Quality("high", cull_tol=1e-6, energy_tol=0.0, visibility_tol=0.0, brdf_lobes=4, exact_ratio=4.0,
                    oblique_cos=0.9),
}
# Ring rules of the exact route: Gauss–Laguerre nodes in u = λ(1 − cos θ) (weight e^{−u}) ×
# uniform azimuths on the light lobe. One ring at u = 1 is exact to second order in the tangent
# plane and serves lobes ≥ EXACT_FINE_RATIO × sharper than the slice there; the fine rule the
# others (`_sharpness_ratio`).
EXACT_COARSE, EXACT_FINE = (1, 4), (4, 8)
EXACT_FINE_RATIO = 16.0
# Slice-following nodes per point (SLICE_SIDE² stratified visible-normal samples) for the broad
# light lobes at oblique views (`Quality.oblique_cos`, `_slice_specular`).
SLICE_SIDE = 8


def _quality(quality: str | Quality) -> Quality:
    if isinstance(quality, Quality):
        return quality
    if quality not in PRESETS:
        raise ValueError(f"quality: expected one of {sorted(PRESETS)}, got {quality!r}")
    return PRESETS[quality]


@dataclass
class Surface:
    """Shading points: unit shading `normals [P, 3]`, unit `view` directions ωo `[P, 3]`
    (towards the viewer), `albedo [P, C]`, `specular [P, C]` (C = 1 or 3), GGX `alpha [P]`."""

    normals: Float[Tensor, "P 3"]
    view: Float[Tensor, "P 3"]
    albedo: Float[Tensor, "P C"]
    specular: Float[Tensor, "P C"]
    alpha: Float[Tensor, "P"]

    def __len__(self) -> int:
        return self.normals.shape[0]


@dataclass
class Block:
    """One block of points with the lobes it kept: unit-amplitude responses `values [p, j]`
    of the points `points [p]` to the basis lobes `lobes [j]` (visibility folded in)."""

    points: Int[Tensor, "p"]
    lobes: Int[Tensor, "j"]
    values: Float[Tensor, "p j"]


@dataclass
class Transfer:
    """The lighting-independent part of a render (module notes) for a lobe basis of size J:
    diffuse blocks (points grouped by normal) and specular blocks (grouped by BRDF lobe)."""

    surface: Surface
    lobes: int
    diffuse: list[Block]
    specular: list[Block]
    report: dict = field(default_factory=dict)
    # the packed form `relight` reads (diffuse, specular `render.packed.PackedTerm`); built
    # by `evaluate`, or from the blocks on first use when None
    packed: tuple | None = None


def lobe_union(
    lights: list[tuple[Tensor, Tensor, Tensor]], energy_tol: float = 0.0
) -> tuple[Float[Tensor, "J 3"], Float[Tensor, "J"], list[Float[Tensor, "J 3"]], dict]:
    """One lobe basis for several lights `[(axes [K, 3], sharpness [K], amplitudes [K, 3])]`.

    Lobes with equal axis and sharpness (to 1e-9, as fitted lights on the same HEALPix grid
    have) become one basis lobe; a lobe carrying less than `energy_tol` of its light's energy
    (luminance of ∫G) is dropped unless another light needs it. Returns the basis axes and
    sharpness (float64), each light's amplitudes in that basis `[J, 3]`, and a report.
    """
    keys: dict[tuple, int] = {}
    axes, sharpness, rows = [], [], []
    dropped = dropped_energy = 0.0
    for xi, lam, mu in lights:
        xi, lam, mu = normalize(xi.double()), lam.double(), mu.double()
        lum = sg.integral(lam, mu @ torch.tensor(LUMINANCE, dtype=torch.float64))
        total = float(lum.sum())
        keep = lum >= energy_tol * total if total > 0 else torch.ones_like(lum, dtype=torch.bool)
        dropped += int((~keep).sum())
        dropped_energy += float(lum[~keep].sum()) / total if total > 0 else 0.0
        index = []
        for k in torch.nonzero(keep).flatten().tolist():
            key = (*[round(float(v), 9) for v in xi[k]], round(math.log(max(float(lam[k]), 1e-300)), 9))
            if key not in keys:
                keys[key] = len(axes)
                axes.append(xi[k])
                sharpness.append(lam[k])
            index.append((keys[key], k))
        rows.append((index, mu))
    J = len(axes)
    basis_xi = torch.stack(axes) if J else torch.zeros(0, 3, dtype=torch.float64)
    basis_lam = torch.stack(sharpness) if J else torch.zeros(0, dtype=torch.float64)
    amplitudes = []
    for index, mu in rows:
        a = torch.zeros(J, mu.shape[-1], dtype=torch.float64)
        for j, k in index:
            a[j] += mu[k]
        amplitudes.append(a)
    report = {
        "basis_lobes": J,
        "lobes_in": sum(len(x[1]) for x in lights),
        "energy_left_out_lobes": int(dropped),
        "energy_left_out_fraction_mean": dropped_energy / max(len(lights), 1),
    }
    return basis_xi, basis_lam, amplitudes, report


def _morton_order(dirs: Tensor) -> Tensor:
    """Points sorted along a Z-order curve over the lat-long bins of the unit `dirs [P, 3]`:
    consecutive points have nearby directions, so a block's directions span a narrow cone."""
    d = dirs.detach().double()
    rows = ((torch.acos(d[:, 1].clamp(-1, 1)) / math.pi) * SORT_ROWS).long().clamp(0, SORT_ROWS - 1)
    u = torch.atan2(d[:, 0], -d[:, 2]) / (2 * math.pi) + 0.5
    cols = (u * 2 * SORT_ROWS).long().clamp(0, 2 * SORT_ROWS - 1)
    code = torch.zeros_like(rows)
    for bit in range(SORT_ROWS.bit_length()):
        code |= ((rows >> bit) & 1) << (2 * bit + 1) | ((cols >> bit) & 1) << (2 * bit)
    return torch.argsort(code, stable=True)


def _cone(dirs: Tensor) -> tuple[Tensor, float]:
    """A cone (unit axis, half-angle) containing the unit `dirs [N, 3]`."""
    mean = dirs.sum(0)
    if float(mean.norm()) < 1e-6 * dirs.shape[0]:
        return torch.tensor([0.0, 1.0, 0.0], dtype=dirs.dtype, device=dirs.device), math.pi
    axis = mean / mean.norm()
    return axis, math.acos(float((dirs @ axis).min().clamp(-1.0, 1.0)))


def _above_some_horizon(xi: Tensor, reach: Tensor, normals: Tensor) -> Tensor:
    """Mask [J] of the lobes (unit `xi [J, 3]`, float64, `reach [J]` from `_reach`) not below
    every horizon of `normals [p, 3]`: a lobe is, when its angle to the normals' cone exceeds
    π/2 + reach."""
    axis, spread = _cone(normals.detach().double())
    return torch.acos((xi @ axis).clamp(-1, 1)) - spread <= 0.5 * math.pi + reach


def _reach(lam: Tensor, tol: float) -> Tensor:
    """Angle beyond which a lobe of sharpness λ is below `tol` of its peak: cos γ = 1 + ln(tol)/λ."""
    c = 1.0 + math.log(tol) / lam.clamp_min(1e-30)
    return torch.acos(c.clamp(-1.0, 1.0))


def _specular_keep(xi: Tensor, lam: Tensor, k_xi: Tensor, k_lam: Tensor, tol: float) -> Tensor:
    """Basis lobes (unit `xi [J, 3]`, `lam [J]`, float64) whose product with some BRDF lobe of
    the block (`k_xi [p, 3]`, `k_lam [p]`) can reach `tol` of that product's own peak value.

    The product of lobes at angle θ has the factor exp(−λjλk‖ξj − ξk‖²/(λ + λj + λk)) ≤
    exp(−λjλk/(λj + λk)·(1 − cos θ)) (λ ≤ λj + λk); θ is bounded below by the angle to the
    cone of the block's axes and λk by the block's broadest lobe. Relative to the pair's own
    peak, so a faint broad lobe never pushes out a bright sharp one (the amplitudes are unknown
    at precompute)."""
    axis, spread = _cone(k_xi)
    lam_k = k_lam.amin()
    theta = (torch.acos((xi @ axis).clamp(-1, 1)) - spread).clamp_min(0.0)
    lam_eff = lam * lam_k / (lam + lam_k).clamp_min(1e-30)
    return torch.nonzero(lam_eff * (1.0 - torch.cos(theta)) <= -math.log(tol)).flatten()


def _ggx_lobes(surface: Surface, lobes: int, validate: bool = True):
    """Unit-colour GGX slice lobes (xi [P, K, 3], λ [P, K], μ [P, K]); `validate`: check α's
    values (a `ValueError` outside `brdf.ALPHA_RANGE`; a host sync, `brdf.models` notes)."""
    one = torch.ones_like(surface.alpha)[:, None]
    xi, lam, mu = GGX.to_sg(surface.normals, surface.view, {"specular": one, "alpha": surface.alpha}, lobes,
                            validate=validate)
    return xi, lam, mu[..., 0]


def _ring_nodes(
    xi: Float[Tensor, "j 3"], lam: Float[Tensor, "j"], rule: tuple[int, int]
) -> tuple[Float[Tensor, "j q 3"], Float[Tensor, "j q"]]:
    """Nodes and weights of a ring rule on unit-amplitude SG lobes: `rule` = (Gauss–Laguerre
    nodes in u = λ(1 − ω·ξ), azimuths), so Σ_q w_q f(ω_q) ≈ ∫ G_j f (the lobe's mass beyond
    u = 2λ, below e^{−2λ}, is not counted)."""
    radial, azimuths = rule
    u, w = (torch.as_tensor(a, dtype=lam.dtype, device=lam.device) for a in np.polynomial.laguerre.laggauss(radial))
    phi = (torch.arange(azimuths, dtype=lam.dtype, device=lam.device) + 0.5) * (2 * math.pi / azimuths)
    cos = (1.0 - u / lam[:, None]).clamp(-1.0, 1.0)  # [j, r]
    sin = (1.0 - cos * cos).clamp_min(0.0).sqrt()
    basis = frame(xi)  # [j, 3, 3]: tangent, bitangent, axis
    ring = torch.stack([torch.cos(phi), torch.sin(phi)], -1) @ basis[:, :, :2].transpose(-1, -2)  # [j, a, 3]
    nodes = cos[:, :, None, None] * xi[:, None, None] + sin[:, :, None, None] * ring[:, None]  # [j, r, a, 3]
    weights = ((2 * math.pi / lam)[:, None] * (w / azimuths)[None])[:, :, None].expand(-1, -1, azimuths)
    return nodes.reshape(len(lam), -1, 3), weights.reshape(len(lam), -1)


def _fused(*tensors: Tensor) -> bool:
    """Whether the exact route may take the compiled loops (`_slice_kernels`): CPU tensors
    that need no gradient (the loops compute values only), and numba importable."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return (all(t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64) for t in tensors)
            and _slice_kernels() is not None)


@functools.cache
def _slice_kernels():
    """The compiled loops' module, imported on first use (numba is heavy); None without numba."""
    try:
        from relight.render import _slice_kernels as kernels
    except ImportError:  # numba missing or broken: the eager form serves
        return None
    return kernels


def _run_fused(name: str, local: Tensor, o: Tensor, alpha: Tensor, nodes: Tensor, weights: Tensor) -> Tensor:
    """`_slice_kernels`' loop `name` in float64, returned in `local`'s dtype."""
    arrays = (t.detach().to(torch.float64).contiguous().numpy() for t in (local, o, alpha, nodes, weights))
    return torch.from_numpy(getattr(_slice_kernels(), name)(*arrays)).to(local.dtype)


def _exact_specular(
    n: Float[Tensor, "p 3"], wo: Float[Tensor, "p 3"], alpha: Float[Tensor, "p"],
    nodes: Float[Tensor, "j q 3"], weights: Float[Tensor, "j q"],
) -> Float[Tensor, "p j"]:
    """∫ G_j(ω) f(ω, ωo)(n·ω)⁺ dω for unit-amplitude light lobes and the exact GGX slice
    (specular 1) at every point, by the lobes' ring rule (`_ring_nodes`)."""
    # components in each point's frame (z = n): three [p, j·q] matrix products
    local = frame(n).transpose(-1, -2)  # [p, 3 (t, b, n), 3]
    o = (local @ wo[:, :, None])[..., 0]  # [p, 3]
    if _fused(n, wo, alpha, nodes, weights):
        return _run_fused("slice_grid", local, o, alpha, nodes, weights)
    p = n.shape[0]
    x, y, z = (local.reshape(3 * p, 3) @ nodes.reshape(-1, 3).T).reshape(p, 3, -1).unbind(1)
    f = mf.ggx_cosine_slice((x, y, z), tuple(o[:, k, None] for k in range(3)), alpha[:, None])
    # the sum over a rule's few nodes as a matrix-vector product: 3× faster than sum(-1)
    return (f.reshape(p, *weights.shape) * weights) @ torch.ones(weights.shape[1], dtype=f.dtype, device=f.device)


def _exact_specular_paired(
    n: Float[Tensor, "m 3"], wo: Float[Tensor, "m 3"], alpha: Float[Tensor, "m"],
    nodes: Float[Tensor, "m q 3"], weights: Float[Tensor, "m q"],
) -> Float[Tensor, "m"]:
    """`_exact_specular` for m (point, lobe) pairs, row by row: point i with the ring rule
    (`_ring_nodes`) of its own lobe."""
    local = frame(n).transpose(-1, -2)  # [m, 3, 3]
    o = (local @ wo[:, :, None])[..., 0]
    if _fused(n, wo, alpha, nodes, weights):
        return _run_fused("slice_paired", local, o, alpha, nodes, weights)
    # multiply-adds of the node components: 2.6× faster here than a sum over the last axis
    # of size 3, and faster than batched [q, 3] @ [3, 3] products
    nx, ny, nz = nodes.unbind(-1)
    x, y, z = (nx * local[:, k, 0, None] + ny * local[:, k, 1, None] + nz * local[:, k, 2, None] for k in range(3))
    f = mf.ggx_cosine_slice((x, y, z), tuple(o[:, k, None] for k in range(3)), alpha[:, None])
    return (f * weights).sum(-1)


def _slice_specular(
    n: Float[Tensor, "p 3"], wo: Float[Tensor, "p 3"], alpha: Float[Tensor, "p"],
    xi: Float[Tensor, "j 3"], lam: Float[Tensor, "j"], side: int,
) -> Float[Tensor, "p j"]:
    """`_exact_specular` on nodes that follow the *slice*: side² stratified samples of the
    visible-normal distribution (`microfacet.sample_ggx_visible`), where the cosine-weighted
    slice over the density is Smith's G1(ωi) (Fresnel 1), and the unit-amplitude lobes are
    evaluated there. For light lobes broader than the slice."""
    t = (torch.arange(side, dtype=n.dtype, device=n.device) + 0.5) / side
    # midpoints in s = √(1 − u₁), the height of the stretched hemisphere's disk sample, with
    # weights du₁ = 2s ds: uniform in u₁ they never reach the tail near its horizon (u₁ > 0.99
    # at α 0.1), where ωi dips below the surface, and overcount the albedo by 1–2 %
    u = torch.stack(torch.meshgrid(1.0 - t * t, t, indexing="ij"), -1).reshape(-1, 2)  # [q, 2]
    w = (2.0 * t / side**2)[:, None].expand(side, side).reshape(-1)  # [q]
    q = u.shape[0]
    p = n.shape[0]
    h = mf.sample_ggx_visible(n[:, None].expand(p, q, 3), wo[:, None].expand(p, q, 3),
                              alpha[:, None].expand(p, q), u[None].expand(p, q, 2))
    wi = mf.reflect(wo[:, None], h)  # [p, q, 3]
    c = (wi * n[:, None]).sum(-1)
    g1 = mf.ggx_g1(c, (1.0 - c * c).clamp_min(0.0), alpha[:, None])  # 0 below the horizon
    values = exp_neg(lam * (1.0 - (wi @ xi.T).clamp(max=1.0)))  # [p, q, j]
    return ((g1 * w)[..., None] * values).sum(1)


def _sharpness_ratio(xi: Tensor, lam: Tensor, mirror: Tensor, alpha: Tensor) -> Tensor:
    """`[p, J]` how many times sharper light lobe j (`xi [J, 3]`, `lam [J]`) is than the GGX
    slice of each point (its mirror direction `[p, 3]`, `alpha [p]`) at the lobe, float64.

    Around the mirror direction the GGX slice falls like (1 + θ²/(4α²))⁻² (D's Cauchy-squared
    in θ ≈ 2θ_h), whose log-curvature — the slice's local sharpness — is λ_B / (1 + λ_B θ²/4)
    with λ_B = 1/α²: λ_B at the core, 4/θ² in the power-law tail. A pair goes exact where the
    ratio is ≥ `exact_ratio`; a broad lobe qualifies only far into the tail. The tail is not
    culled: a sun 10⁴ × the sky at 10⁻⁴ of the slice's peak still counts (the amplitudes are
    unknown here).

    The ratio also picks the ring rule: the slice varies across a lobe only ~4× sharper than
    it, where 4 nodes miss by several %, so pairs below `EXACT_FINE_RATIO` take `EXACT_FINE`,
    pair by pair (per block column, the rule would cover 4× more pairs than need it). The
    measurements behind both: experiments/results/render_shading_notes.md."""
    core = 1.0 / alpha.square()[:, None]  # [p, 1]
    theta = torch.acos((mirror @ xi.T).clamp(-1.0, 1.0))  # [p, J]
    spread = 1.0 + core * theta.square() / 4.0
    return lam[None] * spread / core


@dataclass
class DiffusePlan:
    """One diffuse block: its points `[p]`, the lobes kept `[j]`, whether V multiplies it."""

    points: Int[Tensor, "p"]
    lobes: Int[Tensor, "j"]
    visible: bool


@dataclass
class SpecularPlan:
    """One specular block (module notes): its points `[p]`; the block's columns `union [u]`
    (lobe ids, ascending) and per BRDF lobe k the lobes its SG products take (`keeps`); the
    block rows on SG products (`lobed`) and on slice-following nodes (`oblique`, with the
    columns `cols` of the union they take there); the exact route's lobes `exact [e]`, its
    pairs `use [p, e]` and the pairs on the fine rule `fine [m, 2]` (row, index into exact);
    whether V multiplies it."""

    points: Int[Tensor, "p"]
    union: Int[Tensor, "u"]
    keeps: list[Int[Tensor, "k"]]
    lobed: Int[Tensor, "l"]
    oblique: Int[Tensor, "o"]
    cols: Int[Tensor, "c"]
    exact: Int[Tensor, "e"]
    use: Tensor
    fine: Int[Tensor, "m 2"]
    visible: bool


@dataclass
class Plan:
    """The detached choices of a precompute (module notes, "Plan and evaluation"): for P points
    and a basis of J lobes, the blocks of each term with their culling and routes, built from
    the geometry, the view directions, the lobe basis, the visibility and the materials it
    was planned for. `evaluate` computes the values on it; `report` says what was left out."""

    quality: Quality
    points: int
    lobes: int
    visibility: bool
    diffuse: list[DiffusePlan]
    specular: list[SpecularPlan]
    report: dict = field(default_factory=dict)


def plan(
    surface: Surface,
    xi: Float[Tensor, "J 3"],
    lam: Float[Tensor, "J"],
    visibility: Float[Tensor, "P J"] | None = None,
    quality: str | Quality = "default",
) -> Plan:
    """The culling, routes and blocks of a precompute (detached; module notes).

    Reads the surface's normals, view directions and α, which terms its albedo and specular
    need (a term is planned where they are > 0 somewhere), and, with `visibility`, which
    blocks are fully visible. A plan serves any later materials of the same points with
    `evaluate`: the specular culling and the exact route were chosen for the α planned with,
    so plan with the α (and a specular > 0) the evaluations will be near.
    """
    q = _quality(quality)
    start = time.perf_counter()
    P, J = len(surface), xi.shape[0]
    if visibility is not None and tuple(visibility.shape) != (P, J):
        raise ValueError(f"visibility: expected shape [{P}, {J}], got {list(visibility.shape)}")
    V = None if visibility is None else visibility.detach()
    specular_on = bool((surface.specular.detach() > 0).any())
    diffuse_on = bool((surface.albedo.detach() > 0).any())
    n = normalize(surface.normals.detach())
    view = surface.view.detach()
    front = (n * view).sum(-1) > 0
    # the choices in float64 from the values `evaluate` will use (normalised in their dtype)
    xi_d = normalize(xi.detach().to(dtype=n.dtype, device=n.device)).double()
    lam_d = lam.detach().to(dtype=n.dtype, device=n.device).double()
    reach_d = _reach(lam_d, q.cull_tol)
    counts = {"diffuse_pairs": 0, "specular_pairs": 0, "exact_pairs": 0, "exact_fine_pairs": 0, "visibility_blocks_skipped": 0, "blocks": 0}
    step = max(1, min(BLOCK_POINTS, BLOCK_PAIRS // max(J, 1)))

    def visible(idx) -> bool:
        return V is not None and not bool((V[idx] >= 1.0 - q.visibility_tol).all())

    diffuse = []
    order = _morton_order(n)
    for s in range(0, P, step) if diffuse_on else ():
        idx = order[s : s + step]
        keep = torch.nonzero(_above_some_horizon(xi_d, reach_d, n[idx])).flatten()
        seen = visible(idx)
        counts["visibility_blocks_skipped"] += V is not None and not seen
        counts["blocks"] += 1
        counts["diffuse_pairs"] += len(idx) * len(keep)
        diffuse.append(DiffusePlan(idx, keep, seen))

    specular = []
    if specular_on:
        geometry = Surface(surface.normals.detach(), view, surface.albedo.detach(), surface.specular.detach(),
                           surface.alpha.detach())
        bxi, blam, _ = _ggx_lobes(geometry, q.brdf_lobes)
        blam = torch.where(front[:, None], blam, torch.ones_like(blam))
        bxi_d, blam_d = normalize(bxi.double()), blam.double()
        mirror = mf.reflect(view.double(), n.double())
        order = _morton_order(bxi_d[:, 0])
        # at oblique views the slice is squeezed across the plane of incidence by cos θo, its
        # sharpness there ∝ 1/cos²θo: the fine rule's ratio counts it (Quality.oblique_cos)
        cos_view = (view * n).sum(-1).double().clamp(0.0, 1.0)
        squeeze = cos_view.square() if q.oblique_cos is not None else torch.ones_like(cos_view)
        for s in range(0, P, step):
            idx = order[s : s + step]
            # exact BRDF for the pairs where the slice is smooth across the light lobe (module
            # notes): the lobe is `exact_ratio` × sharper than the slice's local sharpness there
            ratio = _sharpness_ratio(xi_d, lam_d, mirror[idx], surface.alpha[idx].detach().double())  # [p, J]
            use = (ratio >= q.exact_ratio) & _above_some_horizon(xi_d, reach_d, n[idx])[None]
            exact = torch.nonzero(use.any(0)).flatten()
            only_exact = use.all(0)
            # each BRDF lobe k keeps its own lobes; the block's columns are their union
            keeps = [_specular_keep(xi_d, lam_d, bxi_d[idx, k], blam_d[idx, k], q.cull_tol) for k in range(q.brdf_lobes)]
            keeps = [keep[~only_exact[keep]] for keep in keeps]
            union = torch.unique(torch.cat([*keeps, exact]))
            # at oblique views (Quality.oblique_cos) the isotropic SG lobes miss the squeezed,
            # horizon-clipped slice: those points take slice-following nodes instead, and only
            # the others get SG products
            slanted = (cos_view[idx] < q.oblique_cos) if q.oblique_cos is not None else torch.zeros_like(idx, dtype=torch.bool)
            lobed = torch.nonzero(~slanted).flatten()
            oblique = torch.nonzero(slanted).flatten()
            # only the columns that some oblique point does not take exactly (most of the
            # union is sharp lobes far out in the tail, exact for every point)
            cols = torch.nonzero(~use[oblique][:, union].all(0)).flatten() if len(oblique) else oblique
            counts["specular_pairs"] += len(lobed) * sum(len(keep) for keep in keeps)
            # the pairs whose lobe is only a few times sharper than the slice: fine rule
            fine = torch.nonzero(use[:, exact] & (ratio[:, exact] * squeeze[idx, None] < EXACT_FINE_RATIO))
            if len(exact):
                counts["exact_pairs"] += int(use.sum())
                counts["exact_fine_pairs"] += len(fine)
            specular.append(SpecularPlan(idx, union, keeps, lobed, oblique, cols, exact, use[:, exact], fine, visible(idx)))

    left_out = []
    if not specular_on:
        left_out.append("specular term: specular = 0 everywhere")
    if not diffuse_on:
        left_out.append("diffuse term: albedo = 0 everywhere")
    if P * J:
        if diffuse_on:
            saved_d = 1.0 - counts["diffuse_pairs"] / (P * J)
            left_out.append(f"diffuse: {100 * saved_d:.1f} % of point × lobe pairs below every horizon")
        if specular_on:
            saved_s = 1.0 - counts["specular_pairs"] / (P * J * q.brdf_lobes)
            left_out.append(f"specular: {100 * saved_s:.1f} % of point × lobe × BRDF-lobe SG products culled or"
                            f" replaced by the exact BRDF on {100 * counts['exact_pairs'] / (P * J):.1f} % of point × lobe"
                            f" pairs (light lobes ≥ {q.exact_ratio:g} × sharper than the slice there;"
                            f" {100 * counts['exact_fine_pairs'] / (P * J):.1f} % on the fine rule)")
    if V is None:
        left_out.append("visibility: none given (unoccluded)")
    elif counts["visibility_blocks_skipped"]:
        left_out.append(
            f"visibility ≈ 1 in {counts['visibility_blocks_skipped']} of {counts['blocks']} diffuse blocks: multiply skipped"
        )
    report = {
        "quality": q.name,
        "points": P,
        "lobes": J,
        "brdf_lobes": q.brdf_lobes if specular_on else 0,
        "pairs": P * J,
        **counts,
        "left_out": left_out,
        "plan_s": time.perf_counter() - start,
    }
    return Plan(q, P, J, V is not None, diffuse, specular, report)


def evaluate(
    plan: Plan,
    surface: Surface,
    xi: Float[Tensor, "J 3"],
    lam: Float[Tensor, "J"],
    visibility: Float[Tensor, "P J"] | None = None,
    packed: bool = True,
    validate: bool = True,
) -> Transfer:
    """The unit-amplitude responses on a `plan` (module notes): the differentiable values.

    `surface`: the plan's points (same normals and views), with any α `[P]`; its albedo and
    specular are the transfer's defaults for `relight`. `surface` fixes dtype and device; `xi`,
    `lam` and `visibility` (given iff the plan was made with one) are converted to them.
    Differentiable in α, the normals and views (through the values, not the choices), the
    lobe axes and sharpness, and the visibility. Returns a `Transfer` with its packed form
    (`packed=False`: without, for callers that read the blocks only; `relight` packs on first use).
    `validate=False` skips the check of α's values (`ValueError` outside `brdf.ALPHA_RANGE`), the
    one part of an evaluation that waits for the device: for a loop that evaluates every step
    on α it keeps in range itself (e.g. by clamping).
    """
    start = time.perf_counter()
    q = plan.quality
    dtype, device = surface.normals.dtype, surface.normals.device
    P, J = len(surface), xi.shape[0]
    if (P, J) != (plan.points, plan.lobes):
        raise ValueError(f"evaluate: the plan is for {plan.points} points × {plan.lobes} lobes, got {P} × {J}")
    if (visibility is not None) != plan.visibility:
        raise ValueError("evaluate: give visibility exactly when the plan was made with it")
    if visibility is not None and tuple(visibility.shape) != (P, J):
        raise ValueError(f"visibility: expected shape [{P}, {J}], got {list(visibility.shape)}")
    xi = normalize(xi.to(dtype=dtype, device=device))
    lam = lam.to(dtype=dtype, device=device)
    V = None if visibility is None else visibility.to(dtype=dtype, device=device)
    n = normalize(surface.normals)
    # one-sided BRDF (as `brdf.models`): nothing is reflected towards a view below the horizon
    front = ((n * surface.view).sum(-1) > 0).to(dtype)
    one = torch.ones((), dtype=dtype, device=device)

    diffuse = []
    for b in plan.diffuse:
        idx, keep = b.points.to(device), b.lobes.to(device)
        D = sg.clamped_cosine_integral(xi[keep][None], lam[keep][None], one, n[idx][:, None]) / math.pi
        D = D * front[idx, None]
        if b.visible:
            D = D * V[idx][:, keep]
        diffuse.append(Block(idx, keep, D))

    specular = []
    if plan.specular:
        bxi, blam, bmu = _ggx_lobes(surface, q.brdf_lobes, validate)
        # back-facing points reflect nothing; their lobes may be degenerate (λ = ∞, μ = 0)
        facing = front[:, None] > 0
        blam = torch.where(facing, blam, torch.ones_like(blam))
        log_mu = torch.log(torch.where(facing, bmu, torch.ones_like(bmu)).clamp_min(torch.finfo(dtype).tiny))
        # the exact route's ring rules on every lobe, once (they do not depend on the point)
        coarse = _ring_nodes(xi, lam, EXACT_COARSE)
        fine_nodes, fine_weights = _ring_nodes(xi, lam, EXACT_FINE)
        zero = torch.zeros((), dtype=dtype, device=device)
        for b in plan.specular:
            idx, union = b.points.to(device), b.union.to(device)
            lobed, oblique, exact = b.lobed.to(device), b.oblique.to(device), b.exact.to(device)
            points = idx[lobed]
            S = torch.zeros(len(lobed), len(union), dtype=dtype, device=device)
            for k, keep in enumerate(b.keeps):
                keep = keep.to(device)
                # log_product stays in the input dtype (product() widens to float64, 5× slower
                # here); the pair's exponent is ≤ 0 and O(100) at most: float32 keeps ~1e-5.
                p_xi, p_lam, p_log_mu = sg.log_product(
                    bxi[points, k][:, None], blam[points, k][:, None], log_mu[points, k][:, None],
                    xi[keep][None], lam[keep][None], zero,
                )
                pair = sg.hemisphere_integral(p_xi, p_lam, p_log_mu.exp(), n[points][:, None])
                S = S.index_add(1, torch.searchsorted(union, keep), pair)
            if len(oblique):
                points = idx[oblique]
                cols = b.cols.to(device)
                T = torch.zeros(len(oblique), len(union), dtype=dtype, device=device).index_copy(1, cols, _slice_specular(
                    n[points], surface.view[points], surface.alpha[points], xi[union[cols]], lam[union[cols]], SLICE_SIDE))
                S = torch.zeros(len(idx), len(union), dtype=dtype, device=device).index_copy(0, lobed, S).index_copy(0, oblique, T)
            if len(exact):
                E = _exact_specular(n[idx], surface.view[idx], surface.alpha[idx], *(r[exact] for r in coarse))
                fine = b.fine.to(device)
                if len(fine):
                    i, j = idx[fine[:, 0]], exact[fine[:, 1]]
                    E = E.index_put((fine[:, 0], fine[:, 1]), _exact_specular_paired(
                        n[i], surface.view[i], surface.alpha[i], fine_nodes[j], fine_weights[j]))
                at = torch.searchsorted(union, exact)
                S = S.index_copy(1, at, torch.where(b.use.to(device), E, S[:, at]))
            S = S * front[idx, None]
            if b.visible:
                S = S * V[idx][:, union]
            specular.append(Block(idx, union, S))

    terms = (pack_blocks(diffuse, P, J), pack_blocks(specular, P, J)) if packed else None
    evaluate_s = time.perf_counter() - start
    report = {**plan.report, "evaluate_s": evaluate_s, "precompute_s": plan.report.get("plan_s", 0.0) + evaluate_s}
    if terms is not None:
        report["packed_entries"] = terms[0].entries + terms[1].entries
    return Transfer(surface, J, diffuse, specular, report, terms)


def precompute(
    surface: Surface,
    xi: Float[Tensor, "J 3"],
    lam: Float[Tensor, "J"],
    visibility: Float[Tensor, "P J"] | None = None,
    quality: str | Quality = "default",
    packed: bool = True,
) -> Transfer:
    """Unit-amplitude responses of every point to every basis lobe, culled (module notes):
    `evaluate(plan(...), ..., packed)`.

    `surface` fixes dtype and device; `xi`, `lam` (and `visibility`) are converted to them.
    Differentiable in the surface (normals and view only through the culling-free values),
    α, the lobe axes and sharpness, and the visibility.
    """
    # `plan` has checked the α this evaluation reads (when the specular term is planned)
    return evaluate(plan(surface, xi, lam, visibility, quality), surface, xi, lam, visibility, packed, validate=False)


def dense(transfer: Transfer) -> tuple[Float[Tensor, "P J"], Float[Tensor, "P J"] | None]:
    """The transfer as dense matrices: diffuse `D [P, J]` and specular `S [P, J]` (None when
    the specular term was left out), so that `relight` = albedo ⊙ (D μ) + specular ⊙ (S μ)."""

    def scatter(blocks: list[Block]) -> Tensor:
        surface = transfer.surface
        out = surface.normals.new_zeros(len(surface), transfer.lobes)
        for b in blocks:
            out[b.points[:, None], b.lobes[None, :]] += b.values
        return out

    return scatter(transfer.diffuse), (scatter(transfer.specular) if transfer.specular else None)


def relight(
    transfer: Transfer,
    mu: Float[Tensor, "J C"],
    albedo: Float[Tensor, "P C"] | None = None,
    specular: Float[Tensor, "P C"] | None = None,
) -> Float[Tensor, "P C"]:
    """Radiance `[P, C]` at the transfer's points under amplitudes `mu` of its lobe basis
    (C = 3 for RGB; converted to the surface's dtype and device): albedo ⊙ (D μ) +
    specular ⊙ (S μ), one batched product per term on the packed transfer (`render.packed`).

    `albedo`, `specular` `[P, C]` or `[P]` (C = 1 or 3): per-point materials replacing the
    surface's (default). Differentiable in `mu`, the materials and everything the transfer was
    built from."""
    surface = transfer.surface
    if mu.shape[0] != transfer.lobes:
        raise ValueError(f"amplitudes: expected {transfer.lobes} lobes, got {mu.shape[0]}")
    dtype, device = surface.normals.dtype, surface.normals.device
    mu = mu.to(dtype=dtype, device=device)

    def material(value, default, name):
        if value is None:
            return default
        value = value.to(dtype=dtype, device=device)
        value = value[:, None] if value.dim() == 1 else value
        if value.dim() != 2 or value.shape[0] != len(surface) or value.shape[1] not in (1, 3):
            raise ValueError(f"{name}: expected [{len(surface)}] or [{len(surface)}, 1 | 3], got {list(value.shape)}")
        return value

    albedo = material(albedo, surface.albedo, "albedo")
    specular = material(specular, surface.specular, "specular")
    if transfer.packed is None:
        transfer.packed = (pack_blocks(transfer.diffuse, len(surface), transfer.lobes),
                           pack_blocks(transfer.specular, len(surface), transfer.lobes))
    d, s = (term.apply(mu) for term in transfer.packed)
    value = albedo * d if d is not None else mu.new_zeros(len(surface), 1)
    if s is not None:
        value = value + specular * s
    # max of the channel counts (each 1 or C): torch.broadcast_shapes imports sympy on first use (~1 s)
    channels = max(mu.shape[-1], albedo.shape[-1], specular.shape[-1])
    return value.expand(-1, channels)


def shade(
    surface: Surface,
    xi: Float[Tensor, "J 3"],
    lam: Float[Tensor, "J"],
    mu: Float[Tensor, "J C"],
    visibility: Float[Tensor, "P J"] | None = None,
    quality: str | Quality = "default",
) -> Float[Tensor, "P C"]:
    """Outgoing radiance `[P, C]` under the SG light (xi, lam, mu): precompute + relight."""
    return relight(precompute(surface, xi, lam, visibility, quality), mu)
