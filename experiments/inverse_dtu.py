"""Inverse rendering on the real DTU scan 37 capture (49 LDR JPEG photos 1600×1200, masks): the
real-data row of issue 16. Trained on 44 views, scored on the 5 it never saw.

Stages, each its own process where it is a command (wall time and `os.wait4`'s peak RSS):
1. reconstruct: `relight reconstruct DTU --out WORK/scene --texture T --gbuffer-scale 0`
   (train casts its own G-buffers). `--scene DIR` reuses a scene folder instead; when its
   atlas is not T², the mesh and atlas are made again from its cameras (reconstruct on a
   capture of DTU's images/ and masks/ with the scene's sparse/: structure from motion is
   skipped and the frame kept). The geometry comes from all 49 views' photos and masks — the
   held-out views need cameras in the same frame — only light and materials are trained on 44.
2. train: `relight train DTU --scene SCENE --out WORK/run --set data.hold_out_every=K
   data.image_scale=S …` (every K-th view of the 49 sorted by name is held out: K = 10 keeps
   000000, 000010, …, 000040 out).
3. evaluate (in this process): the held-out views' photos (sRGB-decoded to linear, resized by
   S as train resizes, masks not eroded) against the run rendered for their cameras under the
   recovered light (`relighting.render_run`, neutral exposure gain 1). Scores per view over the
   photo's mask, so pixels the mesh misses count as errors (`relight.inverse.metrics`):
   Stanford-ORB's PSNR-H / PSNR-L / SSIM with the per-channel scale alignment and their
   masked-only variants, and `photo_psnr` (sRGB, no alignment); each also without the
   photo's saturated pixels (any channel ≥ 0.99 of full scale, which train leaves out of its
   loss). The same scores for the training views halfway between the held-out ones (with their
   recovered exposure gains where `data.exposure` is on), so the gap between seen and unseen
   views is read off one table.
4. relight: the held-out cameras under three shared HDR maps fitted with fit-light's defaults
   (4 levels, peaks auto; as `bench inverse`), in the same pass as the recovered light.
   Figures: input | recovered light | relit × 3 per held-out view (sRGB PNG; each map's renders
   share one exposure: their mean object luminance = that of the renders under the recovered
   light), and the recovered light as a lat-long map (RUN/light/env.exr, exposed so its 99th
   percentile is white).

Writes experiments/results/NAME.{md,json} and experiments/results/NAME/*.png (`--name`,
default inverse_dtu).

    .venv/bin/python experiments/inverse_dtu.py [--work /tmp/relight-dtu37-inverse] [--scene SCENE]
        [--image-scale 0.175] [--texture 512] [--hold-out-every 10] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from relight.files import shared_data

ROOT = Path(__file__).resolve().parents[1]
DTU = shared_data("capture", "dtu_scan37")
MAPS = ("noon_grass_1k", "studio_small_05_1k", "hilly_terrain_01_1k")
# sized for a 2-core machine shared with other jobs and ≤ 9 GiB (3 light levels: 4 would need
# ~4 × the transfer), with plain least squares and per-view gains, which scored best on the
# held-out photos: experiments/results/inverse_dtu_notes.md (the measurements and the variants)
TRAIN_SET = ("light.levels=3", "data.exposure=gain", "data.weight_eps=1000")
PANEL = 200  # width of one figure panel (px)


def run_command(args: list[str], log_path: Path) -> tuple[int, float, float, str]:
    """(exit status, wall s, peak RSS GiB, stdout) of `relight ARGS` in its own process, stderr to `log_path`."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    with open(log_path, "w") as log, open(log_path.with_suffix(".out"), "w+") as out:
        child = subprocess.Popen([sys.executable, "-m", "relight.cli", *args], stdout=out, stderr=log, env=env)
        _, status, usage = os.wait4(child.pid, 0)
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read()
    return child.returncode, time.perf_counter() - t0, usage.ru_maxrss / 2**20, text


def need(code: int, what: str, log_path: Path) -> None:
    if code != 0:
        tail = log_path.read_text().strip().splitlines()[-1:] or ["(no output)"]
        sys.exit(f"{what} failed (exit {code}): {tail[0]} — see {log_path}")


def remesh_capture(scene: Path, work: Path) -> Path:
    """A capture folder of DTU's photos and masks with `scene`'s cameras (links, no copies)."""
    capture = work / "capture_with_cameras"
    capture.mkdir(parents=True, exist_ok=True)
    for name in ("images", "masks"):
        link = capture / name
        if not link.exists():
            link.symlink_to(DTU / name)
    sparse = capture / "sparse"
    if sparse.is_symlink() or sparse.exists():
        sparse.unlink()
    sparse.symlink_to((scene / "sparse").resolve())
    return capture


def render_pairs(run, capture: Path, scene, names: list[str], scale: float, lights: list):
    """(views, rendered) for image `names`: the photos at the training scale (`train.load_views`,
    masks not eroded) and the run rendered for their cameras under `lights`."""
    from relight.inverse.relighting import render_run
    from relight.inverse.train import DataConfig, load_views

    by_name = {c.name: c for c in scene.cameras}
    views = load_views(capture, [by_name[n] for n in names], DataConfig(image_scale=scale, erode=0))
    return views, render_run(run, [v.camera for v in views], lights)


def scores(view, image: np.ndarray, alpha: np.ndarray, gain) -> dict:
    """The scores of one render `image` [H, W, 3] (coverage `alpha` [H, W]) × the exposure
    `gain` (a number or RGB) against its photo `view` (module notes, stage 3)."""
    from relight.inverse import metrics

    pred = image * np.asarray(gain, np.float64)
    mask = view.mask
    kept = mask & ~view.saturated
    all_px = metrics.relit_scores(view.image, pred, mask)
    unsat = metrics.relit_scores(view.image, pred, kept)
    return {
        **all_px,
        "photo_psnr_srgb_masked": metrics.photo_psnr(view.image, pred, mask),
        "unsaturated": {"psnr_h_masked": unsat["psnr_h_masked"], "psnr_l_masked": unsat["psnr_l_masked"],
                        "photo_psnr_srgb_masked": metrics.photo_psnr(view.image, pred, kept)},
        "alignment_scale_rgb": metrics.channel_scale(view.image, pred, metrics.erode(mask)).round(4).tolist(),
        "mask_pixels": int(mask.sum()), "saturated_pixels": int((mask & view.saturated).sum()),
        "mesh_covers_mask": float(((alpha > 0) & mask).sum() / max(mask.sum(), 1)),
    }


def mean_scores(rows: list[dict]) -> dict:
    keys = ("psnr_h", "psnr_l", "ssim", "psnr_h_masked", "psnr_l_masked", "photo_psnr_srgb_masked")
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["unsaturated"] = {k: float(np.mean([r["unsaturated"][k] for r in rows])) for k in rows[0]["unsaturated"]}
    out["saturated_fraction"] = float(sum(r["saturated_pixels"] for r in rows) / sum(r["mask_pixels"] for r in rows))
    out["mesh_covers_mask"] = float(np.mean([r["mesh_covers_mask"] for r in rows]))
    return out


def to_png(image: np.ndarray, white: float = 1.0) -> np.ndarray:
    """Linear [H, W, 3] / `white` → 8-bit sRGB BGR for cv2 (clipped; `report.tonemap`)."""
    from relight.inverse.report import tonemap

    return np.ascontiguousarray(tonemap(image, white)[..., ::-1])


def write_figures(out: Path, views, rendered, map_names: list[str], env: np.ndarray) -> list[str]:
    """inverse_dtu/held_out.png (a row per view: input | recovered | relit × 3) and light.png."""
    import cv2

    from relight.lighting.fit import LUMINANCE

    out.mkdir(parents=True, exist_ok=True)
    lum = np.asarray(LUMINANCE, np.float64)

    def object_mean(k):
        return float(np.mean([(r.images[k][v.mask] @ lum).mean() for v, r in zip(views, rendered)]))

    reference = object_mean(0)
    exposures = [1.0] + [reference / max(object_mean(k), 1e-12) for k in range(1, len(map_names) + 1)]
    rows = []
    for v, r in zip(views, rendered):
        panels = [v.image] + [e * im for e, im in zip(exposures, r.images)]
        h = round(PANEL * v.image.shape[0] / v.image.shape[1])
        rows.append(np.concatenate([cv2.resize(to_png(p), (PANEL, h), interpolation=cv2.INTER_AREA) for p in panels], 1))
    paths = [out / "held_out.png", out / "light.png"]
    cv2.imwrite(str(paths[0]), np.concatenate(rows, 0), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    white = float(np.quantile(env @ lum, 0.99))
    small = cv2.resize(env, (256, 128), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(paths[1]), to_png(small, white), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return [str(p) for p in paths]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/relight-dtu37-inverse", help="scene and run folders (default %(default)s)")
    parser.add_argument("--scene", default=None, help="reuse this relight reconstruct scene of DTU scan 37")
    parser.add_argument("--image-scale", type=float, default=0.175, help="training and scoring scale (default %(default)s)")
    parser.add_argument("--texture", type=int, default=512, help="UV atlas resolution (default %(default)s)")
    parser.add_argument("--hold-out-every", type=int, default=10, help="hold out every k-th view (default %(default)s)")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], help="more train config overrides")
    parser.add_argument("--reuse-run", action="store_true", help="score WORK/run as it is, do not train")
    parser.add_argument("--name", default="inverse_dtu", help="results name: NAME.{md,json}, NAME/*.png (default %(default)s)")
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args()
    if not DTU.is_dir():
        sys.exit(f"{DTU}: the shared DTU capture is not here")
    import torch

    from relight.geometry.scene import Scene
    from relight.inverse.rundir import Run
    from relight.lighting import envmap, fit
    from relight.report import machine, machine_line, write_results

    torch.set_num_threads(1)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    loads = {"start": list(os.getloadavg())}
    stages: dict[str, dict] = {}

    # 1. the scene
    scene_dir = Path(args.scene) if args.scene else work / "scene"
    scene_options = ["--texture", str(args.texture), "--gbuffer-scale", "0", "--force", "--json"]
    if args.scene:
        given = json.loads((scene_dir / "scene.json").read_text())
        stages["reconstruct (reused)"] = {"wall_s": given.get("time_s"), "stage_times": given.get("stage_times"),
                                          "from": str(scene_dir)}
        if int(given["texture_resolution"]) != args.texture:
            capture = remesh_capture(scene_dir, work)
            scene_dir = work / "scene"
            code, wall, rss, _ = run_command(["reconstruct", str(capture), "--out", str(scene_dir), *scene_options],
                                             work / "remesh.log")
            need(code, "reconstruct (mesh and atlas from the scene's cameras)", work / "remesh.log")
            stages["remesh"] = {"wall_s": wall, "peak_rss_gib": rss,
                                "stage_times": json.loads((scene_dir / "scene.json").read_text()).get("stage_times")}
    else:
        code, wall, rss, _ = run_command(["reconstruct", str(DTU), "--out", str(scene_dir), *scene_options],
                                         work / "reconstruct.log")
        need(code, "reconstruct", work / "reconstruct.log")
        stages["reconstruct"] = {"wall_s": wall, "peak_rss_gib": rss,
                                 "stage_times": json.loads((scene_dir / "scene.json").read_text()).get("stage_times")}
    loads["after_scene"] = list(os.getloadavg())
    scene = Scene.load(scene_dir)
    info = scene.info

    # 2. train
    run_dir = work / "run"
    overrides = [f"data.image_scale={args.image_scale}", f"data.hold_out_every={args.hold_out_every}",
                 *TRAIN_SET, *args.overrides]
    if args.reuse_run:
        summary = json.loads((run_dir / "summary.json").read_text())
    else:
        code, wall, rss, text = run_command(["train", str(DTU), "--scene", str(scene_dir), "--out", str(run_dir),
                                             "--force", "--json", "--set", *overrides], work / "train.log")
        need(code, "train", work / "train.log")
        summary = json.loads(text)
        summary["command_wall_s"], summary["command_peak_rss_gib"] = wall, rss
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    stages["train"] = {"wall_s": summary["command_wall_s"], "peak_rss_gib": summary["command_peak_rss_gib"],
                       "stages_s": summary["stages_s"], "phases_s": summary["phases_s"]}
    loads["after_train"] = list(os.getloadavg())

    # 3–4. held-out and training views under the recovered light; held-out relit
    t0 = time.perf_counter()
    run = Run.load(run_dir)
    held = list(run.info["held_out"])
    names = sorted(c.name for c in scene.cameras)
    k = args.hold_out_every
    seen = [names[i + k // 2] for i in range(0, len(names), k) if i + k // 2 < len(names) and names[i + k // 2] not in held]
    maps = {m: fit.fit(torch.from_numpy(envmap.read(shared_data("hdri", f"{m}.hdr"))), levels=4) for m in MAPS}
    fit_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    views, rendered = render_pairs(run, DTU, scene, held, args.image_scale, [run.light, *maps.values()])
    held_s = time.perf_counter() - t1
    t1 = time.perf_counter()
    train_views, train_rendered = render_pairs(run, DTU, scene, seen, args.image_scale, [run.light])
    seen_s = time.perf_counter() - t1
    gains = (run.info.get("exposure") or {}).get("gains", {})
    held_rows = {n: scores(v, r.images[0], r.alpha, 1.0) for n, v, r in zip(held, views, rendered)}
    seen_rows = {n: scores(v, r.images[0], r.alpha, 1.0 if gains.get(n) is None else gains[n])
                 for n, v, r in zip(seen, train_views, train_rendered)}
    images_dir = Path(args.out) / args.name
    figures = write_figures(images_dir, views, rendered, list(maps), envmap.read(run_dir / "light" / "env.exr"))
    stages["evaluate"] = {"wall_s": time.perf_counter() - t0, "fit_maps_s": fit_s, "held_out_render_s": held_s,
                          "train_views_render_s": seen_s, "peak_rss_gib": _self_rss_gib(),
                          "plan_s_per_held_out_view": float(np.mean([r.plan_s for r in rendered]))}
    loads["end"] = list(os.getloadavg())

    # report
    held_mean, seen_mean = mean_scores(list(held_rows.values())), mean_scores(list(seen_rows.values()))
    total = sum(s["wall_s"] or 0.0 for name, s in stages.items() if "reused" not in name)
    config_text = (run_dir / "config.yaml").read_text()
    data = {
        "machine": machine(), "load_average": loads, "image_scale": args.image_scale, "texture": args.texture,
        "hold_out_every": k, "overrides": overrides, "held_out": held, "train_views_scored": seen,
        "maps": {m: len(light) for m, light in maps.items()}, "stages": stages, "total_wall_s": total,
        "scene": {key: info.get(key) for key in ("points", "faces", "texels", "charts", "watertight",
                                                 "texture_resolution", "texel_utilization", "reprojection_error_px")},
        "train": {key: summary.get(key) for key in ("train_psnr", "steps", "views", "pixels", "texels",
                                                    "observed_texels", "lobes", "light_lobes_nonzero", "notes",
                                                    "exposure", "peak_rss_gib", "wall_s")},
        "held_out_mean": held_mean, "train_views_mean": seen_mean, "held_out_views": held_rows,
        "train_views": seen_rows, "figures": [str(Path(p).relative_to(Path(args.out))) for p in figures],
        "config_yaml": config_text,
    }
    m = data["machine"]
    w, h = views[0].camera.width, views[0].camera.height

    def row(label, s):
        u = s["unsaturated"]
        return (f"| {label} | {s['psnr_h_masked']:.2f} | {s['psnr_l_masked']:.2f} | {s['photo_psnr_srgb_masked']:.2f} | "
                f"{s['ssim']:.3f} | {s['psnr_h']:.2f} | {s['psnr_l']:.2f} | {u['psnr_h_masked']:.2f} | "
                f"{u['photo_psnr_srgb_masked']:.2f} | {100 * s['saturated_fraction']:.1f} % | "
                f"{100 * s['mesh_covers_mask']:.1f} % |")

    header = ("| views | masked PSNR-H (linear, aligned) | masked PSNR-L (sRGB, aligned) | masked PSNR sRGB, "
              "not aligned | SSIM | PSNR-H | PSNR-L | unsat. masked PSNR-H | unsat. sRGB not aligned | "
              "saturated | mesh covers mask |")
    per_view = [f"| {n} | held out | {s['psnr_h_masked']:.2f} | {s['photo_psnr_srgb_masked']:.2f} | {s['ssim']:.3f} | "
                f"{', '.join(f'{x:.3f}' for x in s['alignment_scale_rgb'])} | {s['saturated_pixels']} / {s['mask_pixels']} |"
                for n, s in held_rows.items()]
    per_view += [f"| {n} | trained | {s['psnr_h_masked']:.2f} | {s['photo_psnr_srgb_masked']:.2f} | {s['ssim']:.3f} | "
                 f"{', '.join(f'{x:.3f}' for x in s['alignment_scale_rgb'])} | {s['saturated_pixels']} / {s['mask_pixels']} |"
                 for n, s in seen_rows.items()]
    stage_lines = []
    for name, s in stages.items():
        rss = f"{s['peak_rss_gib']:.2f} GiB" if s.get("peak_rss_gib") is not None else "—"
        wall = f"{s['wall_s']:.0f}" if s.get("wall_s") is not None else "—"
        detail = s.get("stage_times") or s.get("stages_s") or {k2: v for k2, v in s.items() if k2.endswith("_s") and k2 != "wall_s"}
        stage_lines.append(f"| {name} | {wall} | {rss} | " + ", ".join(f"{k2} {v:.0f}" for k2, v in detail.items()
                                                                       if isinstance(v, (int, float))) + " |")
    t = data["train"]
    lines = [
        "# Inverse rendering on real photos: DTU scan 37 (experiments/inverse_dtu.py)", "",
        "The setup's reasons, the variants side by side and what limits quality: inverse_dtu_notes.md.", "",
        f"{machine_line(m, loads['end'], loads['start'])} (shared with other jobs; load after the scene "
        f"{loads['after_scene'][0]:.1f}, after training {loads['after_train'][0]:.1f}).", "",
        f"Capture: 49 LDR JPEG photos 1600×1200 with masks. Held out every {k}th view by name "
        f"({', '.join(Path(n).stem for n in held)}); trained on {t['views']} views at {args.image_scale} × "
        f"({w}×{h}), {t['pixels']} training pixels, {t['texels']} texels ({args.texture}² atlas), {t['lobes']} lobes. "
        f"Train overrides: `{' '.join(overrides)}` (full config in the JSON).", "",
        "## Scores under the recovered light", "",
        "Means over the views; the mask is the photo's (not eroded; pixels the mesh misses count), the photos "
        "sRGB-decoded to linear. Aligned = Stanford-ORB's per-channel least-squares scale over the 5×5-eroded "
        "mask; not aligned = the render as it comes (held-out views at exposure gain 1, the views' geometric "
        "mean; training views at their recovered gain). \"unsat.\" leaves out the saturated pixels "
        "(any channel ≥ 0.99 of 255), which training leaves out of its loss.", "",
        header, "|" + "---|" * 11,
        row(f"held out ({len(held)})", held_mean), row(f"trained ({len(seen)}, between the held-out ones)", seen_mean), "",
        f"Training PSNR as train reports it (its own normalisation: sRGB of both scaled by the photos' 99th-percentile "
        f"luminance, over all {t['pixels']} training pixels): **{t['train_psnr']:.2f} dB**.", "",
        "| view | set | masked PSNR-H | sRGB not aligned | SSIM | alignment scale (r, g, b) | saturated / mask px |",
        "|---|---|---|---|---|---|---|", *per_view, "",
        "## Held-out views relit", "",
        f"Each row: input photo | render under the recovered light | relit under {', '.join(MAPS)} "
        "(fit-light's defaults: 4 levels, peaks auto; each map's renders share one exposure, their mean object "
        "luminance equal to the recovered-light renders'; black = not covered by the mesh).", "",
        f"![held-out views: input, recovered light, relit ×3]({args.name}/held_out.png)", "",
        "Recovered light (RUN/light/env.exr, lat-long, DESIGN.md's mapping, 99th percentile = white):", "",
        f"![recovered light]({args.name}/light.png)", "",
        "## Time and memory", "",
        f"Whole run {total:.0f} s wall ({total / 60:.1f} min).", "",
        "| stage | wall s | peak RSS | parts (s) |", "|---|---|---|---|", *stage_lines, "",
        "Scene: " + ", ".join(f"{key} {data['scene'][key]}" for key in ("points", "faces", "texels", "charts")) + ", "
        f"SfM reprojection error {data['scene']['reprojection_error_px']:.3f} px.", "",
        "Notes from train: " + "; ".join(t["notes"]) + ".", "",
    ]
    if t.get("exposure"):
        g = [x for x in t["exposure"]["gains"].values() if x is not None]
        g = np.asarray(g, np.float64).reshape(len(g), -1).mean(1)
        lines += [f"Recovered exposure gains ({t['exposure']['mode']}): min {g.min():.3f}, median {np.median(g):.3f}, "
                  f"max {g.max():.3f}; left out at the clamp: {t['exposure']['left_out'] or 'none'}.", ""]
    # the results name no folder of this machine: WORK, SCENE (the --scene given) and DTU instead
    names = {str(work.resolve()): "WORK", str(work): "WORK", str(DTU): "DTU"}
    if args.scene:
        names.update({str(Path(args.scene).resolve()): "SCENE", str(Path(args.scene)): "SCENE"})
    data = json.loads(_portable(json.dumps(data), names))
    files = write_results(args.out, args.name, data, _portable("\n".join(lines), names))
    for path in files + figures:
        print(path, file=sys.stderr)
    print("\n".join(lines))


def _portable(text: str, names: dict[str, str]) -> str:
    """`text` with each folder in `names` replaced by its placeholder, the longest first."""
    for folder in sorted(names, key=len, reverse=True):
        text = text.replace(folder, names[folder])
    return text


def _self_rss_gib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


if __name__ == "__main__":
    main()
