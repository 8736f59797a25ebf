"""Lobe visibility — per-lobe Embree rays, voxel cones and shared rays: error against run time.

For each mesh of ../shared/data/mesh (bunny, teapot and the rocker arm by default) and the lobes
of HEALPix lighting levels 0 .. `--levels`−1 (as the light fit places them; 4 levels = 1020):

Points. `--points` surface points (area-uniform, face normals). The reference is
`lobe_visibility(method="rays")` with `--reference-rays` rays per pair. Cones sweep the voxel
resolution and the sub-cone nside, per-lobe rays the rays per pair, "shared" its ray grid's
nside. Errors are the mean absolute difference over the traced pairs (the lobe has ≥ 0.1 % of
its energy above the horizon; culled pairs are 1 in every method), times are per million
(point, lobe) pairs of the full P × K, voxelisation reported apart. The cones/rays ratio is taken
at equal error, rays' time interpolated log-log at the cones' error.

View. A `--view-size`² camera framing the mesh (40° field of view, 20° elevation): its
surface points, as `relight render` sees them. "shared" is timed on every pixel, exactly and as
`relight render --visibility shared` runs it (subsampled, `relight.render.cli.VIEW_STEP`); the
other methods' time per view is their measured time per point × the view's points
(extrapolated, not run: at their settings a view takes minutes). The view errors are against the
reference at `--view-probes` random pixels, and subsampled against exact.

Texels. The mesh (decimated to `--texel-faces` faces if larger) gets a UV atlas at the resolution
that gives about `--texel-density` texels, so the texel spacing is that of a 1M-texel scene; a
patch of the `--texels` texels nearest a random texel (Chebyshev distance) is computed with
"shared" exactly and subsampled (`--steps` × `--tolerances`, `relight.visibility.adaptive`), with
errors against the reference at `--texel-probes` texels of the patch. Times are scaled to 100k
and 1M texels (linear in the texel count at a fixed density). `texel_visibility` is also run
twice on a small atlas to time the cache.

Also: the skip test (`Occluder.is_unoccluded`) per mesh and on a convex ball, and the thesis's
binning table on our HEALPix hierarchy.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import math
import os
import sys
import time
from pathlib import Path

from relight.files import shared_data
from relight.report import machine_line

MESHES = shared_data("mesh")


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--meshes", default="stanford-bunny,teapot,rocker-arm", help="mesh stems in ../shared/data/mesh, or paths")
    parser.add_argument("--points", type=int, default=32, help="surface points per mesh (default: %(default)s)")
    parser.add_argument("--levels", type=int, default=4, help="lighting levels 0..N-1 (default: %(default)s)")
    parser.add_argument("--reference-rays", type=int, default=4096)
    parser.add_argument("--resolutions", type=_ints, default=[64, 128], help="voxel resolutions swept")
    parser.add_argument("--nsides", type=_ints, default=[4, 8], help="sub-cone HEALPix nsides swept")
    parser.add_argument("--rays", type=_ints, default=[4, 16, 64], help="rays per pair swept")
    parser.add_argument("--shared-nsides", type=_ints, default=[4, 8, 16, 32], help="shared ray-grid nsides swept")
    parser.add_argument("--view-size", type=int, default=256, help="view width = height in pixels (0: no view stage)")
    parser.add_argument("--view-probes", type=int, default=16, help="view pixels with a reference")
    parser.add_argument("--texels", type=int, default=40000, help="texels in the patch (0: no texel stage)")
    parser.add_argument("--texel-density", type=int, default=1_000_000, help="texels the atlas is sized for")
    parser.add_argument("--texel-faces", type=int, default=8000, help="faces the texel stage's mesh is decimated to")
    parser.add_argument("--texel-probes", type=int, default=16, help="patch texels with a reference")
    parser.add_argument("--steps", type=_ints, default=[2, 4], help="subsampling steps swept")
    parser.add_argument("--texel-nsides", type=_ints, default=[8, 16], help="shared ray nsides of the subsampled texel runs")
    parser.add_argument("--tolerances", type=lambda t: [float(x) for x in t.split(",") if x], default=[0.1, 0.2],
                        help="subsampling tolerances swept")
    parser.add_argument("--device", default="cpu", help="device for the cones (cpu, cuda)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)


def _mesh_path(name: str) -> Path:
    from relight.errors import UserError

    path = Path(name) if Path(name).suffix else MESHES / f"{name}.obj"
    if not path.is_file():
        raise UserError(f"{path}: no such mesh (bench visibility --meshes)")
    return path


def _load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    value = fn(*args, **kwargs)
    return value, time.perf_counter() - start


def _equal_error_time(rays_rows: list[dict], error: float) -> float | None:
    """Rays' time per Mpair at `error`, interpolated log-log between the bracketing sweeps."""
    pts = sorted((r["mae"], r["s_per_mpair"]) for r in rays_rows if r["mae"] > 0)
    for (e0, t0), (e1, t1) in itertools.pairwise(pts):
        if e0 <= error <= e1:
            w = (math.log(error) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(t0) + w * (math.log(t1) - math.log(t0)))
    return None


def _camera(mesh, size: int):
    """A size² pinhole view framing the mesh's bounding sphere (40° field of view, 20° up)."""
    import numpy as np

    from relight.geometry.cameras import Camera

    centre = mesh.bounds.mean(0)
    radius = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0])) / 2
    distance = 1.05 * radius / math.sin(math.radians(20.0))
    focal = 0.5 * size / math.tan(math.radians(20.0))
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    az, el = math.radians(30.0), math.radians(20.0)
    eye = centre + distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return Camera("bench", size, size, K, R, -R @ eye)


def _texel_patch(mesh, args, rng):
    """(atlas mesh, resolution, patch positions [N, 3], normals [N, 3], atlas texels, faces)."""
    import numpy as np

    from relight.geometry.atlas import parametrize, texel_samples

    small = mesh.simplify_quadric_decimation(face_count=args.texel_faces) if len(mesh.faces) > args.texel_faces else mesh
    atlas, stats = parametrize(small, 256)
    resolution = int(min(4096, 64 * round(256 * math.sqrt(args.texel_density / max(stats["texels"], 1)) / 64)))
    atlas, stats = parametrize(small, resolution)
    samples = texel_samples(atlas)
    seed = samples.position[rng.integers(len(samples.texel))]
    near = np.argsort(np.abs(samples.position - seed).max(1), kind="stable")[: args.texels]
    return small, atlas, resolution, samples.position[near], samples.normal[near], len(samples.texel)


def run(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch
    import trimesh

    from relight.report import machine, plot_panels, write_results
    from relight.geometry.atlas import parametrize
    from relight.geometry.mesh import load_mesh
    from relight.lighting.light import level_lobes
    from relight.render import shadows as render_cli
    from relight.render.scene import Material, ShadedMesh
    from relight.visibility import Occluder, adaptive, culling, lobe_visibility, subsample, texel_visibility
    from relight.visibility.occluder import DEFAULT_RESOLUTION
    from relight.visibility.shared import DEFAULT_RAY_NSIDE
    from relight.visibility.texels import TEXEL_RAY_NSIDE

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    lobes = [level_lobes(ell) for ell in range(args.levels)]
    xi = torch.cat([a for a, _ in lobes]).float().to(device)
    lam = torch.cat([s for _, s in lobes]).float().to(device)
    rng = np.random.default_rng(args.seed)
    load_before = _load_average()
    meshes, rows, views, texel_rows = [], [], [], []

    def log(text):
        print(f"[visibility] {text}", file=sys.stderr, flush=True)

    for name in args.meshes.split(","):
        path = _mesh_path(name)
        mesh = load_mesh(path)
        points, faces = trimesh.sample.sample_surface(mesh, args.points, seed=args.seed)
        p = torch.tensor(points, dtype=torch.float32, device=device)
        n = torch.tensor(mesh.face_normals[faces], dtype=torch.float32, device=device)
        pairs = len(p) * len(xi)
        traced = culling.hemisphere_mask(n, xi, lam)
        log(f"{path.stem}: {len(p)} points × {len(xi)} lobes, reference {args.reference_rays} rays")
        occluder = Occluder.from_mesh(mesh, DEFAULT_RESOLUTION)
        reference, ref_s = _timed(
            lobe_visibility, occluder, p, n, xi, lam, "rays", rays=args.reference_rays, seed=args.seed + 1
        )

        def row(method, setting, value, seconds, voxelise_s=None, reference=reference, traced=traced, mesh=path.stem, pairs=pairs, points=len(p)):
            e = (value - reference)[traced]
            out = {"mesh": mesh, "method": method, **setting, "mae": float(e.abs().mean()),
                   "bias": float(e.mean()), "s_per_mpair": seconds / pairs * 1e6,
                   "s_per_point": seconds / points, "voxelise_s": voxelise_s}  # fmt: skip
            log(f"{mesh} {method} {setting}: MAE {out['mae']:.4f} {out['s_per_mpair']:.1f} s/Mpair")
            rows.append(out)

        cone_settings = [(r, subsample.DEFAULT_NSIDE) for r in sorted({*args.resolutions, DEFAULT_RESOLUTION})]
        cone_settings += [(DEFAULT_RESOLUTION, s) for s in args.nsides if s != subsample.DEFAULT_NSIDE]
        occluders = {}
        for resolution, nside in cone_settings:
            if resolution not in occluders:
                occluders[resolution] = Occluder.from_mesh(mesh, resolution)
                _, vox_s = _timed(occluders[resolution].pyramid, device)
            value, seconds = _timed(lobe_visibility, occluders[resolution], p, n, xi, lam, "cones", nside=nside)
            row("cones", {"resolution": resolution, "nside": nside}, value, seconds, vox_s if nside == subsample.DEFAULT_NSIDE else None)
        for count in args.rays:
            value, seconds = _timed(lobe_visibility, occluder, p, n, xi, lam, "rays", rays=count, seed=args.seed + 2)
            row("rays", {"rays": count}, value, seconds)
        for ray_nside in args.shared_nsides:
            lobe_visibility(occluder, p[:2], n[:2], xi, lam, "shared", ray_nside=ray_nside)  # footprints, once per basis
            value, seconds = _timed(lobe_visibility, occluder, p, n, xi, lam, "shared", ray_nside=ray_nside, seed=args.seed + 3)
            row("shared", {"ray_nside": ray_nside, "rays_per_point": 6 * ray_nside**2}, value, seconds)
        skip = occluder.is_unoccluded(p, n)
        default = next(r for r in rows if r["mesh"] == path.stem and r["method"] == "cones"
                       and r["resolution"] == DEFAULT_RESOLUTION and r["nside"] == subsample.DEFAULT_NSIDE)  # fmt: skip
        rays_rows = [r for r in rows if r["mesh"] == path.stem and r["method"] == "rays"]
        equal = _equal_error_time(rays_rows, default["mae"])
        meshes.append({
            "mesh": path.stem, "points": len(p), "lobes": len(xi), "pairs": pairs,
            "traced_fraction": float(traced.float().mean()), "reference_s": ref_s,
            "mean_reference": float(reference[traced].mean()), "default_cones_mae": default["mae"],
            "rays_s_per_mpair_at_equal_error": equal,
            "cones_over_rays_at_equal_error": None if equal is None else default["s_per_mpair"] / equal,
            "unoccluded": skip.unoccluded, "occluded_fraction": skip.occluded_fraction,
        })  # fmt: skip
        if args.view_size > 0:
            views.append(_view_stage(args, path.stem, mesh, occluder, xi, lam, rows, render_cli, Material, ShadedMesh, log))
        if args.texels > 0:
            texel_rows.append(_texel_stage(args, path.stem, mesh, xi, lam, rng, rows, log, parametrize, texel_visibility, adaptive))
    ball = trimesh.creation.icosphere(subdivisions=4)
    convex = Occluder.from_mesh(ball).is_unoccluded(torch.tensor(ball.vertices).float(), torch.tensor(ball.vertex_normals).float())
    binning, binning_s = _timed(culling.binning_table)
    result = {
        "machine": machine(), "load_before": load_before, "load_after": _load_average(),
        "settings": {k: v for k, v in vars(args).items() if k not in ("json", "out")},
        "defaults": {"resolution": DEFAULT_RESOLUTION, "nside": subsample.DEFAULT_NSIDE, "ray_nside": DEFAULT_RAY_NSIDE,
                     "view_step": render_cli.VIEW_STEP, "view_tolerance": render_cli.VIEW_TOLERANCE,
                     "texel_step": adaptive.DEFAULT_STEP, "texel_tolerance": adaptive.DEFAULT_TOLERANCE,
                     "texel_ray_nside": TEXEL_RAY_NSIDE},
        "meshes": meshes, "rows": rows, "views": views, "texels": texel_rows,
        "convex_ball": {"unoccluded": convex.unoccluded, "message": convex.message},
        "binning": binning, "binning_s": binning_s,
    }  # fmt: skip
    markdown = _markdown(result)
    result["table"] = markdown
    out = Path(args.out)
    result["files"] = write_results(out, "visibility", {k: v for k, v in result.items() if k != "table"}, markdown)
    plot_panels(out / "visibility.png", _panels(result), legend="all")
    result["files"].append(str(out / "visibility.png"))
    return result


def _view_stage(args, mesh_name, mesh, occluder, xi, lam, rows, render_cli, Material, ShadedMesh, log) -> dict:
    """Time and error of visibility for one view's surface points (module notes)."""
    import numpy as np
    import torch

    from relight.visibility import lobe_visibility

    camera = _camera(mesh, args.view_size)
    o, d = camera.pixel_rays()
    g = ShadedMesh(mesh, Material()).trace(o.reshape(-1, 3), d.reshape(-1, 3))
    points = torch.tensor(g.position, dtype=torch.float32)
    normals = torch.tensor(g.ns, dtype=torch.float32)
    count = len(points)
    log(f"{mesh_name} view {args.view_size}²: {count} surface points")
    exact, exact_s = _timed(lobe_visibility, occluder, points, normals, xi, lam, "shared", seed=args.seed + 4)

    class _Surface:  # what render.cli.lobe_visibility reads of a Surface
        pass

    surface = _Surface()
    surface.normals = normals
    render_cli._OCCLUDER.clear()
    render_cli._OCCLUDER[id(mesh)] = (mesh, occluder)
    sub, sub_s = _timed(render_cli.lobe_visibility, mesh, g.position, surface, xi, lam, "shared")
    rng = np.random.default_rng(args.seed + 5)
    probe = torch.from_numpy(rng.choice(count, min(args.view_probes, count), replace=False))
    ref = lobe_visibility(occluder, points[probe], normals[probe], xi, lam, "rays", rays=args.reference_rays, seed=args.seed + 6)
    from relight.visibility import culling

    traced = culling.hemisphere_mask(normals[probe], xi, lam)
    all_traced = culling.hemisphere_mask(normals, xi, lam)
    view = {
        "mesh": mesh_name, "size": args.view_size, "points": count, "lobes": len(xi),
        "shared_exact_s": exact_s, "shared_exact_mae": float((exact[probe] - ref)[traced].abs().mean()),
        "render_s": sub_s, "render_mae": float((sub[probe] - ref)[traced].abs().mean()),
        "render_vs_exact_mae": float((sub - exact)[all_traced].abs().mean()),
        "step": render_cli.VIEW_STEP, "tolerance": render_cli.VIEW_TOLERANCE,
        "extrapolated": {},
    }  # fmt: skip
    for r in rows:
        if r["mesh"] == mesh_name and r["method"] in ("rays", "cones"):
            key = f"{r['method']} " + (f"{r['rays']} rays" if r["method"] == "rays" else f"{r['resolution']}³ nside {r['nside']}")
            view["extrapolated"][key] = {"s": r["s_per_point"] * count, "mae": r["mae"]}
    log(f"{mesh_name} view: shared exact {exact_s:.1f} s (MAE {view['shared_exact_mae']:.4f}), as rendered "
        f"{sub_s:.1f} s (MAE {view['render_mae']:.4f}, {view['render_vs_exact_mae']:.4f} vs exact)")  # fmt: skip
    return view


def _texel_stage(args, mesh_name, mesh, xi, lam, rng, rows, log, parametrize, texel_visibility, adaptive) -> dict:
    """Time and error per texel at a 1M-texel density, exact and subsampled (module notes)."""
    import tempfile

    import torch

    from relight.visibility import Occluder, culling, lobe_visibility
    from relight.visibility.shared import DEFAULT_RAY_NSIDE

    (small, atlas, resolution, pos, nrm, atlas_texels), atlas_s = _timed(_texel_patch, mesh, args, rng)
    occluder = Occluder.from_mesh(small)
    points, normals = torch.tensor(pos, dtype=torch.float32), torch.tensor(nrm, dtype=torch.float32)
    count = len(points)
    log(f"{mesh_name} texels: atlas {resolution}² ({atlas_texels} texels, {atlas_s:.1f} s), patch of {count}")

    def compute(index, ray_nside=DEFAULT_RAY_NSIDE):
        index = torch.as_tensor(index, dtype=torch.int64)
        return lobe_visibility(occluder, points[index], normals[index], xi, lam, "shared", seed=int(index[0]), ray_nside=ray_nside)

    probe = torch.from_numpy(rng.choice(count, min(args.texel_probes, count), replace=False))
    ref = lobe_visibility(occluder, points[probe], normals[probe], xi, lam, "rays", rays=args.reference_rays, seed=args.seed + 7)
    traced = culling.hemisphere_mask(normals[probe], xi, lam)
    all_traced = culling.hemisphere_mask(normals, xi, lam)
    exact, exact_s = _timed(compute, torch.arange(count))
    runs = [{"ray_nside": DEFAULT_RAY_NSIDE, "step": 1, "tolerance": None, "s": exact_s, "computed_fraction": 1.0,
             "mae": float((exact[probe] - ref)[traced].abs().mean()), "vs_exact_mae": 0.0}]  # fmt: skip
    for ray_nside in args.texel_nsides:
        lobe_visibility(occluder, points[:2], normals[:2], xi, lam, "shared", ray_nside=ray_nside)  # footprints
        for step in args.steps:
            for tol in args.tolerances:
                (value, stats), seconds = _timed(adaptive.adaptive_visibility, functools.partial(compute, ray_nside=ray_nside),
                                                 points, normals, len(xi), step, tol, args.seed)  # fmt: skip
                runs.append({"ray_nside": ray_nside, "step": step, "tolerance": tol, "s": seconds,
                             "computed_fraction": stats.computed_fraction,
                             "mae": float((value[probe] - ref)[traced].abs().mean()),
                             "vs_exact_mae": float((value - exact)[all_traced].abs().mean())})  # fmt: skip
    for r in runs:
        r["s_per_100k"] = r["s"] / count * 1e5
        r["s_per_1m"] = r["s"] / count * 1e6
        log(f"{mesh_name} texels nside {r['ray_nside']} step {r['step']} tol {r['tolerance']}: {r['s_per_100k']:.1f} s/100k, "
            f"computed {100 * r['computed_fraction']:.0f} %, MAE {r['mae']:.4f} ({r['vs_exact_mae']:.4f} vs exact)")  # fmt: skip
    # The cache: texel_visibility twice on a small atlas of the same mesh.
    tiny, _ = parametrize(small, 64)
    with tempfile.TemporaryDirectory() as folder:
        (ids, _), first_s = _timed(texel_visibility, tiny, xi, lam, cache=folder)
        _, second_s = _timed(texel_visibility, tiny, xi, lam, cache=folder)
    extrapolated = {}
    for r in rows:
        if r["mesh"] == mesh_name and r["method"] in ("rays", "cones"):
            key = f"{r['method']} " + (f"{r['rays']} rays" if r["method"] == "rays" else f"{r['resolution']}³ nside {r['nside']}")
            extrapolated[key] = {"s_per_100k": r["s_per_point"] * 1e5, "mae": r["mae"]}
    return {"mesh": mesh_name, "faces": len(small.faces), "resolution": resolution, "atlas_texels": atlas_texels,
            "atlas_s": atlas_s, "patch": count, "lobes": len(xi), "runs": runs, "extrapolated": extrapolated,
            "cache": {"texels": len(ids), "first_s": first_s, "second_s": second_s}}  # fmt: skip


def _panels(result: dict) -> list:
    """One panel per mesh for views (s per view) and one per mesh for texels (s per 100k)."""
    panels = []
    for view in result["views"]:
        series = {}
        for r in result["rows"]:
            if r["mesh"] != view["mesh"]:
                continue
            x = r["s_per_point"] * view["points"]
            if r["method"] == "rays":
                series.setdefault("rays per lobe (time extrapolated)", []).append((x, r["mae"], str(r["rays"])))
            elif r["method"] == "cones" and r["nside"] == subsample_default():
                series.setdefault("cones (time extrapolated)", []).append((x, r["mae"], f"{r['resolution']}"))
            elif r["method"] == "shared":
                series.setdefault("shared, ray nside (time extrapolated)", []).append((x, r["mae"], str(r["ray_nside"])))
        series[MEASURED] = [(view["render_s"], view["render_mae"], f"step {view['step']}"),
                            (view["shared_exact_s"], view["shared_exact_mae"], "all")]  # fmt: skip
        panels.append((f"seconds per {view['size']}^2 view ({view['points']} points, {view['lobes']} lobes)",
                       f"{view['mesh']}: MAE vs 4096 rays/lobe", series))  # fmt: skip
    for tex in result["texels"]:
        series = {}
        for r in result["rows"]:
            if r["mesh"] != tex["mesh"]:
                continue
            x = r["s_per_point"] * 1e5
            if r["method"] == "rays":
                series.setdefault("rays per lobe (time extrapolated)", []).append((x, r["mae"], str(r["rays"])))
            elif r["method"] == "cones" and r["nside"] == subsample_default():
                series.setdefault("cones (time extrapolated)", []).append((x, r["mae"], f"{r['resolution']}"))
            elif r["method"] == "shared":
                series.setdefault("shared, ray nside (time extrapolated)", []).append((x, r["mae"], str(r["ray_nside"])))
        for ray_nside in sorted({r["ray_nside"] for r in tex["runs"]}):
            series[f"shared nside {ray_nside} on texels, measured (all / step/tol)"] = [
                (r["s_per_100k"], r["mae"], "all" if r["step"] == 1 else f"{r['step']}/{r['tolerance']:g}")
                for r in sorted(tex["runs"], key=lambda r: r["s_per_100k"]) if r["ray_nside"] == ray_nside
            ]  # fmt: skip
        panels.append((f"seconds per 100k texels ({tex['lobes']} lobes)", f"{tex['mesh']}: MAE vs 4096 rays/lobe", series))
    if not panels:  # points only
        series = {}
        for r in result["rows"]:
            series.setdefault(f"{r['mesh']} {r['method']}", []).append((r["s_per_mpair"], r["mae"], ""))
        panels.append(("seconds per million (point, lobe) pairs", "MAE vs 4096 rays", series))
    return panels


MEASURED = "shared (default nside), measured: all points / as rendered"


def subsample_default() -> int:
    from relight.visibility import subsample

    return subsample.DEFAULT_NSIDE


def _setting(r: dict) -> str:
    if r["method"] == "rays":
        return f"{r['rays']} rays"
    if r["method"] == "shared":
        return f"ray nside {r['ray_nside']} ({r['rays_per_point']} rays / point)"
    return f"{r['resolution']}³, nside {r['nside']}"


def _targets(result: dict) -> list[str]:
    """The issue's targets, per mesh, at the defaults (shared ray nside, the render's view
    subsampling, texel_visibility's step and tolerance)."""
    d = result["defaults"]
    lines = ["", "## Targets at the defaults", "",
             f"Shared rays at ray nside {d['ray_nside']}; a view as `relight render` runs it (step {d['view_step']}, "
             f"tolerance {d['view_tolerance']}); texels as `texel_visibility` runs them (ray nside "
             f"{d['texel_ray_nside']}, step {d['texel_step']}, tolerance {d['texel_tolerance']}), 1M texels "
             "extrapolated from the patch.", "",
             "| mesh | MAE, points (≤ 0.05) | view: s (≤ 5) | view: MAE | 1M texels: s (≤ 180) | texels: MAE |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for s in result["meshes"]:
        name = s["mesh"]
        shared = [r for r in result["rows"] if r["mesh"] == name and r["method"] == "shared" and r["ray_nside"] == d["ray_nside"]]
        view = next((v for v in result["views"] if v["mesh"] == name), None)
        tex = next((t for t in result["texels"] if t["mesh"] == name), None)
        run = None if tex is None else next((r for r in tex["runs"] if r["ray_nside"] == d["texel_ray_nside"]
                                             and r["step"] == d["texel_step"] and r["tolerance"] == d["texel_tolerance"]), None)  # fmt: skip
        cells = [f"{shared[0]['mae']:.4f}" if shared else "n/a",
                 f"{view['render_s']:.1f} ({view['points']} points)" if view else "n/a",
                 f"{view['render_mae']:.4f}" if view else "n/a",
                 f"{run['s_per_1m']:.0f}" if run else "n/a", f"{run['mae']:.4f}" if run else "n/a"]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Lobe visibility: per-lobe rays, voxel cones and shared rays",
        "",
        (
            machine_line(m, result["load_after"], result["load_before"]) + " (shared machine: noisy)."
        ),
        (
            f"Settings: {result['settings']}. Defaults: {result['defaults']}. MAE over traced pairs "
            "(lobe ≥ 0.1 % above the horizon) against the reference (4096 rays per pair); time per million "
            "(point, lobe) pairs and per point."
        ),
        "",
        "## Surface points",
        "",
        "| mesh | method | setting | MAE | bias | s / Mpair | ms / point | voxelise s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        vox = "" if r["voxelise_s"] is None else f"{r['voxelise_s']:.2f}"
        lines.append(f"| {r['mesh']} | {r['method']} | {_setting(r)} | {r['mae']:.4f} | {r['bias']:+.4f} | "
                     f"{r['s_per_mpair']:.1f} | {1e3 * r['s_per_point']:.2f} | {vox} |")  # fmt: skip
    lines += ["", "| mesh | pairs | traced | mean V | cones MAE (default) | rays s/Mpair at equal error | cones / rays | skip test |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in result["meshes"]:
        eq = "n/a" if s["rays_s_per_mpair_at_equal_error"] is None else f"{s['rays_s_per_mpair_at_equal_error']:.1f}"
        ratio = "n/a" if s["cones_over_rays_at_equal_error"] is None else f"{s['cones_over_rays_at_equal_error']:.2f}"
        lines.append(
            f"| {s['mesh']} | {s['pairs']} | {100 * s['traced_fraction']:.0f} % | {s['mean_reference']:.3f} | "
            f"{s['default_cones_mae']:.4f} | {eq} | {ratio} | "
            f"{'skip' if s['unoccluded'] else 'needed'} ({100 * s['occluded_fraction']:.1f} % rays occluded) |"
        )
    lines += _targets(result)
    if result["views"]:
        lines += ["", "## One view (as `relight render` sees it)", "",
                  "Shared rays measured on every surface point of the view (\"all\") and as `relight render "
                  "--visibility shared|auto` runs them (subsampled); per-lobe rays and cones: measured time per "
                  "point × the view's points (extrapolated), MAE from the surface points above.", "",
                  "| mesh | view | points | lobes | method | s per view | MAE | MAE vs all points |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for v in result["views"]:
            head = f"| {v['mesh']} | {v['size']}² | {v['points']} | {v['lobes']} |"
            lines.append(f"{head} shared, all points (measured) | {v['shared_exact_s']:.1f} | {v['shared_exact_mae']:.4f} | |")
            lines.append(f"{head} shared, step {v['step']} tol {v['tolerance']} (measured, the render's) | "
                         f"{v['render_s']:.1f} | {v['render_mae']:.4f} | {v['render_vs_exact_mae']:.4f} |")  # fmt: skip
            for key, e in v["extrapolated"].items():
                lines.append(f"{head} {key} (extrapolated) | {e['s']:.0f} | {e['mae']:.4f} | |")
    if result["texels"]:
        lines += ["", "## Texels (a patch at the texel spacing of a 1M-texel atlas)", "",
                  "Times per 100k and per 1M texels are the patch's time scaled linearly (same density). "
                  "\"vs exact\": MAE of the subsampled table against every texel computed at the default ray "
                  f"nside {result['defaults']['ray_nside']} (the cost in error of subsampling plus both runs' noise; "
                  "the MAE against the reference is the cleaner measure).", "",
                  "| mesh | atlas | patch | lobes | ray nside | step | tolerance | computed | s / 100k | s / 1M | MAE | MAE vs exact |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for t in result["texels"]:
            for r in t["runs"]:
                tol = "" if r["tolerance"] is None else f"{r['tolerance']:g}"
                lines.append(f"| {t['mesh']} | {t['resolution']}², {t['faces']} faces | {t['patch']} | {t['lobes']} | "
                             f"{r['ray_nside']} | {r['step']} | {tol} | {100 * r['computed_fraction']:.0f} % | {r['s_per_100k']:.1f} | "
                             f"{r['s_per_1m']:.0f} | {r['mae']:.4f} | {r['vs_exact_mae']:.4f} |")  # fmt: skip
            for key, e in t["extrapolated"].items():
                lines.append(f"| {t['mesh']} | | | {t['lobes']} | {key} (extrapolated) | | | 100 % | {e['s_per_100k']:.0f} | "
                             f"{10 * e['s_per_100k']:.0f} | {e['mae']:.4f} | |")  # fmt: skip
        lines += ["", "Cache (`texel_visibility` twice on a 64² atlas of the same mesh): " + ", ".join(
            f"{t['mesh']} {t['cache']['texels']} texels {t['cache']['first_s']:.2f} s computed, "
            f"{t['cache']['second_s']:.3f} s loaded" for t in result["texels"]) + "."]  # fmt: skip
    lines += ["", f"Convex ball: {result['convex_ball']['message']}.", "",
              "Binning table (thesis vs ours on HEALPix; `relight.visibility.culling` states the rules):", "",
              "| BRDF λ | bins (thesis) | bins (ours, nside) | mean overlapping (thesis) | mean overlapping (ours) | max level (thesis) | max level (ours) |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for b in result["binning"]:
        t = b["thesis"] or {}
        lines.append(f"| {b['brdf_lambda']:g} | {t.get('bins')} | {b['bins']} ({b['bin_nside']}) | {t.get('mean_overlapping')} | "
                     f"{b['mean_overlapping']:.1f} of {b['lighting_lobes']} | {t.get('max_level')} | {b['max_level']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def summarize(result: dict) -> str:
    return result["table"]
