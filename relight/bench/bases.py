"""Basis comparison at equal coefficient budgets: SH, Haar, Daubechies-4 and SRBF lights.

For every map and budget B ∈ `--budgets` (default 256, 1024, 4096; RGB counts as one
coefficient per basis function, as in the thesis) the map is approximated by
- `sh`: real spherical harmonics with √B bands (16, 32, 64), projected by pixel quadrature on
  the metric grid (the map box-filtered, energy-preserving, to 256 × 128: ≥ 2 rows per band);
- `haar lin`, `db2 lin`: the first B coefficients (levels 0 .. log₄B − 1 complete) of the
  `--wavelet-res` (128) × 128 transform on the octahedral equal-area square
  (`relight.wavelets.sphere_map`) — linear approximation. For Haar this is exactly the
  √B × √B box image; keeping all r² coefficients of an r × r transform would be that box image
  for every family, so it is not a separate row;
- `haar nonlin`, `db2 nonlin`: the B largest coefficients (RGB norm) of the same 128 × 128
  transform — the non-linear approximation of Ng et al. 2003, L2-optimal for that budget
  because the basis is orthonormal on the sphere (up to 4π). Indices are stored on top of the
  B RGB triples; that storage is not counted;
  the periodic boundary of `relight.wavelets.bases` joins opposite edges of the square, which
  are not neighbours on the sphere (in the octahedral map each edge folds onto itself, mirrored),
  so a D4 function whose support crosses an edge mixes distant directions; Haar supports never
  cross an edge;
- `srbf`: the lighting issue's fit (`relight.lighting.fit.fit`, peaks `auto`) with HEALPix
  levels 0 .. log₄B − 2: 4^{log₄B} − 4 grid lobes (252, 1020, 4092) plus the detected peaks
  (≤ 8). Each lobe has an axis and a sharpness too, but both are fixed by the grid except for
  peaks. Budgets above `--srbf-full-max` lobes (default 1024: the 4092-lobe fit takes about a
  minute per map on 2 busy cores) run only on the maps of `--srbf-subset`.

Errors are those of `relight.lighting.fit.errors` (the lighting bench's definitions), on the
metric grid, against the map itself and quadrature over its pixels: (a) solid-angle-weighted
relative L2 of the map, (b) diffuse irradiance, (c) GGX-prefiltered α = 0.1 and 0.3, each the
mean over 256 Fibonacci directions of the per-direction relative error (and the worst
direction, in the JSON). Reconstructions are measured as they are — SH and D4 ringing may be
negative; nothing is clamped. Every approximation is brought onto the metric grid as pixel
averages: SH at the pixel centres (band-limited, smooth at this resolution), wavelets by
`unproject` at 4 × the grid and box filtering, SRBFs by `fit.render` at 2 × and box filtering
(at 1 ×, the 4092-lobe light would go through `render`'s per-lobe path for lobes sharper than a
pixel — the same result, 50 × slower).

Times (wall clock, per map, warm caches; the one-time setup is reported separately):
`project_s` is the projection or fit from the 1024 × 512 map (SH: box filter + one matrix
product with the basis tabulated once on the grid; wavelets: the equal-area resampling with
`samples = ⌈W / res⌉` (≥ 4) bilinear lookups per pixel side — about two per map pixel, so a sun
of a few pixels is integrated, not hit or missed — plus the fast transform and the selection;
SRBF: `fit.fit`'s own time). `eval_s` is the evaluation of the approximation at the metric
grid's pixel centres (32768 directions: SH one matrix product with the tabulated basis, wavelets
`unproject` (inverse transform + lookup), SRBFs `fit.radiance`); the supersampled pixel averages
used for the errors are computed separately, untimed.

Rendered error on meshes (`--meshes`, default stanford-bunny and suzanne, unit ball; maps
`--render-maps`, default the five of `--srbf-subset`: a sun, a hilly sky, a night square, two
indoor studios/halls). Meshes occlude themselves, so the per-direction measures above are not
what a render sees. Per mesh, `--points` (256) primary hits of one `--view-size`² (64) view of
`relight bench render`'s camera, evenly strided over the hit pixels, and per point p the
transfer tabulated at the pixel centres of a `--transfer-res`² (512²) equal-area square
(`sphere_map`, 4π/512² sr per pixel): visibility V_p(ω) by Embree shadow rays (origins offset
as the MC renderer offsets them) and the cosine-weighted slices of DESIGN.md's BRDF
(`brdf.DEFAULT`'s Lambert and GGX, exact) at the point's shading normal and view; the three
materials of `relight bench render` (diffuse; albedo 0.4 + specular 0.5 GGX α 0.3 and 0.1) are
albedo · (V cos/π) + specular · (V GGX_α cos). Reference: the quadrature of the *original* map
against that transfer, the map box-filtered onto the square's pixels (bilinear lookups,
⌈2W/512⌉ ≥ 2 per pixel side). Grid: at 256² the quadrature differed from a 32768-spp MC
reference by 1.16 % rel. RMSE on the bunny under noon_grass at α 0.1 (MC noise 0.42 %), at 512²
by 0.56 % — the sun's covariance with the α 0.1 lobe inside a pixel — so 512² it is; every
run repeats the check on the first mesh × first map × α 0.1 (`--mc-spp`, the MIS renderer
`relight.render.reference` at the same points, reported with its standard error).
Rows (each the relative RMSE ‖v − ref‖ / ‖ref‖ over the points, RGB):
- `sh`, `haar/db2 lin/nonlin`, `srbf`: ∫ L̃ V_p S_p with L̃ the approximation above — the
  lighting representation's rendered error on an occluded mesh, the transfer exact. SH and
  wavelets in coefficient space, as a PRT renderer would: the transfer projected per point
  (SH: ∫ Y_k V S by the 256² square's 2 × 2 pixel means; wavelets: the transform of its 128²
  pixel means, exact for a light that is piecewise constant there), then one dot product with
  the light's B coefficients. `srbf`: the fit's `render` at 512 × 256 box-filtered onto the
  512² square like the map, and the grid quadrature.
- `ng haar{r}` (`--ng-res`, 32 and 64: binding tensors of 38920 and 192520 entries in < 1 s;
  128² would be ~1M entries and 5× the shading time): Ng et al. 2004 — V_p and S_p projected
  separately to r × r Haar (pixel means of the tabulation), the light's r × r Haar projection
  truncated to its B largest coefficients (all r² at B = r²), `wavelets.triple.shade`.
  Error = light truncation + the r × r resolution of V, S and L.
- `sg {preset}`: the SG renderer `relight.render.shading` (precompute + relight) under the
  SRBF fits, with ray-traced lobe visibility (`lobe_visibility(..., "rays")` as `relight
  render`), one union basis over the maps per budget (`lobe_union`). Error = SRBF light + SG
  BRDF + lobe visibility.
Times per mesh × map × material (P points): `project_s` the light's projection or fit;
`transfer_s` the per-point transfer projection into the basis (SG: precompute + the lobe
visibility shared by the materials; `srbf` has none); `shade_s` the shading. Projections and
shading run on the stacked parts (cos/π, GGX 0.1, GGX 0.3) of a mesh and are shared out by the
parts a material uses. The tabulation of V and S (rays + exact BRDF, shared by every row) is
reported apart.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from relight.bench.light import DIRECTIONS
from relight.files import shared_data
from relight.report import machine_line

log = logging.getLogger(__name__)

METRICS = ("rel_l2", "irradiance_rel_err", "glossy_rel_err_0.1", "glossy_rel_err_0.3")
METRIC_NAMES = {
    "rel_l2": "rel. L2 of the map",
    "irradiance_rel_err": "irradiance",
    "glossy_rel_err_0.1": "GGX a=0.1",
    "glossy_rel_err_0.3": "GGX a=0.3",
}
WAVELET_NAMES = {"haar": "haar", "db2": "db2 (D4)", "db3": "db3 (D6)", "coif1": "coif1"}
DEFAULT_SUBSET = (
    "noon_grass_1k,hilly_terrain_01_1k,st_peters_square_night_1k,"
    "brown_photostudio_01_1k,dancing_hall_1k"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--maps", default=None, help="folder of .hdr/.exr maps (default: the shared data's hdri/)"
    )
    parser.add_argument("--limit", type=int, default=0, help="only the first N maps (0: all)")
    parser.add_argument(
        "--budgets", default="256,1024,4096", help="coefficient budgets, powers of 4 ≥ 16 (%(default)s)"
    )
    parser.add_argument(
        "--methods", default="sh,wavelets,srbf", help="which of sh, wavelets, srbf to run (%(default)s)"
    )
    parser.add_argument(
        "--families", default="haar,db2", help="wavelet families, PyWavelets names (%(default)s)"
    )
    parser.add_argument(
        "--wavelet-res", type=int, default=128, help="side of the wavelet transform (%(default)s)"
    )
    parser.add_argument(
        "--metric-width", type=int, default=256, help="metric grid width, height = width/2 (%(default)s)"
    )
    parser.add_argument(
        "--srbf-full-max", type=int, default=1024,
        help="largest SRBF budget run on every map; larger ones only on --srbf-subset (%(default)s)",
    )
    parser.add_argument(
        "--srbf-subset", default=DEFAULT_SUBSET,
        help="comma-separated map stems for the large SRBF budgets ('all': every map; default: %(default)s)",
    )
    parser.add_argument(
        "--meshes", default=DEFAULT_MESHES,
        help="meshes (stems of --mesh-dir) for the rendered error ('': none; default: %(default)s)",
    )
    parser.add_argument("--mesh-dir", default="", help="folder of the meshes (default: the shared data's mesh/)")
    parser.add_argument(
        "--render-maps", default=DEFAULT_SUBSET,
        help="map stems rendered on the meshes ('all': every map; default: %(default)s)",
    )
    parser.add_argument("--view-size", type=int, default=64, help="side of the view in pixels (%(default)s)")
    parser.add_argument("--points", type=int, default=256, help="shaded points per mesh (%(default)s)")
    parser.add_argument(
        "--transfer-res", type=int, default=512, help="side of the transfer's equal-area square (%(default)s)"
    )
    parser.add_argument(
        "--ng-res", default="32,64", help="Haar resolutions of the Ng 2004 triple-product rows (%(default)s)"
    )
    parser.add_argument(
        "--mc-spp", type=int, default=16384, help="MC samples of the reference cross-check (0: skip; %(default)s)"
    )
    parser.add_argument("--sg-quality", default="default", help="preset of the SG renderer rows (%(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (%(default)s)")


def _budgets(text: str) -> list[int]:
    from relight.errors import UserError

    try:
        budgets = sorted({int(b) for b in text.split(",") if b.strip()})
    except ValueError:
        raise UserError(f"--budgets: expected comma-separated integers, got {text!r}") from None
    for b in budgets:
        k = round(math.log(b, 4)) if b > 0 else 0
        if b < 16 or 4**k != b:
            raise UserError(f"--budgets: {b} is not a power of 4 ≥ 16 (16, 64, 256, 1024, 4096, …)")
    if not budgets:
        raise UserError("--budgets: empty")
    return budgets


@functools.lru_cache(maxsize=1)
def _sh_basis(h: int, w: int, bands: int) -> tuple[torch.Tensor, torch.Tensor]:
    """SH basis `[h·w, bands²]` at the grid's pixel centres and its solid-angle-weighted copy.

    Evaluated in float64 in chunks of directions, stored in float32 (0.5 GB each at 64 bands on
    256 × 128): its rounding, 1e-7 relative, is far below every error measured here.
    """
    from relight.lighting import envmap
    from relight.sphere import sh

    dirs = envmap.directions(h, w).reshape(-1, 3)
    basis = torch.cat([sh.evaluate(d, bands).float() for d in dirs.split(4096)])
    return basis, basis * envmap.solid_angles(h, w).reshape(-1, 1).float()


def _sh(image: torch.Tensor, grid_factor: int, basis, weighted, budget: int):
    """SH with √budget bands on the metric grid: (approximation, project_s, eval_s, coefficients)."""
    from relight.lighting import envmap

    k = budget  # bands² columns: the basis tabulated for the largest budget holds the rest
    start = time.perf_counter()
    grid = envmap.downsample(image.to(torch.float64), grid_factor)
    # sh.project_samples and sh.reconstruct, with the basis tabulated once
    coeffs = weighted[:, :k].T @ grid.reshape(-1, 3).float()
    project_s = time.perf_counter() - start
    start = time.perf_counter()
    approx = (basis[:, :k] @ coeffs).double()
    eval_s = time.perf_counter() - start
    return approx.reshape(grid.shape), project_s, eval_s, coeffs.double()


def _wavelet_project(image: torch.Tensor, name: str, res: int):
    """Coefficients `[res², 3]` on the equal-area square and the projection time."""
    from relight.wavelets import sphere_map

    samples = max(4, math.ceil(image.shape[1] / res))
    start = time.perf_counter()
    coeffs = sphere_map.project(image, name, res, samples=samples)
    return coeffs, time.perf_counter() - start


def _wavelet_truncate(coeffs: torch.Tensor, budget: int, nonlinear: bool) -> torch.Tensor:
    """Keep the first `budget` coefficients (linear) or the `budget` largest (RGB norm)."""
    kept = torch.zeros_like(coeffs)
    if nonlinear:
        idx = torch.topk(torch.linalg.vector_norm(coeffs, dim=-1), budget).indices
        kept[idx] = coeffs[idx]
    else:
        kept[:budget] = coeffs[:budget]
    return kept


def _wavelet_eval(coeffs: torch.Tensor, name: str, mh: int):
    """(pixel averages on the metric grid for the errors, time to evaluate at its centres)."""
    from relight.lighting import envmap
    from relight.wavelets import sphere_map

    start = time.perf_counter()
    sphere_map.unproject(coeffs, name, mh)
    eval_s = time.perf_counter() - start
    return envmap.downsample(sphere_map.unproject(coeffs, name, 4 * mh), 4), eval_s


def _srbf_eval(light, mh: int, mw: int):
    """(pixel averages on the metric grid for the errors, time to evaluate at its centres, the
    pixel averages at 2 × the grid they come from)."""
    from relight.lighting import envmap, fit

    start = time.perf_counter()
    fit.radiance(light, envmap.directions(mh, mw))
    eval_s = time.perf_counter() - start
    fine = fit.render(light, 2 * mh, 2 * mw)
    return envmap.downsample(fine, 2), eval_s, fine


def _ng_res(text: str) -> list[int]:
    from relight.errors import UserError

    try:
        res = sorted({int(r) for r in text.split(",") if r.strip()})
    except ValueError:
        raise UserError(f"--ng-res: expected comma-separated integers, got {text!r}") from None
    if any(r < 2 or r & (r - 1) for r in res):
        raise UserError(f"--ng-res: {text!r}: every resolution must be a power of two ≥ 2")
    return res


def _srbf_levels(budget: int) -> int:
    """Levels 0..L−1 hold 4^{L+1} − 4 lobes: L = log₄(budget) − 1."""
    return round(math.log(budget, 4)) - 1


def _mean_worst(rows: list[dict], key: str) -> tuple[float, float]:
    values = [r[key] for r in rows]
    return float(np.mean(values)), float(np.max(values))


def _summary(rows: list[dict], methods: list[str], budgets: list[int], maps: list[str] | None = None) -> list[dict]:
    out = []
    for method in methods:
        for budget in budgets:
            sel = [r for r in rows if r["method"] == method and r["budget"] == budget
                   and (maps is None or r["map"] in maps)]
            if not sel:
                continue
            entry = {"method": method, "budget": budget, "maps": len(sel),
                     "coefficients": float(np.mean([r["coefficients"] for r in sel]))}
            for key in METRICS + ("project_s", "eval_s"):
                entry[f"{key}_mean"], entry[f"{key}_worst"] = _mean_worst(sel, key)
            out.append(entry)
    return out


def _table(summary: list[dict]) -> str:
    lines = [
        "| method | B | maps | coeffs | rel L2 mean / worst | irradiance mean / worst |"
        + " GGX 0.1 mean / worst | GGX 0.3 mean / worst | project s mean / max | eval s mean |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in summary:
        cells = [f"{e['rel_l2_mean']:.3f} / {e['rel_l2_worst']:.3f}"]
        cells += [f"{100 * e[f'{k}_mean']:.2f} / {100 * e[f'{k}_worst']:.1f} %" for k in METRICS[1:]]
        lines.append(
            f"| {e['method']} | {e['budget']} | {e['maps']} | {e['coefficients']:.0f} | " + " | ".join(cells)
            + f" | {e['project_s_mean']:.3f} / {e['project_s_worst']:.2f} | {e['eval_s_mean']:.3f} |"
        )
    return "\n".join(lines)


def _winners(rows: list[dict], methods: list[str], budgets: list[int], names: list[str]) -> dict:
    """Per metric and budget: how many maps each method is best on (among those that ran)."""
    result = {}
    for key in METRICS:
        for budget in budgets:
            counts: dict[str, int] = {}
            for name in names:
                sel = [r for r in rows if r["map"] == name and r["budget"] == budget and r["method"] in methods]
                if not sel or len({r["method"] for r in sel}) < len(methods):
                    continue
                best = min(sel, key=lambda r: r[key])["method"]
                counts[best] = counts.get(best, 0) + 1
            result[f"{key}@{budget}"] = counts
    return result


# --- rendered error on meshes (occlusion) ------------------------------------------------------

RENDER_MATERIALS = ("diffuse", "glossy0.3", "glossy0.1")  # `relight bench render`'s, without the texture
DEFAULT_MESHES = "stanford-bunny,suzanne"


def shading_points(mesh, size: int, count: int):
    """(scene, G-buffer) of up to `count` primary hits of the render bench's view (`size`² pixels,
    `demo_cameras` at distance 3.2), taken at even strides over the hit pixels in raster order."""
    from relight.render import scene as sc

    scene = sc.Scene(mesh, sc.Material())
    o, d = sc.demo_cameras(1, size, distance=3.2)[0].pixel_rays()
    g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
    m = len(g.position)
    pick = np.unique(np.linspace(0, m - 1, min(count, m)).round().astype(np.int64))
    fields = ("position", "ng", "ns", "view", "albedo", "specular", "alpha")
    return scene, sc.GBuffer(hit=np.ones(len(pick), dtype=bool), **{f: getattr(g, f)[pick] for f in fields})


def transfer(g, caster, dirs: torch.Tensor, alphas: tuple[float, ...]) -> tuple[torch.Tensor, dict]:
    """Visibility and cosine-weighted BRDF slices of the points `g` at the directions `dirs [N, 3]`.

    Returns V `[P, N]` bool (Embree shadow rays, origins offset as the MC renderer offsets them;
    `caster` None: nothing occludes) and float32 slices `[P, N]` of DESIGN.md's BRDF at each
    point's shading normal and view, per unit colour parameter: `"d"` = (1/π)(n·ω)⁺ (albedo 1)
    and `f"ggx{α:g}"` = GGX(α) f (n·ω)⁺ (specular 1), zero below the horizon. A material is
    `albedo · d + specular · ggx`; the shaded transfer is V times that.
    """
    from relight.brdf import DEFAULT_DIFFUSE, DEFAULT_SPECULAR

    lambert, ggx = DEFAULT_DIFFUSE, DEFAULT_SPECULAR
    P, N = len(g.position), len(dirs)
    V = torch.zeros(P, N, dtype=torch.bool)
    slices = {k: torch.zeros(P, N) for k in ["d"] + [f"ggx{a:g}" for a in alphas]}
    for p in range(P):
        n = torch.from_numpy(g.ns[p])
        cos = dirs @ n
        up = torch.nonzero(cos > 0).flatten()
        wi, m = dirs[up], len(up)
        if caster is None:
            V[p, up] = True
        else:
            origins = caster.offset_origins(np.repeat(g.position[p : p + 1], m, 0), np.repeat(g.ng[p : p + 1], m, 0), wi.numpy())
            V[p, up] = torch.from_numpy(~caster.occluded(origins, wi.numpy()))
        nn, wo = n.expand(m, 3), torch.from_numpy(g.view[p]).expand(m, 3)
        one = torch.ones(m, 1, dtype=torch.float64)
        slices["d"][p, up] = (lambert.evaluate(nn, wi, wo, {"albedo": one})[:, 0] * cos[up]).float()
        for a in alphas:
            f = ggx.evaluate(nn, wi, wo, {"specular": one, "alpha": torch.full((m,), a, dtype=torch.float64)})
            slices[f"ggx{a:g}"][p, up] = (f[:, 0] * cos[up]).float()
    return V, slices


def _block_mean(x: torch.Tensor, res: int) -> torch.Tensor:
    """`[*B, R²]` values on the R × R square → `[*B, res, res]` pixel means (res divides R)."""
    r = math.isqrt(x.shape[-1])
    f = r // res
    return x.reshape(*x.shape[:-1], res, f, res, f).mean(dim=(-3, -1))


def _material_value(parts: dict, material: str) -> torch.Tensor:
    """`[P, 3]` radiance of a `RENDER_MATERIALS` entry from its parts' responses `[P, 3]`."""
    from relight.bench.render import MATERIALS

    m = MATERIALS[material]
    value = torch.tensor(m["albedo"], dtype=torch.float64) * parts["d"]
    if m["specular"] > 0:
        value = value + m["specular"] * parts[f"ggx{m['alpha']:g}"]
    return value


def _parts_of(material: str) -> list[str]:
    from relight.bench.render import MATERIALS

    m = MATERIALS[material]
    return ["d"] + ([f"ggx{m['alpha']:g}"] if m["specular"] > 0 else [])


def rel_rmse(values: torch.Tensor, reference: torch.Tensor) -> float:
    """`‖values − reference‖ / ‖reference‖` over points and RGB (relative RMSE, as bench render)."""
    num = float((values - reference).square().sum())
    den = float(reference.square().sum())
    return math.sqrt(num / den) if den > 0 else 0.0


def _mc_check(scene, g, material: str, image: np.ndarray, spp: int, reference: torch.Tensor) -> dict:
    """The quadrature reference against `relight.render.reference` (MIS Monte Carlo) at the points."""
    from relight.render import reference as mc

    P = len(g.position)
    g = _with_material(g, material)
    sampler = mc.EnvironmentSampler(image)
    generator = torch.Generator().manual_seed(7)
    total = torch.zeros(P, 3, dtype=torch.float64)
    squares = torch.zeros(P, 3, dtype=torch.float64)
    start = time.perf_counter()
    per_batch = max(1, mc.BATCH_SAMPLES // P)
    done = 0
    while done < spp:
        count = min(per_batch, spp - done)
        v = mc.shade_points(scene, g.repeat(count), sampler, generator).reshape(count, P, 3)
        total += v.sum(0)
        squares += v.square().sum(0)
        done += count
    mean = total / spp
    noise = ((squares / spp - mean.square()).clamp_min(0.0) / spp).sum()  # Σ variance of the mean
    den = float(mean.square().sum())
    return {"material": material, "spp": spp, "points": P, "mc_s": time.perf_counter() - start,
            "quadrature_vs_mc": rel_rmse(reference, mean), "mc_noise": math.sqrt(float(noise) / den)}


def _with_material(g, material: str):
    """The G-buffer `g` with the colour parameters of a `RENDER_MATERIALS` entry."""
    from relight.bench.render import MATERIALS

    m, P = MATERIALS[material], len(g.position)
    return type(g)(**{**g.__dict__, "albedo": np.tile(np.asarray(m["albedo"], dtype=np.float64), (P, 1)),
                      "specular": np.full(P, float(m["specular"])), "alpha": np.full(P, float(m["alpha"]))})


def _render(args, stash: dict, budgets: list[int], families: list[str], ng_res: list[int]) -> tuple[list[dict], dict]:
    """Rendered rows for every mesh × map of `stash` × material × basis × budget (module notes)."""
    from relight.errors import UserError
    from relight.geometry.mesh import load_mesh, unit_ball
    from relight.render import shading
    from relight.render import scene as sc
    from relight.render.cli import lobe_visibility
    from relight.sphere import sh
    from relight.wavelets import binding_tensor, forward, shade
    from relight.wavelets.sphere_map import pixel_directions

    folder = Path(args.mesh_dir) if args.mesh_dir else shared_data("mesh")
    meshes = [m.strip() for m in args.meshes.split(",") if m.strip()]
    for name in meshes:
        if not (folder / f"{name}.obj").is_file():
            raise UserError(f"--meshes: {folder / f'{name}.obj'} not found")
    R, alphas, maps = args.transfer_res, (0.1, 0.3), list(stash)
    dirs = pixel_directions(R).reshape(-1, 3)
    omega = 4 * math.pi / R**2
    sh_res = 256  # the SH transfer is projected from 2 × 2 pixel means (module notes)
    sh_dirs = pixel_directions(sh_res).reshape(-1, 3)
    bands = max(round(math.sqrt(b)) for b in budgets)
    setup = {}
    tensors = {}
    for r in ng_res:
        start = time.perf_counter()
        tensors[r] = binding_tensor("haar", r)
        setup[f"haar_binding_{r}"] = time.perf_counter() - start
    rows, refs, tabulate_s, check = [], {}, {}, None

    def add(mesh, name, method, budget, coefficients, values, project_s, transfer_s, shade_s, **extra):
        """One row per material; the mesh's projection and shading times are shared by parts."""
        for mat in RENDER_MATERIALS:
            share = len(_parts_of(mat)) / len(values)
            rows.append({"mesh": mesh, "map": name, "material": mat, "method": method, "budget": budget,
                         "coefficients": coefficients, "points": len(refs[mesh, name][mat]),
                         "rel_rmse": rel_rmse(_material_value(values, mat), refs[mesh, name][mat]),
                         "project_s": project_s, "transfer_s": None if transfer_s is None else share * transfer_s,
                         "shade_s": share * shade_s, **extra})

    def timed(fn):
        start = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - start

    for mesh_name in meshes:
        mesh = unit_ball(load_mesh(folder / f"{mesh_name}.obj"))[0]
        scene, g = shading_points(mesh, args.view_size, args.points)
        (V, S), tabulate_s[mesh_name] = timed(lambda: transfer(g, scene.caster, dirs, alphas))
        print(f"bench bases: {mesh_name}: {len(g.position)} points × {R}² directions tabulated in "
              f"{tabulate_s[mesh_name]:.0f} s", file=sys.stderr)
        X = {k: V * s for k, s in S.items()}

        def project_sh():
            coarse = {k: _block_mean(x, sh_res).reshape(len(x), -1) for k, x in X.items()}
            t = {k: torch.zeros(len(x), bands * bands, dtype=torch.float64) for k, x in X.items()}
            for rows_ in torch.arange(sh_res * sh_res).split(8192):
                Y = sh.evaluate(sh_dirs[rows_], bands).float()
                for k in t:
                    t[k] += (coarse[k][:, rows_] @ Y).double()
            return {k: v * (4 * math.pi / sh_res**2) for k, v in t.items()}

        t_sh, sh_s = timed(project_sh) if any(e["kind"] == "sh" for s in stash.values() for e in s["lights"]) else ({}, 0.0)
        t_w, w_s = {}, {}
        for name in families:
            t_w[name], w_s[name] = timed(lambda name=name: {
                k: 4 * math.pi * forward(_block_mean(x, args.wavelet_res), name).double() for k, x in X.items()})
        ng, ng_s = {}, {}
        for r in ng_res:
            ng[r], ng_s[r] = timed(lambda r=r: (forward(_block_mean(V.float(), r), "haar").double(),
                                                {k: forward(_block_mean(s, r), "haar").double() for k, s in S.items()}))
        for name in maps:
            st = stash[name]
            L = st["reference"].float()
            parts = {k: (x @ L).double() * omega for k, x in X.items()}
            refs[mesh_name, name] = {mat: _material_value(parts, mat) for mat in RENDER_MATERIALS}
            if check is None and args.mc_spp > 0:
                check = {"mesh": mesh_name, "map": name,
                         **_mc_check(scene, g, "glossy0.1", st["image"], args.mc_spp,
                                     refs[mesh_name, name]["glossy0.1"])}
                print(f"bench bases: quadrature vs MC {100 * check['quadrature_vs_mc']:.2f} % "
                      f"(MC noise {100 * check['mc_noise']:.2f} %)", file=sys.stderr)
            for e in st["lights"]:
                method, budget = e["method"], e["budget"]
                if e["kind"] == "sh":
                    c = e["data"][:budget]
                    values, s = timed(lambda: {k: t[:, :budget] @ c for k, t in t_sh.items()})
                    transfer_s = sh_s
                elif e["kind"] == "wavelet":
                    kept = e["data"]
                    idx = torch.nonzero(kept.abs().sum(-1) > 0).flatten()
                    values, s = timed(lambda: {k: t[:, idx] @ kept[idx] for k, t in t_w[e["family"]].items()})
                    transfer_s = w_s[e["family"]]
                else:  # srbf: its lobes on the common grid; the SG renderer rows below are its renderer
                    Ls = e["data"].float()
                    values, s = timed(lambda: {k: (x @ Ls).double() * omega for k, x in X.items()})
                    transfer_s = None
                add(mesh_name, name, method, budget, e["coefficients"], values, e["project_s"], transfer_s, s)
            for r in ng_res:
                coeffs, project_s = st["ng"][r]
                Vr, Sr = ng[r]
                for budget in [b for b in budgets if b <= r * r]:
                    kept = coeffs if budget == r * r else _wavelet_truncate(coeffs, budget, nonlinear=True)
                    values, s = timed(lambda: {k: shade(tensors[r], Vr, kept, x) for k, x in Sr.items()})
                    add(mesh_name, name, f"ng haar{r}", budget, budget, values, project_s, ng_s[r], s, res=r)
            print(f"bench bases: {mesh_name} / {name}: rendered", file=sys.stderr)
        del X, V, S
        # the SG renderer (relight.render.shading) under each budget's SRBF lights, ray-traced
        # lobe visibility for the union of the maps' lobes (shared grid lobes, per-map peaks)
        q = shading.PRESETS[args.sg_quality]
        for budget in budgets:
            lights = {n: e["light"] for n in maps for e in stash[n]["lights"] if e["kind"] == "srbf" and e["budget"] == budget}
            if not lights:
                continue
            xi, lam, mus, _ = shading.lobe_union([(l.axes, l.sharpness, l.amplitudes) for l in lights.values()], q.energy_tol)
            surface = sc.surface(g)
            vis, vis_s = timed(lambda: lobe_visibility(mesh, g.position, surface, xi, lam, "rays"))
            for mat in RENDER_MATERIALS:
                surface = sc.surface(_with_material(g, mat))
                tr, pre_s = timed(lambda: shading.precompute(surface, xi, lam, vis, quality=q))
                for (name, light), mu in zip(lights.items(), mus):
                    value, s = timed(lambda: shading.relight(tr, mu).double())
                    rows.append({"mesh": mesh_name, "map": name, "material": mat, "method": f"sg {q.name}",
                                 "budget": budget, "coefficients": len(light), "points": len(g.position),
                                 "rel_rmse": rel_rmse(value, refs[mesh_name, name][mat]),
                                 "project_s": light.meta["time_s"],
                                 "transfer_s": pre_s + vis_s / len(RENDER_MATERIALS), "shade_s": s,
                                 "visibility_s": vis_s, "union_lobes": len(lam)})
        print(f"bench bases: {mesh_name}: SG renderer done", file=sys.stderr)
    return rows, {"setup_s": setup, "tabulate_s": tabulate_s, "mc_check": check, "meshes": meshes,
                  "maps": maps, "transfer_res": R, "sh_transfer_res": sh_res, "points": args.points,
                  "view_size": args.view_size, "ng_res": list(ng_res), "sg_quality": q.name}



def run(args: argparse.Namespace) -> dict:
    from relight.report import machine
    from relight.errors import UserError
    from relight.lighting import envmap, fit
    from relight.render.shading import PRESETS
    from relight.wavelets import bases as wavelet_bases
    from relight.wavelets import sphere_map

    folder = Path(args.maps) if args.maps else shared_data("hdri")
    files = envmap.list_maps(folder, args.limit)
    budgets = _budgets(args.budgets)
    families = [f.strip() for f in args.families.split(",") if f.strip()]
    for name in families:
        try:
            wavelet_bases.family(name)
        except ValueError as error:
            raise UserError(f"--families: unknown wavelet {name!r} ({error})") from None
    res = args.wavelet_res
    if res < 2 or res & (res - 1) or res * res < max(budgets):
        raise UserError(f"--wavelet-res: {res} must be a power of two with res² ≥ the largest budget")
    methods = {m.strip() for m in args.methods.split(",") if m.strip()}
    if not methods or methods - {"sh", "wavelets", "srbf"}:
        raise UserError(f"--methods: expected a subset of sh,wavelets,srbf, got {args.methods!r}")
    families = families if "wavelets" in methods else []
    names = [p.stem for p in files]
    subset = names if args.srbf_subset.strip() == "all" else [s.strip() for s in args.srbf_subset.split(",")]

    torch.set_num_threads(args.threads)
    # in the order asked: the first one (a sun map by default) gets the Monte Carlo cross-check
    wanted = names if args.render_maps.strip() == "all" else [s.strip() for s in args.render_maps.split(",")]
    render_maps = [n for n in wanted if n in names] if args.meshes.strip() else []
    ng_res = _ng_res(args.ng_res)
    R = args.transfer_res
    if render_maps and (R < 256 or R & (R - 1) or R < res or any(R < r for r in ng_res)):
        raise UserError(f"--transfer-res: {R} must be a power of two ≥ 256, --wavelet-res and every --ng-res")
    if args.sg_quality not in PRESETS:
        raise UserError(f"--sg-quality: unknown preset {args.sg_quality!r}")
    if args.points < 1 or args.view_size < 2:
        raise UserError("--points and --view-size must be positive")

    probe = torch.from_numpy(envmap.read(files[0]))
    reference = fit.metric_grid(probe, args.metric_width)
    mh, mw = reference.shape[:2]
    grid_factor = probe.shape[1] // mw
    bands = max(round(math.sqrt(b)) for b in budgets)
    if mh < 2 * bands:
        raise UserError(f"--metric-width: {mw} leaves {mh} rows, fewer than 2 per SH band ({bands})")

    # One-time setup outside the per-map timings, as a batch or a video pays it once: the SH
    # basis on the grid, the SRBF grid caches (Gram and design matrices), the error kernels.
    setup = {}
    if "sh" in methods:
        start = time.perf_counter()
        basis, weighted = _sh_basis(mh, mw, bands)
        setup["sh_basis"] = time.perf_counter() - start
    for budget in budgets if "srbf" in methods else []:
        levels = _srbf_levels(budget)
        start = time.perf_counter()
        if budget <= args.srbf_full_max:
            fit.fit(probe, levels=levels, peaks="off")
        else:  # the map's own design rows are not cached at this size: warm only the Gram
            fit.fit(torch.ones(32, 64, 3), levels=levels, peaks="off")
        setup[f"srbf_L{levels}"] = time.perf_counter() - start
    log.info("setup: %s", {k: round(v, 2) for k, v in setup.items()})

    rows = []
    stash: dict[str, dict] = {}  # per rendered map: its reference and approximations on the square
    for path in files:
        image = torch.from_numpy(envmap.read(path))
        rendered = path.stem in render_maps
        if rendered:
            samples = max(2, math.ceil(2 * image.shape[1] / R))
            stash[path.stem] = entry = {"reference": sphere_map.to_square(image, R, samples).reshape(-1, 3),
                                        "image": image.numpy(), "lights": [], "ng": {}}
            for r in ng_res:
                entry["ng"][r] = _wavelet_project(image, "haar", r)

        def keep(method, budget, coefficients, kind, data, project_s, path=path, rendered=rendered, **extra):
            if rendered:
                stash[path.stem]["lights"].append({"method": method, "budget": budget, "coefficients": coefficients,
                                                   "kind": kind, "data": data, "project_s": project_s, **extra})
        if image.shape[1] // grid_factor != mw or image.shape[0] // grid_factor != mh:
            raise UserError(f"{path}: size {image.shape[1]}×{image.shape[0]} differs from the first map's")
        reference = fit.metric_grid(image, args.metric_width)

        def record(method, budget, coefficients, approx, project_s, eval_s, reference=reference, path=path, **extra):
            errs = fit.errors(reference, approx, n_directions=DIRECTIONS)
            rows.append({"map": path.stem, "method": method, "budget": budget, "coefficients": coefficients,
                         "project_s": project_s, "eval_s": eval_s, **extra, **errs})

        for budget in budgets if "sh" in methods else []:
            approx, project_s, eval_s, coeffs = _sh(image, grid_factor, basis, weighted, budget)
            record("sh", budget, budget, approx, project_s, eval_s, bands=round(math.sqrt(budget)))
            keep("sh", budget, budget, "sh", coeffs, project_s)
        for name in families:
            coeffs, project_s = _wavelet_project(image, name, res)
            for nonlinear in (False, True):
                for budget in budgets:
                    start = time.perf_counter()
                    kept = _wavelet_truncate(coeffs, budget, nonlinear)
                    select_s = time.perf_counter() - start
                    approx, eval_s = _wavelet_eval(kept, name, mh)
                    method = f"{WAVELET_NAMES.get(name, name)} {'nonlin' if nonlinear else 'lin'}"
                    record(method, budget, budget, approx, project_s + select_s, eval_s, res=res)
                    keep(method, budget, budget, "wavelet", kept, project_s + select_s, family=name)
        for budget in budgets if "srbf" in methods else []:
            if budget > args.srbf_full_max and path.stem not in subset:
                continue
            light = fit.fit(image, levels=_srbf_levels(budget), peaks="auto")
            approx, eval_s, fine = _srbf_eval(light, mh, mw)
            record("srbf", budget, len(light), approx, light.meta["time_s"], eval_s,
                   levels=light.meta["levels"], peaks=len(light.meta["peaks"]))
            if rendered:  # the same box filter onto the square as the map's
                square = sphere_map.to_square(fine, R, max(2, math.ceil(2 * fine.shape[1] / R))).reshape(-1, 3)
                keep("srbf", budget, len(light), "srbf", square, light.meta["time_s"], light=light)
        log.info("%s: done", path.stem)
        print(f"bench bases: {path.stem}: approximations done", file=sys.stderr)

    stash = {n: stash[n] for n in render_maps if n in stash}
    render_rows, render_info = _render(args, stash, budgets, families, ng_res) if stash else ([], {})
    data = {"machine": machine(), "load_average": [round(x, 2) for x in os.getloadavg()],
            "maps_folder": str(folder), "maps": names, "budgets": budgets, "srbf_full_max": args.srbf_full_max,
            "srbf_subset": [n for n in names if n in subset], "setup_s": setup, "metric_grid": [mh, mw],
            "directions": DIRECTIONS, "rows": rows, "render_rows": render_rows, "render": render_info}
    return write_report(Path(args.out), data)


def _render_summary(rows: list[dict]) -> list[dict]:
    """Per method × budget: mean / worst rel. RMSE over mesh × map per material, mean times."""
    out = []
    for method in dict.fromkeys(r["method"] for r in rows):
        for budget in sorted({r["budget"] for r in rows if r["method"] == method}):
            sel = [r for r in rows if r["method"] == method and r["budget"] == budget]
            entry = {"method": method, "budget": budget, "configs": len({(r["mesh"], r["map"]) for r in sel}),
                     "coefficients": float(np.mean([r["coefficients"] for r in sel]))}
            for mat in RENDER_MATERIALS:
                values = [r["rel_rmse"] for r in sel if r["material"] == mat]
                entry[f"{mat}_mean"], entry[f"{mat}_worst"] = float(np.mean(values)), float(np.max(values))
            for key in ("project_s", "transfer_s", "shade_s"):
                values = [r[key] for r in sel if r[key] is not None]
                entry[key] = float(np.mean(values)) if values else None
            out.append(entry)
    return out


def _render_table(summary: list[dict]) -> str:
    lines = [
        "| method | B | mesh × map | coeffs | diffuse mean / worst | GGX 0.3 mean / worst | GGX 0.1 mean / worst |"
        " project s | transfer s | shade s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in summary:
        cells = [f"{100 * e[f'{m}_mean']:.2f} / {100 * e[f'{m}_worst']:.1f} %" for m in RENDER_MATERIALS]
        times = [f"{e[k]:.3f}" if e[k] is not None else "–" for k in ("project_s", "transfer_s", "shade_s")]
        lines.append(f"| {e['method']} | {e['budget']} | {e['configs']} | {e['coefficients']:.0f} | "
                     + " | ".join(cells + times) + " |")
    return "\n".join(lines)


def _render_section(info: dict, table: str) -> str:
    check = info.get("mc_check")
    check_line = (
        f"Reference cross-check: on {check['mesh']} / {check['map']} / {check['material']} the quadrature"
        f" reference and `relight.render.reference` at {check['spp']} spp differ by"
        f" {100 * check['quadrature_vs_mc']:.2f} % rel. RMSE over the {check['points']} points; the MC"
        f" standard error alone is {100 * check['mc_noise']:.2f} % ({check['mc_s']:.0f} s).\n\n"
        if check else ""
    )
    tab = ", ".join(f"{k}: {v:.0f} s" for k, v in info["tabulate_s"].items())
    setup = ", ".join(f"{k}: {v:.2f} s" for k, v in info["setup_s"].items())
    return (
        f"## Rendered error on meshes (with self-occlusion)\n\n"
        f"Meshes {', '.join(info['meshes'])}; maps {', '.join(info['maps'])}; {info['points']} points per mesh"
        f" from one {info['view_size']}² view; transfer on the {info['transfer_res']}² equal-area square"
        f" (tabulation: {tab}; setup: {setup}). Relative RMSE over the points (RGB) against the quadrature"
        f" reference, mean / worst over mesh × map; times per mesh × map × material for"
        f" {info['points']} points (module notes):\n\n{table}\n\n{check_line}"
    )


def write_report(out: Path, data: dict) -> dict:
    """Summaries, tables, plot and result files from the measured rows (`run`'s `data`).

    Separate from the measurement so a report can be redrawn from a saved `bases.json`.
    """
    from relight.report import plot_panels, write_results

    rows, names, budgets = data["rows"], data["maps"], data["budgets"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    summary = _summary(rows, methods, budgets)
    table = _table(summary)
    large = [b for b in budgets if b > data["srbf_full_max"]]
    subset = data["srbf_subset"]
    subset_summary = _summary(rows, methods, large, subset) if large and subset else []
    subset_table = _table(subset_summary) if subset_summary else ""
    winners = _winners(rows, methods, [b for b in budgets if b <= data["srbf_full_max"]], names)
    if subset_summary:
        winners.update(_winners(rows, methods, large, subset))

    def series(key_x, key_y):
        curves = {}
        for e in summary:
            label = {256: "256", 1024: "1k", 4096: "4k"}.get(e["budget"], str(e["budget"]))
            if e["maps"] < len(names):
                label += f" ({e['maps']} maps)"
            x = e["coefficients"] if key_x == "coefficients" else e["project_s_mean"] + e["eval_s_mean"]
            y = e[f"{key_y}_mean"] if key_y in METRICS else e["project_s_mean"] + e["eval_s_mean"]
            curves.setdefault(e["method"], []).append((x, y, label))
        return curves

    out.mkdir(parents=True, exist_ok=True)
    panels = [("coefficients (log)", f"mean error: {METRIC_NAMES[m]} (log)", series("coefficients", m))
              for m in METRICS]
    panels += [
        ("project + eval s per map (log)", "mean error: GGX a=0.3 (log)", series("time", "glossy_rel_err_0.3")),
        ("coefficients (log)", "project + eval s per map (log)", series("coefficients", "time")),
    ]
    render_rows = data.get("render_rows", [])
    render_summary = _render_summary(render_rows) if render_rows else []
    render_table = _render_table(render_summary) if render_summary else ""
    for mat, title in (("glossy0.1", "GGX a=0.1"), ("diffuse", "diffuse")):
        curves = {}
        for e in render_summary:
            curves.setdefault(e["method"], []).append((e["coefficients"], e[f"{mat}_mean"], str(e["budget"])))
        if curves:
            panels.append(("coefficients (log)", f"rendered rel. RMSE on meshes: {title} (log)", curves))
    plot_panels(out / "bases.png", panels)
    info = data["machine"]
    setup_line = ", ".join(f"{k}: {v:.2f} s" for k, v in data["setup_s"].items())
    mh, mw = data["metric_grid"]
    markdown = (
        "# Basis comparison at equal coefficient budgets\n\n"
        f"{machine_line(info, data['load_average'])} (the cores were shared with other jobs)."
        f" Maps: {len(names)} from `{data['maps_folder']}`; metric grid {mw} × {mh};"
        f" {data['directions']} directions.\n\n"
        "Means and worst over maps (rel L2 as a fraction; the others in %, each the mean over"
        " directions of the per-direction relative error):\n\n"
        f"{table}\n\n"
        + (f"The same on the {len(subset)} maps of the large SRBF budgets ({', '.join(subset)}):\n\n"
           f"{subset_table}\n\n" if subset_table else "")
        + f"Best method per metric@budget (maps won): `{winners}`\n\n"
        f"One-time setup (outside the timings): {setup_line}.\n\n"
        + (_render_section(data["render"], render_table) if render_table else "")
        + f"![error vs coefficients and time](bases.png)\n\n{__doc__}\n"
    )
    data = {**data, "summary": summary, "subset_summary": subset_summary, "winners": winners,
            "render_summary": render_summary}
    paths = write_results(out, "bases", data, markdown)
    return {"table": table + ("\n\n" + subset_table if subset_table else "")
            + ("\n\n" + render_table if render_table else ""), "summary": summary,
            "subset_summary": subset_summary, "winners": winners, "render_summary": render_summary,
            "mc_check": data.get("render", {}).get("mc_check"),
            "files": paths + [str(out / "bases.png")]}
