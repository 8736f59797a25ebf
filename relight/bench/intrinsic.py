"""Single-image decomposition on the MIT intrinsic images: LMSE of ours against two baselines.

For every object folder of each set under `--data` (`diffuse.png`, or `original.png` with
`--input original`; `mask.png`; ground truth `reflectance.png`, `shading.png` and, in
mit-Natural, `shading_color.png`), three decompositions are scored with Grosse et al.'s LMSE
(`relight.intrinsic.metrics`: 20 × 20 windows, step 10, normalised by the ground truth's
energy) for reflectance, shading and their mean, grayscale (as the original benchmark) and
per-channel colour:

- ours: `relight.intrinsic.optimise.decompose` with the config (`--config`, `--set`), scored
  three ways: `ours` (rendered shading + refinement with the thresholds that minimise the
  set's mean grayscale LMSE over the grid `GRID_GRAY` × `GRID_COLOR`), `ours_config` (the
  config's refinement thresholds, tuned on mit-Laboratory), `ours_model` (the rendered
  shading alone, no refinement: the SIRFS-style model by itself);
- retinex: Grosse-style colour Retinex (`relight.intrinsic.baselines`) with the thresholds
  that minimise the set's mean grayscale LMSE over the same grid — tuned on the images it is
  scored on, as Grosse et al. tuned theirs on their training objects, and as `ours` is;
- constant: constant reflectance (R = 1, S = the image).

The wall-clock time of each of our decompositions and the load average are recorded.
Results: `<out>/intrinsic.{md,json}`.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os
import time
from pathlib import Path

import numpy as np

from relight.files import shared_data
from relight.report import machine_line

log = logging.getLogger(__name__)

DATA = shared_data("intrinsic")
OFF = 1e9  # a threshold no gradient reaches: that cue is off
SETS = ("mit-Laboratory", "mit-Natural")
GRID_GRAY = (0.0, 0.2, 0.3, 0.5, OFF)  # 0: every gradient kept, i.e. no refinement
GRID_COLOR = (0.01, 0.02, 0.03, OFF)
METHODS = ("ours", "ours_config", "ours_model", "retinex", "constant")
KEYS = ("reflectance", "shading", "mean", "reflectance_color", "shading_color", "mean_color")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.config import add_config_arguments

    parser.add_argument("--data", default=str(DATA), help="folder of sets (or one set) of object folders")
    parser.add_argument("--sets", default=",".join(SETS), help="comma-separated set names under --data")
    parser.add_argument("--objects", default="", help="comma-separated object names (default: all)")
    parser.add_argument("--input", choices=("diffuse", "original"), default="diffuse",
                        help="input image of each object (original falls back to diffuse)")
    add_config_arguments(parser)


def _load(folder: Path, which: str) -> dict:
    from relight.intrinsic import io

    name = "original.png" if which == "original" and (folder / "original.png").is_file() else "diffuse.png"
    image = io.read_image(folder / name)
    mask = io.read_mask(folder / "mask.png", image.shape[:2])
    colour = folder / "shading_color.png"
    shading = io.read_image(colour if colour.is_file() else folder / "shading.png")
    return {
        "input": name,
        "image": image,
        "mask": mask,
        "reflectance": io.read_image(folder / "reflectance.png"),
        "shading": shading,
        "shading_gray": io.read_image(folder / "shading.png").mean(2),
    }


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([row[key] for row in rows]))


def _run_set(name: str, folders: list[Path], args, config) -> dict:
    from relight.intrinsic import baselines, metrics, optimise

    objects, retinex_grid, ours_grid = [], {}, {}
    for folder in folders:
        data = _load(folder, args.input)

        def score(r, s, data=data):
            return metrics.score(r, s, data["reflectance"], data["shading"], data["mask"], data["shading_gray"])

        start, cpu = time.perf_counter(), time.process_time()
        ours = optimise.decompose(data["image"], data["mask"], config)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        retinex = baselines.Retinex(data["image"], data["mask"])
        for t in itertools.product(GRID_GRAY, GRID_COLOR):
            retinex_grid.setdefault(t, []).append(score(*retinex(*t)))
            shading = optimise.refine(data["image"], data["mask"], ours.model_shading, *t, retinex)
            reflectance = data["image"] / np.maximum(shading, 1e-30) * data["mask"][..., None]
            ours_grid.setdefault(t, []).append(score(reflectance, shading))
        model_reflectance = data["image"] / np.maximum(ours.model_shading, 1e-30) * data["mask"][..., None]
        row = {
            "object": folder.name,
            "input": data["input"],
            "size": list(data["mask"].shape),
            "working_size": ours.meta["working_size"],
            "time_s": seconds,
            "cpu_s": cpu,
            "iterations": ours.meta["iterations"],
            "ours_config": score(ours.reflectance, ours.shading),
            "ours_model": score(model_reflectance, ours.model_shading),
            "constant": score(*baselines.constant_reflectance(data["image"], data["mask"])),
        }
        objects.append(row)
        log.info("bench intrinsic: %s/%s ours %.4f (model alone %.4f) constant %.4f (%.1f s)", name,
                 folder.name, row["ours_config"]["mean"], row["ours_model"]["mean"], row["constant"]["mean"], seconds)
    thresholds = {}
    for method, grid in (("ours", ours_grid), ("retinex", retinex_grid)):
        best = min(grid, key=lambda t: np.mean([s["mean"] for s in grid[t]]))
        thresholds[method] = {"gray": best[0], "color": best[1]}
        for row, s in zip(objects, grid[best]):
            row[method] = s
    summary = {
        method: {key: _mean([row[method] for row in objects], key) for key in KEYS}
        for method in METHODS
    }
    return {
        "objects": objects,
        "summary": summary,
        "thresholds": thresholds,
        "time_s_mean": _mean(objects, "time_s"),
        "cpu_s_mean": _mean(objects, "cpu_s"),
        "time_s_max": max(row["time_s"] for row in objects),
    }


def _fmt(value: float) -> str:
    return "off" if value >= OFF else f"{value:g}"


def _markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# bench intrinsic: single-image decomposition, LMSE (Grosse et al. 2009)",
        "",
        (
            machine_line(m, result["load_after"], result["load_before"], result["config"]["threads"])
            + " (the machine is shared: wall times include waiting for a core; CPU s is the process's own). "
            f"Input: {result['input']}. Working resolution: longest side of the mask's box ≤ "
            f"{result['config']['max_size']} px."
        ),
        "",
        (
            "LMSE, 20×20 windows step 10; 'mean' = (reflectance + shading)/2; gray as the original "
            "benchmark, colour per channel. Methods: ours = SIRFS-style model + refinement with the "
            f"thresholds tuned on the scored set over the grid gray ({', '.join(map(_fmt, GRID_GRAY))}) × "
            f"colour ({', '.join(map(_fmt, GRID_COLOR))}) (gray 0: no refinement); ours_config = the config's thresholds (tuned on mit-Laboratory); "
            "ours_model = the rendered shading alone (no refinement); retinex = Grosse-style colour "
            "Retinex with thresholds tuned on the scored set over the same grid; constant = constant "
            "reflectance."
        ),
        "",
        "| set | method | refl. | shading | **mean** | refl. colour | shading colour | mean colour |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, data in result["sets"].items():
        for method, scores in data["summary"].items():
            cells = [f"{scores[k]:.4f}" for k in KEYS]
            cells[2] = f"**{cells[2]}**"
            lines.append(f"| {name} | {method} | {' | '.join(cells)} |")
    lines.append("")
    for name, data in result["sets"].items():
        t, o = data["thresholds"]["retinex"], data["thresholds"]["ours"]
        lines += [
            f"## {name}",
            "",
            (
                f"Ours: {data['time_s_mean']:.1f} s per image on average ({data['cpu_s_mean']:.1f} CPU s), "
                f"{data['time_s_max']:.1f} s at most. Refinement thresholds of ours: gray {_fmt(o['gray'])}, "
                f"colour {_fmt(o['color'])}; Retinex thresholds: gray {_fmt(t['gray'])}, colour {_fmt(t['color'])}."
            ),
            "",
            "| object | ours R | ours S | ours mean | ours, config | model alone | Retinex mean | constant mean | time s | CPU s | working |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in data["objects"]:
            o = row["ours"]
            lines.append(
                f"| {row['object']} | {o['reflectance']:.4f} | {o['shading']:.4f} | {o['mean']:.4f} | "
                f"{row['ours_config']['mean']:.4f} | {row['ours_model']['mean']:.4f} | "
                f"{row['retinex']['mean']:.4f} | {row['constant']['mean']:.4f} | {row['time_s']:.1f} | {row['cpu_s']:.1f} | "
                f"{row['working_size'][1]}×{row['working_size'][0]} |"
            )
        lines.append("")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict:
    from relight import config as configs
    from relight.report import machine, write_results
    from relight.errors import UserError
    from relight.intrinsic.optimise import IntrinsicConfig

    config = configs.from_args(IntrinsicConfig, args)
    root = Path(args.data)
    wanted = {o for o in args.objects.split(",") if o}
    sets = {}
    for name in [s for s in args.sets.split(",") if s]:
        folder = root / name
        if not folder.is_dir():
            raise UserError(f"{folder}: no such set folder (--data, --sets)")
        folders = sorted(p for p in folder.iterdir() if (p / "mask.png").is_file() and (not wanted or p.name in wanted))
        if not folders:
            raise UserError(f"{folder}: no object folders with mask.png" + (f" among {sorted(wanted)}" if wanted else ""))
        sets[name] = folders
    load_before = os.getloadavg()
    result = {
        "benchmark": "intrinsic",
        "machine": machine(),
        "input": args.input,
        "config": configs.to_dict(config),
        "load_before": list(load_before),
        "sets": {name: _run_set(name, folders, args, config) for name, folders in sets.items()},
    }
    result["load_after"] = list(os.getloadavg())
    markdown = _markdown(result)
    result["files"] = write_results(args.out, "intrinsic", result, markdown)
    result["table"] = markdown
    return result
