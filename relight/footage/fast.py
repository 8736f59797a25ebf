"""Fast relighting of registered frames: the run's object under fixed SG lights for any
camera, without a per-frame transfer. The object, its materials and the lights do not change
between frames, only the camera; so everything that does not depend on the view is computed
once per light (`FrameRenderer(run, lights)`), and a frame (`render(camera)`) costs a G-buffer
and a few gathers and closed forms per pixel. The per-pixel path it replaces,
`relighting.render_run`, builds the renderer's packed transfer for every frame's pixels.

- Primary hits: `gbuffer.primary_hits` (the same rays as `gbuffer.cast`, only inside the box
  the mesh projects to, float32) → shading normal, view direction and texel (nearest, in
  float64 as `gbuffer.assemble`: the materials are per texel, looked up as the per-pixel path
  does) per covered pixel.
- Bright lobes: the few compact lobes (narrower than ~11°) that carry ≥ `BRIGHT_SHARE` of a
  light's energy (a sun, a lamp; at most `BRIGHT_MAX`) are evaluated per pixel exactly as the
  renderer does: the clamped-cosine integral for the diffuse term, and for the specular term
  the renderer's per-pair rule — its exact-GGX route (ring rule) where the lobe is
  ≥ `exact_ratio` × sharper than the slice at it, else the SG products of the slice's lobes
  clipped at the horizon. Left to tables, a bright compact lobe
  is where the errors were largest (the exact route's GGX tail and core are what SG lobes miss).
- Diffuse, the rest of the light: irradiance/π as a function of the normal, the renderer's
  clamped-cosine integral on a 64 × 128 lat-long grid of normals, bilinear, × the texel's
  albedo, kept where the pixel's normal faces the camera (the one-sided BRDF). Chosen over the
  texel-space pass (`albedo · D μ` per texel sample, gathered nearest): the per-pixel path
  shades every pixel with its own interpolated normal, which a texel value cannot follow — a
  texel spans ~7 pixels at 960 × 540 — while the normal-indexed table can (errors in
  experiments/results/footage_speed.md).
- Specular, the rest of the light, per pixel: the slice of each basis α as the quality
  preset's SG lobes (b_k, λ_k, μ_k) (`brdf.CookTorrance.to_sg`, as the renderer), the light
  prefiltered once: `F(b, λ) = Σ_j μ_j ∫ G(ω; b, λ) G_j(ω) dω` on lat-long grids of b at
  sharpness levels λ_l = λ_0 · √2^l (`Prefiltered`; a level's grid spacing is `GRID_FRACTION`
  of its kernel's width 1/√λ_l), stored as log F on one stack of grids. A lobe reads it by one
  trilinear `grid_sample`: bilinear in direction, linear in log λ between the two levels
  around its λ (exact for a light lobe much broader than the kernel, where F ∝ 1/λ); the
  lobes' angles, sharpness and weights depend on α and n·ωo only and are tabulated over n·ωo; × the fraction of the lobe above the horizon (`sg.hemisphere_integral` of
  the lobe alone), × the ratio of the exact slice's directional albedo to the SG lobes' at
  the pixel's n·ωo (tabulated per α: the renderer's exact route gives broad light the GGX
  tail the lobes miss, 1–4 % of the albedo). Radiance = Σ_m w_m Σ_k μ_k · clip_k · ratio ·
  F(b_k, λ_k). Chosen over per-texel view-direction samples: the slice of α = 0.12 is ~5°
  wide, so tabulating the view per texel needs thousands of samples per texel (a precompute
  of many frames), while F has two directions and a sharpness for the whole object.
- Per-texel visibility (run.json "visibility" not "off"): the renderer's V [texels, lobes]
  (`train.scene_visibility`, as the per-pixel path; cached in the run's cache/) is reduced
  once per light to per-texel factors (`shadowing`, `Shadowing`) and V is not kept: the
  diffuse table × the texel's ratio of shadowed to unshadowed irradiance at its normal (per
  channel), each prefiltered specular lobe × the texel's visible fraction of the light around
  the lobe's axis (per light, a 12 × 24 lat-long grid of directions smoothed by a kernel as
  wide as its spacing, 8 bits), and each bright lobe × its own V at the texel (exact as the
  renderer). Approximations: the diffuse ratio is taken at the texel's normal, not the pixel's,
  and the specular visibility is smoothed over ~15°, where the renderer weights each lobe's
  V by the slice at the pixel. Against the per-pixel path (which is exact for the SG model
  with visibility) on a torus, under a sky and a sun, tests/footage/test_fast.py bounds the
  error at mean 2 %, 99th percentile 15 % of the mean (the measure of the unoccluded test);
  on a trained run's mesh the error is about twice the fast path's own without visibility.
  Without visibility there are no factors and the loop is today's, bit for bit.
- A frame (`render`) is one compiled loop over the covered pixels (`footage._kernels`: the
  geometry, the tables and the bright lobes per pixel, float64 arithmetic on float32 tables);
  `view` + `radiance`, the same formulas as eager torch in any float dtype, are its reference
  (`render_reference`, the tests' oracle in float64).

The measured error and speed against the per-pixel path are in
experiments/results/footage_speed.md. Tables are float32 on CPU (the footage workers'
device); `render` returns numpy arrays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

# grid spacing of a prefiltered level, as a fraction of its kernel's width 1/√λ
GRID_FRACTION = 0.5
LEVEL_RATIO = math.sqrt(2.0)  # ρ: sharpness ratio of consecutive levels
MAX_ROWS = 192
MIN_ROWS = 8
BUILD_CHUNK = 1 << 20  # direction × lobe pairs per step of the table builds
LOG_FLOOR = 1e-30  # F below this is stored as this (its log)
CULL_EXPONENT = 25.0  # pairs below e^{-25} ≈ 1e-11 of their peak are left out of the table
SLICE_NODES = 256  # n·ωo nodes of the slice's lobes and the directional-albedo ratio
ALBEDO_SIDE = 32  # the exact directional albedo: 32² visible-normal samples
IRRADIANCE_ROWS = 64  # the diffuse table's lat-long grid: 64 × 128 normals
# compact lobes — narrower than two cells of the diffuse table, 1/√λ < 2π/64 (~11°) — with
# ≥ BRIGHT_SHARE of a light's energy (at most BRIGHT_MAX of them) are evaluated per pixel
BRIGHT_SHARPNESS = (IRRADIANCE_ROWS / (2 * math.pi)) ** 2
BRIGHT_SHARE = 0.02
BRIGHT_MAX = 4


_POOLS: dict = {}


def _pool(threads: int):
    """This process's thread pool of `threads` threads for `FrameRenderer.render` (kept: a
    pool per frame would cost its start every frame; threads are not pickled with a renderer)."""
    if threads not in _POOLS:
        from concurrent.futures import ThreadPoolExecutor

        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="relight-shade")
    return _POOLS[threads]


def supported(run) -> bool:
    """Whether the fast path renders `run`: every run, with or without per-texel visibility
    (module notes)."""
    return True


SHADOW_ROWS = 12  # the per-texel specular visibility's lat-long grid: 12 × 24 directions


@dataclass
class Shadowing:
    """A visibility run's per-texel factors (`shadowing`; module notes), by texel id over the
    atlas: `diffuse [R², C]` float32, `bright [R², Jb]` float32, and the specular visibility
    `row [R²]` int64 (−1: none, factor 1) into `specular [T, SHADOW_ROWS, 2 SHADOW_ROWS, L]`
    uint8 (/255; L lights)."""

    diffuse: Tensor
    bright: Tensor
    row: Tensor
    specular: Tensor

    def specular_at(self, texel: Tensor, d: Float[Tensor, "P 3"]) -> Float[Tensor, "P L"]:
        """The specular factor per light at the points' texels `texel [P]` towards `d [P, 3]`."""
        row = self.row[texel]
        H = self.specular.shape[1]
        values = self.specular.reshape(-1, self.specular.shape[-1]).to(d.dtype) / 255.0
        offset = row.clamp_min(0) * (H * 2 * H)
        out = bilinear(values, offset, torch.full_like(row, H), d)
        return torch.where((row >= 0)[:, None], out, torch.ones_like(out))


def shadowing(samples, texels: int, V: Float[Tensor, "T J"], xi: Tensor, lam: Tensor, mu: Float[Tensor, "J C"],
              bright: Tensor) -> Shadowing:
    """The per-texel shadowing factors (`Shadowing`) from the visibility `V [T, J]` of the lobes
    (unit axes `xi`, sharpness `lam`, amplitudes `mu [J, C]`, C = 3 per light) at the texel
    `samples`; 1 where a texel has no sample:
    - diffuse: Σ_j V_tj μ_j D_j(n_t) / Σ_j μ_j D_j(n_t) per channel over the lobes that are not
      `bright`, D_j the clamped-cosine integral at the texel's normal;
    - specular, per light, towards each direction d of a `SHADOW_ROWS` × 2 `SHADOW_ROWS` lat-long
      grid: Σ_j V_tj w_j K_j(d) / Σ_j w_j K_j(d) over the same lobes, w_j the lobe's luminance,
      K_j(d) = ∫ G(ω; d, λ_s) G_j(ω) dω with λ_s = (SHADOW_ROWS/π)² (a kernel as wide as the
      grid's spacing): the light's visible fraction around d;
    - bright: V_tj of each bright lobe itself."""
    from relight.colour import LUMINANCE
    from relight.sphere import sg

    rest = ~bright
    xi_r, lam_r, mu_r = xi[rest].double(), lam[rest].double(), mu[rest].double()
    C = mu.shape[1]
    L = C // 3
    diffuse = torch.ones(texels, C, dtype=torch.float32)
    shadow_b = torch.ones(texels, int(bright.sum()), dtype=torch.float32)
    ids = torch.from_numpy(np.asarray(samples.texel, np.int64))
    normals = torch.from_numpy(np.asarray(samples.normal, np.float64))
    one = torch.ones((), dtype=torch.float64)
    H = SHADOW_ROWS
    d = grid_directions(H)  # [G, 3]
    lum = mu_r.reshape(len(lam_r), L, 3) @ torch.tensor(LUMINANCE, dtype=torch.float64)  # [J', L]
    K = _kernel((H / math.pi) ** 2, d[:, None], lam_r[None], xi_r[None])  # [G, J']
    A = (K.T[:, :, None] * lum[:, None]).reshape(len(lam_r), -1)  # [J', G·L]
    den = A.sum(0).clamp_min(1e-300)
    A = (A / den).float()  # the texels' product in float32 (the factors are stored in 8 bits)
    specular = torch.zeros(len(ids), H * 2 * H * L, dtype=torch.uint8)
    step = max(1, BUILD_CHUNK // max(int(rest.sum()), 1))
    for s in range(0, len(ids), step):
        n = normals[s:s + step, None]
        v = V[s:s + step].double()
        vr = v[:, rest]
        D = sg.clamped_cosine_integral(xi_r[None], lam_r[None], one, n)  # [t, J']
        num, dd = (vr * D) @ mu_r, D @ mu_r
        diffuse[ids[s:s + step]] = torch.where(dd > 0, num / dd.clamp_min(1e-300), one).float()
        ratio = (V[s:s + step][:, rest].float() @ A).clamp(0.0, 1.0)
        specular[s:s + step] = torch.round(ratio * 255.0).to(torch.uint8)
        shadow_b[ids[s:s + step]] = v[:, bright].float()
    row = torch.full((texels,), -1, dtype=torch.long)
    row[ids] = torch.arange(len(ids))
    return Shadowing(diffuse, shadow_b, row, specular.reshape(len(ids), H, 2 * H, L))


@dataclass
class Prefiltered:
    """F(b, λ) of one or more lights (module notes) at sharpness levels `lam [D]`: `volume
    [1, C, D, H, W + 2]` float32 (C: the lights' RGB side by side), each level resampled onto
    the finest level's `H × W` lat-long grid of cell centres (W = 2H, v down from +Y as
    `envmap`, one column of wrap on each side), holding log F, so that one trilinear
    `grid_sample` reads F bilinearly in direction and log-linearly in log λ."""

    volume: Float[Tensor, "1 C D H W2"]
    lam: np.ndarray

    def level(self, lam: Tensor) -> Tensor:
        """The fractional level index of sharpness `lam` (clamped to the levels' range)."""
        t = torch.log(lam.clamp_min(1e-30) / float(self.lam[0])) / math.log(LEVEL_RATIO)
        return t.clamp(0.0, len(self.lam) - 1.0)

    def lookup(self, b: Float[Tensor, "P 3"], lam: Float[Tensor, "P"]) -> Float[Tensor, "P C"]:
        """F at unit axes `b [P, 3]` and sharpness `lam [P]` (clamped to the levels' range)."""
        return self.lookup_level(b, self.level(lam))

    def lookup_level(self, b: Float[Tensor, "P 3"], t: Float[Tensor, "P"]) -> Float[Tensor, "P C"]:
        """F at unit axes `b [P, 3]` and fractional level indices `t [P]` (`level`)."""
        D = self.volume.shape[2]
        return lat_long_sample(self.volume, b, t * (2.0 / (D - 1)) - 1.0).exp()


def lat_long_sample(texture: Tensor, d: Float[Tensor, "P 3"], z: Tensor | None = None) -> Float[Tensor, "P C"]:
    """Bilinear lookup of a lat-long `texture [1, C, H, W + 2]` of cell centres (the `envmap`
    mapping, W = 2H, one column of wrap on each side) at unit directions `d [P, 3]`; with `z
    [P]` in [−1, 1], trilinear in a stack of such maps `[1, C, D, H, W + 2]` (z = ∓1: the first
    and last). One `grid_sample`; rows clamp at the poles."""
    H, W2 = texture.shape[-2:]
    W = W2 - 2
    v = torch.acos(d[:, 1].clamp(-1.0, 1.0)) / math.pi
    u = torch.remainder(torch.atan2(d[:, 0], -d[:, 2]) / (2 * math.pi), 1.0)
    # align_corners: −1 and 1 are the centres of the first and last cells on each axis
    x = (u * W + 0.5) * (2.0 / (W2 - 1)) - 1.0
    y = (v * H - 0.5) * (2.0 / (H - 1)) - 1.0
    if z is None:
        grid = torch.stack([x, y], -1).view(1, 1, -1, 2)
    else:
        grid = torch.stack([x, y, z], -1).view(1, 1, 1, -1, 3)
    out = torch.nn.functional.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.view(texture.shape[1], -1).T


def bilinear(values: Float[Tensor, "N C"], offset: Tensor, rows: Tensor, d: Float[Tensor, "P 3"]) -> Float[Tensor, "P C"]:
    """Bilinear lookup of lat-long grids stored flat in `values` (a grid of `rows [P]` ×
    2 `rows` cell centres from `offset [P]`, per point) at unit directions `d [P, 3]` (the
    `envmap` mapping; columns wrap, rows clamp at the poles)."""
    v = torch.acos(d[:, 1].clamp(-1.0, 1.0)) / math.pi
    u = torch.remainder(torch.atan2(d[:, 0], -d[:, 2]) / (2 * math.pi), 1.0)
    rows = rows.to(d.dtype)
    cols = 2 * rows
    y = (v * rows - 0.5).clamp_min(0.0)
    y0 = y.floor().clamp_max(rows - 1)
    fy = (y - y0).clamp(0.0, 1.0)
    y1 = (y0 + 1).clamp_max(rows - 1)
    x = u * cols - 0.5
    x0 = x.floor()
    fx = x - x0
    x0 = torch.remainder(x0, cols)
    x1 = torch.remainder(x0 + 1, cols)
    idx = torch.stack([y0 * cols + x0, y0 * cols + x1, y1 * cols + x0, y1 * cols + x1], -1).long() + offset[..., None]
    w = torch.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], -1)
    return (values[idx] * w[..., None]).sum(1)


def _kernel(lam: float, b: Tensor, lam_j: Tensor, xi: Tensor) -> Tensor:
    """∫ G(ω; b, λ) G(ω; ξ_j, λ_j) dω = 2π e^{r − λ − λ_j} (1 − e^{−2r}) / r, r = ‖λb + λ_j ξ_j‖
    (`sg.inner_product` for unit amplitudes), broadcast over b `[..., 3]`, λ_j, ξ_j."""
    r = (lam * b + lam_j[..., None] * xi).norm(dim=-1).clamp_min(1e-12)
    return 2 * math.pi * torch.exp(r - lam - lam_j) * (-torch.expm1(-2 * r)) / r


def grid_directions(rows: int) -> Float[Tensor, "N 3"]:
    """Unit directions of the cell centres of a `rows × 2 rows` lat-long grid, row-major,
    float64 (the `envmap` mapping)."""
    v = (torch.arange(rows, dtype=torch.float64) + 0.5) / rows
    u = (torch.arange(2 * rows, dtype=torch.float64) + 0.5) / (2 * rows)
    theta, phi = torch.meshgrid(v * math.pi, u * 2 * math.pi, indexing="ij")
    d = torch.stack([torch.sin(theta) * torch.sin(phi), torch.cos(theta), -torch.sin(theta) * torch.cos(phi)], -1)
    return d.reshape(-1, 3)


def prefilter(xi: Float[Tensor, "J 3"], lam_j: Float[Tensor, "J"], mu: Float[Tensor, "J C"],
              lam_range: tuple[float, float]) -> Prefiltered:
    """F(b, λ) of the SG light (unit axes `xi`, sharpness `lam_j`, amplitudes `mu [J, C]`,
    several lights' RGB side by side in C) on levels covering `lam_range` (module notes);
    float64 sums, stored float32."""
    lo, hi = lam_range
    count = max(2, int(math.ceil(math.log(max(hi / lo, 1.0 + 1e-9)) / math.log(LEVEL_RATIO))) + 1)
    lams = lo * LEVEL_RATIO ** np.arange(count)
    rows = np.clip(np.ceil(math.pi * np.sqrt(lams) / GRID_FRACTION), MIN_ROWS, MAX_ROWS).astype(np.int64)
    xi, lam_j, mu = xi.double(), lam_j.double(), mu.double()
    tables = []
    for lam, r in zip(lams, rows):
        d = grid_directions(int(r))
        values = torch.zeros(len(d), mu.shape[1], dtype=torch.float64)
        # a pair counts where its kernel e^{r − λ − λ_j} ≥ e^{−CULL_EXPONENT}: there
        # λλ_j/(λ + λ_j)·(1 − b·ξ_j) ≤ CULL_EXPONENT (the exponent's bound, as shading's culling)
        lam_eff = lam * lam_j / (lam + lam_j)
        cos_min = 1.0 - CULL_EXPONENT / lam_eff
        # lobes that reach more than a tenth of the sphere are summed densely, the others pair by pair
        broad = cos_min < 0.8
        step = max(1, BUILD_CHUNK // max(len(lam_j), 1))
        for s in range(0, len(d), step):
            block = d[s:s + step]
            values[s:s + step] = _kernel(lam, block[:, None], lam_j[broad][None], xi[broad][None]) @ mu[broad]
            i, j = torch.nonzero(block @ xi[~broad].T >= cos_min[~broad][None]).unbind(1)
            values[s:s + step].index_add_(0, i, _kernel(lam, block[i], lam_j[~broad][j], xi[~broad][j])[:, None]
                                          * mu[~broad][j])
        tables.append(values)
    # every level on the finest grid (bilinear on its own), as log F with a floor
    H = int(rows.max())
    top = grid_directions(H).float()
    levels = []
    for values, r in zip(tables, rows):
        f = bilinear(values.float(), torch.zeros(len(top), dtype=torch.long), torch.full((len(top),), int(r)), top)
        levels.append(torch.log(f.clamp_min(LOG_FLOOR)).T.reshape(-1, H, 2 * H))
    volume = torch.stack(levels, 1)  # [C, D, H, W]
    volume = torch.cat([volume[..., -1:], volume, volume[..., :1]], -1)
    return Prefiltered(volume[None].contiguous(), lams)


def bright_lobes(lam: Float[Tensor, "J"], amplitudes: list[Float[Tensor, "J 3"]]) -> Tensor:
    """Mask `[J]` of the compact lobes (λ ≥ `BRIGHT_SHARPNESS`) carrying at least
    `BRIGHT_SHARE` of some light's energy (luminance of ∫G), at most `BRIGHT_MAX` of them,
    brightest first."""
    from relight.colour import LUMINANCE
    from relight.sphere import sg

    lum = torch.tensor(LUMINANCE, dtype=torch.float64)
    share = torch.stack([sg.integral(lam.double(), a.double() @ lum) for a in amplitudes])
    share = (share / share.sum(1, keepdim=True).clamp_min(1e-300)).amax(0)
    mask = torch.zeros(len(lam), dtype=torch.bool)
    share = torch.where(lam >= BRIGHT_SHARPNESS, share, torch.zeros_like(share))
    order = torch.argsort(share, descending=True)[:BRIGHT_MAX]
    mask[order[share[order] >= BRIGHT_SHARE]] = True
    return mask


@dataclass
class Specular:
    """One basis α's specular tables: the prefiltered light less its bright lobes, `table`,
    and over the nodes c_i = (i + ½)/SLICE_NODES of n·ωo, `slice [SLICE_NODES, 6, K]`: the
    slice's SG lobes (`to_sg`: at angle a from n towards the mirror side, cos a and sin a,
    sharpness λ, amplitude μ), each lobe's level coordinate in `table` and its weight
    μ · (its fraction above the horizon) · (the albedo ratio) (module notes)."""

    table: Prefiltered
    slice: Float[Tensor, "N 6 K"]  # cos, sin, lam, mu, level, scale

    def at(self, c: Float[Tensor, "P"]) -> Float[Tensor, "P 6 K"]:
        """The slice's rows at n·ωo = `c [P]`, linear between the nodes."""
        x = (c * SLICE_NODES - 0.5).clamp(0.0, SLICE_NODES - 1.0)
        i0 = x.floor().long().clamp_max(SLICE_NODES - 2)
        return torch.lerp(self.slice[i0], self.slice[i0 + 1], (x - i0)[:, None, None])


@dataclass
class View:
    """One camera's covered pixels: `pixel [P]` row-major ids, shading `normal [P, 3]`, unit
    `view [P, 3]` towards the eye, `texel [P]` atlas ids (nearest), `front [P]` bool; the
    image `width`."""

    width: int
    pixel: np.ndarray
    normal: Tensor
    view: Tensor
    texel: Tensor
    front: Tensor


class FrameRenderer:
    """The run's object under fixed lights for any camera (module notes).

    `FrameRenderer(run, lights, quality, lobes)`: the per-light work (diffuse table,
    prefiltered specular, the bright lobes' ring rules, a visibility run's per-texel factors
    `shadow`, else None) is done here, for the quality
    preset's tolerances and `lobes` SG lobes per slice (default: the preset's); `render(camera)` then returns per
    light a linear `[H, W, 3]` float32 image and the coverage `[H, W]` float32, like
    `relighting.render_run` (`render_reference`: the same by the eager formulas)."""

    def __init__(self, run, lights, quality: str = "default", lobes: int | None = None):
        from relight.brdf import DEFAULT_SPECULAR
        from relight.geometry.rays import RayCaster
        from relight.render import shading
        from relight.sphere import sg

        t0 = time.perf_counter()
        self.run, self.lights = run, list(lights)
        self.quality = shading.PRESETS[quality]
        self.lobes = lobes or self.quality.brdf_lobes  # SG lobes per slice (the preset's by default)
        self.ggx = DEFAULT_SPECULAR
        mesh = run.scene.mesh
        self.mesh = mesh
        self.caster = RayCaster(mesh.vertices, mesh.faces)
        faces = np.asarray(mesh.faces, np.int64)
        # per face: position and normal at the first corner and the two edges from it (one
        # gather per pixel), and the corners' uv in float64
        attr = np.concatenate([mesh.vertices, mesh.normals], 1)[faces]  # [F, 3, 6]
        self.corners = torch.from_numpy(np.concatenate([attr[:, 0], attr[:, 1] - attr[:, 0], attr[:, 2] - attr[:, 0]],
                                                       1).astype(np.float32))
        self.uv_corners = torch.from_numpy(np.asarray(mesh.uv, np.float64)[faces])
        albedo, weights = (torch.from_numpy(a).float() for a in run.materials.flat())
        self.albedo, self.weights = albedo, weights  # [R², 3], [R², M] by texel id
        self.alphas = [float(a) for a in run.materials.alphas]
        xi, lam, amplitudes, _ = shading.lobe_union([(lt.axes, lt.sharpness, lt.amplitudes) for lt in self.lights],
                                                    self.quality.energy_tol)
        union_xi = xi  # as `relighting.relight_views` passes it to `scene_visibility` (its cache key)
        xi = xi / xi.norm(dim=-1, keepdim=True)
        mu = torch.cat(amplitudes, 1)  # [J, 3L]
        # the bright lobes (`bright_lobes`) are evaluated per pixel as the renderer does; the
        # rest of the light goes into tables
        bright = bright_lobes(lam, amplitudes)
        # diffuse: irradiance / π as a function of the normal (the renderer's clamped-cosine
        # integral) tabulated, but for the bright lobes (narrower than the table resolves)
        fine = bright
        d = grid_directions(IRRADIANCE_ROWS)
        E = torch.zeros(len(d), mu.shape[1], dtype=torch.float64)
        step = max(1, BUILD_CHUNK // max(len(lam), 1))
        one = torch.ones((), dtype=torch.float64)
        for s in range(0, len(d), step):
            E[s:s + step] = (sg.clamped_cosine_integral(xi[~fine][None], lam[~fine][None], one, d[s:s + step, None])
                             @ mu[~fine]) / math.pi
        rows = IRRADIANCE_ROWS
        E = E.float().T.reshape(1, -1, rows, 2 * rows)
        self.irradiance = torch.cat([E[..., -1:], E, E[..., :1]], -1).contiguous()  # one column of wrap each side
        self.diffuse_lobes = (xi[fine].float(), lam[fine].float(), mu[fine].float() / math.pi)
        self.diffuse_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        # specular: the bright lobes per pixel by the renderer's rule (SG products, or its exact
        # route where the lobe is ≥ exact_ratio × sharper than the slice there), the rest
        # prefiltered, with the ratio of the exact slice's directional albedo to the SG lobes'
        # over n·ωo, per basis α
        self.bright = (xi[bright].float(), lam[bright].float(), mu[bright].float())
        if bright.any():
            self.bright_coarse = shading._ring_nodes(xi[bright].float(), lam[bright].float(), shading.EXACT_COARSE)
            self.bright_fine = shading._ring_nodes(xi[bright].float(), lam[bright].float(), shading.EXACT_FINE)
        # the slice's lobes depend on α and n·ωo only (in the frame of n and the mirror side)
        c = (torch.arange(SLICE_NODES, dtype=torch.float64) + 0.5) / SLICE_NODES
        nn = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(len(c), 3)
        wo = torch.stack([-torch.sqrt(1 - c * c), torch.zeros_like(c), c], -1)  # mirror side +x
        self.specular = []
        for alpha in self.alphas:
            b, lk, mk = self._lobes(nn, wo, alpha)
            full = sg.integral(lk, torch.ones_like(lk))
            clip = sg.hemisphere_integral(b, lk, torch.ones_like(lk), nn[:, None].expand_as(b))
            # the albedo ratio: the exact slice's directional albedo over the SG lobes'
            exact = shading._slice_specular(nn, wo, torch.full_like(c, alpha), nn[:1], torch.zeros(1, dtype=torch.float64),
                                            ALBEDO_SIDE)[:, 0]
            ratio = exact / (mk * clip).sum(-1).clamp_min(1e-30)
            table = prefilter(xi[~bright], lam[~bright], mu[~bright], (float(lk.min()), float(lk.max())))
            rows = [b[..., 2], b[..., 0], lk, mk, table.level(lk), mk * clip / full * ratio[:, None]]
            self.specular.append(Specular(table, torch.stack(rows, 1).float()))
        self.specular_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        # per-texel visibility (the run's "visibility"): reduced at once to per-texel factors
        # (`shadowing`); V itself is not kept
        self.shadow = None
        if run.info.get("visibility", "off") != "off":
            from relight import memory
            from relight.geometry import atlas
            from relight.inverse.train import scene_visibility

            samples = atlas.texel_samples(mesh)
            memory.check_fits(memory.relight_estimate(len(samples.texel), len(lam), 0, 0))  # as the per-pixel path
            V, _ = scene_visibility(mesh, samples, union_xi, lam, run.info["visibility"], run.root / "cache")
            if V is not None:
                self.shadow = shadowing(samples, int(mesh.resolution) ** 2, V, xi, lam, mu, bright)
            del V
        self.shadow_s = time.perf_counter() - t0
        self._kernel_args = self._compiled()

    def _compiled(self) -> tuple:
        """The tables as `_kernels.shade` takes them (numpy, contiguous; the per-pixel
        layout [..., C] with the lights' channels last)."""
        from relight.render import shading

        def arr(t, dtype=np.float32):
            return np.ascontiguousarray(t.detach().numpy().astype(dtype))

        flat, meta, offset = [], [], 0
        for spec in self.specular:
            v = spec.table.volume[0].permute(1, 2, 3, 0)  # [D, H, W2, C]
            flat.append(arr(v).reshape(-1))
            meta.append([offset, *v.shape])
            offset += v.numel()
        d_xi, d_lam, d_mu = self.diffuse_lobes
        s_xi, s_lam, s_mu = self.bright
        J = len(s_lam)
        coarse = self.bright_coarse if J else (torch.zeros(0, 1, 3), torch.zeros(0, 1))
        fine = self.bright_fine if J else (torch.zeros(0, 1, 3), torch.zeros(0, 1))
        C = self.irradiance.shape[1]
        if self.shadow is None:  # unoccluded: empty factors, which the loop skips
            shadow = (np.ones((0, C), np.float32), np.ones((0, J), np.float32), np.zeros(0, np.int64),
                      np.zeros((0, 1, 2, C // 3), np.uint8))
        else:
            sh = self.shadow
            shadow = (arr(sh.diffuse), arr(sh.bright), arr(sh.row, np.int64), arr(sh.specular, np.uint8))
        return (arr(self.corners), arr(self.uv_corners, np.float64), int(self.mesh.resolution),
                arr(self.albedo), arr(self.weights), arr(self.irradiance[0, :].permute(1, 2, 0)),
                arr(d_xi, np.float64), arr(d_lam, np.float64), arr(d_mu, np.float64), *shadow,
                np.asarray(self.alphas, np.float64), arr(torch.stack([sp.slice for sp in self.specular])),
                np.concatenate(flat) if flat else np.zeros(0, np.float32), np.asarray(meta, np.int64).reshape(-1, 5),
                arr(s_xi, np.float64), arr(s_lam, np.float64), arr(s_mu, np.float64),
                *(arr(t, np.float64) for t in (*coarse, *fine)),
                float(self.quality.exact_ratio), float(shading.EXACT_FINE_RATIO))

    def _lobes(self, n: Tensor, wo: Tensor, alpha: float):
        one = torch.ones(len(n), 1, dtype=n.dtype)
        xi, lam, mu = self.ggx.to_sg(n, wo, {"specular": one, "alpha": torch.full((len(n),), alpha, dtype=n.dtype)},
                                     self.lobes, validate=False)
        return xi, lam, mu[..., 0]

    def view(self, camera, dtype: torch.dtype = torch.float32) -> View:
        """The covered pixels of `camera` with their shading data (`View`) in `dtype`."""
        from relight.geometry import gbuffer

        hits = gbuffer.primary_hits(self.mesh, camera, self.caster)
        f = torch.from_numpy(hits.face)
        bary = torch.from_numpy(hits.bary).to(dtype)
        u, v = bary[:, :1], bary[:, 1:]
        corner = self.corners[f].to(dtype)  # [P, 18]: position, normal at the first corner, then the edges
        position = corner[:, 0:3] + u * corner[:, 6:9] + v * corner[:, 12:15]
        normal = corner[:, 3:6] + u * corner[:, 9:12] + v * corner[:, 15:18]
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        # the texel of the uv in float64 and in the form of `gbuffer.assemble` (float32 can
        # cross a texel edge, and then take another texel's material than the per-pixel path)
        tri = self.uv_corners[f]  # [P, 3, 2]
        u, v = u.double(), v.double()
        uv = (1.0 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
        r = self.mesh.resolution
        texel = (uv[:, 1] * r).long().clamp(0, r - 1) * r + (uv[:, 0] * r).long().clamp(0, r - 1)
        view = torch.from_numpy(np.asarray(camera.center, np.float32)).to(dtype)[None] - position
        view = view / view.norm(dim=-1, keepdim=True)
        return View(camera.width, hits.pixel, normal, view, texel, (normal * view).sum(-1) > 0)

    def _bright_specular(self, n: Tensor, wo: Tensor, alpha: float, b: Tensor, lam: Tensor, mu: Tensor) -> Tensor:
        """Unit-amplitude specular responses `[p, j]` of the bright lobes at the points (normals
        `n`, views `wo`, their SG slice lobes b, λ, μ `[p, K, …]`) by the renderer's per-pair
        rule (`shading.plan`/`evaluate`): the exact slice on the lobe's ring rule (fine below
        EXACT_FINE_RATIO) where the lobe is ≥ exact_ratio × sharper than the slice at it, else
        the SG products clipped at the horizon. (The renderer also sends a pair to the SG
        products when its lobe lies wholly below the horizon, beyond the culling tolerance:
        both routes give ~0 there.)"""
        from relight.brdf import microfacet as mf
        from relight.render import shading
        from relight.sphere import sg

        xi, lj, _ = (t.to(n.dtype) for t in self.bright)
        p, K = lam.shape
        alphas = torch.full((p,), alpha, dtype=n.dtype)
        core = 1.0 / alpha ** 2
        if bool((lj >= shading.EXACT_FINE_RATIO * core).all()):
            # the ratio is ≥ λ_j/core everywhere (the slice is sharpest at its core): all coarse
            return shading._exact_specular(n, wo, alphas, *(t.to(n.dtype) for t in self.bright_coarse))
        ratio = shading._sharpness_ratio(xi.double(), lj.double(), mf.reflect(wo, n).double(), alphas.double()).to(n.dtype)
        use = ratio >= self.quality.exact_ratio
        S = torch.zeros(p, len(lj), dtype=n.dtype)
        rows = torch.nonzero(~use.all(1)).flatten()
        if len(rows):
            zero = torch.zeros((), dtype=n.dtype)
            for k in range(K):
                p_xi, p_lam, p_log_mu = sg.log_product(b[rows, k, None], lam[rows, k, None],
                                                       torch.log(mu[rows, k, None].clamp_min(1e-38)), xi[None], lj[None], zero)
                S[rows] += sg.hemisphere_integral(p_xi, p_lam, p_log_mu.exp(), n[rows, None])
        rows = torch.nonzero(use.any(1)).flatten()
        if len(rows):
            exact = shading._exact_specular(n[rows], wo[rows], alphas[rows], *(t.to(n.dtype) for t in self.bright_coarse))
            fine = torch.nonzero(use[rows] & (ratio[rows] < shading.EXACT_FINE_RATIO))
            if len(fine):
                i, j = rows[fine[:, 0]], fine[:, 1]
                nodes, weights = (t.to(n.dtype) for t in self.bright_fine)
                exact[fine[:, 0], j] = shading._exact_specular_paired(n[i], wo[i], alphas[i], nodes[j], weights[j])
            S[rows] = torch.where(use[rows], exact, S[rows])
        return S

    def radiance(self, v: View) -> Float[Tensor, "P C"]:
        """Radiance of the view's pixels under every light: `[P, 3L]` in the view's dtype, by
        the eager formulas (`render`'s reference)."""
        from relight.sphere import sg

        dtype = v.normal.dtype
        E = lat_long_sample(self.irradiance.to(dtype), v.normal)
        sh = self.shadow
        if sh is not None:
            E = E * sh.diffuse.to(dtype)[v.texel]
            shadow_b = sh.bright.to(dtype)[v.texel]
        xi, lam, mu = (t.to(dtype) for t in self.diffuse_lobes)
        if len(lam):
            D = sg.clamped_cosine_integral(xi[None], lam[None], torch.ones((), dtype=dtype), v.normal[:, None])
            E = E + (D if sh is None else D * shadow_b) @ mu
        P = len(v.texel)
        out = (E.view(P, -1, 3) * (self.albedo.to(dtype)[v.texel] * v.front[:, None])[:, None]).view(P, -1)
        weights = self.weights.to(dtype)[v.texel]
        for m, (alpha, spec_m) in enumerate(zip(self.alphas, self.specular)):
            w = weights[:, m]
            on = torch.nonzero((w > 0) & v.front).flatten()
            if not len(on):
                continue
            n, wo = v.normal[on], v.view[on]
            c = (n * wo).sum(-1)
            table = Specular(Prefiltered(spec_m.table.volume.to(dtype), spec_m.table.lam), spec_m.slice.to(dtype))
            cos, sin, lam, mu, level, scale = table.at(c).unbind(1)  # [p, K] each
            side = c[:, None] * n - wo  # towards the mirror direction, in the tangent plane
            side = side / side.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            b = cos[..., None] * n[:, None] + sin[..., None] * side[:, None]  # [p, K, 3]
            K = b.shape[1]
            F = table.table.lookup_level(b.reshape(-1, 3), level.reshape(-1)).reshape(len(on), K, -1)
            if sh is not None:  # × the texel's visibility of the light around each lobe's axis
                ratio = sh.specular_at(v.texel[on].repeat_interleave(K), b.reshape(-1, 3))
                F = F * ratio.reshape(len(on), K, -1).repeat_interleave(3, -1)
            spec = (scale[..., None] * F).sum(1)
            if len(self.bright[1]):
                S = self._bright_specular(n, wo, alpha, b, lam, mu)
                spec = spec + (S if sh is None else S * shadow_b[on]) @ self.bright[2].to(dtype)
            out.index_add_(0, on, w[on, None] * spec)
        return out

    def render(self, camera, threads: int = 1) -> tuple[list[np.ndarray], np.ndarray]:
        """(per light a linear `[H, W, 3]` float32 image, coverage `[H, W]` float32), by the
        compiled loop (`_kernels.shade`); `threads` > 1 splits the covered pixels into that
        many runs of the loop side by side (it releases the GIL; every pixel is computed alone,
        so the images are the same bit for bit)."""
        from relight.footage import _kernels
        from relight.geometry import gbuffer

        hits = gbuffer.primary_hits(self.mesh, camera, self.caster)
        hw = camera.height * camera.width
        images = np.zeros((len(self.lights), hw, 3), np.float32)
        a = self._kernel_args
        centre = np.asarray(camera.center, np.float64)

        def part(lo: int, hi: int) -> None:
            _kernels.shade(hits.face[lo:hi], hits.bary[lo:hi], hits.pixel[lo:hi], *a[:3], centre, *a[3:], images)

        n = len(hits.pixel)
        threads = max(1, min(int(threads), n // 4096))  # a small frame is not worth a thread
        if threads == 1:
            part(0, n)
        else:
            bounds = np.linspace(0, n, threads + 1).astype(np.int64)
            futures = [_pool(threads).submit(part, int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]
            for f in futures:
                f.result()
        alpha = np.zeros(hw, np.float32)
        alpha[hits.pixel] = 1.0
        return list(images.reshape(len(self.lights), camera.height, camera.width, 3)), \
            alpha.reshape(camera.height, camera.width)

    def render_reference(self, camera, dtype: torch.dtype = torch.float64) -> tuple[list[np.ndarray], np.ndarray]:
        """`render` by the eager formulas (`view`, `radiance`) in `dtype`: the compiled loop's
        reference; images float32 as `render`'s."""
        v = self.view(camera, dtype)
        with torch.no_grad():
            rgb = self.radiance(v).float().numpy()
        hw = camera.height * camera.width
        images = []
        for i in range(len(self.lights)):
            image = np.zeros((hw, 3), np.float32)
            image[v.pixel] = rgb[:, 3 * i:3 * i + 3]
            images.append(image.reshape(camera.height, camera.width, 3))
        alpha = np.zeros(hw, np.float32)
        alpha[v.pixel] = 1.0
        return images, alpha.reshape(camera.height, camera.width)
