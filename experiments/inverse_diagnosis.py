"""Where the inverse problem loses accuracy, on captures rendered by the trainer's own SG
renderer (no Monte Carlo noise, no model mismatch): albedo and relit PSNR per training config.

A shared mesh with procedural materials (12 patches, basis α 0.12 / 0.35, 128² atlas), 16 orbit
views of 128² under a shared map fitted at 3 levels, shadows left out of both rendering and
training (`visibility=off`); 4 alternation rounds unless a variant says otherwise. Scores:
albedo PSNR over the observed texels, relit PSNR on 3 held-out views under another map, both
per-channel scale-aligned. Each variant is a list of `--set` overrides.

Usage: python experiments/inverse_diagnosis.py [--mesh suzanne] [--work DIR] \
           '{"known": ["light.fixed=TRAIN_LIGHT"], "free": [], "free_ridge0": ["light.ridge=0"]}'
(`TRAIN_LIGHT` is replaced by the fitted training light's light.json.) Prints one JSON line per
variant; results and their reading in experiments/results/inverse_diagnosis.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relight import config as cfg  # noqa: E402
from relight.files import shared_data  # noqa: E402
from relight.geometry import atlas  # noqa: E402
from relight.geometry.mesh import load_mesh, unit_ball  # noqa: E402
from relight.inverse import metrics, rundir, synthetic  # noqa: E402
from relight.inverse.train import TrainConfig, train  # noqa: E402
from relight.lighting import envmap, fit  # noqa: E402

RES, SIZE, VIEWS = 128, 128, 16
BASE = [f"data.texture_resolution={RES}", "material.alphas=[0.12, 0.35]", "light.levels=3", "refine.steps=0",
        "iterations=4", "visibility=off"]


def psnr_scaled(p: np.ndarray, t: np.ndarray) -> float:
    """PSNR (peak 1) of values `[N, 3]` after Stanford-ORB's per-channel scale (`metrics`)."""
    p, t = p[:, None].astype(np.float64), t[:, None].astype(np.float64)
    scale = metrics.channel_scale(t, p, np.ones(p.shape[:2], bool))
    return metrics.psnr(p * scale, t, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variants", help="JSON object: name → list of --set overrides")
    parser.add_argument("--mesh", default="suzanne")
    parser.add_argument("--work", default="runs/inverse_diagnosis")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    mesh, _ = atlas.parametrize(unit_ball(load_mesh(shared_data("mesh", f"{args.mesh}.obj")))[0], RES)
    truth = synthetic.procedural_materials(mesh, seed=2, patches=12, alphas=(0.12, 0.35))
    train_light = fit.fit(torch.from_numpy(envmap.read(shared_data("hdri", "aerodynamics_workshop_1k.hdr"))), levels=3)
    test_light = fit.fit(torch.from_numpy(envmap.read(shared_data("hdri", "studio_small_05_1k.hdr"))), levels=4)
    capture = work / f"capture_{args.mesh}"
    light_file = work / "train_light.json"
    if not (capture / "mesh.ply").is_file():
        cameras = synthetic.orbit_cameras(VIEWS, SIZE)
        synthetic.write_capture(capture, mesh, cameras, synthetic.render_views(mesh, truth, train_light, cameras))
    fit.save(light_file, train_light)
    held_out = synthetic.orbit_cameras(3, SIZE, offset=0.37, elevations=(15.0, 45.0))
    truth_views = synthetic.render_views(mesh, truth, test_light, held_out)
    for name, sets in json.loads(args.variants).items():
        sets = [s.replace("TRAIN_LIGHT", str(light_file)) for s in sets]
        run_dir = work / f"run_{args.mesh}_{name}"
        kind = "known" if any(s.startswith("light.fixed=") for s in sets) else "free"
        cache = work / f"cache_{args.mesh}_{kind}"  # the transfer, shared by variants of one basis
        if cache.is_dir() and not (run_dir / "cache").exists():
            shutil.copytree(cache, run_dir / "cache")
        t0 = time.perf_counter()
        summary = train(capture, run_dir, cfg.load(TrainConfig, None, BASE + sets), force=True)
        if not cache.is_dir():
            shutil.copytree(run_dir / "cache", cache)
        m = rundir.Run.load(run_dir).materials
        seen = m.observed.reshape(-1) & truth.observed.reshape(-1)
        albedo = psnr_scaled(m.albedo.reshape(-1, 3)[seen], truth.albedo.reshape(-1, 3)[seen])
        relit = []
        for (image, hit), (true, true_hit) in zip(synthetic.render_views(mesh, m, test_light, held_out), truth_views,
                                                  strict=True):
            k = hit & true_hit
            white = np.percentile(true[k], 99)
            relit.append(psnr_scaled(image[k] / white, true[k] / white))
        last = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()][-1]
        print(json.dumps({"variant": name, "albedo_psnr": round(albedo, 2), "relit_psnr": round(float(np.mean(relit)), 2),
                          "train_psnr": round(summary["train_psnr"], 2), "data": last["data"],
                          "light_ridge": last["light_ridge"], "time_s": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
