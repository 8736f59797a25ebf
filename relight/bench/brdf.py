"""BRDF slices as spherical Gaussians: rendered error vs number of lobes vs evaluation time.

For each model and parameter, view angle θv ∈ 0..85° and lobe count K = 1..4, the
cosine-weighted slice `f(ωi, ωo)(n·ωi)⁺` (n = +Y, ωo at θv from n, at several azimuths) is
compared with its SG approximation `to_sg(n, ωo, params, K)` (white colour parameters):
- `l2`: relative L2 error over the sphere, √(∫(S − F)²/∫F²), by the same quadrature;
- `rendered`: |∫L·S − ∫L·F| / ∫L·F for each environment map L of `../shared/data/hdri`
  (max over RGB channels; the table shows the max over maps and azimuths). The SG lobes are
  integrated over the whole sphere, as a triple-product renderer without horizon clipping
  would; the exact slice is zero below the horizon.
The integrals are sums over the map's pixel cells (the map is piecewise constant), each cell
sampled at s × s points, s chosen so that the sharpest lobe spans ≥ 3 samples per σ.
- `peaks exact`: the same error when the map's compact bright peaks (`lighting.fit.detect_peaks`,
  peaks="on": suns, lamps) are rendered with the exact slice and only the rest of the map with
  the lobes, |∫R·(S − F)| / ∫L·F, R the map less its peaks: the route recommended to the
  renderer where pure lobes miss (a peak deep in the slice's power-law tail);
- `clipped`: the lobes integrated over the upper hemisphere only (the leak below the horizon
  removed, as `sg.hemisphere_integral` of light × lobe products or visibility would do).
Each map's error is its worst over the view azimuths; "max" is the worst map, "median" the
median map. `to_sg_s_per_M`: wall time of `to_sg` for 1M random (n, ωo, parameter) points
(float32; per million lobes: divided by K), `exact_s_per_M`: the exact `evaluate` for 1M points.
The diffuse term is reported both as fitted lobes (`lambert`, K lobes) and through the
clamped-cosine route (`lambert_radiance`, `lambert_radiance` rows): there each pixel cell of
the map is one SG light (λ matched to the cell size, μ = L·ΔΩ/∫G), so the error is that of
`sg.clamped_cosine_integral` against the exact ∫L(n·ω)⁺ over the same cells.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from relight.errors import UserError
from relight.files import shared_data
from relight.report import machine_line

ALPHAS = [0.02, 0.05, 0.1, 0.2, 0.4, 0.8]
EXPONENTS = [1.0, 10.0, 100.0, 1000.0]
VIEWS = [0, 10, 20, 30, 40, 50, 60, 70, 75, 80, 85]
LOBES = [1, 2, 3, 4]
# the renderer's route is measured with these presets' exact-route settings (shading.PRESETS)
ROUTE_PRESETS = ("default", "high")
# model name -> (scalar parameter or None, values)
SWEEP = {
    "lambert": (None, [None]),
    "ggx": ("alpha", ALPHAS),
    "beckmann": ("alpha", ALPHAS),
    "ward": ("alpha", ALPHAS),
    "phong": ("exponent", EXPONENTS),
    "blinn_phong": ("exponent", EXPONENTS),
}


# The target grid: GGX, α ≥ 0.1, views ≤ 70°, K ≤ 3 (`--target`).
TARGET = {"models": "ggx", "alphas": "0.1,0.2,0.4,0.8", "views": "0,10,20,30,40,50,60,70", "lobes": "1,2,3"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", default=None, help="folder of .hdr/.exr maps (default: the shared data's hdri/)"
    )
    parser.add_argument("--maps", type=int, default=0, help="use only the first N maps (0: all)")
    parser.add_argument("--downsample", type=int, default=2, help="map downsampling factor")
    parser.add_argument("--azimuths", type=int, default=4, help="view azimuths per view angle")
    parser.add_argument(
        "--models", default=",".join(SWEEP), help="comma-separated models (default: %(default)s)"
    )
    parser.add_argument("--alphas", default=None, help=f"comma-separated α values (default: {ALPHAS})")
    parser.add_argument("--exponents", default=None, help=f"comma-separated exponents (default: {EXPONENTS})")
    parser.add_argument("--views", default=None, help=f"comma-separated view angles in degrees (default: {VIEWS})")
    parser.add_argument("--lobes", default=None, help=f"comma-separated lobe counts K (default: {LOBES})")
    parser.add_argument(
        "--target", action="store_true",
        help="the issue's target grid only: " + " ".join(f"--{k} {v}" for k, v in TARGET.items()),
    )


def _numbers(option: str, text: str | None, default: list, kind=float, low: float = 0.0, high: float = math.inf) -> list:
    """A comma-separated option as a list of numbers in [low, high] (UserError otherwise)."""
    if text is None:
        return default
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--{option}: expected comma-separated numbers, got {text!r}") from None
    bad = [v for v in values if not low <= v <= high]
    if not values or bad:
        raise UserError(f"--{option}: values must lie in [{low:g}, {high:g}], got {text!r}")
    return values


def default_data() -> Path:
    return shared_data("hdri")


def load_maps(folder: Path, limit: int = 0, downsample: int = 1) -> tuple[list[str], torch.Tensor]:
    """Maps as one float64 tensor [H, W, M, 3] (solid-angle-preserving downsampling)."""
    from relight.lighting import envmap

    paths = envmap.list_maps(folder, limit)
    images = [
        envmap.downsample(torch.from_numpy(envmap.read(p)).double(), downsample) for p in paths
    ]
    return [p.stem for p in paths], torch.stack(images, dim=2)


def cell_nodes(h: int, w: int, s: int) -> tuple[torch.Tensor, torch.Tensor]:
    """s × s sample directions per pixel cell [H, s, W, s, 3] and their solid angles [H, s, W, s]."""
    from relight.lighting import envmap

    v = (torch.arange(h * s, dtype=torch.float64) + 0.5) / (h * s)
    u = (torch.arange(w * s, dtype=torch.float64) + 0.5) / (w * s)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    dirs = envmap.from_uv(torch.stack([uu, vv], -1))
    area = envmap.solid_angles(h * s, w * s)
    return dirs.reshape(h, s, w, s, 3), area.reshape(h, s, w, s)


def peak_residuals(maps: torch.Tensor) -> torch.Tensor:
    """The maps [H, W, M, 3] without their compact bright peaks (`lighting.fit.detect_peaks`,
    peaks="on"): the light a renderer would still integrate against the SG lobes if it
    evaluated the exact BRDF for the peaks (suns, lamps) and the lobes for the rest."""
    from relight.lighting.fit import detect_peaks

    return torch.stack([detect_peaks(maps[:, :, i], peaks="on")[1] for i in range(maps.shape[2])], 2)


class Renderer:
    """∫ L·F dω for every map at once, with F sampled s × s per pixel cell. With `residual`
    (maps less their peaks) the light also holds the residuals, as maps M..2M−1."""

    def __init__(self, maps: torch.Tensor, residual: torch.Tensor | None = None):
        self.maps = maps.shape[2]
        if residual is not None:
            maps = torch.cat([maps, residual], 2)
        self.h, self.w, m, _ = maps.shape
        self.light = maps.reshape(self.h * self.w, m * 3)
        self.pixel = math.pi / self.h  # angular size of a row
        self._nodes: dict[int, tuple] = {}

    def nodes(self, s: int):
        if s not in self._nodes:
            self._nodes = {s: cell_nodes(self.h, self.w, s)}  # keep one set: they are large
        return self._nodes[s]

    def supersampling(self, lam_max: float) -> int:
        sigma = 1.0 / math.sqrt(max(lam_max, 1e-12))
        return int(min(4, max(1, math.ceil(3.0 * self.pixel / sigma))))

    def integrate(self, fn, s: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(Σ_cells L·F·ΔΩ [R, M, 3], Σ F²ΔΩ [R]) for fn: dirs [N, 3] -> values [N, R]."""
        dirs, area = self.nodes(s)
        values = fn(dirs.reshape(-1, 3))  # [N, R]
        weighted = (values * area.reshape(-1, 1)).reshape(self.h, s, self.w, s, -1).sum((1, 3))
        rendered = weighted.reshape(self.h * self.w, -1).T @ self.light
        l2 = (values.square() * area.reshape(-1, 1)).sum(0)
        return rendered.reshape(values.shape[1], -1, 3), l2


def _view(theta_deg: float, phi_deg: float) -> torch.Tensor:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return torch.tensor([math.sin(t) * math.cos(p), math.cos(t), math.sin(t) * math.sin(p)], dtype=torch.float64)


def _params(model, value, dtype=torch.float64, shape=()):
    from relight.brdf import MODELS

    params = {}
    for p in MODELS[model].parameters:
        if p.colour:
            params[p.name] = torch.ones(*shape, 1, dtype=dtype)
        else:
            params[p.name] = torch.full(shape, float(value), dtype=dtype)
    return params


def slice_errors(
    renderer: Renderer, model: str, value, view_deg: float, phi_deg: float, lobes: list[int]
) -> dict:
    """Rendered and L2 errors of K-lobe fits of one slice: {"rendered": [K, M], "l2": [K]},
    and, when the renderer holds residuals, "peaks_exact" [K, M]: the error when the peaks are
    rendered with the exact slice and only the residual light with the lobes,
    |∫ R·(S − F)| / ∫ L·F."""
    from relight.brdf import MODELS
    from relight.sphere import sg

    brdf = MODELS[model]
    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    wo = _view(view_deg, phi_deg)
    params = _params(model, value)
    fits = [brdf.to_sg(n, wo, params, k) for k in lobes]
    lam_max = max(float(f[1].max()) for f in fits)

    def values(dirs):
        exact = brdf.evaluate(n, dirs, wo, params)[..., 0] * (dirs @ n).clamp_min(0.0)
        approx = [sg.evaluate(dirs[:, None, :], xi, lam, mu[..., 0]).sum(-1) for xi, lam, mu in fits]
        above = (dirs @ n > 0).to(exact.dtype)
        return torch.stack([exact, *[a - exact for a in approx], *[a * above - exact for a in approx]], dim=-1)

    rendered, sq = renderer.integrate(values, renderer.supersampling(lam_max))
    m, k = renderer.maps, len(lobes)
    exact = rendered[0, :m].clamp_min(1e-300)
    out = {
        "rendered": (rendered[1 : k + 1, :m].abs() / exact).amax(-1),  # [K, M], max over RGB
        "horizon_clipped": (rendered[k + 1 :, :m].abs() / exact).amax(-1),
        "l2": torch.sqrt(sq[1 : k + 1] / sq[0]),
    }
    if rendered.shape[1] > m:
        out["peaks_exact"] = (rendered[1 : k + 1, m:].abs() / exact).amax(-1)
    return out


def renderer_route(maps: torch.Tensor, alphas, views, azimuths: int, lobes, preset: str = "default") -> dict:
    """What the renderer does with the GGX slice (`relight.render.shading`: SG products for
    broad light lobes, the exact slice for light lobes much sharper than it; `preset`'s exact
    ratio and oblique-view setting, with K lobes and no culling beyond 1e-3), measured per map
    on the map's fitted SRBF light (levels 0–3 + peaks, `lighting.fit.fit`). The reference is
    the exact slice integrated against that same light, rendered as pixel averages on the
    map's grid (`fit.render`; lobes sharper than a pixel on their own lobe-following 8 × 16 product rule,
    `sphere.quadrature.product_rule`),
    so the light fit's own error is not counted: what is left is the renderer's BRDF
    approximation. Returns {"error": [K, A, V, M] (worst over azimuths
    and RGB), "fit_s", "shade_s"}."""
    from relight.lighting import fit
    from relight.render import shading
    from relight.sphere import quadrature

    h, w, m, _ = maps.shape
    n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    configs = [(a, v, 360.0 * j / azimuths) for a in alphas for v in views for j in range(azimuths)]
    wo = torch.stack([_view(v, phi) for _, v, phi in configs])
    alpha = torch.tensor([a for a, _, _ in configs], dtype=torch.float64)
    P = len(configs)
    surface = shading.Surface(n.expand(P, 3), wo, torch.zeros(P, 1, dtype=torch.float64),
                              torch.ones(P, 1, dtype=torch.float64), alpha)
    slices = _ggx_slices(n, wo, alpha)
    lights, fitted, peaks, fit_s = [], [], [], 0.0
    for i in range(m):
        t0 = time.perf_counter()
        light = fit.fit(maps[:, :, i].float(), levels=4)
        fit_s += time.perf_counter() - t0
        lights.append(light)
        # lobes sharper than the map's pixels (peaks: suns, lamps) would be smeared over a
        # pixel, whose position error alone is tens of % on a glossy highlight: each is
        # integrated on its own fine quadrature instead
        sharp = light.sharpness > 4.0 / (math.pi / h) ** 2
        broad = fit.Light(light.axes[~sharp], light.sharpness[~sharp], light.amplitudes[~sharp])
        fitted.append(fit.render(broad, h, w).double())
        peak = torch.zeros(P, 3, dtype=torch.float64)
        for k in torch.nonzero(sharp).flatten().tolist():
            xi, lam = light.axes[k].double(), float(light.sharpness[k])
            nodes, weights = quadrature.product_rule(8, 16, pole=xi, lam=lam)  # nodes follow the lobe
            weights = weights * torch.exp(lam * (nodes @ xi - 1.0))
            peak += (slices(nodes) * weights[:, None]).sum(0)[:, None] * light.amplitudes[k].double()
        peaks.append(peak)
    renderer = Renderer(torch.stack(fitted, 2))
    # 4 × 4 samples per cell: oblique views squeeze the slice to a few pixels across
    exact, _ = renderer.integrate(slices, 4)
    exact = (exact + torch.stack(peaks, 1)).clamp_min(1e-300)
    errors, shade_s = [], 0.0
    for k in lobes:
        q = dataclasses.replace(shading.PRESETS[preset], name=f"route {preset} K={k}", cull_tol=1e-3,
                                energy_tol=0.0, visibility_tol=0.0, brdf_lobes=k)
        per_map = []
        for i, light in enumerate(lights):
            t0 = time.perf_counter()
            got = shading.shade(surface, light.axes, light.sharpness, light.amplitudes, quality=q)
            shade_s += time.perf_counter() - t0
            per_map.append(((got - exact[:, i]).abs() / exact[:, i]).amax(-1))  # [P]
        err = torch.stack(per_map, -1).reshape(len(alphas), len(views), azimuths, m).amax(2)
        errors.append(err)
    return {"error": torch.stack(errors), "fit_s": fit_s, "shade_s": shade_s}


def _ggx_slices(n: torch.Tensor, wo: torch.Tensor, alpha: torch.Tensor):
    """dirs [N, 3] -> the exact GGX cosine-weighted slices f·(n·ω)⁺ [N, P] for P views `wo` and α."""
    from relight.brdf import MODELS

    ggx = MODELS["ggx"]
    P = wo.shape[0]

    def fn(dirs):
        out = []
        for p in range(P):
            f = ggx.evaluate(n, dirs, wo[p], {"specular": torch.ones(1, dtype=torch.float64), "alpha": alpha[p]})
            out.append(f[..., 0] * (dirs @ n).clamp_min(0.0))
        return torch.stack(out, -1)

    return fn


def _timings(model: str, lobes: list[int], value, size: int = 1_000_000) -> dict:
    from relight.brdf import MODELS

    brdf = MODELS[model]
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(size, 3, generator=g), dim=-1)
    wi = torch.nn.functional.normalize(torch.randn(size, 3, generator=g), dim=-1)
    wo = torch.nn.functional.normalize(n + 0.9 * torch.randn(size, 3, generator=g), dim=-1)
    params = _params(model, 1.0 if value is None else value, torch.float32, (size,))

    def best(fn):
        fn()
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times) * 1_000_000 / size

    out = {"exact_s_per_M": best(lambda: brdf.evaluate(n, wi, wo, params))}
    for k in lobes:
        out[f"to_sg_K{k}_s_per_M"] = best(lambda k=k: brdf.to_sg(n, wo, params, k))
    return out


def sweep(renderer: Renderer, models: list[str], values: dict, views, azimuths: int, lobes=LOBES) -> list[dict]:
    """One row per (model, parameter value, view): errors for every K, max/median over maps
    (each map's error is its worst over the view azimuths)."""
    rows = []
    for model in models:
        name = SWEEP[model][0]
        for value in values[model]:
            for view in views if model != "lambert" else [0]:
                per = [
                    slice_errors(renderer, model, value, view, 360.0 * j / azimuths, lobes)
                    for j in range(azimuths)
                ]
                row = {"model": model, "parameter": name, "value": value, "view_deg": view, "lobes": lobes}
                for key in ("rendered", "peaks_exact", "horizon_clipped"):
                    if key in per[0]:
                        per_map = torch.stack([p[key] for p in per]).amax(0)  # [K, M]
                        row[f"{key}_max"] = per_map.amax(-1).tolist()
                        row[f"{key}_median"] = per_map.median(-1).values.tolist()
                        row[f"{key}_per_map_max"] = per_map.T.tolist()  # [M][K]
                row["l2"] = torch.stack([p["l2"] for p in per]).amax(0).tolist()
                rows.append(row)
                print(f"{model} {name or ''}={value} view {view}°: rendered max "
                      + " / ".join(f"{100 * e:.1f}%" for e in row["rendered_max"]), file=sys.stderr, flush=True)
    return rows


def lambert_radiance_errors(maps: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Relative error of `lambert_radiance` with every pixel cell as one SG light: [N, M]."""
    from relight.brdf import lambert_radiance
    from relight.lighting import envmap
    from relight.sphere import sg

    h, w, m, _ = maps.shape
    dirs = envmap.directions(h, w).reshape(-1, 3)
    area = envmap.solid_angles(h, w).reshape(-1)
    lam = torch.full_like(area, 4.0 / (math.pi / h) ** 2)  # σ ≈ half a row
    radiance = maps.reshape(h * w, m * 3) * (area / sg.integral(lam, torch.ones_like(lam)))[:, None]
    out = []
    for n in normals:
        exact = (area * (dirs @ n).clamp_min(0.0)) @ maps.reshape(h * w, m * 3) / math.pi
        got = lambert_radiance(n, torch.ones(m * 3, dtype=torch.float64), dirs, lam, radiance)
        out.append(((got - exact).abs() / exact).reshape(m, 3).amax(-1))
    return torch.stack(out)


def _plot(rows: list[dict], path: Path) -> None:
    """Max rendered error vs view angle, one panel per model, a line per parameter (K = 3)."""
    import cv2

    models = sorted({r["model"] for r in rows if r["model"] != "lambert"})
    panel_w, panel_h, pad = 360, 260, 40
    image = np.full((panel_h + 2 * pad, len(models) * (panel_w + pad) + pad, 3), 255, np.uint8)
    colours = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140)]
    lo, hi = -4.0, 1.0  # log10 error range
    for p, model in enumerate(models):
        x0 = pad + p * (panel_w + pad)
        cv2.rectangle(image, (x0, pad), (x0 + panel_w, pad + panel_h), (0, 0, 0), 1)
        cv2.putText(image, f"{model} (K=3)", (x0 + 5, pad - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        y3 = pad + int(panel_h * (hi - math.log10(0.03)) / (hi - lo))
        cv2.line(image, (x0, y3), (x0 + panel_w, y3), (160, 160, 160), 1)  # the 3 % target
        values = sorted({r["value"] for r in rows if r["model"] == model})
        for c, value in enumerate(values):
            pts = []
            for r in sorted((r for r in rows if r["model"] == model and r["value"] == value), key=lambda r: r["view_deg"]):
                k = r["lobes"].index(3) if 3 in r["lobes"] else -1
                err = max(r["rendered_max"][k], 10**lo)
                x = x0 + int(panel_w * r["view_deg"] / 90.0)
                y = pad + int(panel_h * (hi - min(math.log10(err), hi)) / (hi - lo))
                pts.append((x, y))
            colour = colours[c % len(colours)]
            cv2.polylines(image, [np.array(pts, np.int32)], False, colour, 2)
            cv2.putText(image, f"{value:g}", (x0 + 5, pad + 15 + 14 * c), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
    cv2.putText(image, "max rendered rel. error (log10 -4..1) vs view angle 0..90 deg; grey: 3 %",
                (pad, panel_h + 2 * pad - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def _percent(values: list[float]) -> str:
    return " / ".join(f"{100 * e:.1f}%" for e in values)


def target_summary(rows: list[dict]) -> list[dict]:
    """Per K: the worst map error over the issue's target grid (GGX, α ≥ 0.1, view ≤ 70°),
    with pure lobes and with the peaks rendered exactly, and where it occurs."""
    grid = [r for r in rows if r["model"] == "ggx" and r["value"] >= 0.1 and r["view_deg"] <= 70]
    out = []
    for k_index, k in enumerate(grid[0]["lobes"] if grid else []):
        entry = {"lobes": k}
        for key in ("rendered", "peaks_exact", "horizon_clipped"):
            if f"{key}_max" in grid[0]:
                worst = max(grid, key=lambda r: r[f"{key}_max"][k_index])
                entry[key] = {
                    "max": worst[f"{key}_max"][k_index],
                    "at": {"alpha": worst["value"], "view_deg": worst["view_deg"]},
                    "median_of_medians": float(np.median([r[f"{key}_median"][k_index] for r in grid])),
                }
        out.append(entry)
    return out


def run(args: argparse.Namespace) -> dict:
    from relight.brdf.microfacet import ALPHA_RANGE
    from relight.report import machine, write_results

    if args.target:
        for key, value in TARGET.items():
            setattr(args, key, value)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in SWEEP]
    if unknown:
        raise UserError(f"--models: unknown model {unknown[0]!r} (choose from {', '.join(SWEEP)})")
    alphas = _numbers("alphas", args.alphas, ALPHAS, low=ALPHA_RANGE[0], high=ALPHA_RANGE[1])
    exponents = _numbers("exponents", args.exponents, EXPONENTS, low=1.0, high=1e6)
    views = _numbers("views", args.views, VIEWS, low=0.0, high=89.9)
    lobes = _numbers("lobes", args.lobes, LOBES, kind=int, low=1, high=4)
    values = {m: {"alpha": alphas, "exponent": exponents, None: [None]}[SWEEP[m][0]] for m in models}
    data_dir = Path(args.data) if args.data else default_data()
    if not data_dir.is_dir():
        raise UserError(f"{data_dir}: no such folder (pass --data)")
    names, maps = load_maps(data_dir, args.maps, args.downsample)
    renderer = Renderer(maps, peak_residuals(maps))
    t0 = time.perf_counter()
    rows = sweep(renderer, models, values, views, args.azimuths, lobes)
    normals = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    diffuse = lambert_radiance_errors(maps, normals)
    sweep_s = time.perf_counter() - t0
    timings = {m: _timings(m, lobes, values[m][len(values[m]) // 2]) for m in models}
    summary = target_summary(rows)
    routes = {p: renderer_route(maps, alphas, views, args.azimuths, lobes, p) for p in ROUTE_PRESETS} if "ggx" in models else {}
    load = os.getloadavg()

    ks = " / ".join(str(k) for k in lobes)
    lines = [
        (
            f"| model | param | view° | rendered max, K = {ks} | rendered median (maps) | peaks exact: max |"
            f" peaks exact: median | clipped: max | L2 |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['parameter'] or ''}={r['value'] if r['value'] is not None else ''} |"
            f" {r['view_deg']} | {_percent(r['rendered_max'])} | {_percent(r['rendered_median'])} |"
            f" {_percent(r['peaks_exact_max'])} | {_percent(r['peaks_exact_median'])} |"
            f" {_percent(r['horizon_clipped_max'])} | {_percent(r['l2'])} |"
        )
    lines.append(
        f"| lambert_radiance (clamped cosine, SG light) | normals +Y,+X,−Y | – |"
        f" max {100 * float(diffuse.max()):.3f}% | median {100 * float(diffuse.median()):.3f}% | – | – | – | – |"
    )
    target_lines = [
        (
            "| K | worst map (at α, view°): pure lobes | peaks exact | lobes clipped at the horizon |"
            " median of map medians: lobes / peaks exact / clipped |"
        ),
        "|---|---|---|---|---|",
    ]
    for entry in summary:
        cells = [f"{100 * e['max']:.1f}% ({e['at']['alpha']:g}, {e['at']['view_deg']:g})"
                 for e in (entry["rendered"], entry["peaks_exact"], entry["horizon_clipped"])]
        medians = " / ".join(f"{100 * entry[key]['median_of_medians']:.2f}%"
                             for key in ("rendered", "peaks_exact", "horizon_clipped"))
        target_lines.append(f"| {entry['lobes']} | {' | '.join(cells)} | {medians} |")
    route_lines, route_data = [], {}
    for preset, route in routes.items():
        err = route["error"]  # [K, A, V, M]
        in_target = [i for i, v in enumerate(views) if v <= 70]
        route_lines += [
            f"Renderer route, `{preset}` preset (`relight.render.shading`: SG lobes for broad light lobes, the"
            " exact slice for sharp ones, and with `oblique_cos` slice-following nodes at oblique views) on each"
            " map's fitted SRBF light, against the exact slice under the same light (fits"
            f" {route['fit_s']:.1f} s, shading {route['shade_s']:.1f} s); worst map over views ≤ 70° and azimuths:", "",
            f"| α | K = {ks}: worst map (view°, map) | median map |", "|---|---|---|",
        ]
        for a_i, a in enumerate(alphas):
            cells, medians = [], []
            for k_i in range(len(lobes)):
                block = err[k_i, a_i][in_target] if in_target else err[k_i, a_i]  # [V, M]
                worst = int(block.argmax())
                v_i, m_i = divmod(worst, block.shape[1])
                cells.append(f"{100 * float(block.max()):.2f}% ({views[in_target[v_i] if in_target else v_i]:g}, {names[m_i]})")
                medians.append(f"{100 * float(block.amax(0).median()):.2f}%")
            route_lines.append(f"| {a:g} | {' / '.join(cells)} | {' / '.join(medians)} |")
        route_lines.append("")
        route_data[preset] = {"alphas": alphas, "views": views, "lobes": lobes, "error": err.tolist(),
                              "fit_s": route["fit_s"], "shade_s": route["shade_s"]}
    time_lines = [
        f"| model | exact evaluate s/1M points | to_sg s/1M points, K = {ks} | to_sg s/1M lobes |",
        "|---|---|---|---|",
    ]
    for m, t in timings.items():
        per_point = " / ".join(f"{t[f'to_sg_K{k}_s_per_M']:.3f}" for k in lobes)
        per_lobe = " / ".join(f"{t[f'to_sg_K{k}_s_per_M'] / k:.3f}" for k in lobes)
        time_lines.append(f"| {m} | {t['exact_s_per_M']:.3f} | {per_point} | {per_lobe} |")
    table = "\n".join(lines) + "\n\n" + "\n".join(time_lines)
    if summary:
        table = "Target grid (GGX, α ≥ 0.1, view ≤ 70°, every map ≤ 3 %):\n\n" + "\n".join(target_lines) + "\n\n" + table
    if route_lines:
        table = "\n".join(route_lines) + "\n\n" + table
    info = machine()
    markdown = (
        "# BRDF slices as spherical Gaussians\n\n"
        f"{machine_line(info, load)} (shared machine: timings are noisy). Maps: {len(names)} from"
        f" {os.path.relpath(data_dir)} at {maps.shape[1]}×{maps.shape[0]}, {args.azimuths} view azimuths;"
        f" sweep {sweep_s:.0f} s.\n\n{table}\n\n{__doc__}\n"
    )
    data = {
        "machine": info,
        "load_average": list(load),
        "maps": names,
        "downsample": args.downsample,
        "azimuths": args.azimuths,
        "rows": rows,
        "target": summary,
        "lambert_radiance": {"normals": normals.tolist(), "rel_err": diffuse.tolist()},
        "timings": timings,
        "sweep_s": sweep_s,
        "renderer_route": route_data,  # by preset
    }
    paths = write_results(args.out, "brdf", data, markdown)
    png = Path(args.out) / "brdf.png"
    _plot(rows, png)
    return {"table": table, "files": [*paths, str(png)], **data}
