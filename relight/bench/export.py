"""ONNX relighter: onnxruntime frame time vs error, uncompressed, float16 and a rank sweep,
beside the torch relight of the same run.

Scene: the procedural pebble (convex: no visibility) with known procedural materials
(`inverse.synthetic`, two basis α 0.12 / 0.35) on a `--atlas`² atlas, the basis of a light
fitted to the demo sky (`--levels` HEALPix levels), one view at `--size` (960x540).
Probe lights: maps of `../shared/data/hdri` (`--maps`) at the graph's env size, each at the
identity and a rotated pose; the demo sky when the folder is absent.

Rows: torch eager relight (the renderer's `shading.relight` per basis α, plus the map
rotation and projection in torch), onnxruntime float32, float16 weights, and each rank of
`--ranks` (float32, and float16 at the largest rank). Frame time: the median of `--frames`
runs after `--warmup`, onnxruntime with `--threads` intra-op threads (graph optimisations on),
torch with `torch.set_num_threads(--threads)`. Error: relative RMSE over the covered pixels
against the uncompressed torch relight (`transfer.relight_reference`), the worst probe.
The projection's error against fit-light's NNLS fit on the same maps is reported beside.
Left out: the Monte Carlo reference (the renderer's own error is `bench render`'s subject).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default="960x540", help="view WIDTHxHEIGHT (default: %(default)s)")
    parser.add_argument("--env-size", default="64x128", help="graph env HEIGHTxWIDTH (default: %(default)s)")
    parser.add_argument("--levels", type=int, default=3, help="HEALPix lobe levels (default: %(default)s)")
    parser.add_argument("--atlas", type=int, default=256, help="atlas resolution (default: %(default)s)")
    parser.add_argument("--ranks", default="8,32,64,128", help="rank sweep (default: %(default)s)")
    parser.add_argument("--maps", default="noon_grass_1k,studio_small_05_1k,rainforest_trail_1k",
                        help="probe maps of ../shared/data/hdri (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=50, help="timed frames per row (default: %(default)s)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed frames first (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="onnxruntime and torch-eager threads (default: %(default)s; the precompute runs on 1:"
                             " 2 torch threads on 2 shared cores spin-wait under load)")


def _median_time(fn, frames: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run(args: argparse.Namespace) -> dict:
    import onnxruntime as ort
    import torch

    from relight.bench.report import machine, plot_panels, write_results
    from relight.errors import UserError
    from relight.export import graph, onnx_export, transfer
    from relight.geometry.atlas import parametrize
    from relight.geometry.cameras import Camera
    from relight.inverse.rundir import Run, write_run
    from relight.inverse.synthetic import procedural_materials
    from relight.lighting import fit
    from relight.render.scene import demo_mesh, demo_sky

    torch.set_num_threads(1)
    load_start = os.getloadavg()
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise UserError(f"--size: expected WIDTHxHEIGHT, got {args.size!r}") from None
    he, we = onnx_export.parse_env_size(args.env_size)
    ranks = [int(r) for r in args.ranks.split(",") if r]
    out = Path(args.out)
    work = out / ".export_bench_run"

    t = time.perf_counter()
    atlas, _ = parametrize(demo_mesh(4), args.atlas)
    light = fit.fit(torch.from_numpy(demo_sky(128)), levels=args.levels)
    focal = 0.5 * height / math.tan(math.radians(20.0))
    K = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    el, az, distance = math.radians(20.0), math.radians(30.0), 2.6
    centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    camera = Camera("view.png", width, height, K, R, -R @ centre)
    write_run(work, atlas, [camera], light, procedural_materials(atlas))
    run_dir = Run.load(work)
    setup_s = time.perf_counter() - t

    from relight.bench.render import data_dir

    folder = data_dir() / "hdri"
    names = [n for n in args.maps.split(",") if n]
    paths = [folder / f"{n}.hdr" for n in names if (folder / f"{n}.hdr").is_file()]
    maps = onnx_export.probe_maps([str(p) for p in paths] or None, he, we)
    basis = transfer.lobe_basis(run_dir.light)
    P = transfer.projection_operator(basis, he, we)
    t = time.perf_counter()
    view = onnx_export.build_views(run_dir, [camera], basis)[0]
    precompute_s = time.perf_counter() - t
    T = view.packed()
    log.info("precompute %.1f s: %d pixels x %d lobes", precompute_s, len(view.pixels), len(basis))
    rotation = (transfer.rotation_y(37.0) @ np.array([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)],
                                                        [0, math.sin(0.3), math.cos(0.3)]])).astype(np.float32)
    cases = [(name, env, Rm) for name, env in maps for Rm in (np.eye(3, dtype=np.float32), rotation)]
    mus = [P @ transfer.rotate_map(torch.from_numpy(env), torch.from_numpy(Rm.astype(np.float64))).reshape(-1, 3)
           for _, env, Rm in cases]
    references = [transfer.images([view], [transfer.relight_reference(view, mu)]) for mu in mus]

    torch.set_num_threads(args.threads)

    def torch_frame(env=torch.from_numpy(cases[1][1]), Rm=torch.from_numpy(rotation.astype(np.float64))):
        mu = P @ transfer.rotate_map(env, Rm).reshape(-1, 3)
        return transfer.relight_reference(view, mu)

    rows = [{"method": "torch eager (shading.relight)", "rank": None, "fp16": False,
             "frame_s": _median_time(torch_frame, max(5, args.frames // 5), 1), "rel_rmse": 0.0,
             "bytes": int(sum(tr_bytes(tr) for tr in view.transfers))}]
    configs = [("onnxruntime float32", None, False), ("onnxruntime float16 weights", None, True)]
    configs += [(f"onnxruntime rank {r}", r, False) for r in ranks]
    if ranks:
        configs.append((f"onnxruntime rank {max(ranks)} float16", max(ranks), True))
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = args.threads
    model_path = work / "bench.onnx"
    for label, rank, fp16 in configs:
        if rank is None:
            weights = graph.ViewWeights(view.pixels, transfer=T.numpy())
            projection = P.float().numpy()
        else:
            left, right_basis, _ = onnx_export.compress(T, rank)
            weights = graph.ViewWeights(view.pixels, left=left.float().numpy(), right=(right_basis.T @ P).float().numpy())
            projection = None
        spec = graph.GraphSpec(he, we, height, width, projection, [weights], fp16)
        saved = graph.save(graph.build(spec), model_path)
        session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
        errs = []
        for (name, env, Rm), want in zip(cases, references, strict=True):
            got = session.run(None, {"env": env, "rotation": Rm})[0]
            errs.append(onnx_export.rel_rmse(got, want))
        feeds = {"env": cases[1][1], "rotation": rotation}
        frame_s = _median_time(lambda s=session, f=feeds: s.run(None, f), args.frames, args.warmup)
        rows.append({"method": label, "rank": rank, "fp16": fp16, "frame_s": frame_s, "rel_rmse": max(errs),
                     "bytes": saved["bytes"]})
        log.info("%s: %.2f ms, error %.2e, %.1f MB", label, 1e3 * frame_s, max(errs), saved["bytes"] / 1e6)
        del session
    projection = onnx_export.projection_errors(P, basis, maps, [T])
    model_path.unlink(missing_ok=True)
    info = {**machine(), "onnxruntime": ort.__version__, "threads": args.threads,
            "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg())}
    result = {
        "benchmark": "export",
        "machine": info,
        "size": [width, height],
        "covered_pixels": int(len(view.pixels)),
        "env_size": [he, we],
        "lobes": len(basis),
        "levels": basis.levels,
        "basis_alphas": [float(a) for a in run_dir.materials.alphas],
        "maps": [name for name, _ in maps],
        "setup_s": setup_s,
        "precompute_s": precompute_s,
        "rows": rows,
        "projection": projection,
        "frames": args.frames,
    }
    table = ["| method | frame (ms) | frames/s | rel. RMSE vs torch | model (MB) |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        table.append(f"| {r['method']} | {1e3 * r['frame_s']:.2f} | {1 / r['frame_s']:.1f} | {r['rel_rmse']:.2e} | "
                     f"{r['bytes'] / 1e6:.1f} |")
    proj_lines = [f"| {p['map']} | {p['projection_vs_map']['irradiance_rel_err']:.4f} | "
                  f"{p['nnls_vs_map']['irradiance_rel_err']:.4f} | {p['projection_vs_map']['glossy_rel_err_0.1']:.4f} | "
                  f"{p['nnls_vs_map']['glossy_rel_err_0.1']:.4f} | {p['relit_rel_rmse_projection_vs_nnls']:.4f} |"
                  for p in projection["against_nnls"]]
    markdown = "\n".join([
        "# bench export — ONNX relighter: frame time vs error", "",
        f"One view {width}×{height} ({len(view.pixels)} covered pixels) of the procedural pebble with known materials "
        f"(basis α {result['basis_alphas']}), {len(basis)} lobes (HEALPix levels 0–{basis.levels - 1}), env "
        f"{he}×{we}; probes {result['maps']} at identity and a rotated pose (error: worst probe, relative RMSE over "
        f"covered pixels against the uncompressed torch relight). Median of {args.frames} frames after "
        f"{args.warmup} warm-up, {args.threads} threads. Machine: {info['cpu']}, {info['cores']} cores, "
        f"load average {load_start[0]:.2f} → {info['loadavg_end'][0]:.2f}. Precompute {precompute_s:.1f} s.", "",
        *table, "",
        "Projection (graph's linear operator) vs fit-light's NNLS on the same basis (peaks off): mean relative "
        "error against the map", "",
        "| map | irradiance proj. | irradiance NNLS | GGX 0.1 proj. | GGX 0.1 NNLS | relit proj. vs NNLS |",
        "|---|---:|---:|---:|---:|---:|", *proj_lines, "",
    ])
    out.mkdir(parents=True, exist_ok=True)
    series = {"onnxruntime rank sweep (float32)": [(r["frame_s"], max(r["rel_rmse"], 1e-7), str(r["rank"]))
                                                   for r in rows if r["rank"] and not r["fp16"]],
              "onnxruntime uncompressed": [(r["frame_s"], max(r["rel_rmse"], 1e-7), "fp16" if r["fp16"] else "fp32")
                                           for r in rows if r["rank"] is None and "onnx" in r["method"]],
              "torch eager": [(rows[0]["frame_s"], 1e-7, "torch")]}
    plot_panels(out / "export.png", [("frame time (s)", "relative RMSE vs torch relight", series)])
    result["files"] = write_results(out, "export", result, markdown) + [str(out / "export.png")]
    result["table"] = markdown
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    return result


def tr_bytes(transfer) -> int:
    """Bytes the renderer's block transfer holds (values + indices)."""
    blocks = transfer.diffuse + transfer.specular
    return sum(b.values.numel() * b.values.element_size() + b.points.numel() * 8 + b.lobes.numel() * 8 for b in blocks)
