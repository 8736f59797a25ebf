"""`relight footage` on a synthetic clip: registration, relit PSNR-H of `ratio` and `replace`,
flicker, frames/s without Ray and with 1 and 2 Ray workers, in one run.

Scene: the procedural pebble (`inverse.synthetic` materials, `--patches` patches on a
`--atlas`² atlas, basis α 0.12 / 0.35) as a run made from known materials, its training
cameras an orbit of 16 views (elevations 30° / −5°, distance 2.5). The clip: `--frames`
frames at `--size` on another path (an arc of `--arc`° at elevation 12° ± 4°, distance 2.6; 40° vertical field of view),
rendered by the project's SG renderer under the capture light (the demo sky, a soft sun) at
an exposure that puts the object's 99th percentile at 0.9,
encoded H.264 8-bit (CRF 18) as a camera would give it; the truth is the same clip under
`--maps` (HDR maps of ../shared/data/hdri, the demo sky turned by 120° when absent).

Rows: `relight footage` end to end (pycolmap registration, ratio, first map); then the
registered poses drive `ratio` and `replace` under every map (the same functions:
`footage.fast`'s renderer for all lights, built once, and `footage.shade`), scored per frame with
`inverse.metrics.relit_scores` (Stanford-ORB's scale-aligned PSNR-H; the truth clipped to
[0, 1] as an 8-bit output must be) over the object's mask, beside the unrelit input; flicker
as `footage.pipeline` defines it; pose error against the true poses; frames/s of
`--speed-frames` frames with known poses without Ray, with 1 and with 2 Ray workers.
The renderer is the truth here, so the scores measure the footage path — registration, the
ratio's floors, 8-bit and H.264 — not the SG model's error; `--capture CAPTURE [--run RUN]`
makes the clip and its truth with Mitsuba 3 from a capture of tools/make_capture.py instead
(`bench.footage_mitsuba`, results in footage_mitsuba.{md,json}).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SG_SIZE = "256x144"
SG_MAPS = "noon_grass_1k,studio_small_05_1k"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default=None,
                        help=f"clip WIDTHxHEIGHT (default: {SG_SIZE}; with --capture 128x128, square as its views)")
    parser.add_argument("--frames", type=int, default=60, help="clip frames (default: %(default)s)")
    parser.add_argument("--arc", type=float, default=120.0, help="degrees of azimuth the clip covers (default: %(default)s)")
    parser.add_argument("--atlas", type=int, default=128, help="atlas resolution (default: %(default)s)")
    parser.add_argument("--patches", type=int, default=200, help="material patches (default: %(default)s)")
    parser.add_argument("--levels", type=int, default=2, help="HEALPix levels of the lights (default: %(default)s)")
    parser.add_argument("--maps", default=None,
                        help=f"new lights (default: {SG_MAPS}; with --capture the capture's held-out maps)")
    parser.add_argument("--quality", default="default", help="SG renderer preset for relighting (default: %(default)s)")
    parser.add_argument("--speed-frames", type=int, default=8, help="frames of the speed rows (default: %(default)s)")
    mitsuba = parser.add_argument_group("Mitsuba 3 clip (relight.bench.footage_mitsuba)")
    mitsuba.add_argument("--capture", default=None,
                         help="a capture made by tools/make_capture.py: the clip and its truth are Mitsuba 3 renders "
                              "of its object; results go to footage_mitsuba.{md,json}")
    mitsuba.add_argument("--run", default=None,
                         help="a run trained on --capture, copied into --work (default: train one there with train's defaults)")
    mitsuba.add_argument("--work", default="runs/bench_footage",
                         help="with --capture: the Mitsuba renders (cached), the clip, the run copied or trained (default: %(default)s)")
    mitsuba.add_argument("--image-scale", type=float, default=0.5,
                         help="with --capture and no --run: the training scale (default: %(default)s)")
    mitsuba.add_argument("--spp", type=int, default=128, help="with --capture: spp of the clip (default: %(default)s)")
    mitsuba.add_argument("--truth-spp", type=int, default=256,
                         help="with --capture: spp of the held-out maps' truth (default: %(default)s)")
    mitsuba.add_argument("--hdri", default=None, help="with --capture: folder of its maps (default: the shared data's hdri/)")
    mitsuba.add_argument("--model-every", type=int, default=4,
                         help="with --capture: the `model (true pose)` row's frame step (default: %(default)s)")
    mitsuba.add_argument("--reference-psnr", type=float, default=None,
                         help="with --capture: the inverse bench's relit PSNR-H of the run, quoted beside the means")


def _look_at(name, centre, width, height, fov_deg=40.0):
    """A pinhole camera at `centre` looking at the origin, +Y up, `fov_deg` across the height."""
    from relight.geometry.cameras import Camera

    focal = 0.5 * height / math.tan(math.radians(fov_deg / 2))
    K = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return Camera(name, width, height, K, R, -R @ centre)


def _spherical(az_deg, el_deg, distance):
    az, el = math.radians(az_deg), math.radians(el_deg)
    return distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])


def _lights(names, levels):
    import torch

    from relight.bench.render import data_dir
    from relight.lighting import envmap, fit
    from relight.render.scene import demo_sky

    out = []
    folder = data_dir() / "hdri"
    for name in names:
        path = folder / f"{name}.hdr"
        if path.is_file():
            image = torch.from_numpy(envmap.read(path))
            factor = max(1, image.shape[0] // 64)
            image = envmap.downsample(image, factor) if factor > 1 else image
            out.append((name, fit.fit(image.double(), levels=levels)))
    if not out:
        sky = demo_sky(64, sun_azimuth_deg=180.0, sun_elevation_deg=50.0)
        out = [("demo_sky_turned", fit.fit(torch.from_numpy(sky), levels=levels))]
    return out


def _f(x, spec=".2f"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _stats(values):
    values = [v for v in values if v is not None]
    return {"mean": float(np.mean(values)), "median": float(np.median(values)), "min": float(np.min(values))} if values else None


def run(args: argparse.Namespace) -> dict:
    import torch

    from relight.bench.footage_tables import registration_lines
    from relight.bench.report import machine, write_results
    from relight.config import parse_size
    from relight.errors import UserError
    from relight.footage import frames as fio
    from relight.footage import shade
    from relight.footage.pipeline import Job, flicker_terms, footage
    from relight.footage.register import rotation_error_deg
    from relight.geometry.atlas import parametrize
    from relight.geometry.cameras import write_colmap
    from relight.inverse import synthetic
    from relight.inverse.metrics import relit_scores
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run, write_run
    from relight.lighting import fit
    from relight.render.scene import demo_sky

    if getattr(args, "capture", None):
        from relight.bench import footage_mitsuba

        return footage_mitsuba.run(args)
    torch.set_num_threads(1)
    load_start = os.getloadavg()
    width, height = parse_size(args.size or SG_SIZE, "--size")
    if args.frames < 3 or args.speed_frames < 1:
        raise UserError("--frames must be ≥ 3 and --speed-frames ≥ 1")
    wall = time.perf_counter()
    tmp = tempfile.TemporaryDirectory(prefix="relight-bench-footage-")
    work = Path(tmp.name)

    import trimesh

    t = time.perf_counter()
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = parametrize(mesh, args.atlas)
    materials = synthetic.procedural_materials(am, seed=3, patches=args.patches, alphas=(0.12, 0.35), variation=0.4)
    capture = fit.fit(torch.from_numpy(demo_sky(64, sun_radiance=3.0, sun_radius_deg=8.0)), levels=args.levels)
    train = [_look_at(f"v{i:02d}.png", _spherical(360.0 * i / 16, 30.0 if i % 2 else -5.0, 2.5), width, height)
             for i in range(16)]
    write_run(work / "run", am, train, capture, materials)
    run_dir = Run.load(work / "run")
    maps = _lights([m for m in (args.maps or SG_MAPS).split(",") if m], args.levels)
    clip = [_look_at(f"{k:05d}.png", _spherical(10.0 + args.arc * k / (args.frames - 1),
                                                12.0 + 4.0 * math.sin(2 * math.pi * k / (args.frames - 1)), 2.6),
                     width, height) for k in range(args.frames)]
    views = synthetic.render_views(am, materials, [capture] + [lt for _, lt in maps], clip, args.quality)
    # exposure: the object's 99th percentile at 0.9; each new map scaled to the capture light's
    # level (renders are linear in the light), so that neither clips nor sinks into 8-bit noise
    level = [float(np.percentile(np.concatenate([v[0][j][v[1]] for v in views]), 99)) for j in range(1 + len(maps))]
    exposure = 0.9 / level[0]
    for j, (name, light) in enumerate(maps, start=1):
        scale = level[0] / level[j]
        light.amplitudes = light.amplitudes * scale
        fit.save(work / f"{name}.json", light)
        for v in views:
            v[0][j] = v[0][j] * np.float32(scale)
    truth_s = time.perf_counter() - t
    writer = fio.VideoWriter(work / "clip.mp4", fio.fractions.Fraction(30), (height, width))
    for images, _ in views:
        writer.write(fio.srgb_encode(exposure * images[0]))
    writer.close()
    log.info("footage bench: scene, truth and clip in %.1f s", truth_s)

    # 1. end to end: registration + ratio under the first map
    first = maps[0][0]
    e2e = footage(Job(str(work / "run"), str(work / "clip.mp4"), str(work / f"{first}.json"),
                      str(work / "ratio.mp4"), options=shade.Options(quality=args.quality)))
    registered = {d["frame"]: d for d in e2e["poses_detail"] if "R" in d}
    rot_err = [rotation_error_deg(np.array(d["R"]), clip[k].R) for k, d in registered.items()]
    centre_err = [float(np.linalg.norm(-np.array(d["R"]).T @ np.array(d["t"]) - clip[k].center))
                  for k, d in registered.items()]
    from relight.geometry.cameras import Camera

    est = {k: Camera(clip[k].name, width, height, clip[k].K, np.array(d["R"]), np.array(d["t"]))
           for k, d in registered.items()}
    write_colmap(list(est.values()), work / "registered")

    # 2. ratio and replace under every map from the registered poses; the unrelit input beside
    source = fio.open_source(work / "clip.mp4")
    scores = {f"{mode}/{name}": [] for name, _ in maps for mode in ("ratio", "replace", "input")}
    flick = {key: [] for key in scores}
    previous = {}
    plan_times, fast_times = [], []
    from relight.footage.fast import FrameRenderer

    t0 = time.perf_counter()
    renderer = FrameRenderer(run_dir, [run_dir.light] + [lt for _, lt in maps], args.quality)
    fast_build_s = time.perf_counter() - t0
    for k, frame in source.frames():
        truth_images, mask = views[k]
        if k not in est:
            previous.clear()
            continue
        if len(plan_times) < 2:  # the per-pixel path, for the speed line
            t0 = time.perf_counter()
            render_run(run_dir, [est[k]], [run_dir.light] + [lt for _, lt in maps], quality=args.quality)
            plan_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        images, alpha = renderer.render(est[k])
        fast_times.append(time.perf_counter() - t0)
        old = images[0]
        coverage = alpha > 0
        for j, (name, _) in enumerate(maps):
            truth = np.minimum(exposure * truth_images[j + 1], 1.0)
            for mode in ("ratio", "replace", "input"):
                if mode == "input":
                    image = fio.srgb_encode(frame)
                else:
                    relit = shade.combine(frame, old, images[j + 1], coverage, True,
                                          shade.Options(mode=mode, quality=args.quality))
                    image = fio.srgb_encode(relit.image)
                key = f"{mode}/{name}"
                scores[key].append(relit_scores(truth, fio.srgb_decode(image), mask)["psnr_h"])
                current = (fio.srgb_encode(frame) / 255.0, image / 255.0, coverage)
                if key in previous:
                    terms = flicker_terms(previous[key], current)
                    if terms is not None:
                        flick[key].append(terms)
                previous[key] = current

    # 3. speed: known poses, the first frames, without Ray and with 1 / 2 Ray workers
    write_colmap(clip, work / "true_cameras")
    speed_dir = work / "speed_frames"
    for k, frame in source.frames():
        if k >= args.speed_frames:
            break
        fio.write_frame(speed_dir / f"{k:05d}.png", fio.srgb_encode(frame))
    speed = {}
    try:
        import ray  # noqa: F401

        engines = [("no Ray, 1 process", None, 1), ("Ray, 1 worker", "auto", 1), ("Ray, 2 workers", "auto", 2)]
    except ImportError:
        engines = [("no Ray, 1 process", None, 1), ("2 local processes", None, 2)]
    for label, ray_address, workers in engines:
        if ray_address is not None:
            import ray

            if ray.is_initialized():
                ray.shutdown()
        result = footage(Job(str(work / "run"), str(speed_dir), str(work / f"{first}.json"),
                             str(work / f"speed_{workers}_{ray_address}"), str(work / "true_cameras"),
                             shade.Options(quality=args.quality), workers, ray_address))
        speed[label] = {"relight_s": result["relight_s"], "frames_per_s": result["relight_frames_per_s"],
                        "time_s": result["time_s"]}

    load_end = os.getloadavg()
    rows = []
    for key in scores:
        mode, name = key.split("/")
        f = np.array(flick[key]).reshape(-1, 3)
        means = [float(f[:, i].mean()) if len(f) else None for i in range(3)]
        rows.append({"mode": mode, "map": name, "psnr_h": _stats(scores[key]), "flicker_input": means[0],
                     "flicker_output": means[1], "flicker_relight": means[2]})
    result = {
        "machine": machine(), "load_start": load_start, "load_end": load_end,
        "setup": {"size": [width, height], "frames": args.frames, "arc_deg": args.arc, "atlas": args.atlas,
                  "patches": args.patches, "light_levels": args.levels, "light_lobes": len(capture),
                  "maps": [m for m, _ in maps], "quality": args.quality, "exposure": exposure,
                  "encoding": "H.264 CRF 18 yuv420p 8-bit", "truth_and_clip_s": truth_s},
        "registration": {
            "registered": len(registered), "frames": args.frames, "rate": len(registered) / args.frames,
            "rotation_error_deg": _stats(rot_err) | {"max": float(np.max(rot_err))} if rot_err else None,
            "centre_error": _stats(centre_err) | {"max": float(np.max(centre_err))} if centre_err else None,
            "poses_s": e2e["poses_s"], "inliers_median": e2e["inliers_median"],
            "raw_registered": e2e["registered"], "not_registered": e2e["passed_through"],
        },
        "end_to_end": {k: e2e[k] for k in ("frames_relit", "frames_passed_through", "time_s", "poses_s", "relight_s",
                                           "output_s", "frames_per_s", "relight_frames_per_s", "flicker_input",
                                           "flicker_output", "flicker_relight")},
        "relit": rows,
        "render_plan_s_per_frame": float(np.median(plan_times)) if plan_times else None,
        "fast_render_s_per_frame": float(np.median(fast_times)) if fast_times else None,
        "fast_build_s": fast_build_s,
        "speed": speed,
        "time_s": time.perf_counter() - wall,
    }
    lines = [
        "# relight footage: synthetic clip",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores, 1 torch thread; load average "
        f"{load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end (shared machine). Total {result['time_s']:.0f} s.",
        "",
        f"Clip: {args.frames} frames of {width}×{height} on a {args.arc:.0f}° arc (not the training orbit), the SG "
        f"renderer's images of a known-material run ({args.atlas}² atlas, {args.patches} patches, lights of "
        f"{len(capture)} lobes; new maps scaled to the capture light's level), exposure {exposure:.3f} (99th percentile at 0.9), H.264 CRF 18 8-bit. Truth: the same clip under each map. "
        "The renderer is the truth, so these scores measure the footage path (registration, the ratio's floor and "
        "clamp, soft edges, 8-bit, H.264), not the SG model's error (Mitsuba 3 clips were left out for time).",
        "",
        *registration_lines(result["registration"], args.frames, result["registration"]["poses_s"]),
    ]
    lines += ["", f"Registered before smoothing: {e2e['registered']}/{args.frames}."]
    lines += [f"Not registered: frame {p['frame']}: {p['reason']}." for p in e2e["passed_through"]]
    lines += ["", "## Relit PSNR-H per frame (registered frames) and flicker", "",
              "| mode | map | PSNR-H mean | median | min | flicker input | output | relight change |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = r["psnr_h"] or {"mean": None, "median": None, "min": None}
        lines.append(f"| {r['mode']} | {r['map']} | {_f(p['mean'])} | {_f(p['median'])} | {_f(p['min'])} | "
                     f"{_f(r['flicker_input'], '.4f')} | {_f(r['flicker_output'], '.4f')} | "
                     f"{_f(r['flicker_relight'], '.4f')} |")
    e = result["end_to_end"]
    lines += ["", "`input` is the unrelit clip scored against the new light's truth (what relighting starts from).",
              "Flicker (sRGB values, inside both frames' coverage): input = mean |I_t − I_t−1|, output = mean "
              "|O_t − O_t−1|, relight change = mean |(O_t − I_t) − (O_t−1 − I_t−1)|; the camera moves, so most of "
              "the first two is motion, not flicker.", "",
              "## Speed", "",
              f"End to end ({args.frames} frames, registration + ratio + H.264): {_f(e['time_s'], '.1f')} s = "
              f"{_f(e['frames_per_s'])} frames/s; registration {_f(e['poses_s'], '.1f')} s, relight "
              f"{_f(e['relight_s'], '.1f')} s ({_f(e['relight_frames_per_s'])} frames/s), output "
              f"{_f(e['output_s'], '.1f')} s. Rendering a frame under {1 + len(maps)} lights at {width}×{height}: "
              f"{_f(result['fast_render_s_per_frame'], '.3f')} s by `footage.fast` (what `relight footage` uses; its "
              f"tables built once in {_f(fast_build_s, '.1f')} s), {_f(result['render_plan_s_per_frame'])} s by the "
              f"per-pixel path (G-buffer + packed transfer for the frame's pose, `relighting.render_run`, median of "
              f"{len(plan_times)} frames). At 960 × 540: experiments/results/footage_speed.md.", "",
              f"| relight of {args.speed_frames} frames (known poses) | time (s) | frames/s |", "|---|---|---|"]
    for label, s in speed.items():
        lines.append(f"| {label} | {_f(s['relight_s'], '.1f')} | {_f(s['frames_per_s'], '.3f')} |")
    parallel = "The Ray rows include starting the local cluster and its workers'" if any(
        k.startswith("Ray") for k in speed) else "Ray was not installed: its rows were not measured. The 2-process row includes its workers'"
    lines += ["", f"{parallel} start and imports (seconds; started before the poses, here given, so the stage waits "
              "for them), and the fast path's tables built once in `footage`'s process and handed to the workers, "
              "which a few frames cannot amortise.", ""]
    written = write_results(args.out, "footage", result, "\n".join(lines) + "\n")
    tmp.cleanup()
    result["files"] = written
    result["table"] = "\n".join(lines)
    return result
