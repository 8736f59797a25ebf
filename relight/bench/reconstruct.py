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
    parser.add_argument("--runs", default="hidden,given", help="which runs: hidden (masks made), given (default: %(default)s)")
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
    from relight.geometry.rays import RayCaster
    from relight.geometry.scene import Scene

    scene = Scene.load(scene_dir)
    width, height = round(1600 * scale), round(1200 * scale)
    all_names = [f"{i:06d}.png" for i in range(49)]
    truth = camera_formats.read_idr(src / "cameras_sphere.npz", 1600, 1200, names=all_names)
    truth = [cam.scaled(scale) for cam in truth if cam.name in names]
    errors = camera_formats.pose_errors(scene.cameras, truth, align="centers")
    s, R, t = errors["scale"], np.array(errors["R"]), np.array(errors["t"])
    caster = RayCaster(s * scene.mesh.vertices @ R.T + t, scene.mesh.faces)
    reference = given_masks(src, names, (width, height))
    mesh_iou = {}
    for cam in truth:
        origins, directions = cam.pixel_rays()
        hit = caster.occluded(origins.reshape(-1, 3), directions.reshape(-1, 3)).reshape(cam.height, cam.width)
        mask = reference[cam.name]
        mesh_iou[cam.name] = float((mask & hit).sum() / (mask | hit).sum())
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
    runs = [r for r in args.runs.split(",") if r]
    if not runs or set(runs) - {"hidden", "given"}:
        raise UserError(f"--runs: expected hidden and/or given, got {args.runs!r}")
    extra = shlex.split(args.options)
    keep = Path(args.keep) if args.keep else None
    base = Path(tempfile.mkdtemp(prefix="relight-bench-reconstruct-"))
    info = machine()
    load_start = os.getloadavg()
    result = {"benchmark": "reconstruct", "machine": info, "load_start": list(load_start), "scale": args.scale,
              "image_size": [round(1600 * args.scale), round(1200 * args.scale)], "views": args.views,
              "options": extra, "threads": args.threads, "runs": {}}
    try:
        for name in runs:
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
                                    "stage_times": summary["stage_times"], "metrics": metrics,
                                    "summary": {k: v for k, v in summary.items() if k not in ("stage_times", "options")}}
    finally:
        shutil.rmtree(base, ignore_errors=True)
    result["load_end"] = list(os.getloadavg())
    markdown = _markdown(result, machine_line(info, result["load_end"], load_start, threads=1))
    result["files"] = write_results(args.out, "reconstruct", result, markdown)
    result["table"] = markdown
    return result


def _markdown(result: dict, header: str) -> str:
    runs = result["runs"]
    w, h = result["image_size"]
    lines = [
        f"# `relight reconstruct` on DTU scan 37: masks hidden vs given ({result['views']} views at {w}×{h}, scale {result['scale']})",
        "",
        f"{header}; pycolmap/hull threads {result['threads']} (the machine is shared). "
        f"Options beyond the defaults: `{' '.join(result['options']) or 'none'}`. "
        "Scores against the capture's given masks and calibration at the same scale; camera errors after a "
        "Umeyama similarity on the centres (unit-sphere frame: the object's radius is 1); mesh IoU: the scene "
        "mesh seen by the given cameras against the given masks.",
        "",
        "| run | registered | mask IoU mean (min) | median rot ° (max) | median centre % radius | mesh IoU mean (min) | wall s | load 1-min before → after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        m = r["metrics"]
        masks = f"{m['mask_iou_mean']:.4f} ({m['mask_iou_min']:.4f})" if "mask_iou_mean" in m else "given"
        lines.append(
            f"| masks {name} | {m['registered']}/{result['views']} | {masks} | {m['median_rotation_deg']:.3f} "
            f"({m['max_rotation_deg']:.3f}) | {100 * m['median_center_error_radii']:.3f} | "
            f"{m['mesh_iou_mean']:.4f} ({m['mesh_iou_min']:.4f}) | {r['wall_s']:.0f} | "
            f"{r['load_before'][0]:.1f} → {r['load_after'][0]:.1f} |")
    stages = list(dict.fromkeys(k for r in runs.values() for k in r["stage_times"]))
    lines += ["", "Wall time per stage (s):", "",
              "| run | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    for name, r in runs.items():
        lines.append(f"| masks {name} | " + " | ".join(f"{r['stage_times'][s]:.1f}" if s in r["stage_times"] else "–"
                                                     for s in stages) + " |")
    if "hidden" in runs:
        m, s = runs["hidden"]["metrics"], runs["hidden"]["summary"]
        met = {k: (m[k] >= v if k != "median_rotation_deg" else m[k] <= v) for k, v in TARGETS.items() if k in m}
        lines += ["", "Targets with the masks hidden: " + ", ".join(
            f"{k} {'≤' if k == 'median_rotation_deg' else '≥'} {v}: {'met' if met.get(k) else 'not met'}"
            for k, v in TARGETS.items()) + ".",
            "", f"Masks made: {s.get('masks_made')} (mean area {100 * s.get('mask_area_mean', 0):.1f} % of the frame; "
            f"the given masks {100 * m.get('mask_area_given', 0):.1f} %), object points {s.get('object_points')} "
            f"of {s.get('points')}, supporting plane found: {s.get('support_plane')}; worst mask {m.get('mask_iou_worst')}."]
    lines.append("")
    return "\n".join(lines)
