"""Run the main job on a built-in scene: a small synthetic capture is made, trained and relit.

1. Capture (no data files): a procedural pebble with painted, spatially varying materials
   (`relight.inverse.synthetic`: albedo patches and gradients, two specular lobes) under a
   procedural sky with a sun, rendered by the SG renderer for `--views` cameras around it
   (the same renderer the trainer uses: the demo shows the chain, the benchmark `relight bench
   inverse` measures it on Mitsuba 3 captures).
2. `relight train` on it with the default config (light levels 0–2 to stay within minutes).
3. `relight relight` of the run for two held-out cameras at twice the training size under two
   new skies (a low sun, an overcast sky), against the truth rendered the same way.
4. `report.md` in `--out`: the scores (PSNR of the relit views and of the albedo,
   scale-aligned per channel as Stanford-ORB does), the times, and the pictures —
   input | reconstruction | error, relit | truth under each new sky, the recovered light
   next to the true one.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--size", type=int, default=112, help="training view size in pixels (default: %(default)s)")
    parser.add_argument("--views", type=int, default=10, help="training views (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default: %(default)s; 2 threads on 2 shared cores spin-wait under load)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _psnr(pred, truth, mask) -> float:
    """Masked PSNR in linear RGB after the per-channel least-squares scale (Stanford-ORB's
    alignment), both clipped to [0, 1] after dividing by the truth's 99th percentile."""
    import numpy as np

    p, t = pred[mask].astype(np.float64), truth[mask].astype(np.float64)
    scale = (p * t).sum(0) / np.maximum((p * p).sum(0), 1e-30)
    white = max(float(np.percentile(t, 99)), 1e-12)
    mse = float(np.mean((np.clip(p * scale / white, 0, 1) - np.clip(t / white, 0, 1)) ** 2))
    return 10 * math.log10(1.0 / max(mse, 1e-20))


def run(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from relight import config as cfg
    from relight.report import machine
    from relight.errors import UserError
    from relight.files import atomic_write_text
    from relight.geometry import atlas, gbuffer
    from relight.inverse import report as rep
    from relight.inverse import rundir, synthetic
    from relight.inverse.relighting import render_run
    from relight.inverse.train import TrainConfig, train
    from relight.lighting import fit
    from relight.render import scene as sc

    if args.size < 16 or args.views < 2 or args.threads < 1:
        raise UserError("--size must be ≥ 16, --views ≥ 2 and --threads ≥ 1")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    start = time.perf_counter()

    def say(text: str) -> None:
        print(f"demo: {text} ({time.perf_counter() - start:.0f} s)", file=sys.stderr)

    # 1. the capture
    mesh, _ = atlas.parametrize(sc.demo_mesh(4), 128)
    alphas = (0.12, 0.35)
    truth = synthetic.procedural_materials(mesh, seed=1, patches=8, alphas=alphas)
    skies = {
        "noon": sc.demo_sky(128),
        "low_sun": sc.demo_sky(128, sun_elevation_deg=8.0, sun_azimuth_deg=200.0, sun_radiance=2.0e4),
        "overcast": sc.demo_sky(128, sun_radiance=2.0, sun_radius_deg=20.0),
    }
    lights = {name: fit.fit(torch.from_numpy(sky), levels=3) for name, sky in skies.items()}
    cameras = synthetic.orbit_cameras(args.views, args.size, 0.0, "view_")
    capture = out / "capture"
    say(f"rendering the capture: {args.views} views of {args.size}²")
    views = synthetic.render_views(mesh, truth, lights["noon"], cameras, "default")
    synthetic.write_capture(capture, mesh, cameras, views)

    # 2. train
    run_dir = out / "run"
    config = cfg.load(TrainConfig, None, [f"data.texture_resolution={mesh.resolution}", "light.levels=3",
                                          f"material.alphas=[{alphas[0]}, {alphas[1]}]", "iterations=5"])
    say("training")
    summary = train(capture, run_dir, config, force=True)
    say(f"trained: {summary['steps']} steps, training PSNR {summary['train_psnr']:.1f} dB")

    # 3. relight held-out views under new skies, against the truth
    test = synthetic.orbit_cameras(2, max(256, 2 * args.size) if args.size >= 64 else 2 * args.size, 0.5, "test_")
    trained = rundir.Run.load(run_dir)
    new = ["low_sun", "overcast"]
    say("relighting two held-out views under two new skies")
    relit = render_run(trained, test, [lights[n] for n in new], aovs=("albedo",), keep_plan=True)
    # the truth on the same plan (same pixels, lobes and basis α; the pebble occludes nothing)
    truth_albedo, truth_weights = (torch.from_numpy(a) for a in truth.flat())
    scores, rows = {n: [] for n in new}, []
    albedo_scores = []
    for v, (camera, r) in enumerate(zip(test, relit, strict=True)):
        mask = r.alpha > 0
        g = gbuffer.cast(mesh, [camera])[0]
        albedo_truth = np.zeros((camera.height * camera.width, 3), np.float32)
        albedo_truth[g.hit.reshape(-1)] = truth.albedo.reshape(-1, 3)[g.texel[g.hit]]
        albedo_truth = albedo_truth.reshape(camera.height, camera.width, 3)
        albedo_scores.append(_psnr(r.aovs["albedo"], albedo_truth, mask))
        for k, name in enumerate(new):
            with torch.no_grad():
                rgb = r.transfer.radiance(r.amplitudes[k].float(), truth_albedo[r.texel], truth_weights[r.texel])
            image = np.zeros((camera.height * camera.width, 3), np.float32)
            image[r.alpha.reshape(-1) > 0] = rgb.numpy()
            image = image.reshape(camera.height, camera.width, 3)
            scores[name].append(_psnr(r.images[k], image, mask))
            white = rep.white_point(image, mask)
            s = (r.images[k][mask] * image[mask]).sum(0) / np.maximum((r.images[k][mask] ** 2).sum(0), 1e-30)
            rows.append(np.concatenate([rep.tonemap(r.images[k] * s, white), rep.tonemap(image, white)], 1))
        rows.append(np.concatenate([rep.tonemap(r.aovs["albedo"], 1.0), rep.tonemap(albedo_truth, 1.0)], 1))
    rep.write_png(out / "relit.png", np.concatenate(rows, 0))
    true_env = fit.render(lights["noon"], 64, 128).numpy()
    got_env = fit.render(trained.light, 64, 128).numpy()
    got_env *= true_env.sum() / max(float(got_env.sum()), 1e-30)
    white = rep.white_point(true_env)
    rep.write_png(out / "light.png", np.concatenate([rep.tonemap(true_env, white), rep.tonemap(got_env, white)], 0))

    m = machine()
    elapsed = time.perf_counter() - start
    table = ["| new sky | relit PSNR (dB), 2 held-out views |", "|---|---|"]
    for name in new:
        table.append(f"| {name} | {', '.join(f'{x:.2f}' for x in scores[name])} |")
    table.append(f"| albedo | {', '.join(f'{x:.2f}' for x in albedo_scores)} |")
    lines = [
        "# relight demo: a synthetic capture trained and relit", "",
        f"A procedural pebble ({len(mesh.faces)} faces, {mesh.resolution}² atlas) with painted materials "
        f"(albedo patches with gradients, specular weights on GGX α {alphas}), {args.views} views of "
        f"{args.size}² under a procedural sky with a sun, rendered by the SG renderer. Trained with the "
        f"default config (light levels 0–2 + a peak search) in {summary['time_s']:.0f} s of optimisation "
        f"({summary['wall_s']:.0f} s with the transfer), relit for 2 held-out views of {test[0].width}².",
        f"Machine: {m['cpu']}, {m['cores']} cores, torch threads {m['torch_threads']}; demo {elapsed:.0f} s.", "",
        "Scores (masked PSNR after a per-channel least-squares scale, as Stanford-ORB aligns):", "",
        *table, "",
        "Training: input | reconstruction | 4 × |error| (the run's own report: `run/report.md`):", "",
        "![training views](run/views.png)", "",
        "Held-out views, relit (scale-aligned) | truth: low sun, overcast, then recovered | true albedo:", "",
        "![relit](relit.png)", "",
        "The training light: true (top) and recovered (bottom, at the true energy):", "",
        "![light](light.png)", "",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return {"out": str(out), "time_s": elapsed, "train": {k: summary[k] for k in ("steps", "loss", "train_psnr", "time_s")},
            "relit_psnr": scores, "albedo_psnr": albedo_scores, "table": "\n".join(table)}


def summarize(result: dict) -> str:
    return f"{result['table']}\n{result['time_s']:.1f} s; report in {result['out']}/report.md"
