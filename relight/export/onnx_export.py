"""`relight export`: a run directory → `relighter.onnx` + `relighter.json` (DESIGN.md's ONNX
relighter contract). The graph is `relight.export.graph`; what it computes is
`relight.export.transfer`.

Compression, each measured at export on the probe maps (relative RMSE over the covered
pixels' RGB against the uncompressed float64 product T μ, the worst view):
- `rank`: per view, the best rank-R approximation of the stacked channels `[3N, J]` of the
  packed transfer (truncated SVD through the eigenvectors of its J × J Gram, in float64), one
  right basis V_R `[J, R]` per view shared by the channels: T_c ≈ (T_c V_R) V_Rᵀ, and
  V_Rᵀ P is folded into one `[R, He·We]` matrix (the PRT compression of Sloan et al. 2003
  without the clustering). Cost per frame N·R·3 + R·He·We·3 instead of N·J·3 + J·He·We·3.
- `clusters` (with `rank` r): clustered PCA (Sloan et al. 2003) — the pixels of a view are
  clustered by k-means on their transfer rows (`cluster_pixels`) and each cluster k gets its
  own best rank-r basis V_k: T_c(p) ≈ (T_c(p) V_k) V_kᵀ for p in cluster k. Cost per frame
  3·N·r + Σ_k r·J·3 + J·He·We·3; at a given error r is far below the global rank (the
  pixels of one cluster see the light through similar lobes).
- `fp16`: the large weights (transfer or its left factors) stored as float16, cast to
  float32 in the graph.

Errors are relative RMSE over the RGB of the covered pixels (`rel_rmse`; the coverage alpha
is not part of it). Parity: the exported graph is run with onnxruntime (graph optimisations
on) and compared with the renderer's own relight (`transfer.relight_reference`) of the same run under each probe
map, rotated by a non-identity rotation too. All of it lands in `relighter.json`.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from relight.errors import UserError
from relight.export import graph, transfer

log = logging.getLogger(__name__)

PROBE_ROTATION_DEG = 37.0


def parse_env_size(text: str) -> tuple[int, int]:
    """"HExWE" (e.g. 64x128, width = 2 × height, height 4..1024)."""
    try:
        he, we = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--env-size: expected HEIGHTxWIDTH such as 64x128, got {text!r}") from None
    if we != 2 * he or not 4 <= he <= 1024:
        raise UserError(f"--env-size: a lat-long map is 2:1 with height in 4..1024, got {text!r}")
    return he, we


def rel_rmse(estimate, reference, rgba: bool | None = None) -> float:
    """‖estimate − reference‖ / ‖reference‖ (0 when both are 0). Images `[..., 4]` (RGBA, and
    `rgba` not False) are compared on RGB alone: the coverage alpha would inflate ‖reference‖."""
    a, b = np.asarray(estimate, np.float64), np.asarray(reference, np.float64)
    if rgba or (rgba is None and a.shape[-1:] == (4,)):
        a, b = a[..., :3], b[..., :3]
    den = float(np.sqrt((b**2).sum()))
    num = float(np.sqrt(((a - b) ** 2).sum()))
    return num / den if den > 0 else num


def visibility_mode(mode: str, atlas_mesh) -> tuple[str, str | None]:
    """(method, note): "auto" is "off" for a closed convex mesh (nothing occludes), else cones.
    The atlas mesh's seams split vertices; they are merged (positions only) for the test."""
    import trimesh

    if mode not in ("auto", "off", "rays", "cones"):
        raise UserError(f"--visibility: expected auto, off, rays or cones, got {mode!r}")
    if mode == "off":
        return "off", "visibility: off (--visibility off)"
    if mode == "auto":
        mesh = trimesh.Trimesh(atlas_mesh.vertices, atlas_mesh.faces, process=False)
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
        if mesh.is_watertight and mesh.is_convex:
            return "off", "visibility: convex closed mesh, nothing occludes"
        return "cones", None
    return mode, None


def probe_maps(paths: list[str] | None, he: int, we: int) -> list[tuple[str, np.ndarray]]:
    """The maps the errors are measured on, at He × We: the given files, else the procedural
    demo sky (a sun 4e4 × the sky)."""
    from relight.export import envio

    if paths:
        return [(Path(p).stem, envio.resize(envio.read(p), he, we)) for p in paths]
    from relight.render.scene import demo_sky

    return [("demo_sky", envio.resize(demo_sky(4 * he), he, we))]


def compress(T: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Left factor `[3, N, R]` and right basis `[J, R]` (float64) of the best rank-R
    approximation of the stacked `T [3, N, J]`, and the captured energy."""
    J = T.shape[-1]
    rank = min(rank, J)
    T64 = T.double()
    gram = torch.einsum("cnj,cnk->jk", T64, T64)
    values, vectors = torch.linalg.eigh(gram)
    order = torch.argsort(values, descending=True)
    values, vectors = values[order].clamp_min(0.0), vectors[:, order]
    basis = vectors[:, :rank]
    total = float(values.sum())
    captured = float(values[:rank].sum()) / total if total > 0 else 1.0
    return T64 @ basis, basis, {"rank": rank, "energy_captured": captured}


def cluster_pixels(T: torch.Tensor, clusters: int, seed: int = 0, sample: int = 40_000,
                   features: int = 32) -> np.ndarray:
    """Cluster labels `[N]` of one view's pixels for clustered PCA: k-means on the pixels'
    transfer rows, represented by the three channel rows' coefficients in the view's top
    `features` right singular vectors and normalised to unit length (a cluster gathers pixels
    whose rows point the same way, which is what a shared low-rank basis needs); k-means++ on
    at most `sample` pixels drawn with `seed`, then every pixel to its nearest centre."""
    from scipy.cluster.vq import kmeans2

    n, j = T.shape[1], T.shape[2]
    if clusters < 1:
        raise UserError(f"--clusters: must be ≥ 1, got {clusters}")
    _, global_basis, _ = compress(T, min(features, j))
    feats = torch.einsum("cnj,jr->ncr", T.double(), global_basis).reshape(n, -1).numpy()
    feats /= np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-300)
    rng = np.random.default_rng(seed)
    pick = rng.choice(n, size=sample, replace=False) if n > sample else np.arange(n)
    centres, _ = kmeans2(feats[pick], min(clusters, len(pick)), iter=20, minit="++", seed=seed)
    label = np.empty(n, np.int64)
    c2 = (centres**2).sum(1)
    for start in range(0, n, 65536):
        block = feats[start : start + 65536]
        label[start : start + 65536] = np.argmin(c2[None] - 2.0 * block @ centres.T, axis=1)
    return label


def compress_clustered(T: torch.Tensor, clusters: int, rank: int, labels: np.ndarray | None = None,
                       seed: int = 0) -> tuple[np.ndarray, list[torch.Tensor], list[torch.Tensor], dict]:
    """Clustered PCA (Sloan et al. 2003) of one view's `T [3, N, J]`: the pixels clustered by
    `cluster_pixels` (or the given `labels [N]`), each cluster with its own best
    rank-`rank` right basis (`compress` of the cluster's rows, uncentred). Returns
    (`order [N]`: the pixels grouped by cluster, `lefts` `[3, n_k, r]`, `bases` `[J, r]`
    float64 per non-empty cluster in that order, info)."""
    j = T.shape[2]
    label = cluster_pixels(T, clusters, seed) if labels is None else labels
    order, lefts, bases, sizes = [], [], [], []
    energy = total = 0.0
    for c in np.unique(label):
        idx = np.flatnonzero(label == c)
        X = T[:, torch.from_numpy(idx)]
        left, basis, info = compress(X, rank)
        order.append(idx)
        lefts.append(left)
        bases.append(basis)
        sizes.append(len(idx))
        e = float((X.double() ** 2).sum())
        total += e
        energy += info["energy_captured"] * e
    return np.concatenate(order), lefts, bases, {
        "clusters": len(sizes), "rank": int(min(rank, j)), "cluster_size_max": int(max(sizes)),
        "cluster_size_min": int(min(sizes)), "energy_captured": energy / total if total > 0 else 1.0,
        "clustering": "k-means++ of the unit-normalised channel rows in the view's top 32 singular vectors"}


def build_views(run, cameras, basis, visibility: str = "off", quality: str = "default", gbuffers=None) -> list:
    """`transfer.ViewTransfer` of each camera of a loaded run (`gbuffers`: the cameras'
    G-buffers, default cast now or stored)."""
    views = []
    gbuffers = run.scene.gbuffers(cameras) if gbuffers is None else gbuffers
    for k, (camera, gbuffer) in enumerate(zip(cameras, gbuffers, strict=True)):
        log.info("view %d/%d: %s (%d pixels covered)", k + 1, len(cameras), camera.name, int(gbuffer.hit.sum()))
        views.append(transfer.view_transfer(run, camera, gbuffer, basis, visibility, quality))
    return views


def export(run_root: str, sparse: str, out: str, env_size: tuple[int, int] = (64, 128), rank: int | None = None,
           fp16: bool = False, levels: int | None = None, visibility: str = "auto", quality: str = "default",
           probes: list[str] | None = None, regularization: float = transfer.REGULARIZATION,
           nnls_check: bool = True, web: bool = False, clusters: int | None = None) -> dict:
    """Export the run at `run_root` for the cameras of the COLMAP model `sparse` into `out`
    (module notes); `clusters` (with `rank`): clustered PCA, `rank` per cluster
    (`compress_clustered`); `web`: write the static viewer beside it (`relight.export.web`: the
    probe maps and the procedural ones bundled). Returns relighter.json's content."""
    import onnxruntime as ort

    from relight.files import atomic_write_text
    from relight.geometry.cameras import read_colmap
    from relight.inverse.rundir import Run

    start = time.perf_counter()
    he, we = env_size
    if rank is not None and rank < 1:
        raise UserError(f"--rank: must be ≥ 1, got {rank}")
    if clusters is not None and (rank is None or clusters < 1):
        raise UserError(f"--clusters: needs --rank (the rank per cluster) and must be ≥ 1, got {clusters}")
    ort_web = None
    if web:
        from relight.export import web as web_viewer

        ort_web = web_viewer.ort_dist()  # fails before the long precompute when not installed
    run = Run.load(run_root)
    cameras = read_colmap(sparse)
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise UserError(f"{sparse}: the exported cameras must share one image size, got {sorted(sizes)}")
    maps = probe_maps(probes, he, we)
    width, height = sizes.pop()
    basis = transfer.lobe_basis(run.light, levels)
    t = time.perf_counter()
    P = transfer.projection_operator(basis, he, we, regularization)
    projection_s = time.perf_counter() - t
    vis_method, vis_note = visibility_mode(visibility, run.scene.mesh)
    left_out = [] if vis_note is None else [vis_note]
    left_out.append("light: the run light's peak lobes (its training map's sun) are not in the map-independent basis")
    from relight import memory

    gbuffers = list(run.scene.gbuffers(cameras))
    covered = [int(g.hit.sum()) for g in gbuffers]
    memory.check_fits(memory.export_estimate(sum(covered), max(covered, default=0), len(basis),
                                             len(run.materials.alphas)))
    t = time.perf_counter()
    views = build_views(run, cameras, basis, vis_method, quality, gbuffers)
    precompute_s = time.perf_counter() - t
    if views and views[0].report["left_out"]:
        left_out += views[0].report["left_out"]

    rotation = transfer.rotation_y(PROBE_ROTATION_DEG) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(0.3), -np.sin(0.3)], [0.0, np.sin(0.3), np.cos(0.3)]])
    cases = [(name, env, R) for name, env in maps for R in (np.eye(3), rotation)]
    mus = [P @ transfer.rotate_map(torch.from_numpy(env), torch.from_numpy(R)).reshape(-1, 3) for _, env, R in cases]

    weights, compression = [], {"rank": None, "fp16": fp16, "views": []}
    packed = [view.packed() for view in views]
    for view, T in zip(views, packed, strict=True):
        if rank is None:
            weights.append(graph.ViewWeights(view.pixels, transfer=T.numpy()))
            continue
        if clusters is not None:
            order, lefts, bases, info = compress_clustered(T, clusters, rank)
            full = [T[:, torch.from_numpy(order)].double() @ mu.T[..., None] for mu in mus]
            approx = [torch.cat([lc @ (b.T @ mu).T[..., None] for lc, b in zip(lefts, bases, strict=True)], 1)
                      for mu in mus]
            info["rel_rmse"] = max(rel_rmse(a, f) for a, f in zip(approx, full, strict=True))
            compression["views"].append(info)
            weights.append(graph.ViewWeights(view.pixels[order], clusters=[
                (lc.float().numpy(), b.T.float().numpy()) for lc, b in zip(lefts, bases, strict=True)]))
            continue
        left, right, info = compress(T, rank)
        full = [T.double() @ mu.T[..., None] for mu in mus]
        approx = [left @ (right.T @ mu).T[..., None] for mu in mus]
        info["rel_rmse"] = max(rel_rmse(a, f) for a, f in zip(approx, full, strict=True))
        compression["views"].append(info)
        weights.append(graph.ViewWeights(view.pixels, left=left.float().numpy(), right=(right.T @ P).float().numpy()))
    if rank is not None:
        compression["rank"] = rank
        compression["clusters"] = clusters
        compression["rank_rel_rmse_max"] = max(v["rel_rmse"] for v in compression["views"])

    meta = {"relight_version": __import__("relight").__version__, "opset": graph.OPSET}
    spec = graph.GraphSpec(he, we, height, width, P.float().numpy() if rank is None or clusters else None, weights, fp16,
                           doc="relight relighter: env [He,We,3] linear lat-long, rotation [3,3] -> rgba [V,H,W,4]",
                           metadata=meta)
    from relight.files import make_dir

    out = make_dir(out)
    model_path = out / "relighter.onnx"
    t = time.perf_counter()
    saved = graph.save(graph.build(spec), model_path)
    build_s = time.perf_counter() - t
    if web and saved["external_data"]:
        raise UserError(f"--web: {model_path} is {saved['bytes'] / 1e9:.1f} GB with its weights in a sidecar file, "
                        "which the browser viewer cannot load; export with --rank or --fp16")

    # parity: onnxruntime against the renderer's own relight of the same run
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
    parity, frame_times = [], []
    for (name, env, R), mu in zip(cases, mus, strict=True):
        t = time.perf_counter()
        got = session.run(None, {graph.INPUT_ENV: env.astype(np.float32), graph.INPUT_ROTATION: R.astype(np.float32)})[0]
        frame_times.append(time.perf_counter() - t)
        want = transfer.images(views, [transfer.relight_reference(view, mu) for view in views])
        parity.append({"map": name, "rotation": "identity" if np.allclose(R, np.eye(3)) else f"{PROBE_ROTATION_DEG}° about +Y, 0.3 rad about +X",
                       "rel_rmse": rel_rmse(got, want), "alpha_exact": bool(np.array_equal(got[..., 3], want[..., 3]))})
    if fp16 and rank is None:
        compression["note"] = "fp16: transfer stored as float16, float32 arithmetic"
    elif fp16:
        compression["note"] = "fp16: left factors stored as float16, float32 arithmetic"

    projection = projection_errors(P, basis, maps, packed) if nnls_check else None
    viewer = None
    if web:
        viewer = web_viewer.write_viewer(out, maps + web_viewer.procedural_maps(he, we), ort_web)
    info = {
        "format": "relight ONNX relighter",
        "model": model_path.name,
        "opset": graph.OPSET,
        "bytes": saved["bytes"],
        "external_data": saved["external_data"],
        "inputs": [
            {"name": graph.INPUT_ENV, "shape": [he, we, 3], "dtype": "float32",
             "units": "linear radiance (the units of the map), RGB",
             "mapping": "lat-long (Mitsuba 3 envmap): u = atan2(d.x, -d.z)/2pi mod 1 across the width from the left, "
                        "v = acos(d.y)/pi down from the top; pixel centres at ((j+0.5)/We, (i+0.5)/He); +Y up"},
            {"name": graph.INPUT_ROTATION, "shape": [3, 3], "dtype": "float32",
             "units": "rotation of the lighting: the graph lights with L'(w) = L(R^T w); identity = as given"},
        ],
        "outputs": [{"name": graph.OUTPUT, "shape": [len(views), height, width, 4], "dtype": "float32",
                     "units": "linear radiance RGB in the map's units; alpha = coverage of the pixel centre (0 or 1)",
                     "order": "cameras in the order below"}],
        "env_size": [he, we],
        "cameras": [{"name": c.name, "width": c.width, "height": c.height, "K": c.K.tolist(), "R": c.R.tolist(),
                     "t": c.t.tolist(), "convention": "COLMAP world-to-camera, OpenCV axes"} for c in cameras],
        "covered_pixels": [int(len(v.pixels)) for v in views],
        "basis": basis.to_dict(),
        "projection": {"method": "fit-light objective (blurred L2 + spectral term) without non-negativity, as one linear operator",
                       "regularization": regularization, "time_s": projection_s, **(projection or {})},
        "materials": {"basis_alphas": [float(a) for a in run.materials.alphas],
                      "lookup": "texel under the pixel centre (nearest)"},
        "visibility": vis_method,
        "quality": quality,
        "compression": compression,
        "parity": parity,
        "parity_rel_rmse_max": max(p["rel_rmse"] for p in parity),
        "onnxruntime": {"version": ort.__version__, "frame_s_first_calls": frame_times,
                        "graph_optimization": "ORT_ENABLE_ALL"},
        "web": viewer,
        "left_out": left_out,
        "time_s": {"precompute": precompute_s, "build": build_s, "total": time.perf_counter() - start},
        "run": str(run_root),
    }
    atomic_write_text(out / "relighter.json", json.dumps(info, indent=2, allow_nan=False) + "\n")
    return info


def projection_errors(P, basis, maps, packed) -> dict:
    """The linear projection against `fit-light`'s NNLS fit on the same basis (`fit.fit` with
    the basis's levels and c, peaks off so the lobes are the same): both lights' errors
    against the map (`fit.errors`: relative L2, irradiance, GGX-prefiltered), and the relit
    views' relative RMSE between the two lights."""
    from relight.lighting import fit

    rows = []
    for name, env in maps:
        image = torch.from_numpy(env)
        mu = P @ image.reshape(-1, 3).double()
        nnls = fit.fit(image, levels=basis.levels, c=basis.c, peaks="off")
        projected = fit.Light(basis.axes, basis.sharpness, mu)
        reference = fit.metric_grid(image)
        gh, gw = reference.shape[:2]
        e_proj = fit.errors(reference, fit.render(projected, gh, gw))
        e_nnls = fit.errors(reference, fit.render(nnls, gh, gw))
        relit_p = [T.double() @ mu.T[..., None] for T in packed]
        relit_n = [T.double() @ nnls.amplitudes.T[..., None] for T in packed]
        rows.append({
            "map": name,
            "projection_vs_map": e_proj,
            "nnls_vs_map": e_nnls,
            "relit_rel_rmse_projection_vs_nnls": rel_rmse(torch.cat(relit_p, 1), torch.cat(relit_n, 1)),
            "negative_amplitude_fraction": float((mu < 0).double().mean()),
        })
    return {"against_nnls": rows,
            "relit_rel_rmse_vs_nnls_max": max(r["relit_rel_rmse_projection_vs_nnls"] for r in rows)}
