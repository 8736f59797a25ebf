"""`relight reconstruct` on the real DTU scan 37 capture (49 photos 1600×1200, masks), checked
against its calibration (IDR `cameras_sphere.npz`, unit-sphere frame: the object's radius is 1).

Measures: registered images; after a Umeyama similarity on the camera centres, per-camera
rotation error (°) and centre error (in object radii; also after the orientation-based
alignment); the scene mesh moved by that similarity and ray cast with the *given* cameras at
full resolution against the given masks (IoU per view); wall time per stage and the CPU time
(the machine is shared: load averages before and after are recorded). Writes
experiments/results/reconstruct_dtu_full.{md,json} (`relight bench reconstruct` writes
reconstruct.{md,json}: the same capture downscaled, masks hidden vs given).

    .venv/bin/python experiments/reconstruct_dtu.py [--scene /tmp/dtu37] [--reuse] [relight reconstruct options]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from relight.files import shared_data

ROOT = Path(__file__).resolve().parents[1]
DTU = shared_data("capture", "dtu_scan37")


def cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def evaluate(scene_dir: Path) -> dict:
    import cv2

    from relight.geometry import camera_formats
    from relight.geometry.rays import RayCaster
    from relight.geometry.scene import Scene

    scene = Scene.load(scene_dir)
    names = sorted(p.name for p in (DTU / "images").glob("*.jpg"))
    truth = camera_formats.read_idr(DTU / "cameras_sphere.npz", 1600, 1200, names=names)
    umeyama = camera_formats.pose_errors(scene.cameras, truth, align="centers")
    poses = camera_formats.pose_errors(scene.cameras, truth, align="poses")
    # The mesh into the calibration's frame with the same similarity, seen by the true cameras.
    s, R, t = umeyama["scale"], np.array(umeyama["R"]), np.array(umeyama["t"])
    caster = RayCaster(s * scene.mesh.vertices @ R.T + t, scene.mesh.faces)
    iou = {}
    for cam in truth:
        origins, directions = cam.pixel_rays()
        hit = caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3)).hit.reshape(cam.height, cam.width)
        mask = cv2.imread(str(DTU / "masks" / f"{Path(cam.name).stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
        iou[cam.name] = float((mask & hit).sum() / (mask | hit).sum())
    values = np.array(list(iou.values()))
    return {
        "registered": len(scene.cameras), "matched": umeyama["matched"],
        "median_rotation_deg": umeyama["median_rotation_deg"],
        "median_center_error_radii": umeyama["median_center_error"],
        "max_rotation_deg": max(umeyama["rotation_deg"]),
        "max_center_error_radii": max(umeyama["center_error"]),
        "poses_alignment": {"median_rotation_deg": poses["median_rotation_deg"],
                            "median_center_error_radii": poses["median_center_error"]},
        "iou_mean": float(values.mean()), "iou_min": float(values.min()),
        "iou_worst_view": min(iou, key=iou.get), "iou": iou,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="/tmp/relight-dtu37", help="scene folder to write (default %(default)s)")
    parser.add_argument("--reuse", action="store_true", help="evaluate an existing scene, do not reconstruct")
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args, options = parser.parse_known_args()
    if not DTU.is_dir():
        sys.exit(f"{DTU}: the shared DTU capture is not here")
    from relight.report import machine, machine_line, write_results
    from relight.cli import main as relight

    load_before = os.getloadavg()
    result_path = Path(args.scene) / "scene.json"
    cpu0, wall0 = cpu_seconds(), time.perf_counter()
    if not args.reuse:
        code = relight(["reconstruct", str(DTU), "--out", args.scene, "--force", *options])
        if code != 0:
            sys.exit(code)
    wall, cpu = time.perf_counter() - wall0, cpu_seconds() - cpu0
    load_after = os.getloadavg()
    info = json.loads(result_path.read_text())
    stage_times = info.get("stage_times")
    metrics = evaluate(Path(args.scene))
    targets = {
        "registered >= 45/49": metrics["registered"] >= 45,
        "median rotation <= 1 deg": metrics["median_rotation_deg"] <= 1.0,
        "median centre error <= 1 % of the radius": metrics["median_center_error_radii"] <= 0.01,
        "mean mask IoU >= 0.95": metrics["iou_mean"] >= 0.95,
        "whole run <= 15 min": (wall <= 900) if not args.reuse else None,
    }
    data = {
        "machine": machine(), "load_average_before": load_before, "load_average_after": load_after,
        "wall_s": None if args.reuse else wall, "cpu_s": None if args.reuse else cpu,
        "scene": info, "stage_times": stage_times, "metrics": metrics, "targets": targets,
        "options": options,
    }
    lines = [
        "# `relight reconstruct` on DTU scan 37 (49 × 1600×1200, masks), CPU path",
        "",
        (f"{machine_line(data['machine'], load_after, load_before)} (shared with other jobs). "
         f"Options: `{' '.join(options) or 'defaults'}`."),
        "",
        "| check | value | target | met |",
        "|---|---|---|---|",
        f"| registered | {metrics['registered']} / 49 | ≥ 45 | {targets['registered >= 45/49']} |",
        f"| median rotation error (Umeyama on centres) | {metrics['median_rotation_deg']:.3f}° (max {metrics['max_rotation_deg']:.3f}°) | ≤ 1° | {targets['median rotation <= 1 deg']} |",
        f"| median centre error | {100 * metrics['median_center_error_radii']:.3f} % of the radius (max {100 * metrics['max_center_error_radii']:.3f} %) | ≤ 1 % | {targets['median centre error <= 1 % of the radius']} |",
        f"| mesh vs masks, given cameras, full res | mean IoU {metrics['iou_mean']:.4f} (min {metrics['iou_min']:.4f}, {metrics['iou_worst_view']}) | ≥ 0.95 | {targets['mean mask IoU >= 0.95']} |",
        f"| whole run, wall | {'n/a' if args.reuse else f'{wall:.0f} s (CPU {cpu:.0f} s)'} | ≤ 900 s | {targets['whole run <= 15 min']} |",
        "",
        ("With the orientation-based alignment instead: median rotation "
         f"{metrics['poses_alignment']['median_rotation_deg']:.3f}°, centre "
         f"{100 * metrics['poses_alignment']['median_center_error_radii']:.3f} %."),
        "",
        "Scene: " + ", ".join(f"{k} {info[k]}" for k in ("points", "faces", "texels", "charts", "watertight")) +
        f", texel utilisation {100 * info['texel_utilization']:.1f} % of {info['texture_resolution']}²,"
        f" SfM reprojection error {info['reprojection_error_px']:.3f} px.",
        "",
        "| stage | wall s |",
        "|---|---|",
        *[f"| {k} | {v:.1f} |" for k, v in (stage_times or {}).items()],
        "",
    ]
    for path in write_results(args.out, "reconstruct_dtu_full", data, "\n".join(lines)):
        print(path, file=sys.stderr)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
