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
Clustered PCA rows (`--cpca`, CLUSTERSxRANK): `onnx_export.compress_clustered`. The Monte
Carlo reference (`monte_carlo`, `--mc-points` random covered pixels × `--mc-spp`) gives each
row's error against the ground truth of the same shading points. `--web`: each compressed
model also in the web viewer in headless Chromium (`web_row`).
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
    parser.add_argument("--cpca", default="64x16,64x24,256x16,256x24",
                        help="clustered PCA sweep, CLUSTERSxRANK,... (default: %(default)s)")
    parser.add_argument("--mc-points", type=int, default=2048,
                        help="covered pixels drawn for the Monte Carlo reference (0: none; default: %(default)s)")
    parser.add_argument("--mc-spp", type=int, default=1024, help="Monte Carlo samples per pixel (default: %(default)s)")
    parser.add_argument("--web", action="store_true",
                        help="also time each compressed model in the web viewer (headless Chromium, WebAssembly)")
    parser.add_argument("--web-max-mb", type=float, default=200.0,
                        help="largest model loaded in the browser (default: %(default)s MB)")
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
    from relight.config import parse_size
    from relight.export import graph, onnx_export, transfer
    from relight.geometry.atlas import parametrize
    from relight.geometry.cameras import Camera
    from relight.inverse.rundir import Run, write_run
    from relight.inverse.synthetic import procedural_materials
    from relight.lighting import fit
    from relight.render.scene import demo_mesh, demo_sky

    torch.set_num_threads(1)
    load_start = os.getloadavg()
    width, height = parse_size(args.size, "--size")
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

    # the Monte Carlo reference at random covered pixels, each probe map at the identity
    mc, mc_s = [], 0.0
    if args.mc_points > 0 and args.mc_spp > 0:
        t = time.perf_counter()
        for name, env, _ in cases[::2]:
            mc.append(monte_carlo(run_dir, camera, view, env, args.mc_points, args.mc_spp, seed=1))
            log.info("monte carlo %s: %d points x %d spp", name, len(mc[-1]["index"]), args.mc_spp)
        mc_s = time.perf_counter() - t

    def mc_errors(outputs) -> tuple[float | None, float | None]:
        """(worst relative RMSE against the Monte Carlo reference over the probes at the
        identity, the reference's own relative standard error there)."""
        if not mc:
            return None, None
        errs, noise = [], []
        for out_image, ref in zip(outputs[::2], mc, strict=True):
            got = np.asarray(out_image, np.float64).reshape(-1, 4)[view.pixels[ref["index"]], :3]
            den = float(np.sqrt((ref["radiance"] ** 2).sum()))
            errs.append(float(np.sqrt(((got - ref["radiance"]) ** 2).sum())) / den)
            noise.append(float(np.sqrt(ref["variance"].sum())) / den)
        return max(errs), max(noise)

    mc_err, mc_noise = mc_errors(references)
    rows = [{"method": "torch eager (shading.relight)", "rank": None, "clusters": None, "fp16": False,
             "frame_s": _median_time(torch_frame, max(5, args.frames // 5), 1), "rel_rmse": 0.0,
             "rel_rmse_mc": mc_err, "bytes": int(sum(tr_bytes(tr) for tr in view.transfers))}]
    configs = [("onnxruntime float32", None, None, False), ("onnxruntime float16 weights", None, None, True)]
    configs += [(f"onnxruntime rank {r}", r, None, False) for r in ranks]
    if ranks:
        configs.append((f"onnxruntime rank {max(ranks)} float16", max(ranks), None, True))
    cpca = [tuple(int(v) for v in c.lower().split("x")) for c in args.cpca.split(",") if c]
    configs += [(f"onnxruntime CPCA {k} clusters × rank {r}", r, k, False) for k, r in cpca]
    if cpca:
        configs.append((f"onnxruntime CPCA {cpca[-1][0]} clusters × rank {cpca[-1][1]} float16", cpca[-1][1],
                        cpca[-1][0], True))
    web_dir = work / "web"
    labels = {}  # clusters → pixel labels (one k-means per cluster count)
    web_ok = args.web and _browser_ready()
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = args.threads
    model_path = work / "bench.onnx"
    for label, rank, clusters, fp16 in configs:
        t = time.perf_counter()
        if rank is None:
            weights = graph.ViewWeights(view.pixels, transfer=T.numpy())
            projection = P.float().numpy()
        elif clusters is not None:
            if clusters not in labels:
                labels[clusters] = onnx_export.cluster_pixels(T, clusters)
            order, lefts, bases, _ = onnx_export.compress_clustered(T, clusters, rank, labels[clusters])
            weights = graph.ViewWeights(view.pixels[order], clusters=[
                (lc.float().numpy(), b.T.float().numpy()) for lc, b in zip(lefts, bases, strict=True)])
            projection = P.float().numpy()
        else:
            left, right_basis, _ = onnx_export.compress(T, rank)
            weights = graph.ViewWeights(view.pixels, left=left.float().numpy(), right=(right_basis.T @ P).float().numpy())
            projection = None
        spec = graph.GraphSpec(he, we, height, width, projection, [weights], fp16)
        saved = graph.save(graph.build(spec), model_path)
        build_s = time.perf_counter() - t
        session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
        errs, outputs = [], []
        for (name, env, Rm), want in zip(cases, references, strict=True):
            got = session.run(None, {"env": env, "rotation": Rm})[0]
            outputs.append(got)
            errs.append(onnx_export.rel_rmse(got, want))
        feeds = {"env": cases[1][1], "rotation": rotation}
        frame_s = _median_time(lambda s=session, f=feeds: s.run(None, f), args.frames, args.warmup)
        row = {"method": label, "rank": rank, "clusters": clusters, "fp16": fp16, "frame_s": frame_s,
               "rel_rmse": max(errs), "rel_rmse_mc": mc_errors(outputs)[0], "bytes": saved["bytes"],
               "compress_build_s": build_s}
        del session, outputs
        if web_ok and rank is not None and saved["bytes"] <= args.web_max_mb * 1e6:
            row.update(web_row(model_path, web_dir, maps, cases, he, we, args, len(basis)))
        rows.append(row)
        log.info("%s: %.2f ms, error %.2e, %.1f MB%s", label, 1e3 * frame_s, max(errs), saved["bytes"] / 1e6,
                 f", browser {row['web_frame_s'] * 1e3:.1f} ms" if "web_frame_s" in row else "")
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
        "monte_carlo": {"points": args.mc_points, "spp": args.mc_spp, "rel_std_error_max": mc_noise,
                        "reference_rel_rmse_torch": mc_err, "time_s": mc_s} if mc else None,
    }
    table = ["| method | frame (ms) | frames/s | rel. RMSE vs torch | rel. RMSE vs Monte Carlo | model (MB) | "
             "browser frame (ms) | browser frames/s |", "|---|---:|---:|---:|---:|---:|---:|---:|"]

    def fmt(value, spec):
        return "—" if value is None else format(value, spec)

    for r in rows:
        web_s = r.get("web_frame_s")
        table.append(f"| {r['method']} | {1e3 * r['frame_s']:.2f} | {1 / r['frame_s']:.1f} | {r['rel_rmse']:.2e} | "
                     f"{fmt(r['rel_rmse_mc'], '.3f')} | {r['bytes'] / 1e6:.1f} | "
                     f"{fmt(None if web_s is None else 1e3 * web_s, '.1f')} | "
                     f"{fmt(None if web_s is None else 1 / web_s, '.1f')} |")
    web_rows = [r for r in rows if "web_frame_s" in r]
    web_note = (f"Browser: the web viewer in headless Chromium ({web_rows[0]['web_user_agent'].split(' ')[-2]}), "
                f"onnxruntime-web WebAssembly, {web_rows[0]['web_threads']} thread, median of {args.frames} frames "
                f"(session.run + tone mapping + drawing) with the light turning; its output against onnxruntime in "
                f"Python ≤ {max(r['web_vs_onnxruntime'] for r in web_rows):.1e} relative RMSE. Models above "
                f"{args.web_max_mb:.0f} MB are not loaded in the browser."
                if web_rows else "Browser rows: not run (`--web`).")
    mc_note = (f"Monte Carlo: `render.reference` (MIS, exact BRDF, shadow rays, the {he}×{we} map piecewise "
               f"constant) at {args.mc_points} random covered pixels, {args.mc_spp} spp, the probes at the identity "
               f"(worst probe); its own relative standard error ≤ {mc_noise:.3f}, so differences below that are "
               f"noise. The torch row's Monte Carlo error is the SG renderer's and the projection's (a map of "
               f"{len(basis)} lobes), which every row inherits. {mc_s:.0f} s."
               if mc else "Monte Carlo reference: not run (`--mc-points 0`).")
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
        *table, "", mc_note, "", web_note, "",
        "CPCA: clustered PCA (Sloan et al. 2003) — k-means of the pixels' transfer rows, a basis of the given rank "
        "per cluster (`--clusters K --rank r` of `relight export`); the per-frame work is ~3·r multiply-adds per "
        "pixel plus Σr·J for the cluster projections, against 3·R for the global rank R.", "",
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
              "onnxruntime CPCA (float32)": [(r["frame_s"], max(r["rel_rmse"], 1e-7), f"{r['clusters']}×{r['rank']}")
                                             for r in rows if r["clusters"] and not r["fp16"]],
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


def monte_carlo(run, camera, view, env: np.ndarray, points: int, spp: int, seed: int = 0) -> dict:
    """The Monte Carlo reference (`render.reference.shade_points`: MIS, exact BRDF, Embree
    shadow rays, the map piecewise constant per pixel) at `points` covered pixels drawn at
    random, with the export's own shading points: the G-buffer's position and interpolated
    normal, the material of the texel under the pixel centre (one GGX α per texel: the run's
    weights must be one-hot). Returns {"index" into view.pixels, "radiance" [n, 3], "variance"
    of the mean [n, 3]} (float64)."""
    import torch

    from relight.render import reference
    from relight.render import scene as sc

    albedo_flat, weights_flat = run.materials.flat()
    gbuffer = run.scene.gbuffers([camera])[0]
    rng = np.random.default_rng(seed)
    index = np.sort(rng.choice(len(view.pixels), size=min(points, len(view.pixels)), replace=False))
    pixel = view.pixels[index]
    texel = gbuffer.texel.reshape(-1)[pixel]
    weights = weights_flat[texel].astype(np.float64)
    if ((weights > 0).sum(-1) > 1).any():
        raise ValueError("monte_carlo: texels mix several basis α (the reference BRDF has one α)")
    mesh = run.scene.mesh.to_trimesh()
    scene = sc.Scene(mesh, sc.Material())
    face = gbuffer.face.reshape(-1)[pixel]
    position = gbuffer.position.reshape(-1, 3)[pixel].astype(np.float64)
    to_eye = camera.center[None] - position
    g = sc.GBuffer(hit=np.ones(len(pixel), bool), position=position, ng=np.asarray(mesh.face_normals)[face],
                   ns=gbuffer.normal.reshape(-1, 3)[pixel].astype(np.float64),
                   view=to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True),
                   albedo=albedo_flat[texel].astype(np.float64), specular=weights.sum(-1),
                   alpha=np.asarray(run.materials.alphas, np.float64)[weights.argmax(-1)])
    sampler = reference.EnvironmentSampler(env.astype(np.float64))
    generator = torch.Generator().manual_seed(seed)
    n = len(pixel)
    total, total_sq = np.zeros((n, 3)), np.zeros((n, 3))
    per_batch = max(1, min(spp, reference.BATCH_SAMPLES // max(n, 1)))
    done = 0
    while done < spp:
        count = min(per_batch, spp - done)
        value = reference.shade_points(scene, g.repeat(count), sampler, generator).numpy().reshape(count, n, 3)
        total += value.sum(0)
        total_sq += (value**2).sum(0)
        done += count
    mean = total / spp
    return {"index": index, "radiance": mean, "variance": np.maximum(total_sq / spp - mean**2, 0.0) / spp}


def _browser_ready() -> bool:
    try:
        from relight.export import web

        web.ort_dist()
        import playwright.sync_api  # noqa: F401
    except (ImportError, Exception) as error:  # UserError, or playwright missing
        log.warning("--web: skipped (%s)", error)
        return False
    if not Path(web.CHROMIUM).is_file():
        log.warning("--web: skipped (no %s)", web.CHROMIUM)
        return False
    return True


def web_row(model_path: Path, folder: Path, maps, cases, he: int, we: int, args, lobes: int) -> dict:
    """The model in the web viewer (headless Chromium, onnxruntime-web WebAssembly, 1 thread):
    the median frame time over `args.frames` after `args.warmup` (the light turning), and the
    page's linear output against onnxruntime in Python at one rotated pose."""
    import json
    import shutil

    import onnxruntime as ort

    from relight.export import web

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    shutil.copyfile(model_path, folder / "relighter.onnx")
    session = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    shape = [int(d) for d in session.get_outputs()[0].shape]
    (folder / "relighter.json").write_text(json.dumps({
        "model": "relighter.onnx", "env_size": [he, we], "outputs": [{"shape": shape}],
        "cameras": [{"name": "view"}], "basis": {"lobes": lobes}, "compression": {}}))
    web.write_viewer(folder, [(name, env) for name, env in maps])
    t = time.perf_counter()
    with web.HeadlessViewer(folder, timeout_s=600) as viewer:
        load_s = time.perf_counter() - t
        got = viewer.render(yaw=37, pitch=17, map=0)
        want = session.run(None, {"env": cases[0][1], "rotation": got["rotation"]})[0][0]
        from relight.export.onnx_export import rel_rmse

        parity = rel_rmse(got["linear"], want)
        timing = viewer.benchmark(frames=args.frames, warmup=args.warmup)
    shutil.rmtree(folder, ignore_errors=True)
    return {"web_frame_s": timing["frameMs"] / 1e3, "web_run_s": timing["runMs"] / 1e3, "web_load_s": load_s,
            "web_vs_onnxruntime": parity, "web_threads": timing["threads"], "web_user_agent": timing["userAgent"]}
