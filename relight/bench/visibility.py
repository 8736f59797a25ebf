"""Lobe visibility, voxel cones against Embree rays: error against run time.

For each mesh of ../shared/data/mesh (bunny and teapot by default), `--points` surface points
(area-uniform, face normals) see the lobes of HEALPix lighting levels 0 .. `--levels`−1 (as the
light fit places them). The reference is `lobe_visibility(method="rays")` with
`--reference-rays` rays per pair. Cones sweep the voxel resolution (at the default sub-cone
nside) and the sub-cone nside (at the default resolution); rays sweep rays per pair. Errors are
the mean absolute difference over the traced pairs (the lobe has ≥ 0.1 % of its energy above the
horizon; culled pairs are 1 in every method), times are per million (point, lobe) pairs of the
full P × K, voxelisation reported apart. The cones/rays ratio is taken at equal error, rays'
time interpolated log-log at the cones' error. Also: the skip test (`Occluder.is_unoccluded`)
per mesh and on a convex ball, and the thesis's binning table on our HEALPix hierarchy.
"""

from __future__ import annotations

import argparse
import itertools
import math
import subprocess
import sys
import time
from pathlib import Path

MESHES = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "mesh"


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--meshes", default="stanford-bunny,teapot", help="mesh stems in ../shared/data/mesh, or paths")
    parser.add_argument("--points", type=int, default=64, help="surface points per mesh (default: %(default)s)")
    parser.add_argument("--levels", type=int, default=3, help="lighting levels 0..N-1 (default: %(default)s)")
    parser.add_argument("--reference-rays", type=int, default=4096)
    parser.add_argument("--resolutions", type=_ints, default=[64, 128, 256], help="voxel resolutions swept")
    parser.add_argument("--nsides", type=_ints, default=[2, 4, 8], help="sub-cone HEALPix nsides swept")
    parser.add_argument("--rays", type=_ints, default=[4, 16, 64, 256], help="rays per pair swept")
    parser.add_argument("--device", default="cpu", help="device for the cones (cpu, cuda)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)


def _mesh_path(name: str) -> Path:
    from relight.errors import UserError

    path = Path(name) if Path(name).suffix else MESHES / f"{name}.obj"
    if not path.is_file():
        raise UserError(f"{path}: no such mesh (bench visibility --meshes)")
    return path


def _load_average() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "unknown"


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


def run(args: argparse.Namespace) -> dict:
    import torch
    import trimesh

    from relight.bench.report import machine, plot_panels, write_results
    from relight.geometry.mesh import load_mesh
    from relight.lighting.fit import level_lobes
    from relight.visibility import Occluder, culling, lobe_visibility, subsample
    from relight.visibility.occluder import DEFAULT_RESOLUTION

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    lobes = [level_lobes(ell) for ell in range(args.levels)]
    xi = torch.cat([a for a, _ in lobes]).float().to(device)
    lam = torch.cat([s for _, s in lobes]).float().to(device)
    load_before = _load_average()
    meshes, rows = [], []
    for name in args.meshes.split(","):
        path = _mesh_path(name)
        mesh = load_mesh(path)
        points, faces = trimesh.sample.sample_surface(mesh, args.points, seed=args.seed)
        p = torch.tensor(points, dtype=torch.float32, device=device)
        n = torch.tensor(mesh.face_normals[faces], dtype=torch.float32, device=device)
        pairs = len(p) * len(xi)
        traced = culling.hemisphere_mask(n, xi, lam)
        print(f"[visibility] {path.stem}: {len(p)} points × {len(xi)} lobes, reference {args.reference_rays} rays",
              file=sys.stderr, flush=True)  # fmt: skip
        occluder = Occluder.from_mesh(mesh, DEFAULT_RESOLUTION)
        reference, ref_s = _timed(
            lobe_visibility, occluder, p, n, xi, lam, "rays", rays=args.reference_rays, seed=args.seed + 1
        )

        def row(method, setting, value, seconds, voxelise_s=None, reference=reference, traced=traced, mesh=path.stem, pairs=pairs):
            e = (value - reference)[traced]
            out = {"mesh": mesh, "method": method, **setting, "mae": float(e.abs().mean()),
                   "bias": float(e.mean()), "s_per_mpair": seconds / pairs * 1e6, "voxelise_s": voxelise_s}  # fmt: skip
            print(f"[visibility] {mesh} {method} {setting}: MAE {out['mae']:.4f} "
                  f"{out['s_per_mpair']:.1f} s/Mpair", file=sys.stderr, flush=True)  # fmt: skip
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
    ball = trimesh.creation.icosphere(subdivisions=4)
    convex = Occluder.from_mesh(ball).is_unoccluded(torch.tensor(ball.vertices).float(), torch.tensor(ball.vertex_normals).float())
    binning, binning_s = _timed(culling.binning_table)
    result = {
        "machine": machine(), "load_before": load_before, "load_after": _load_average(),
        "settings": {k: v for k, v in vars(args).items() if k not in ("json", "out")},
        "defaults": {"resolution": DEFAULT_RESOLUTION, "nside": subsample.DEFAULT_NSIDE},
        "meshes": meshes, "rows": rows,
        "convex_ball": {"unoccluded": convex.unoccluded, "message": convex.message},
        "binning": binning, "binning_s": binning_s,
    }  # fmt: skip
    markdown = _markdown(result)
    result["table"] = markdown
    out = Path(args.out)
    result["files"] = write_results(out, "visibility", {k: v for k, v in result.items() if k != "table"}, markdown)
    series = {}
    for r in rows:
        key = f"{r['mesh']} {r['method']}" + (f" nside {r['nside']}" if r["method"] == "cones" and r["resolution"] == DEFAULT_RESOLUTION else "")
        label = str(r.get("rays", r.get("resolution")))
        series.setdefault(key, []).append((r["s_per_mpair"], r["mae"], label))
    series = {k: v for k, v in series.items() if len(v) > 1 or "rays" in k}
    plot_panels(out / "visibility.png", [("seconds per million (point, lobe) pairs", "MAE vs 4096 rays", series)])
    result["files"].append(str(out / "visibility.png"))
    return result


def _markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Lobe visibility: voxel cones vs Embree rays",
        "",
        (
            f"Machine: {m['cpu']}, {m['cores']} cores, torch threads {m['torch_threads']}, GPU {m['gpu']}. "
            f"Load: `{result['load_before']}` before, `{result['load_after']}` after (shared machine: noisy)."
        ),
        (
            f"Settings: {result['settings']}. Defaults: {result['defaults']}. MAE over traced pairs "
            "(lobe ≥ 0.1 % above the horizon) against the reference; time per million (point, lobe) pairs."
        ),
        "",
        "| mesh | method | setting | MAE | bias | s / Mpair | voxelise s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        setting = f"{r['rays']} rays" if r["method"] == "rays" else f"{r['resolution']}³, nside {r['nside']}"
        vox = "" if r["voxelise_s"] is None else f"{r['voxelise_s']:.2f}"
        lines.append(f"| {r['mesh']} | {r['method']} | {setting} | {r['mae']:.4f} | {r['bias']:+.4f} | {r['s_per_mpair']:.1f} | {vox} |")
    lines += ["", "| mesh | pairs | traced | mean V | cones MAE (default) | target ≤ 0.05 | rays s/Mpair at equal error | cones / rays | skip test |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in result["meshes"]:
        eq = "n/a" if s["rays_s_per_mpair_at_equal_error"] is None else f"{s['rays_s_per_mpair_at_equal_error']:.1f}"
        ratio = "n/a" if s["cones_over_rays_at_equal_error"] is None else f"{s['cones_over_rays_at_equal_error']:.2f}"
        lines.append(
            f"| {s['mesh']} | {s['pairs']} | {100 * s['traced_fraction']:.0f} % | {s['mean_reference']:.3f} | "
            f"{s['default_cones_mae']:.4f} | {'met' if s['default_cones_mae'] <= 0.05 else 'missed'} | {eq} | {ratio} | "
            f"{'skip' if s['unoccluded'] else 'needed'} ({100 * s['occluded_fraction']:.1f} % rays occluded) |"
        )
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
