"""SG renderer vs the Monte Carlo reference vs Mitsuba 3: relative RMSE inside the mask vs time.

Scenes: the procedural demo scene (pebble under a sky with a sun) and meshes of
`../shared/data/mesh` (unit ball) under maps of `../shared/data/hdri`, with four materials:
diffuse, glossy GGX α 0.1 and 0.3 (albedo 0.4 + specular 0.5), textured (procedural checker
albedo on spherical UVs). One view per scene at `--size`² (256 by default).
- reference: our MC at `--ref-spp` through the pixel centres (the points the SG path shades);
- sweep: SG presets draft/default/high (precompute and per-light relight timed separately;
  shadows of non-convex meshes from ray-traced lobe visibility, computed once per scene and
  timed apart as `visibility_s`),
  MC spp, Mitsuba 3 `path` (max_depth=2 = direct light) spp — Mitsuba samples the pixel area
  (box filter), so its error includes the pixel-footprint difference; it is reported beside
  the time-to-equal-error ratio `relight_s / mitsuba_s` at the SG default error;
- cross-check of the reference itself: the mean over the (eroded) mask of MC with pixel
  jitter vs Mitsuba 3 at the same spp.
Error: `‖SG − ref‖ / ‖ref‖` over the masked pixels (RGB), i.e. relative RMSE.

`--end-to-end` (issue "visibility at the speed of the rest"): `relight render` itself, with its
defaults (visibility auto → shared rays, quality default, the HDR map fitted on load), on one
`--size`² view of a self-occluding shared mesh (`--e2e-mesh`) under a shared map (`--e2e-map`),
timed from the call to the written EXR, beside Mitsuba 3 (`mitsuba_render`, scene build
included, drjit's default thread count) at increasing spp until its error is at most ours, the
time at equal error interpolated log-log between the bracketing spp. Both errors are against
Mitsuba at `--e2e-ref-spp` over the hit pixels eroded by one pixel (Mitsuba integrates the pixel
area, we shade its centre: the silhouette pixels are left out). Further lights: a second call
with `--e2e-further` maps given as light.json (fitted beforehand; the fit is timed apart), whose
per-light relight and relight + EXR write are reported. Writes
`experiments/results/render_end_to_end.{md,json}`.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from relight.files import shared_data
from relight.report import machine_line

log = logging.getLogger(__name__)

MATERIALS = {
    "diffuse": dict(albedo=(0.6, 0.5, 0.4), specular=0.0, alpha=0.3),
    "glossy0.3": dict(albedo=(0.4, 0.4, 0.4), specular=0.5, alpha=0.3),
    "glossy0.1": dict(albedo=(0.4, 0.4, 0.4), specular=0.5, alpha=0.1),
    "textured": dict(albedo=(0.5, 0.5, 0.5), specular=0.0, alpha=0.3),
}


MITSUBA_MAP_WIDTH = 4096  # the map is repeated to at least this width for Mitsuba (`mitsuba_render`)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=256, help="view size in pixels (default: %(default)s)")
    parser.add_argument("--ref-spp", type=int, default=256, help="MC reference spp (default: %(default)s)")
    parser.add_argument("--spp", default="4,16,64", help="MC / Mitsuba spp sweep (default: %(default)s)")
    parser.add_argument("--meshes", default="suzanne", help="meshes of ../shared/data/mesh (comma list, '' none)")
    parser.add_argument("--maps", default="noon_grass_1k,studio_small_05_1k", help="maps of ../shared/data/hdri")
    parser.add_argument("--materials", default=",".join(MATERIALS), help="materials (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default: %(default)s; 2 on 2 shared cores spin-wait under load)")
    parser.add_argument("--end-to-end", action="store_true", help="only the `relight render` vs Mitsuba stage (module notes)")
    parser.add_argument("--e2e-mesh", default="stanford-bunny", help="mesh of ../shared/data/mesh (default: %(default)s)")
    parser.add_argument("--e2e-map", default="brown_photostudio_02_1k", help="map of ../shared/data/hdri")
    parser.add_argument("--e2e-further", default="aerodynamics_workshop_1k,noon_grass_1k,autoshop_01_1k",
                        help="further maps (as light.json) for the per-light times")
    parser.add_argument("--e2e-materials", default="diffuse,glossy0.3", help="materials (default: %(default)s)")
    parser.add_argument("--e2e-ref-spp", type=int, default=2048, help="Mitsuba reference spp (default: %(default)s)")
    parser.add_argument("--e2e-spp", default="4,16,64,128,256,512,1024", help="Mitsuba spp tried, ascending")


def data_dir() -> Path:
    return shared_data()


def mitsuba_render(scene, camera, image: np.ndarray, spp: int, seed: int = 0) -> np.ndarray:
    """Mitsuba 3 (`scalar_rgb`) direct illumination of the same scene: `path` with max_depth=2,
    `envmap` from the same map, DESIGN.md's BRDF as `blendbsdf(weight ½)` of `diffuse(2·albedo)`
    and `roughconductor(material='none', ggx, 2·specular)` — blendbsdf interpolates
    (1−w)·f₁ + w·f₂, so the factors 2 make it the sum (reflectances above 1 are divided by a
    common factor and the emitter multiplied by it). Same vertices and vertex normals.

    The map goes to Mitsuba repeated k × in both axes (nearest), k = ⌈`MITSUBA_MAP_WIDTH`/W⌉:
    Mitsuba reconstructs an envmap bilinearly with its H rows at v = i/(H − 1)
    (`lighting.envmap` notes), ours is piecewise constant over the pixel cells. For a sun of a few pixels near the
    zenith that alone made Mitsuba 5 % darker (noon_grass: pebble and Suzanne alike); with the
    repeated map its reconstruction converges to the cells as 1/k (k = 1, 2, 4, 8: MC/Mitsuba
    1.050, 1.024, 1.011, 1.004 on the pebble, 512 × 256)."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    m = scene.material
    mesh = scene.mesh
    has_uv = m.texture is not None
    albedo = m.texture if has_uv else np.asarray(m.albedo)
    # Mitsuba rejects reflectances > 1: scale them by 1/boost and the emitter by boost (linear)
    boost = max(1.0, 2.0 * float(np.max(albedo)), 2.0 * m.specular)
    if has_uv:
        diffuse = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(2.0 * m.texture / boost, np.float32)),
                   "raw": True, "wrap_mode": "repeat"}
    else:
        diffuse = {"type": "rgb", "value": [2.0 * a / boost for a in m.albedo]}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({
        "type": "blendbsdf",
        "weight": 0.5,
        "a": {"type": "diffuse", "reflectance": diffuse},
        "b": {"type": "roughconductor", "material": "none", "distribution": "ggx",
              "alpha": float(m.alpha), "specular_reflectance": {"type": "rgb", "value": [2.0 * m.specular / boost] * 3}},
    })
    shape = mi.Mesh("mesh", len(mesh.vertices), len(mesh.faces), props,
                    has_vertex_normals=True, has_vertex_texcoords=has_uv)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.asarray(mesh.vertices, np.float32).ravel()
    params["vertex_normals"] = np.asarray(scene.vertex_normals, np.float32).ravel()
    params["faces"] = np.asarray(mesh.faces, np.uint32).ravel()
    if has_uv:
        # Mitsuba's bitmap puts v = 0 at the top row; ours (OBJ, trimesh) at the bottom.
        uv = scene.uv.copy()
        uv[:, 1] = 1.0 - uv[:, 1]
        params["vertex_texcoords"] = np.asarray(uv, np.float32).ravel()
    params.update()
    # OpenCV camera (x right, y down, z forward) → Mitsuba (x left, y up, z forward).
    c2w = np.eye(4)
    c2w[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])
    c2w[:3, 3] = camera.center
    fov = math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.K[0, 0])))
    sensor = {
        "type": "perspective", "fov": fov, "fov_axis": "x", "to_world": mi.ScalarTransform4f(c2w.tolist()),
        "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                 "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
    }
    repeat = max(1, -(-MITSUBA_MAP_WIDTH // image.shape[1]))
    scene_mi = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2, "hide_emitters": True},
        "sensor": sensor,
        "emitter": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(
            boost * np.repeat(np.repeat(image, repeat, 0), repeat, 1), np.float32))},
        "shape": shape,
    })
    return np.array(mi.render(scene_mi, spp=spp), dtype=np.float32)[..., :3]


def _checker(size: int = 64) -> np.ndarray:
    """A linear-albedo checker (8 × 8 squares of two colours) for the textured material."""
    i, j = np.meshgrid(np.arange(size) * 8 // size, np.arange(size) * 8 // size, indexing="ij")
    a, b = np.array([0.7, 0.6, 0.4]), np.array([0.15, 0.25, 0.5])
    return np.where(((i + j) % 2 == 0)[..., None], a, b)


def _spherical_uv(mesh):
    """The mesh with UVs from the direction of each vertex (for the textured material)."""
    import trimesh

    v = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True).clip(1e-9)
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * math.pi) + 0.5, np.arccos(v[:, 1].clip(-1, 1)) / math.pi], 1)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


def _scenes(args) -> list[tuple[str, object, np.ndarray]]:
    """(name, mesh, map) of the demo scene and the data meshes under the data maps."""
    import torch

    from relight.geometry.mesh import load_mesh, unit_ball
    from relight.lighting import envmap
    from relight.render import scene as sc

    scenes = [("demo", _spherical_uv(sc.demo_mesh()), sc.demo_sky(256))]
    data = data_dir()
    meshes = [m for m in args.meshes.split(",") if m]
    maps = [m for m in args.maps.split(",") if m]
    if meshes and not (data / "mesh").is_dir():
        log.warning("bench render: %s not found, only the demo scene", data)
        return scenes
    for name in meshes:
        mesh = _spherical_uv(unit_ball(load_mesh(data / "mesh" / f"{name}.obj"))[0])
        for m in maps:
            image = envmap.downsample(torch.from_numpy(envmap.read(data / "hdri" / f"{m}.hdr")), 2).numpy()
            scenes.append((f"{name}/{m}", mesh, image))
    return scenes


def _columns(xi, lam, full_xi, full_lam):
    """Indices of the lobes (xi [J, 3], lam [J]) in the basis (full_xi, full_lam) holding them."""
    same = ((xi @ full_xi.T) > 1.0 - 1e-12) & ((lam[:, None] - full_lam[None]).abs() <= 1e-9 * full_lam[None])
    return same.double().argmax(1)


def _camera(size: int):
    from relight.render import scene as sc

    return sc.demo_cameras(1, size, distance=3.2)[0]


def _equal_error_time(points: list[tuple[float, float]], error: float) -> float | None:
    """Time at `error` from (time, error) points, log-log between the bracketing pair."""
    pts = sorted(points)
    for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
        if e1 <= error <= e0 and e0 > e1 > 0:
            w = (math.log(e0) - math.log(error)) / (math.log(e0) - math.log(e1))
            return math.exp(math.log(t0) + w * (math.log(t1) - math.log(t0)))
    return None


def _read_rgba(path) -> np.ndarray:
    """An RGBA EXR as float32 `[H, W, 4]` (as `relight render` writes them)."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGBA" in channels:
            return np.asarray(channels["RGBA"].pixels, np.float32)
        return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGBA"], -1)


RELIGHT_REPEATS = 20


def _relight_op(mesh, camera, material: dict, lights: list[str]) -> dict:
    """The relight operation alone on the view `relight render` shades (the further lights'
    basis, shared visibility): packed `shading.relight`, best of `RELIGHT_REPEATS` per light,
    and the loop over blocks it replaces (one product per block), best of 3."""

    from relight.lighting import fit
    from relight.render import scene as sc
    from relight.render import shading, shadows

    q = shading.PRESETS["default"]
    loaded = [fit.load(p) for p in lights]
    xi, lam, amplitudes, _ = shading.lobe_union([(lt.axes, lt.sharpness, lt.amplitudes) for lt in loaded], q.energy_tol)
    o, d = camera.pixel_rays()
    hits = sc.ShadedMesh(mesh, sc.Material(**material)).trace(o.reshape(-1, 3), d.reshape(-1, 3))
    s = sc.surface(hits)
    V = shadows.lobe_visibility(mesh, hits.position, s, xi, lam, "shared")
    transfer = shading.precompute(s, xi, lam, V, q)

    def loop(mu):
        mu = mu.float()
        out = []
        for blocks in (transfer.diffuse, transfer.specular):
            acc = mu.new_zeros(len(s), 3)
            for b in blocks:
                acc = acc.index_add(0, b.points, b.values @ mu[b.lobes])
            out.append(acc)
        return s.albedo * out[0] + s.specular * out[1]

    def best(fn, mu, repeats):
        fn(mu)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(mu)
            times.append(time.perf_counter() - t)
        return min(times)

    packed = [best(lambda mu: shading.relight(transfer, mu), mu, RELIGHT_REPEATS) for mu in amplitudes]
    blocks = [best(loop, mu, 3) for mu in amplitudes]
    error = max(float((shading.relight(transfer, mu) - loop(mu)).abs().max() / loop(mu).abs().max().clamp_min(1e-30))
                for mu in amplitudes)
    return {"relight_op_lobes": len(lam), "relight_op_points": len(s), "relight_packed_best_s": packed,
            "relight_blocks_best_s": blocks, "relight_packed_vs_blocks_max_rel": error,
            "packed_entries": transfer.report["packed_entries"]}


def end_to_end(args: argparse.Namespace) -> dict:
    """`relight render` end to end against Mitsuba 3 at equal error (module notes)."""
    import os
    import tempfile

    import scipy.ndimage
    import torch

    from relight.bench.report import machine, write_results
    from relight.bench.visibility import _camera as framing
    from relight.errors import UserError
    from relight.geometry.cameras import Camera, write_colmap
    from relight.geometry.mesh import load_mesh
    from relight.lighting import envmap, fit
    from relight.render import job as render_job
    from relight.render.lights import FIT_LEVELS
    from relight.render import scene as sc

    torch.set_num_threads(args.threads)
    data = data_dir()
    mesh_path, map_path = data / "mesh" / f"{args.e2e_mesh}.obj", data / "hdri" / f"{args.e2e_map}.hdr"
    for path in (mesh_path, map_path):
        if not path.is_file():
            raise UserError(f"{path}: not found (bench render --end-to-end needs the shared data)")
    unknown = set(args.e2e_materials.split(",")) - set(MATERIALS)
    if unknown:
        raise UserError(f"--e2e-materials: unknown {sorted(unknown)} (expected {sorted(MATERIALS)})")
    spps = [int(x) for x in args.e2e_spp.split(",") if x]
    load_start = os.getloadavg()
    start = time.perf_counter()
    mesh = load_mesh(mesh_path)
    image = envmap.read(map_path)
    c = framing(mesh, args.size)
    camera = Camera("view.png", c.width, c.height, c.K, c.R, c.t)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_colmap([camera], tmp / "sparse")
        further, fit_s = [], []
        for name in [m for m in args.e2e_further.split(",") if m]:
            t = time.perf_counter()
            light = fit.fit(torch.from_numpy(envmap.read(data / "hdri" / f"{name}.hdr")), levels=FIT_LEVELS)
            fit_s.append(time.perf_counter() - t)
            fit.save(tmp / f"{name}.json", light)
            further.append(str(tmp / f"{name}.json"))
        for material in args.e2e_materials.split(","):
            m = MATERIALS[material]

            def call(lights, out, m=m):
                cfg = render_job.RenderConfig(mesh=mesh_path, light=[Path(p) for p in lights], cameras=tmp / "sparse",
                                              albedo=tuple(m["albedo"]), specular=m["specular"], alpha=m["alpha"],
                                              device="cpu")
                t = time.perf_counter()
                result = render_job.render(cfg, out)
                return result, time.perf_counter() - t

            first, first_s = call([str(map_path)], tmp / material / "first")
            ours = _read_rgba(first["images"][0])
            log.info("%s: relight render %.1f s", material, first_s)
            again, _ = call(further, tmp / material / "further") if further else (None, None)
            op = _relight_op(mesh, camera, m, further) if further else {}
            scene = sc.ShadedMesh(mesh, sc.Material(**m))
            t = time.perf_counter()
            ref = mitsuba_render(scene, camera, image, args.e2e_ref_spp, seed=11)
            ref_s = time.perf_counter() - t
            log.info("%s: Mitsuba reference %d spp %.1f s", material, args.e2e_ref_spp, ref_s)
            mask = scipy.ndimage.binary_erosion(ours[..., 3] >= 1.0, iterations=1)

            def error(values, ref=ref, mask=mask):
                d, r = values[..., :3][mask] - ref[mask], ref[mask]
                return float(np.sqrt((d**2).sum(-1).mean() / (r**2).sum(-1).mean()))

            ours_error = error(ours)
            sweep = []
            for spp in spps:
                t = time.perf_counter()
                theirs = mitsuba_render(scene, camera, image, spp, seed=spp)
                sweep.append({"spp": spp, "time_s": time.perf_counter() - t, "rel_rmse": error(theirs)})
                log.info("%s: Mitsuba %d spp %.1f s, error %.2f %% (ours %.2f %%)", material, spp,
                         sweep[-1]["time_s"], 100 * sweep[-1]["rel_rmse"], 100 * ours_error)  # fmt: skip
                if sweep[-1]["rel_rmse"] <= ours_error:
                    break
            equal = _equal_error_time([(r["time_s"], r["rel_rmse"]) for r in sweep], ours_error)
            # the reference's own noise, extrapolated as 1/√spp from the sweep's last point
            ref_noise = sweep[-1]["rel_rmse"] * math.sqrt(sweep[-1]["spp"] / args.e2e_ref_spp)
            further_light_s = again["relight_s_per_light"] if again else None
            rows.append({
                "material": material, **m, "points": int((ours[..., 3] >= 1).sum()), "error_pixels": int(mask.sum()),
                "lobes": first["lobes"], "visibility": first["visibility"], "ours_rel_rmse": ours_error,
                "ours_first_s": first_s, "ours_breakdown": {k: first[k] for k in (
                    "light_load_s", "visibility_s", "precompute_s", "relight_s_per_light", "image_s_per_light")},
                "further_relight_s": further_light_s,
                "further_image_s": again["image_s_per_light"] if again else None,
                "further_lights": len(further), "further_lobes": again["lobes"] if again else None, **op,
                "mitsuba_ref_spp": args.e2e_ref_spp, "mitsuba_ref_s": ref_s,
                "mitsuba_ref_noise_estimate": ref_noise, "mitsuba_sweep": sweep, "mitsuba_equal_error_s": equal,
                "first_ratio": (equal / first_s) if equal else None,
                "further_speedup": (equal / further_light_s) if equal and further_light_s else None,
                "left_out": first["left_out"],
            })
            print(f"bench render --end-to-end: {material} done, {time.perf_counter() - start:.0f} s", file=sys.stderr)
    load_end = os.getloadavg()
    mach = machine()
    lines = [
        "# `relight render` end to end vs Mitsuba 3 at equal error", "",
        f"Machine: {mach['cpu']}, {mach['cores']} cores, torch threads {args.threads} (Embree and Mitsuba use their "
        f"own thread pools), GPU: {mach['gpu'] or 'none'}; load average {load_start[0]:.1f} at the start, "
        f"{load_end[0]:.1f} at the end (other jobs share the cores: every time is wall clock under that load). "
        f"Mesh {args.e2e_mesh}, map {args.e2e_map} (fitted by `relight render` on load, {FIT_LEVELS} levels), "
        f"one {args.size}² view; `relight render` defaults (visibility auto, quality default). Errors: relative RMSE "
        f"against Mitsuba at {args.e2e_ref_spp} spp over the hit pixels eroded by 1. Further lights: "
        f"{', '.join(m for m in args.e2e_further.split(',') if m)} as light.json (fit per map "
        f"{np.mean(fit_s) if fit_s else float('nan'):.1f} s, not included). Total {time.perf_counter() - start:.0f} s.", "",
        "| material | lobes | ours: error | ours: first render (s) | of which fit / visibility / precompute / relight (s) "
        "| Mitsuba spp → error (s) | Mitsuba at equal error (s) | first: Mitsuba / ours | further light: relight (ms) "
        "| relight + EXR (ms) | further: Mitsuba / relight |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b = r["ours_breakdown"]
        sweep = ", ".join(f"{x['spp']} → {100 * x['rel_rmse']:.2f} % ({x['time_s']:.1f})" for x in r["mitsuba_sweep"])
        eq = f"{r['mitsuba_equal_error_s']:.1f}" if r["mitsuba_equal_error_s"] else "not bracketed"
        lines.append(
            f"| {r['material']} | {r['lobes']} | {100 * r['ours_rel_rmse']:.2f} % | {r['ours_first_s']:.1f} | "
            f"{b['light_load_s']:.1f} / {b['visibility_s']:.1f} / {b['precompute_s']:.1f} / {b['relight_s_per_light']:.3f} | "
            f"{sweep} | {eq} | {r['first_ratio'] or float('nan'):.2f} | "
            f"{1e3 * (r['further_relight_s'] or float('nan')):.1f} | {1e3 * (r['further_image_s'] or float('nan')):.1f} | "
            f"{r['further_speedup'] or float('nan'):.0f}× |")
    lines += ["", f"The relight operation alone (the further lights' basis, on the same view and visibility): packed "
              f"`shading.relight` best of {RELIGHT_REPEATS}, against the loop over blocks it replaces (best of 3):", "",
              "| material | points | lobes | packed entries | packed relight (ms per light) | block loop (ms per light) "
              "| speed-up | max rel. difference |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "relight_packed_best_s" in r:
            p, b = r["relight_packed_best_s"], r["relight_blocks_best_s"]
            lines.append(f"| {r['material']} | {r['relight_op_points']} | {r['relight_op_lobes']} | {r['packed_entries']} | "
                         f"{', '.join(f'{1e3 * x:.1f}' for x in p)} | {', '.join(f'{1e3 * x:.0f}' for x in b)} | "
                         f"{np.mean(b) / np.mean(p):.0f}× | {r['relight_packed_vs_blocks_max_rel']:.1e} |")
    lines += ["", "Mitsuba reference noise (extrapolated 1/√spp from the sweep's last point): " + ", ".join(
        f"{r['material']} {100 * r['mitsuba_ref_noise_estimate']:.2f} %" for r in rows) + ".", ""]
    markdown = "\n".join(lines) + "\n"
    result = {"machine": mach, "load_average": {"start": list(load_start), "end": list(load_end)}, "size": args.size,
              "mesh": args.e2e_mesh, "map": args.e2e_map, "fit_s_per_map": fit_s, "rows": rows, "table": markdown}
    write_results(Path(args.out), "render_end_to_end", result, markdown)
    return result


def plot_rows(rows: list[dict]) -> list[tuple]:
    """One panel per scene and material, one line per method (SG presets draft → high, Monte
    Carlo and Mitsuba 4 → 64 spp), each point at its time and error."""
    panels: dict[tuple[str, str], dict[str, list]] = {}
    order = {"draft": 0, "default": 1, "high": 2}
    for r in rows:
        if r["method"] == "check":
            continue
        kind, setting = r["method"].split()
        t = r.get("relight_s", r.get("time_s"))
        key = order.get(setting, float(setting) if setting.replace(".", "").isdigit() else 0)
        panels.setdefault((r["scene"], r["material"]), {}).setdefault(
            {"sg": "SG relight (draft, default, high)", "mc": "Monte Carlo (4, 16, 64 spp)",
             "mitsuba": "Mitsuba 3 (4, 16, 64 spp)"}.get(kind, kind), []).append((key, t, r["rel_rmse"], setting))
    out = []
    for (scene, material), series in panels.items():
        lines = {name: [(t, e, label) for _, t, e, label in sorted(pts)] for name, pts in series.items()}
        out.append(("time (s)", "relative RMSE in the mask", lines, f"{scene}, {material}"))
    return out


def run(args: argparse.Namespace) -> dict:
    import torch

    if args.end_to_end:
        return end_to_end(args)

    from relight.report import machine, plot_panels, write_results
    from relight.errors import UserError
    from relight.lighting import fit
    from relight.render import reference, shading
    from relight.render import scene as sc
    from relight.render.cli import lobe_visibility, visibility_mode

    torch.set_num_threads(args.threads)
    sweep = [int(s) for s in args.spp.split(",") if s]
    unknown = set(args.materials.split(",")) - set(MATERIALS)
    if unknown:
        raise UserError(f"--materials: unknown {sorted(unknown)} (expected {sorted(MATERIALS)})")
    start = time.perf_counter()
    rows = []
    for name, mesh, image in _scenes(args):
        light = fit.fit(torch.from_numpy(image), levels=4)
        sampler = reference.EnvironmentSampler(image)
        camera = _camera(args.size)
        # shadows: ray-traced lobe visibility for the whole basis, once per scene (geometry
        # only); each preset's basis is a subset of it (`lobe_union` keeps lobes as they are)
        full_xi, full_lam, _, _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)])
        vis_method, _ = visibility_mode("auto", mesh)
        o, d = camera.pixel_rays()
        g = sc.ShadedMesh(mesh, sc.Material()).trace(o.reshape(-1, 3), d.reshape(-1, 3))
        t = time.perf_counter()
        V_full = None if vis_method == "off" else lobe_visibility(
            mesh, g.position, sc.surface(g), full_xi, full_lam, "rays")
        visibility_s = time.perf_counter() - t
        for material in args.materials.split(","):
            params = dict(MATERIALS[material])
            texture = _checker() if material == "textured" else None
            scene = sc.ShadedMesh(mesh, sc.Material(texture=texture, **params))
            o, d = camera.pixel_rays()
            g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
            t = time.perf_counter()
            ref_image, _ = reference.render(scene, camera, image, args.ref_spp, seed=1, sampler=sampler)
            ref_s = time.perf_counter() - t
            ref = ref_image.reshape(-1, 3)[g.hit]

            def error(values, ref=ref):
                return float(np.sqrt(((values - ref) ** 2).sum(-1).mean() / (ref**2).sum(-1).mean()))

            base = {"scene": name, "material": material, "points": int(g.hit.sum()), "reference_s": ref_s,
                    "visibility": "off" if V_full is None else "rays", "visibility_s": visibility_s}
            surface = sc.surface(g)
            for preset in ("draft", "default", "high"):
                t = time.perf_counter()
                xi, lam, (mu,), _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)],
                                                       shading.PRESETS[preset].energy_tol)
                V = None if V_full is None else V_full[:, _columns(xi, lam, full_xi, full_lam)]
                transfer = shading.precompute(surface, xi, lam, V, quality=preset)
                precompute_s = time.perf_counter() - t
                shading.relight(transfer, mu)  # warm-up
                t = time.perf_counter()
                values = shading.relight(transfer, mu).numpy()
                rows.append({**base, "method": f"sg {preset}", "precompute_s": precompute_s,
                             "relight_s": time.perf_counter() - t, "rel_rmse": error(values), "lobes": len(lam),
                             "left_out": transfer.report["left_out"]})
            for spp in sweep:
                t = time.perf_counter()
                mc, _ = reference.render(scene, camera, image, spp, seed=2, sampler=sampler)
                rows.append({**base, "method": f"mc {spp}", "time_s": time.perf_counter() - t,
                             "rel_rmse": error(mc.reshape(-1, 3)[g.hit])})
            mitsuba_rows = []
            for spp in sweep:
                t = time.perf_counter()
                theirs = mitsuba_render(scene, camera, image, spp, seed=3)
                row = {**base, "method": f"mitsuba {spp}", "time_s": time.perf_counter() - t,
                       "rel_rmse": error(theirs.reshape(-1, 3)[g.hit])}
                mitsuba_rows.append(row)
                rows.append(row)
            # the reference itself against Mitsuba: mean over fully covered pixels, equal footprint
            jittered, jcover = reference.render(scene, camera, image, sweep[-1], seed=4, jitter=True, sampler=sampler)
            inside = jcover == 1
            ratio = float(jittered[inside].mean() / max(theirs[inside].mean(), 1e-30))
            sg_default = next(r for r in rows[::-1] if r["method"] == "sg default" and r["scene"] == name)
            best = min(mitsuba_rows, key=lambda r: r["rel_rmse"])
            # Monte Carlo error ∝ 1/√time: the time Mitsuba needs for the SG default error
            need = best["time_s"] * (best["rel_rmse"] / max(sg_default["rel_rmse"], 1e-9)) ** 2
            rows.append({**base, "method": "check", "mc_over_mitsuba_mean": ratio,
                         "mitsuba_s_at_sg_default_error": need,
                         "speedup_relight_vs_mitsuba": need / max(sg_default["relight_s"], 1e-9)})
            log.info("%s %s: SG default %.2f %%, MC/Mitsuba %.4f", name, material, 100 * sg_default["rel_rmse"], ratio)
            print(f"bench render: {name} {material} done, {time.perf_counter() - start:.0f} s", file=sys.stderr)
    table = [
        "| scene | material | method | precompute (s) | relight / render (s) | rel. RMSE |",
        "|---|---|---|---|---|---|",
    ]
    checks = ["| scene | material | MC/Mitsuba mean | Mitsuba s at SG-default error | relight speed-up |", "|---|---|---|---|---|"]
    for r in rows:
        if r["method"] == "check":
            checks.append(f"| {r['scene']} | {r['material']} | {r['mc_over_mitsuba_mean']:.4f} | "
                          f"{r['mitsuba_s_at_sg_default_error']:.2f} | {r['speedup_relight_vs_mitsuba']:.0f}× |")
            continue
        pre = f"{r['precompute_s']:.2f}" if "precompute_s" in r else "–"
        t = r.get("relight_s", r.get("time_s"))
        table.append(f"| {r['scene']} | {r['material']} | {r['method']} | {pre} | {t:.3f} | {100 * r['rel_rmse']:.2f} % |")
    m = machine()
    import os

    load = os.getloadavg()
    header = (f"# SG renderer vs Monte Carlo vs Mitsuba 3\n\n{machine_line(m, load, threads=args.threads)}. Views {args.size}², "
              f"reference MC {args.ref_spp} spp at pixel centres (its noise is in every error). SG shadows of "
              f"non-convex meshes: ray-traced lobe visibility, once per scene, not in the precompute column. "
              f"Total {time.perf_counter() - start:.0f} s.\n\n")
    markdown = header + "\n".join(table) + "\n\n" + "\n".join(checks) + "\n"
    out = Path(args.out)
    plot_panels(out / "render.png", plot_rows(rows), legend="all", labels=False, columns=4, corner="upper left")
    result = {"machine": m, "load_average": list(load), "size": args.size, "reference_spp": args.ref_spp, "rows": rows,
              "table": markdown}
    write_results(out, "render", result, markdown)
    return result
