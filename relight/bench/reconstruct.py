"""`relight reconstruct` on the real DTU scan 37 capture with its masks hidden, next to the same
run with the masks given.

The capture (../shared/data/capture/dtu_scan37: 49 photos 1600×1200, object masks, IDR
`cameras_sphere.npz`) is downscaled by `--scale` (area filter; images and masks alike) into
a temporary capture folder, once without masks/ (`--masks auto`: structure from motion on the
whole frames, masks made from the cameras and sparse points) and once with them (`--masks
given`: masked SIFT, as before). Each run is scored against the given data at that scale:

- masks (the hidden run): IoU of each mask written to SCENE/masks/ against the given mask;
- cameras: rotation (°) and centre error (object radii: the calibration's unit-sphere frame)
  per camera after a Umeyama similarity on the centres;
- mesh: the scene mesh moved by that similarity, ray cast with the *given* cameras, IoU of its
  silhouette against the given masks per view;
- wall time per stage (`stage_times` of the run), the load average before and after.

A third run (`synthetic`) has full truth: a shared mesh (`--synthetic-mesh`, default the
Stanford bunny, placed where `synthetic.object_on_floor`'s brick-and-ball stands) with a solid
texture on a textured floor inside a textured backdrop, lit by a shared HDR map
(`--synthetic-map`, its sun turned to 55° of elevation), rendered by Mitsuba 3 (`scalar_rgb`,
`--synthetic-spp` samples per pixel, direct light; `geometry.mitsuba_capture`), 40 frames on a
handheld-like path at 480×360, encoded as an H.264 clip and given to `relight reconstruct` as a
video (no masks; with a motion-blurred frame and a pause of two repeated frames inserted, which
the frame selection must drop): mask IoU against the true masks (ray cast from the same meshes
and cameras), camera errors against the true cameras, the mesh's silhouette IoU, and how far
the visual hull is from the true surface (it is an outer bound: the distance of its surface
samples to the true surface is its excess), in object radii. The render time is reported
beside the run's stages. `--synthetic-renderer raycast` renders the earlier clip instead: the
brick-and-ball ray cast by the project's Embree caster (`synthetic.write_cluttered_capture`:
Lambertian, one directional light).

Writes experiments/results/reconstruct.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"mask_iou_mean": 0.90, "median_rotation_deg": 0.5, "mesh_iou_mean": 0.90}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=None, help="the DTU scan 37 folder (default: ../shared/data/capture/dtu_scan37)")
    parser.add_argument("--scale", type=float, default=0.5, help="image scale for the run (default: %(default)s → 800×600)")
    parser.add_argument("--views", type=int, default=49, help="use the first N views (default: %(default)s)")
    parser.add_argument("--runs", default="hidden,given,synthetic",
                        help="which runs: hidden (DTU, masks made), given (DTU, masks given), synthetic (a clip, "
                             "full truth) (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=40, help="synthetic run: frames of the clip (default: %(default)s)")
    parser.add_argument("--size", default="480x360", help="synthetic run: WIDTHxHEIGHT of the clip (default: %(default)s)")
    parser.add_argument("--synthetic-renderer", choices=("mitsuba", "raycast"), default="mitsuba",
                        help="synthetic run: Mitsuba 3 (a shared mesh under an HDR map) or the project's ray caster "
                             "(the brick-and-ball, one light) (default: %(default)s)")
    parser.add_argument("--synthetic-mesh", default="stanford-bunny",
                        help="synthetic run, mitsuba: mesh of ../shared/data/mesh (default: %(default)s)")
    parser.add_argument("--synthetic-map", default="noon_grass_1k",
                        help="synthetic run, mitsuba: map of ../shared/data/hdri (default: %(default)s)")
    parser.add_argument("--synthetic-spp", type=int, default=16,
                        help="synthetic run, mitsuba: samples per pixel (default: %(default)s)")
    parser.add_argument("--name", default="reconstruct", help="results file name (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for pycolmap and the hull (default: %(default)s)")
    parser.add_argument("--keep", default=None, help="keep the scenes in this folder (default: a temporary one)")
    parser.add_argument("--options", default="", help="extra `relight reconstruct` options, one string")


def _downscale(src: Path, dst: Path, scale: float, views: int, with_masks: bool) -> list[str]:
    """A capture folder at `scale`: images/ as PNG (no second JPEG loss), masks/ when asked."""
    import cv2

    from relight.errors import UserError

    names = sorted(p.name for p in (src / "images").glob("*.jpg"))[:views]
    if not names:
        raise UserError(f"{src / 'images'}: no .jpg images (not the DTU scan 37 folder?)")
    (dst / "images").mkdir(parents=True)
    if with_masks:
        (dst / "masks").mkdir()
    out = []
    for name in names:
        image = cv2.imread(str(src / "images" / name))
        size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
        png = f"{Path(name).stem}.png"
        cv2.imwrite(str(dst / "images" / png), cv2.resize(image, size, interpolation=cv2.INTER_AREA))
        if with_masks:
            mask = cv2.imread(str(src / "masks" / png), cv2.IMREAD_GRAYSCALE)
            cv2.imwrite(str(dst / "masks" / png), cv2.resize(mask, size, interpolation=cv2.INTER_AREA))
        out.append(png)
    return out


def given_masks(src: Path, names: list[str], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The given masks at `size` (W, H), bool, as the downscaled capture has them (> 127)."""
    import cv2

    return {n: cv2.resize(cv2.imread(str(src / "masks" / n), cv2.IMREAD_GRAYSCALE), size,
                          interpolation=cv2.INTER_AREA) > 127 for n in names}


def evaluate(scene_dir: Path, src: Path, names: list[str], scale: float) -> dict:
    """Camera, mesh and (when SCENE/masks/ exists) mask scores of a scene against DTU's data."""
    import cv2

    from relight.geometry import camera_formats
    from relight.geometry.scene import Scene

    scene = Scene.load(scene_dir)
    width, height = round(1600 * scale), round(1200 * scale)
    all_names = [f"{i:06d}.png" for i in range(49)]
    truth = camera_formats.read_idr(src / "cameras_sphere.npz", 1600, 1200, names=all_names)
    truth = [cam.scaled(scale) for cam in truth if cam.name in names]
    errors = camera_formats.pose_errors(scene.cameras, truth, align="centers")
    s, R, t = errors["scale"], np.array(errors["R"]), np.array(errors["t"])
    reference = given_masks(src, names, (width, height))
    mesh_iou = _silhouette_iou(s * scene.mesh.vertices @ R.T + t, scene.mesh.faces, truth, reference)
    out = {
        "registered": len(scene.cameras), "matched": errors["matched"],
        "median_rotation_deg": errors["median_rotation_deg"], "max_rotation_deg": max(errors["rotation_deg"]),
        "median_center_error_radii": errors["median_center_error"], "max_center_error_radii": max(errors["center_error"]),
        "mesh_iou_mean": float(np.mean(list(mesh_iou.values()))), "mesh_iou_min": float(min(mesh_iou.values())),
        "mesh_iou_worst": min(mesh_iou, key=mesh_iou.get), "mesh_iou": mesh_iou,
    }
    if (scene_dir / "masks").is_dir():
        mask_iou = {}
        for path in sorted((scene_dir / "masks").glob("*.png")):
            made = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0
            ref = reference[path.name]
            mask_iou[path.name] = float((made & ref).sum() / (made | ref).sum())
        out |= {"mask_iou_mean": float(np.mean(list(mask_iou.values()))), "mask_iou_min": float(min(mask_iou.values())),
                "mask_iou_worst": min(mask_iou, key=mask_iou.get), "mask_iou": mask_iou,
                "mask_area_given": float(np.mean([reference[n].mean() for n in mask_iou]))}
    return out


def _silhouette_iou(vertices, faces, cameras, masks: dict[str, np.ndarray]) -> dict[str, float]:
    """Per camera, IoU of the mesh's ray-cast silhouette against `masks[camera.name]`."""
    from relight.geometry.rays import RayCaster

    caster = RayCaster(vertices, faces)
    out = {}
    for cam in cameras:
        origins, directions = cam.pixel_rays()
        hit = caster.occluded(origins.reshape(-1, 3), directions.reshape(-1, 3)).reshape(cam.height, cam.width)
        mask = masks[cam.name]
        out[cam.name] = float((mask & hit).sum() / (mask | hit).sum())
    return out


def render_clip(base: Path, frames: int, size: tuple[int, int], renderer: dict | None = None) -> dict:
    """The synthetic run's clip (module notes), rendered into `base`/render/ and encoded as
    `base`/clip.mp4. `renderer`: {"name": "mitsuba", "mesh": path, "map": path, "spp": int}
    (default) or {"name": "raycast"}. Returns {"clip": path, "truth": {view name: bool [H, W]},
    "cameras": the true cameras (views in order), "source": the view of each clip frame,
    "object": the object's trimesh, "render": the render's info}."""
    import cv2

    from relight.errors import UserError
    from relight.files import shared_data
    from relight.geometry import synthetic, video

    renderer = renderer or {"name": "mitsuba"}
    width, height = size
    truth_cameras = synthetic.handheld(frames, width=width, height=height, focal=1.25 * height)
    step, samples = max(5, width // 100), 2 if width <= 640 else 1
    start = time.perf_counter()
    if renderer["name"] == "raycast":
        obj, background = synthetic.object_on_floor()
        truth, _, _, _ = synthetic.write_cluttered_capture(base / "render", obj, background, truth_cameras,
                                                           step=step, samples=samples)
        render = {"renderer": "raycast", "object": "brick-and-ball", "render_s": time.perf_counter() - start}
    else:
        from relight.geometry import mitsuba_capture

        mesh = Path(renderer.get("mesh") or shared_data("mesh", "stanford-bunny.obj"))
        light = Path(renderer.get("map") or shared_data("hdri", "noon_grass_1k.hdr"))
        for path in (mesh, light):
            if not path.is_file():
                raise UserError(f"{path}: not found (the shared data is not here?)")
        obj, background = mitsuba_capture.mesh_on_floor(mesh)
        truth, _, _, _, render = mitsuba_capture.write_capture(
            base / "render", obj, background, truth_cameras, light, spp=renderer.get("spp", 16), step=step,
            samples=samples)
        render = {**render, "object": mesh.stem, "wall_s": time.perf_counter() - start}
    # The clip: the views in order, plus a motion-blurred copy of one (a whip) and two repeats of
    # another (a pause), which the frame selection must drop; `source[k]`: the view of clip frame k.
    images = [cv2.imread(str(base / "render" / "images" / c.name)) for c in truth_cameras]
    clip_frames, source = [], []
    for i, image in enumerate(images):
        clip_frames.append(image)
        source.append(i)
        if i == frames // 3:
            clip_frames.append(cv2.filter2D(image, -1, np.full((1, 15), 1 / 15)))
            source.append(i)
        if i == 2 * frames // 3:
            clip_frames += [image, image]
            source += [i, i]
    clip = base / "clip.mp4"
    video.write_video(clip, clip_frames, fps=10, crf=18)
    return {"clip": clip, "truth": truth, "cameras": truth_cameras, "source": source, "object": obj, "render": render}


def clip_truth(clip: dict, scene_cameras) -> tuple[list, dict[str, np.ndarray]]:
    """The true cameras and masks of the frames a scene kept (named `<clip frame index>.jpg`,
    as `relight reconstruct` names a video's frames), from `render_clip`'s result."""
    import dataclasses

    source, cameras = clip["source"], clip["cameras"]
    kept = [Path(c.name).stem for c in scene_cameras]
    truth_cameras = [dataclasses.replace(cameras[source[int(k)]], name=f"{k}.jpg") for k in kept]
    truth = {cam.name: clip["truth"][f"{source[int(Path(cam.name).stem)]:05d}.png"] for cam in truth_cameras}
    return truth_cameras, truth


def _synthetic(base: Path, frames: int, size: tuple[int, int], threads: int, extra: list[str], keep: Path | None,
               renderer: dict | None = None) -> dict:
    """The synthetic clip run (module notes): render, encode, reconstruct, score. `renderer`:
    as `render_clip` takes it."""
    import cv2
    from scipy.spatial import cKDTree

    from relight.cli import main as relight
    from relight.errors import UserError
    from relight.geometry import camera_formats
    from relight.geometry.scene import Scene

    made = render_clip(base, frames, size, renderer)
    clip, obj, render = made["clip"], made["object"], made["render"]
    scene_dir = (keep or base) / "scene-synthetic"
    load = os.getloadavg()
    start = time.perf_counter()
    code = relight(["reconstruct", str(clip), "--out", str(scene_dir), "--force", "--frame-rate", "10",
                    "--threads", str(threads), *extra])
    wall = time.perf_counter() - start
    if code != 0:
        raise UserError(f"reconstruct (synthetic clip) failed with status {code}")
    summary = json.loads((scene_dir / "scene.json").read_text())
    scene = Scene.load(scene_dir)
    truth_cameras, truth = clip_truth(made, scene.cameras)
    radius = float(np.linalg.norm(obj.vertices - obj.bounds.mean(0), axis=1).max())
    errors = camera_formats.pose_errors(scene.cameras, truth_cameras, align="centers")
    s, R, t = errors["scale"], np.array(errors["R"]), np.array(errors["t"])
    vertices = s * scene.mesh.vertices @ R.T + t
    mesh_iou = _silhouette_iou(vertices, scene.mesh.faces, truth_cameras, truth)
    mask_iou = {}
    for path in sorted((scene_dir / "masks").glob("*.png")):
        made, ref = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0, truth[f"{path.stem}.jpg"]
        mask_iou[path.name] = float((made & ref).sum() / (made | ref).sum())
    import trimesh

    hull = trimesh.Trimesh(vertices, scene.mesh.faces, process=False)
    excess = cKDTree(obj.sample(100_000, seed=1)).query(hull.sample(50_000, seed=0))[0] / radius
    metrics = {
        "registered": len(scene.cameras), "matched": errors["matched"],
        "median_rotation_deg": errors["median_rotation_deg"], "max_rotation_deg": max(errors["rotation_deg"]),
        "median_center_error_radii": errors["median_center_error"] / radius,
        "max_center_error_radii": max(errors["center_error"]) / radius,
        "mesh_iou_mean": float(np.mean(list(mesh_iou.values()))), "mesh_iou_min": float(min(mesh_iou.values())),
        "mesh_iou_worst": min(mesh_iou, key=mesh_iou.get), "mesh_iou": mesh_iou,
        "mask_iou_mean": float(np.mean(list(mask_iou.values()))), "mask_iou_min": float(min(mask_iou.values())),
        "mask_iou_worst": min(mask_iou, key=mask_iou.get), "mask_iou": mask_iou,
        "mask_area_given": float(np.mean([m.mean() for m in truth.values()])),
        "hull_to_object_radii": {"mean": float(excess.mean()), "p95": float(np.percentile(excess, 95)),
                                 "max": float(excess.max())},
    }
    return {"wall_s": wall, "load_before": list(load), "load_after": list(os.getloadavg()), "render": render,
            "stage_times": summary["stage_times"], "metrics": metrics, "views": frames,
            "summary": {k: v for k, v in summary.items() if k not in ("stage_times", "options")}}


def relative_paths(value, roots: dict[str, Path]):
    """`value` (JSON-ready: dicts, lists, strings, numbers) with every string naming a path
    inside one of `roots` {label: folder} written relative to it as `label/rest` — the
    bench's temporary folders (and `--keep`'s) belong to that run, not to the results."""
    if isinstance(value, dict):
        return {k: relative_paths(v, roots) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, roots) for v in value]
    if isinstance(value, str) and os.path.isabs(value):
        for label, root in roots.items():
            try:
                rest = Path(value).relative_to(root)
            except ValueError:
                continue
            return str(Path(label) / rest)
    return value


def run(args: argparse.Namespace) -> dict:
    import shlex

    import torch

    from relight.cli import main as relight
    from relight.errors import UserError
    from relight.files import shared_data
    from relight.report import machine, machine_line, write_results

    torch.set_num_threads(1)
    src = Path(args.data) if args.data else shared_data("capture", "dtu_scan37")
    if not (src / "cameras_sphere.npz").is_file():
        raise UserError(f"{src}: no cameras_sphere.npz (the DTU scan 37 capture is not here; --data)")
    if not 0.1 <= args.scale <= 1:
        raise UserError(f"--scale: {args.scale} out of range [0.1, 1]")
    from relight.config import parse_size

    width, height = parse_size(args.size, "--size")
    size = (width + width % 2, height + height % 2)  # H.264 yuv420p: even sizes
    if args.synthetic_spp < 1:
        raise UserError(f"--synthetic-spp: expected ≥ 1, got {args.synthetic_spp}")
    runs = [r for r in args.runs.split(",") if r]
    if not runs or set(runs) - {"hidden", "given", "synthetic"}:
        raise UserError(f"--runs: expected hidden, given and/or synthetic, got {args.runs!r}")
    extra = shlex.split(args.options)
    keep = Path(args.keep) if args.keep else None
    base = Path(tempfile.mkdtemp(prefix="relight-bench-reconstruct-"))
    info = machine()
    load_start = os.getloadavg()
    result = {"benchmark": "reconstruct", "machine": info, "load_start": list(load_start), "scale": args.scale,
              "image_size": [round(1600 * args.scale), round(1200 * args.scale)], "views": args.views,
              "frames": args.frames, "size": list(size), "options": extra, "threads": args.threads, "runs": {}}
    try:
        for name in runs:
            if name == "synthetic":
                renderer = {"name": args.synthetic_renderer, "spp": args.synthetic_spp,
                            "mesh": shared_data("mesh", f"{args.synthetic_mesh}.obj"),
                            "map": shared_data("hdri", f"{args.synthetic_map}.hdr")}
                result["runs"][name] = _synthetic(base / "synthetic", args.frames, size, args.threads, extra, keep,
                                                  renderer)
                continue
            capture = base / f"capture-{name}"
            names = _downscale(src, capture, args.scale, args.views, with_masks=name == "given")
            scene = (keep or base) / f"scene-{name}"
            load = os.getloadavg()
            start = time.perf_counter()
            code = relight(["reconstruct", str(capture), "--out", str(scene), "--force", "--masks",
                            "auto" if name == "hidden" else "given", "--threads", str(args.threads), *extra])
            wall = time.perf_counter() - start
            if code != 0:
                raise UserError(f"reconstruct ({name} masks) failed with status {code}")
            summary = json.loads((scene / "scene.json").read_text())
            metrics = evaluate(scene, src, names, args.scale)
            result["runs"][name] = {"wall_s": wall, "load_before": list(load), "load_after": list(os.getloadavg()),
                                    "views": len(names),
                                    "stage_times": summary["stage_times"], "metrics": metrics,
                                    "summary": {k: v for k, v in summary.items() if k not in ("stage_times", "options")}}
    finally:
        shutil.rmtree(base, ignore_errors=True)
    result["load_end"] = list(os.getloadavg())
    result = relative_paths(result, {"TMP": base, **({"KEEP": keep.resolve()} if keep else {})})
    markdown = _markdown(result, machine_line(info, result["load_end"], load_start, threads=1))
    result["files"] = write_results(args.out, args.name, result, markdown)
    result["table"] = markdown
    return result


# what a visual hull of each synthetic object keeps that the object has not (the report's hull note)
HULL_EXAMPLES = {"brick-and-ball": "such as the ring where the ball sits on the brick",
                 "stanford-bunny": "such as the hollows between the bunny's ears, back and feet"}
LABELS = {"hidden": "DTU, masks hidden", "given": "DTU, masks given", "synthetic": "synthetic clip, no masks"}


def _markdown(result: dict, header: str) -> str:
    runs = result["runs"]
    w, h = result["image_size"]
    render = runs.get("synthetic", {}).get("render", {"renderer": "raycast"})
    if render["renderer"] == "mitsuba":
        rendered = (f"the {render['object']} mesh with a solid texture on a textured floor inside a textured backdrop, "
                    f"rendered by Mitsuba 3 ({render['variant']}, {render['spp']} spp, direct light from "
                    f"{render['envmap']}; render {render['render_s']:.0f} s wall, {render['render_cpu_s']:.0f} s CPU)")
    else:
        rendered = "a ray-cast brick-and-ball on a textured floor before a textured backdrop (Lambertian, one light)"
    lines = [
        "# `relight reconstruct`: DTU scan 37 with its masks hidden vs given, and a synthetic clip",
        "",
        (f"{header}; pycolmap/hull threads {result['threads']} (the machine is shared). "
         f"Options beyond the defaults: `{' '.join(result['options']) or 'none'}`."),
        "",
        ((f"DTU: {result['views']} views downscaled by {result['scale']} to {w}×{h}; scores against the capture's "
          "given masks and calibration at that scale. " if {"hidden", "given"} & set(runs) else "") +
         f"Synthetic: {result['frames']} frames "
         f"({'×'.join(map(str, result.get('size', (480, 360))))}, H.264) of {rendered}, handheld path, "
         "read as a video at 10 "
         "frames/s; scores against the true masks and cameras. Camera errors after a Umeyama similarity on the "
         "centres, centre errors in object radii (DTU: the unit-sphere frame); mesh IoU: the scene mesh seen by "
         "the reference cameras against the reference masks."),
        "",
        "| run | registered | mask IoU mean (min) | median rot ° (max) | median centre % radius | mesh IoU mean (min) | wall s | load 1-min before → after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        m = r["metrics"]
        masks = f"{m['mask_iou_mean']:.4f} ({m['mask_iou_min']:.4f})" if "mask_iou_mean" in m else "given"
        lines.append(
            f"| {LABELS[name]} | {m['registered']}/{r['views']} | {masks} | {m['median_rotation_deg']:.3f} "
            f"({m['max_rotation_deg']:.3f}) | {100 * m['median_center_error_radii']:.3f} | "
            f"{m['mesh_iou_mean']:.4f} ({m['mesh_iou_min']:.4f}) | {r['wall_s']:.0f} | "
            f"{r['load_before'][0]:.1f} → {r['load_after'][0]:.1f} |")
    # the synthetic run's render (by the bench, before `relight reconstruct`) as a first column
    times = {name: ({"render (bench)": r["render"]["render_s"]} if "render" in r else {}) | r["stage_times"]
             for name, r in runs.items()}
    stages = list(dict.fromkeys(k for t in times.values() for k in t))
    lines += ["", "Wall time per stage (s):", "",
              "| run | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    for name in runs:
        lines.append(f"| {LABELS[name]} | " + " | ".join(f"{times[name][s]:.1f}" if s in times[name] else "–"
                                                        for s in stages) + " |")
    lines.append("")
    for name in ("hidden", "synthetic"):
        if name not in runs:
            continue
        m, s = runs[name]["metrics"], runs[name]["summary"]
        met = {k: (m[k] <= v if k == "median_rotation_deg" else m[k] >= v) for k, v in TARGETS.items()}
        lines += [f"{LABELS[name]}: targets " + ", ".join(
            f"{k} {'≤' if k == 'median_rotation_deg' else '≥'} {v} {'met' if met[k] else 'NOT met'}"
            for k, v in TARGETS.items()) + f". Masks made: {s.get('masks_made')} (mean area "
            f"{100 * s.get('mask_area_mean', 0):.1f} % of the frame, reference {100 * m['mask_area_given']:.1f} %), "
            f"object points {s.get('object_points')} of {s.get('points')}, supporting plane found: "
            f"{s.get('support_plane')}; worst mask {m['mask_iou_worst']}, worst mesh view {m['mesh_iou_worst']}.", ""]
    if "synthetic" in runs:
        m, s = runs["synthetic"]["metrics"], runs["synthetic"]["summary"]
        e = m["hull_to_object_radii"]
        lines += [(f"Synthetic clip: {s.get('video_frames')} frames decoded, {s.get('frames_extracted')} kept "
                   f"({s.get('frames_blurred')} blurred, {s.get('frames_duplicate')} near-duplicates dropped). "
                   f"The hull is an outer bound: the scene mesh (moved by the camera similarity) lies "
                   f"{100 * e['mean']:.2f} % of the object radius from the true surface on average (95th "
                   f"percentile {100 * e['p95']:.2f} %, max {100 * e['max']:.2f} %). A visual hull keeps what no "
                   "silhouette carves away: concavities (" + HULL_EXAMPLES.get(
                       "brick-and-ball" if render["renderer"] == "raycast" else render["object"], "of the object")
                   + "), and, "
                   "with every camera above the floor, a wedge under the object's base."), ""]
    return "\n".join(lines)
