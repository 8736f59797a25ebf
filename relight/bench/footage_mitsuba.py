"""`relight bench footage --capture CAPTURE [--run RUN]`: the footage bench on a clip rendered
by Mitsuba 3, so that its relit scores include the trained model's error (issue 19).

CAPTURE is a synthetic capture made by `tools/make_capture.py` (its mesh, true materials,
training map and held-out maps in truth/truth.json); RUN a run trained on it (without `--run`,
one is trained into `--work` with train's defaults at `--image-scale`, as `bench inverse`'s
`ours` row). A given RUN is copied into `--work` without its checkpoints, its cache files
linked, so that what relighting adds to a run's cache (per-texel visibility of the new
lights) stays out of RUN.

The clip: `--frames` square frames with the capture's field of view (the pipeline's
intrinsics, the run's camera scaled to the frame, are then the true ones; a run of square
views cannot register a 16:9 clip without `--cameras`) on an orbit that is not the capture's
path (`clip_cameras`: an arc of `--arc`° in azimuth, elevation 20° ± 10° over one sine period,
distance 3.2 against the capture's 3.0), rendered by Mitsuba 3 (`inverse.captures.MitsubaScene`:
the capture's BSDF, direct light) under the capture's training map at `--spp` and under each
held-out map at `--truth-spp` as the truth; masks from the mesh's G-buffer (pixel centres).
Exposure: the object's 99th percentile at 0.9 over the training-map clip. Each held-out map is
scaled to the training map's level (`level_scales`: the truth × s and the map handed to
`relight footage` × s, written as EXR; renders are linear in the light), so that the relit
clip neither clips nor sinks into 8-bit noise. The clip is encoded H.264 CRF 18, 8-bit.
Mitsuba noise: frame 0 rendered once more under each map with another seed (`noise`: the
pair's scores and the estimate of one render against the converged image, `noise_gain_db`).
Renders are cached in `--work/renders/`, one file per map named by `cache_key` of everything
that determines them, so a rerun does not render them again.

Rows: the registration stage of `relight footage` (`pipeline.register_all`: pycolmap against
references rendered from the run's training views, render-and-compare; `register.smooth`), its
poses scored against the true ones (registration rate, rotation and centre errors). From those
poses the relight stage of `relight footage` for every held-out map at once: the per-pixel
renders of `relighting.relight_views` (the reference renderer, `--renderer per-pixel`; the
command's default fast path approximates a run's per-texel visibility, its error against
these renders in experiments/results/footage_visibility.md) and `shade.combine` in `ratio`
and `replace` mode, encoded to 8 bits; the `ratio`
clip under the first map is written as the command would (`--work`/ratio.mp4, unregistered
frames as they are). Scores per registered frame: `inverse.metrics.relit_scores` (PSNR-H)
against the truth × exposure clipped to [0, 1] (what an 8-bit output can reach) over the
G-buffer mask, beside the unrelit `input`; flicker as `footage.pipeline.flicker_terms`, also
of the truth clip (`truth`: what a perfect relight shows, the new light's contrast moving with
the camera). For the diagnosis: `model`, the run's linear render under the new map from the
registered pose against the unclipped truth (the inverse bench's protocol on the clip's views:
no footage, no 8-bit, no ratio), and `model (true pose)` from the true pose on every
`--model-every`-th frame. `targets` judges issue 19's targets. No speed rows (those are
experiments/results/footage.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

DISTANCE = 3.2
ELEVATION = (20.0, 10.0)  # degrees: the clip's elevation, centre ± amplitude over one sine period
AZIMUTH_START = 10.0
LEVEL_PERCENTILE = 99.0
LEVEL_TARGET = 0.9
FPS = 30
NOISE_SEED = 999_983  # added to a map's seed for the second render of frame 0


def clip_cameras(frames: int, size: tuple[int, int], arc_deg: float, fov_deg: float,
                 distance: float = DISTANCE) -> list:
    """The clip's `frames` cameras (`geometry.cameras.Camera`, names `00000.png`, …) looking at
    the origin, +Y up, `fov_deg` across the height: azimuth from `AZIMUTH_START` over `arc_deg`,
    elevation `ELEVATION[0] ± ELEVATION[1]` (one sine period), at `distance`."""
    from relight.geometry.synthetic import look_at

    width, height = size
    focal = 0.5 * height / math.tan(math.radians(fov_deg / 2))
    out = []
    for k in range(frames):
        s = k / max(frames - 1, 1)
        az = math.radians(AZIMUTH_START + arc_deg * s)
        el = math.radians(ELEVATION[0] + ELEVATION[1] * math.sin(2 * math.pi * s))
        centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        out.append(look_at(centre, width=width, height=height, focal=focal, name=f"{k:05d}.png"))
    return out


def separation_deg(cameras_a: list, cameras_b: list) -> float:
    """The smallest angle (degrees, seen from the origin) between a camera centre of `cameras_a`
    and one of `cameras_b`."""
    a = np.stack([c.center / np.linalg.norm(c.center) for c in cameras_a])
    b = np.stack([c.center / np.linalg.norm(c.center) for c in cameras_b])
    return float(np.degrees(np.arccos(np.clip((a @ b.T).max(), -1.0, 1.0))))


def level_scales(levels: list[float]) -> list[float]:
    """The factors levels[0] / level that bring each clip's level to the first's (the training
    map's); `ValueError` for a level that is not positive and finite."""
    if any(not (v > 0 and math.isfinite(v)) for v in levels):
        raise ValueError(f"levels must be positive and finite, got {levels}")
    return [levels[0] / v for v in levels]


def noise_gain_db(spp_a: int, spp_b: int) -> float:
    """How much higher the PSNR of one render at `spp_a` against the converged image is than
    that of a pair of independent renders at `spp_a` and `spp_b` (variance ∝ 1/spp):
    10 log10(1 + spp_a / spp_b)."""
    return 10.0 * math.log10(1.0 + spp_a / spp_b)


def _stats(values: list) -> dict | None:
    values = [v for v in values if v is not None]
    return {"mean": float(np.mean(values)), "median": float(np.median(values)),
            "min": float(np.min(values))} if values else None


def _f(x, spec: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def cache_key(settings: dict) -> str:
    """A short hex digest of `settings` (JSON-able; key order does not matter)."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _file_id(path: Path) -> list:
    stat = path.stat()
    return [str(path.resolve()), stat.st_size, stat.st_mtime_ns]


def render_clip(scene, cameras: list, spp: int, seed: int, path: Path, say) -> dict:
    """The clip under one `captures.MitsubaScene`, cached in `path` (.npz): `images`
    [N, H, W, 3] float32 linear (frame k with seed `seed` + k), `again` (frame 0 once more,
    seed `seed` + `NOISE_SEED`), `seconds` (the renders' time), `spp` (the count Mitsuba used)."""
    from relight.files import atomic_savez

    if path.is_file():
        with np.load(path) as data:
            return {k: data[k] for k in ("images", "again")} | {"seconds": float(data["seconds"]),
                                                                 "spp": int(data["spp"]), "cached": True}
    t = time.perf_counter()
    images = []
    for k, camera in enumerate(cameras):
        images.append(scene.render(camera, spp, seed=seed + k))
        if (k + 1) % 10 == 0:
            say(f"{k + 1}/{len(cameras)} frames")
    again = scene.render(cameras[0], spp, seed=seed + NOISE_SEED)
    out = {"images": np.stack(images), "again": again, "seconds": time.perf_counter() - t, "spp": int(scene.spp)}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, images=out["images"], again=again, seconds=np.asarray(out["seconds"]),
                 spp=np.asarray(out["spp"]))
    return out | {"cached": False}


def _train(capture: Path, info: dict, work: Path, scale: float) -> tuple[Path, dict]:
    from relight import config as cfg
    from relight.bench.inverse import base_overrides
    from relight.inverse.rundir import load_materials
    from relight.inverse.train import TrainConfig, train

    materials = load_materials(capture / "truth" / "materials.safetensors")
    overrides = base_overrides(info, materials.resolution, scale)
    run_dir = work / "trained"
    summary = train(capture, run_dir, cfg.load(TrainConfig, None, overrides), force=True)
    return run_dir, {"trained_here": True, "overrides": overrides, "train_s": summary["time_s"]}


def _copy_run(src: Path, dst: Path) -> None:
    """Run directory `src` copied to `dst` without checkpoints/; the files of its cache/ are
    linked into `dst/cache/`, a folder of its own that keeps what was cached there before."""
    if dst.exists():
        for entry in dst.iterdir():
            if entry.name != "cache":
                shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    shutil.copytree(src, dst, symlinks=True, ignore=shutil.ignore_patterns("checkpoints", "cache"),
                    dirs_exist_ok=True)
    (dst / "cache").mkdir(exist_ok=True)
    for file in sorted((src / "cache").glob("*")) if (src / "cache").is_dir() else []:
        link = dst / "cache" / file.name
        if not (link.exists() or link.is_symlink()):
            link.symlink_to(file.resolve())


def _inputs(args) -> dict:
    """The checked inputs (`UserError`, one line, for a folder that is not a capture, a missing
    map, a run that is not one, a bad number), before any work."""
    from relight.config import parse_size
    from relight.errors import UserError
    from relight.files import read_json, shared_data
    from relight.inverse.rundir import Run

    capture = Path(args.capture)
    info_path = capture / "truth" / "truth.json"
    if not capture.is_dir() or not info_path.is_file():
        raise UserError(f"{capture}: not a capture made by tools/make_capture.py (no truth/truth.json)")
    info = read_json(info_path, "a capture's truth.json")
    for needed in ("mesh.ply", "sparse", "truth/materials.safetensors"):
        if not (capture / needed).exists():
            raise UserError(f"{capture}: not a capture made by tools/make_capture.py ({needed} is missing)")
    if not isinstance(info, dict) or not all(k in info for k in ("train_map", "test_maps", "alphas")):
        raise UserError(f"{info_path}: not a capture's truth.json (train_map, test_maps or alphas missing)")
    width, height = parse_size(args.size or "128x128", "--size")
    if args.frames < 3:
        raise UserError(f"--frames: must be ≥ 3, got {args.frames}")
    for name in ("spp", "truth_spp", "model_every"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')}: must be ≥ 1, got {getattr(args, name)}")
    names = [m for m in args.maps.split(",") if m] if args.maps else list(info["test_maps"])
    if not names:
        raise UserError("--maps: no map named")
    hdri = Path(args.hdri) if args.hdri else shared_data("hdri")
    paths = {m: hdri / f"{m}.hdr" for m in [info["train_map"], *names]}
    for m, p in paths.items():
        if not p.is_file():
            raise UserError(f"{p}: no such HDR map ({m})")
    if args.run:
        Run.load(args.run)  # checks it is a run directory
    return {"capture": capture, "info": info, "size": (width, height), "names": names, "paths": paths}


def render_all(inputs: dict, args, say) -> tuple[list, list, dict, dict]:
    """The clip's cameras, their G-buffer masks, the Mitsuba renders under the training map and
    every held-out map ({map: `render_clip`'s dict}, cached in `--work/renders/`) and the
    noise check of each ({map: pair scores, spp, estimate against the converged image})."""
    from relight.geometry import gbuffer as gb
    from relight.geometry.atlas import AtlasMesh
    from relight.geometry.mesh import load_mesh
    from relight.inverse.captures import MitsubaScene
    from relight.inverse.metrics import relit_scores
    from relight.inverse.rundir import load_materials
    from relight.lighting import envmap

    capture, info, paths = inputs["capture"], inputs["info"], inputs["paths"]
    width, height = inputs["size"]
    materials = load_materials(capture / "truth" / "materials.safetensors")
    mesh = AtlasMesh.from_trimesh(load_mesh(capture / "mesh.ply"), materials.resolution)
    fov = float(info.get("fov_deg", 40.0))
    clip = clip_cameras(args.frames, (width, height), args.arc, fov)
    masks = [g.hit for g in gb.cast(mesh, clip)]
    renders, noise = {}, {}
    for j, m in enumerate(paths):
        spp = args.spp if j == 0 else args.truth_spp
        seed = 1_000_003 * (j + 1)
        settings = {"capture": _file_id(capture / "truth" / "truth.json"), "map": _file_id(paths[m]),
                    "size": [width, height], "frames": args.frames, "arc": args.arc, "fov": fov, "spp": spp,
                    "seed": seed, "noise_seed": NOISE_SEED, "distance": DISTANCE, "elevation": ELEVATION,
                    "azimuth_start": AZIMUTH_START}
        path = Path(args.work) / "renders" / f"{m}_{cache_key(settings)}.npz"
        scene = MitsubaScene(mesh, materials, envmap.read(paths[m]))
        renders[m] = r = render_clip(scene, clip, spp, seed, path, lambda text, m=m: say(f"Mitsuba {m}: {text}"))
        pair = relit_scores(r["images"][0], r["again"], masks[0])
        noise[m] = {"pair": pair, "spp": r["spp"],
                    "est_vs_converged": {k: v + noise_gain_db(r["spp"], r["spp"]) for k, v in pair.items()
                                         if k.startswith("psnr")}}
        say(f"Mitsuba {m}: {r['spp']} spp, {r['seconds']:.0f} s{' (cached)' if r['cached'] else ''}, "
            f"noise pair PSNR-H {pair['psnr_h']:.2f} dB")
    return clip, masks, renders, noise


def run(args) -> dict:
    import torch

    from relight.footage import frames as fio
    from relight.footage import shade
    from relight.footage import register
    from relight.footage.pipeline import Job, flicker_terms, load_light, register_all
    from relight.footage.register import rotation_error_deg
    from relight.geometry.cameras import Camera, read_colmap
    from relight.inverse.metrics import relit_scores
    from relight.inverse.relighting import relight_views
    from relight.inverse.rundir import Run
    from relight.lighting import envmap
    from relight.report import machine, write_results

    torch.set_num_threads(1)
    load_start = os.getloadavg()
    wall = time.perf_counter()
    inputs = _inputs(args)
    capture, info, names, paths = inputs["capture"], inputs["info"], inputs["names"], inputs["paths"]
    width, height = inputs["size"]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    def say(text):
        log.info("bench footage --capture %s: %s (%.0f s)", capture.name, text, time.perf_counter() - wall)

    # the run: given (copied into the work folder), or trained here with train's defaults
    t = time.perf_counter()
    if args.run:
        run_root, run_info = work / "run", {"trained_here": False, "given": Path(args.run).resolve().name}
        _copy_run(Path(args.run), run_root)
    else:
        say("training a run (no --run)")
        run_root, run_info = _train(capture, info, work, args.image_scale)
    run_info["path"] = f"--work/{run_root.name}"  # results name no machine path
    run_info["prepare_s"] = time.perf_counter() - t
    run_dir = Run.load(run_root)
    run_info["visibility"] = run_dir.info.get("visibility", "off")

    clip, masks, renders, noise = render_all(inputs, args, say)
    fov = float(info.get("fov_deg", 40.0))
    train_cams = read_colmap(capture / "sparse")
    separations = [separation_deg([c], train_cams) for c in clip]
    levels = [float(np.percentile(np.concatenate([img[mk] for img, mk in zip(renders[m]["images"], masks)]),
                                  LEVEL_PERCENTILE)) for m in paths]
    scales = dict(zip(paths, level_scales(levels)))
    exposure = LEVEL_TARGET / levels[0]
    light_files = {}
    for m in names:
        light_files[m] = work / f"{m}_scaled.exr"
        envmap.write(light_files[m], (scales[m] * envmap.read(paths[m])).astype(np.float32))
    clip_path = work / "clip.mp4"
    writer = fio.VideoWriter(clip_path, fio.fractions.Fraction(FPS), (height, width))
    for image in renders[info["train_map"]]["images"]:
        writer.write(fio.srgb_encode(exposure * image))
    writer.close()
    clip_s = time.perf_counter() - wall
    say("clip written")

    # 1. registration: the stage `relight footage` runs (pycolmap, render-and-compare, smoothing)
    t = time.perf_counter()
    job = Job(str(run_root), str(clip_path), str(light_files[names[0]]), str(work / "ratio.mp4"))
    reg_work = work / "registration"
    shutil.rmtree(reg_work, ignore_errors=True)  # register_all resumes: never from another clip
    reg_work.mkdir(parents=True)
    source = fio.open_source(clip_path)
    raw = register_all(run_dir, source, reg_work, job)
    poses = register.smooth(raw, job.smooth_sigma)
    poses_s = time.perf_counter() - t
    est = {k: Camera(clip[k].name, width, height, clip[k].K, p.R, p.t) for k, p in enumerate(poses) if p.ok}
    rot_err = [rotation_error_deg(c.R, clip[k].R) for k, c in est.items()]
    centre_err = [float(np.linalg.norm(c.center - clip[k].center)) for k, c in est.items()]
    say(f"registration done: {len(est)}/{args.frames} frames registered")

    # 2. the model alone from the true poses, every --model-every-th frame
    lights = [load_light(str(light_files[m]))[0] for m in names]
    scores = {f"{mode}/{m}": [] for m in names for mode in ("ratio", "replace", "input", "model", "model (true pose)")}
    flick = {f"{mode}/{m}": [] for m in names for mode in ("ratio", "replace", "input", "truth")}
    t = time.perf_counter()
    sampled = list(range(0, args.frames, args.model_every))
    every = [run_dir.light] + lights  # the lobes of step 3 too: one visibility table for both
    for k, rendered in zip(sampled, relight_views(run_dir, [clip[k] for k in sampled], every, quality=args.quality)):
        for j, m in enumerate(names):
            scores[f"model (true pose)/{m}"].append(
                relit_scores(exposure * scales[m] * renders[m]["images"][k], rendered.images[j + 1], masks[k])["psnr_h"])
    true_pose_s = time.perf_counter() - t
    say("true-pose model rows done")

    # 3. ratio / replace / input / model under every map from the registered poses (the
    # relight stage of `relight footage`: `shade.combine` of the per-pixel renders), the ratio
    # under the first map written as the footage command would (unregistered frames as they are)
    t = time.perf_counter()
    views = relight_views(run_dir, [est[k] for k in sorted(est)], every, quality=args.quality)
    writer = fio.VideoWriter(work / "ratio.mp4", source.fps, source.size)
    previous = {}
    plan_s = []
    for k, frame in source.frames():
        frame_codes = fio.srgb_encode(frame)
        if k not in est:
            writer.write(frame_codes)
            previous.clear()  # flicker is taken between consecutive relit frames only
            continue
        rendered = next(views)
        plan_s.append(rendered.plan_s)
        old, coverage = rendered.images[0], rendered.alpha > 0
        for j, m in enumerate(names):
            truth_linear = exposure * scales[m] * renders[m]["images"][k]
            truth = np.minimum(truth_linear, 1.0)
            scores[f"model/{m}"].append(relit_scores(truth_linear, rendered.images[j + 1], masks[k])["psnr_h"])
            for mode in ("ratio", "replace", "input", "truth"):
                if mode == "input":
                    codes = frame_codes
                elif mode == "truth":  # the flicker a perfect relight would have
                    codes = fio.srgb_encode(truth)
                else:
                    relit = shade.combine(frame, old, rendered.images[j + 1], coverage, True,
                                          shade.Options(mode=mode, quality=args.quality))
                    codes = fio.srgb_encode(relit.image)
                    if j == 0 and mode == "ratio":
                        writer.write(codes)
                key = f"{mode}/{m}"
                if mode != "truth":
                    scores[key].append(relit_scores(truth, fio.srgb_decode(codes), masks[k])["psnr_h"])
                current = (frame_codes / 255.0, codes / 255.0, coverage)
                if key in previous:
                    terms = flicker_terms(previous[key], current)
                    if terms is not None:
                        flick[key].append(terms)
                previous[key] = current
        if (k + 1) % 10 == 0:
            say(f"scored {k + 1}/{args.frames} frames")
    writer.close()
    score_s = time.perf_counter() - t

    load_end = os.getloadavg()
    rows = []
    for key in [f"{mode}/{m}" for m in names for mode in ("ratio", "replace", "input", "truth", "model",
                                                           "model (true pose)")]:
        mode, m = key.split("/")
        values = scores.get(key, [])
        f = np.array(flick.get(key, [])).reshape(-1, 3)
        means = [float(f[:, i].mean()) if len(f) else None for i in range(3)]
        rows.append({"mode": mode, "map": m, "frames": len(values) or None, "psnr_h": _stats(values),
                     "psnr_h_per_frame": values, "flicker_input": means[0], "flicker_output": means[1],
                     "flicker_relight": means[2]})
    mitsuba_s = {m: r["seconds"] for m, r in renders.items()}
    result = {
        "renderer": "Mitsuba 3 scalar_rgb (inverse.captures.MitsubaScene)",
        "machine": machine(), "load_start": list(load_start), "load_end": list(load_end),
        "capture": capture.name, "object": info.get("mesh"), "run": run_info,
        "setup": {"work": "--work", "size": [width, height], "frames": args.frames, "arc_deg": args.arc, "distance": DISTANCE,
                  "elevation_deg": list(ELEVATION), "fov_deg": fov, "train_map": info["train_map"], "maps": names,
                  "spp": {m: r["spp"] for m, r in renders.items()}, "map_scales": scales, "exposure": exposure,
                  "quality": args.quality, "separation_from_training_cameras_deg": {
                      q: float(f(separations)) for q, f in (("min", np.min), ("median", np.median), ("max", np.max))},
                  "capture_cameras": {"distance": info.get("camera_distance"), "fov_deg": info.get("fov_deg"),
                                      "views": len(train_cams)},
                  "encoding": "H.264 CRF 18 yuv420p 8-bit", "mitsuba_s": mitsuba_s,
                  "mitsuba_cached": {m: r["cached"] for m, r in renders.items()}, "clip_s": clip_s},
        "noise": noise,
        "registration": {
            "registered": len(est), "frames": args.frames, "rate": len(est) / args.frames,
            "rotation_error_deg": _stats(rot_err) | {"max": float(np.max(rot_err))} if rot_err else None,
            "centre_error": _stats(centre_err) | {"max": float(np.max(centre_err))} if centre_err else None,
            "time_s": poses_s, "raw_registered": sum(p.ok for p in raw),
            "inliers_median": float(np.median([p.inliers for p in raw if p.ok])) if any(p.ok for p in raw) else 0.0,
            "not_registered": [{"frame": k, "reason": p.reason} for k, p in enumerate(poses) if not p.ok],
        },
        "relit": rows,
        "relight_s": score_s, "true_pose_s": true_pose_s,
        "plan_s_per_frame": float(np.median(plan_s)) if plan_s else None,
        "reference": {"inverse_bench_psnr_h": args.reference_psnr},
        "time_s": time.perf_counter() - wall,
    }
    result["targets"] = targets(result)
    markdown = _markdown(result, args)
    result["files"] = write_results(args.out, "footage_mitsuba", result, markdown)
    result["table"] = markdown
    return result


def _mean_of(rows: list[dict], mode: str) -> float | None:
    values = [r["psnr_h"]["mean"] for r in rows if r["mode"] == mode and r["psnr_h"]]
    return float(np.mean(values)) if values else None


def targets(result: dict) -> dict:
    """Issue 19's targets, each {value, target, met}: `ratio`'s relit PSNR-H (mean over the
    maps) within 1 dB of the inverse bench's (when `--reference-psnr` was given), `ratio`'s
    flicker — the frame-to-frame change of output − input — no higher than the input's own
    frame-to-frame change (each map),
    registration of ≥ 95 % of the frames with median rotation error ≤ 0.5°."""
    rows, reg = result["relit"], result["registration"]
    ratio = _mean_of(rows, "ratio")
    reference = result["reference"]["inverse_bench_psnr_h"]
    out = {}
    if reference is not None and ratio is not None:
        out["ratio_psnr_h_within_1db"] = {"value": ratio, "target": f"≥ {reference - 1.0:.2f}",
                                          "met": bool(ratio >= reference - 1.0)}
    # the issue's flicker: the frame-to-frame change of what relighting did (output − input)
    # against the input's own; `ratio` keeps the footage, so that is its target (`replace`
    # draws the render instead, whose change is the new shading's: reported, with the truth's)
    flick = {r["map"]: [r["flicker_relight"], r["flicker_input"]] for r in rows
             if r["mode"] == "ratio" and r["flicker_relight"] is not None}
    out["ratio_flicker_not_above_input"] = {"value": flick, "target": "relight change ≤ input's change",
                                            "met": bool(flick) and all(o <= i for o, i in flick.values())}
    out["registration_rate"] = {"value": reg["rate"], "target": "≥ 0.95", "met": bool(reg["rate"] >= 0.95)}
    median = reg["rotation_error_deg"]["median"] if reg["rotation_error_deg"] else None
    out["rotation_error_median_deg"] = {"value": median, "target": "≤ 0.5",
                                        "met": median is not None and bool(median <= 0.5)}
    return out


def _markdown(result: dict, args) -> str:
    from relight.bench.footage_tables import registration_lines
    from relight.report import machine_line

    s = result["setup"]
    width, height = s["size"]
    la, lb = result["load_start"], result["load_end"]
    spp = s["spp"]
    sep = s["separation_from_training_cameras_deg"]
    cached = all(s["mitsuba_cached"].values())
    lines = [
        "# relight footage: synthetic clip rendered by Mitsuba 3",
        "",
        machine_line(result["machine"], lb, la, threads=1)
        + f" (1 / 5 / 15 min: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} at the start, {lb[0]:.2f} / {lb[1]:.2f} / "
        f"{lb[2]:.2f} at the end; shared machine). Mitsuba on its own thread pool. Total {result['time_s']:.0f} s"
        + (f", the Mitsuba renders read from the cache (rendering them took {sum(s['mitsuba_s'].values()):.0f} s)."
           if cached else f", of which Mitsuba {sum(s['mitsuba_s'].values()):.0f} s."),
        "",
        f"Object: {result['object']} of the capture {result['capture']} (tools/make_capture.py, "
        f"{s['capture_cameras']['views']} training views at distance {s['capture_cameras']['distance']}, "
        f"{s['capture_cameras']['fov_deg']}° field of view, under {s['train_map']}); run "
        + (f"{result['run']['given']} (given; per-texel visibility: {result['run']['visibility']})."
           if not result["run"]["trained_here"] else "trained here with train's defaults and "
           f"{' '.join(result['run']['overrides']) or 'no overrides'}."),
        "",
        f"Clip: {s['frames']} frames of {width}×{height} rendered by Mitsuba 3 (scalar_rgb, the capture's BSDF, "
        f"direct light) on a {s['arc_deg']:.0f}° arc at elevation {s['elevation_deg'][0]:.0f}° ± "
        f"{s['elevation_deg'][1]:.0f}°, distance {s['distance']}, {s['fov_deg']:.0f}° field of view (seen from the object, "
        f"the nearest training camera is {sep['min']:.1f}° / {sep['median']:.1f}° / {sep['max']:.1f}° away at the "
        f"closest / median / farthest frame), "
        f"under the training map {s['train_map']} at {spp[s['train_map']]} spp, exposure {s['exposure']:.3f} "
        f"(99th percentile of the object at 0.9), H.264 CRF 18 8-bit. Truth: the same clip under "
        + ", ".join(f"{m} ({spp[m]} spp, × {s['map_scales'][m]:.3f} to the training map's level)" for m in s["maps"])
        + "; the scaled maps are what `relight footage` is given (fitted by fit-light's defaults). Masks: the mesh's "
        "G-buffer at the pixel centres.",
        "",
        "Mitsuba noise (frame 0 rendered again with another seed; PSNR-H of the pair, and in brackets the estimate "
        "of one render against the converged image): "
        + ", ".join(f"{m} {n['pair']['psnr_h']:.2f} dB ({n['est_vs_converged']['psnr_h']:.1f})"
                    for m, n in result["noise"].items()) + ".",
        "",
        *registration_lines(result["registration"], s["frames"], result["registration"]["time_s"]),
    ]
    reg = result["registration"]
    lines += ["", f"Registered before smoothing: {reg['raw_registered']}/{s['frames']}."]
    lines += [f"Not registered: frame {p['frame']}: {p['reason']}." for p in reg["not_registered"]]
    lines += ["", "## Relit PSNR-H per frame and flicker", "",
              "| mode | map | frames | PSNR-H mean | median | min | flicker input | output | relight change |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in result["relit"]:
        p = r["psnr_h"] or {"mean": None, "median": None, "min": None}
        lines.append(f"| {r['mode']} | {r['map']} | {_f(r['frames'], 'd')} | {_f(p['mean'])} | {_f(p['median'])} | "
                     f"{_f(p['min'])} | {_f(r['flicker_input'], '.4f')} | {_f(r['flicker_output'], '.4f')} | "
                     f"{_f(r['flicker_relight'], '.4f')} |")
    modes = dict.fromkeys(r["mode"] for r in result["relit"] if r["psnr_h"])
    reference = result["reference"]["inverse_bench_psnr_h"]
    lines += ["", "Means over the maps: " + ", ".join(f"{mode} {_f(_mean_of(result['relit'], mode))} dB" for mode in modes)
              + (f"; the inverse bench's relit PSNR-H of this run (its held-out views, same maps): {reference:.2f} dB."
                 if reference is not None else ".")]
    lines += ["", "`input`: the unrelit clip scored against the new light's truth. `ratio`, `replace`, `input`: "
              "8-bit outputs against the truth × exposure clipped to [0, 1], registered frames. `model`: the run's "
              "linear render under the new map from the registered pose against the unclipped truth (the inverse "
              "bench's protocol on the clip's views); `model (true pose)`: the same from the true pose, every "
              f"{args.model_every}th frame. Flicker (sRGB values, inside both frames' coverage, consecutive relit "
              "frames): input = mean |I_t − I_t−1|, output = mean |O_t − O_t−1|, relight change = mean "
              "|(O_t − I_t) − (O_t−1 − I_t−1)|; the camera moves, so most of the first two is motion. `truth`: the "
              "truth clip as 8-bit frames, the flicker a perfect relight would have (the new light's contrast "
              "moving with the camera). The issue's flicker is the relight change against the input's: "
              "what relighting adds from frame to frame, against the footage's own change.", ""]
    lines += ["## Targets (issue 19)", "", "| target | value | wanted | met |", "|---|---|---|---|"]
    for name, t in result["targets"].items():
        value = t["value"]
        if isinstance(value, dict):
            value = "; ".join(f"{k} {_f(o, '.4f')} vs {_f(i, '.4f')}" for k, (o, i) in value.items())
        elif isinstance(value, float):
            value = _f(value, ".3f")
        lines.append(f"| {name} | {value} | {t['target']} | {'yes' if t['met'] else 'no'} |")
    lines += ["", f"Time: registration {result['registration']['time_s']:.0f} s (references rendered from the run's "
              f"training views, then render-and-compare per frame); the relit rows {result['relight_s']:.0f} s "
              f"(`relight_views` under {1 + len(s['maps'])} lights, {_f(result['plan_s_per_frame'])} s a frame to plan, "
              f"median), the true-pose rows {result['true_pose_s']:.0f} s. The ratio clip under {s['maps'][0]}: "
              f"{s['work']}/ratio.mp4.", ""]
    return "\n".join(lines)
