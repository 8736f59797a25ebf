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


def run(args: argparse.Namespace) -> dict:
    import torch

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
        g = sc.Scene(mesh, sc.Material()).trace(o.reshape(-1, 3), d.reshape(-1, 3))
        t = time.perf_counter()
        V_full = None if vis_method == "off" else lobe_visibility(
            mesh, g.position, sc.surface(g), full_xi, full_lam, "rays")
        visibility_s = time.perf_counter() - t
        for material in args.materials.split(","):
            params = dict(MATERIALS[material])
            texture = _checker() if material == "textured" else None
            scene = sc.Scene(mesh, sc.Material(texture=texture, **params))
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
    series: dict[str, list] = {}
    for r in rows:
        if r["method"] != "check":
            kind = r["method"].split()[0]
            t = r.get("relight_s", r.get("time_s"))
            series.setdefault(kind, []).append((t, r["rel_rmse"], r["method"].split()[1]))
    plot_panels(out / "render.png", [("time (s): SG relight, MC/Mitsuba render", "relative RMSE in the mask", series)])
    result = {"machine": m, "load_average": list(load), "size": args.size, "reference_spp": args.ref_spp, "rows": rows,
              "table": markdown}
    write_results(out, "render", result, markdown)
    return result
