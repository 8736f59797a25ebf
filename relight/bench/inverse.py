"""Inverse rendering on synthetic captures with known answers (Mitsuba 3 renders made by
`tools/make_capture.py`): relit and albedo scores on the held-out views, Stanford-ORB's way
(`relight.inverse.metrics`), against the time each row took.

Rows per capture:
- oracle: the true materials and the training map fitted by `fit-light` — the ceiling of the
  representation and the renderer;
- trivial: albedo from the images under a constant white light (the light fixed, one
  alternation round), no specular;
- ours: the default config's alternation (no refinement);
- ours + refinement: ours continued (`train --resume` from its last checkpoint, so the
  alternation is not run twice) by 100 steps of the joint Adam refinement; its time is the
  whole run's;
- haar 1024: ours with the light on the Haar basis (`light.basis: haar`, 32 × 32 cells) instead
  of the SRBF one — the thesis's wavelet comparison in the same optimiser.
Every row is relit under the capture's test maps (fitted with `fit-light`'s defaults) for its
held-out cameras, scored at `--image-scale` (resized truth, to fit a session); the trained rows
train at `--train-scale`, by default train's own scale (the default config's row).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--captures", nargs="+", default=[], help="capture folders made by tools/make_capture.py")
    parser.add_argument("--merge", nargs="+", default=[], metavar="INVERSE_JSON",
                        help="write one table from the rows of earlier results files (e.g. captures run apart)")
    parser.add_argument("--work", default="runs/bench_inverse", help="run directories (default: %(default)s)")
    parser.add_argument("--image-scale", type=float, default=0.5, help="scale the held-out views are scored at (default: %(default)s)")
    parser.add_argument("--train-scale", type=float, default=None,
                        help="scale the trained rows train at (default: train's own, data.image_scale)")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], help="train config overrides for our rows")
    parser.add_argument("--test-views", type=int, default=3, help="held-out views scored (default: %(default)s)")
    parser.add_argument("--maps", default=None, help="folder of the captures' HDR maps (default: the shared data's hdri/)")


def _truth_views(capture: Path, maps: list[str], scale: float, count: int):
    import cv2
    import numpy as np

    from relight.geometry.cameras import read_colmap
    from relight.lighting import envmap

    cameras = read_colmap(capture / "truth" / "sparse")[:count]
    out = []
    for camera in cameras:
        stem = Path(camera.name).stem
        small = camera.scaled(scale)
        size = (small.width, small.height)
        images = {m: cv2.resize(envmap.read_image(capture / "truth" / m / f"{stem}.exr"), size, interpolation=cv2.INTER_AREA)
                  for m in maps}
        albedo = cv2.resize(envmap.read_image(capture / "truth" / "albedo" / f"{stem}.exr"), size, interpolation=cv2.INTER_AREA)
        mask = cv2.imread(str(capture / "truth" / "masks" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
        mask = cv2.resize((mask > 0).astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.999
        out.append((small, images, albedo, mask))
    return out


def base_overrides(info: dict, resolution: int, scale: float) -> list[str]:
    """The train overrides every trained row shares: the scale, half the truth's atlas
    `resolution`, the capture's basis α (`info`: its truth.json)."""
    return [f"data.image_scale={scale}", f"data.texture_resolution={resolution // 2}",
            f"material.alphas=[{', '.join(str(a) for a in info['alphas'])}]"]


def _score(run_dir: Path, truth, lights: dict) -> dict:
    import numpy as np

    from relight.inverse import metrics
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run

    run = Run.load(run_dir)
    t0 = time.perf_counter()
    rendered = render_run(run, [t[0] for t in truth], list(lights.values()), aovs=("albedo",))
    render_s = time.perf_counter() - t0
    relit = {k: [] for k in ("psnr_h", "psnr_l", "ssim", "psnr_h_masked")}
    albedo = []
    for (camera, images, albedo_truth, mask), r in zip(truth, rendered, strict=True):
        mask = mask & (r.alpha > 0)
        for k, name in enumerate(lights):
            s = metrics.relit_scores(images[name], r.images[k], mask)
            for key in relit:
                relit[key].append(s[key])
        albedo.append(metrics.albedo_scores(albedo_truth, r.aovs["albedo"], mask)["albedo_psnr"])
    out = {key: float(np.mean(v)) for key, v in relit.items()}
    out["albedo_psnr"] = float(np.mean(albedo))
    out["relight_plan_s_per_view"] = float(np.mean([r.plan_s for r in rendered]))
    out["render_s"] = render_s
    return out


def _copy_run(src: Path, dst: Path) -> None:
    """A copy of run directory `src` at `dst` (links kept as links, so a shared cache stays shared)."""
    import shutil

    if dst.exists():
        shutil.rmtree(dst) if not dst.is_symlink() else dst.unlink()
    shutil.copytree(src, dst, symlinks=True)


def _merged(paths: list[str]) -> tuple[list[dict], list[str]]:
    """Rows and a header line per results file of earlier runs."""
    from relight.errors import UserError
    from relight.files import read_json
    from relight.report import machine_line

    rows, lines = [], []
    for path in paths:
        data = read_json(Path(path), "bench inverse results")
        if "rows" not in data or "machine" not in data:
            raise UserError(f"{path}: not a bench inverse results file (no rows)")
        rows += data["rows"]
        names = sorted({r["capture"] for r in data["rows"]})
        # rows measured by another script with the bench's config say so ("source")
        sources = sorted({r["source"] for r in data["rows"] if r.get("source")})
        lines.append(f"- {', '.join(names)}" + (f" ({'; '.join(sources)})" if sources else "") + ": "
                     + machine_line(data["machine"], data.get("load")) + ".")
    return rows, lines


def run(args: argparse.Namespace) -> dict:
    import torch

    from relight import config as cfg
    from relight.files import shared_data
    from relight.errors import UserError
    from relight.geometry import atlas
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.inverse import rundir
    from relight.inverse.train import TrainConfig, train
    from relight.lighting import envmap, fit

    torch.set_num_threads(1)
    if bool(args.captures) == bool(args.merge):
        raise UserError("bench inverse: give --captures (run them) or --merge (earlier results), not both")
    work = Path(args.work)
    train_scale = args.train_scale if args.train_scale is not None else TrainConfig().data.image_scale
    rows, parts = _merged(args.merge) if args.merge else ([], [])
    for capture in map(Path, args.captures):
        info_path = capture / "truth" / "truth.json"
        if not info_path.is_file():
            raise UserError(f"{capture}: not a synthetic capture (truth/truth.json is missing)")
        info = json.loads(info_path.read_text())
        hdri = Path(args.maps) if args.maps else shared_data("hdri")
        maps = {m: fit.fit(torch.from_numpy(envmap.read(hdri / f"{m}.hdr")), levels=4) for m in info["test_maps"]}
        truth = _truth_views(capture, list(maps), args.image_scale, args.test_views)
        name = capture.name
        print(f"bench inverse: {name}", file=sys.stderr, flush=True)
        # oracle: true materials, the training map fitted, the same renderer
        materials = rundir.load_materials(capture / "truth" / "materials.safetensors")
        mesh = atlas.AtlasMesh.from_trimesh(load_mesh(capture / "mesh.ply"), materials.resolution)
        t0 = time.perf_counter()
        train_light = fit.fit(torch.from_numpy(envmap.read(hdri / f"{info['train_map']}.hdr")), levels=4)
        oracle_dir = work / name / "oracle"
        rundir.write_run(oracle_dir, mesh, read_colmap(capture / "sparse"), train_light, materials, kind="known",
                         info={"visibility": "shared"})
        rows.append({"capture": name, "row": "oracle", "train_s": time.perf_counter() - t0,
                     **_score(oracle_dir, truth, maps)})
        print(f"  oracle {rows[-1]}", file=sys.stderr, flush=True)
        _write(rows, parts, args, train_scale)
        base = base_overrides(info, materials.resolution, train_scale)
        constant = work / name / "constant_light.json"
        fit.save(constant, fit.Light(*fit.level_lobes(0), torch.ones(12, 3, dtype=torch.float64)))
        configs = {
            "trivial": base + [f"light.fixed={constant}", "iterations=1", "refine.steps=0", "material.weight_max=1e-6"],
            "ours": base + [*args.overrides],
            "ours + refinement": base + ["refine.steps=100", *args.overrides],
            # the thesis's comparison: a Haar lighting basis with 1024 coefficients, same optimiser
            "haar 1024": base + ["refine.steps=0", "light.basis=haar", "light.haar_size=32", *args.overrides],
        }
        for row, overrides in configs.items():
            run_dir = work / name / row.replace(" + ", "_").replace(" ", "_")
            config = cfg.load(TrainConfig, None, overrides)
            if row == "ours + refinement":
                # continue ours: its checkpoints and caches, this row's config
                _copy_run(work / name / "ours", run_dir)
                cfg.save(config, run_dir / "config.yaml")
                summary = train(capture, run_dir, config, resume=True)
            else:
                summary = train(capture, run_dir, config, force=True)
            rows.append({"capture": name, "row": row, "train_s": summary["time_s"], "wall_s": summary["wall_s"],
                         "train_psnr": summary["train_psnr"], **_score(run_dir, truth, maps)})
            print(f"  {row} {rows[-1]}", file=sys.stderr, flush=True)
            _write(rows, parts, args, train_scale)
    files, table = _write(rows, parts, args, train_scale)
    return {"rows": rows, "files": files, "table": "\n".join(table)}


def _write(rows: list[dict], parts: list[str], args, train_scale: float) -> tuple[dict, list[str]]:
    """Write inverse.{md,json,png} from the rows so far (after every row: a bench stopped
    midway keeps what it measured); returns the files and the table's lines."""
    from relight.report import machine, machine_line, plot_panels, write_results

    m = machine()
    table = ["| capture | row | train (s) | relit PSNR-H | PSNR-L | SSIM | masked PSNR-H | albedo PSNR |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['capture']} | {r['row']} | {r['train_s']:.1f} | {r['psnr_h']:.2f} | {r['psnr_l']:.2f} | "
                     f"{r['ssim']:.3f} | {r['psnr_h_masked']:.2f} | {r['albedo_psnr']:.2f} |")
    # the targets are means over objects (and their test maps): relit PSNR-H against the oracle, albedo PSNR
    means = ["| row | captures | mean relit PSNR-H | below the oracle | mean albedo PSNR |", "|---|---|---|---|---|"]
    oracle = {r["capture"]: r["psnr_h"] for r in rows if r["row"] == "oracle"}
    for name in dict.fromkeys(r["row"] for r in rows):
        picked = [r for r in rows if r["row"] == name and r["capture"] in oracle]
        if picked:
            gap = sum(oracle[r["capture"]] - r["psnr_h"] for r in picked) / len(picked)
            means.append(f"| {name} | {len(picked)} | {sum(r['psnr_h'] for r in picked) / len(picked):.2f} | {gap:.2f} | "
                         f"{sum(r['albedo_psnr'] for r in picked) / len(picked):.2f} |")
    load = [round(x, 2) for x in os.getloadavg()]
    markdown = "\n".join([
        "# bench inverse", "",
        *(["Merged from runs made apart:", *parts, ""] if parts else [machine_line(m, load) + "."]),
        f"Captures: Mitsuba 3 renders (tools/make_capture.py); trained at {train_scale} × their size and scored at "
        f"{args.image_scale} ×, "
        f"{args.test_views} held-out views × the capture's test maps. Scores per Stanford-ORB (relight.inverse.metrics).",
        "", *table, "",
        "Means over the captures (targets: within 1.5 dB of the oracle, albedo ≥ 30 dB):", "", *means, "",
        "![PSNR-H against training time](inverse.png)", "",
    ])
    out = Path(getattr(args, "out", "experiments/results"))
    series: dict = {}
    for r in rows:
        series.setdefault(r["row"], []).append((max(r["train_s"], 1e-2), r["psnr_h"], ""))
    plot_panels(out / "inverse.png", [("training time (s)", "relit PSNR-H (dB)", series)])
    files = write_results(out, "inverse", {"machine": m, "load": load, "image_scale": args.image_scale,
                                            "train_scale": train_scale, "rows": rows},
                          markdown + "\n")
    return files, table
