"""Run the main job on a built-in scene: a procedural pebble under a procedural HDR sky with a
sun (no data files), the light fitted (SRBF + peak), rendered with SG triple products and with
the Monte Carlo reference; error and times printed; `report.md`, a side-by-side PNG
(SG | MC reference | 4 × |difference|) and an error-vs-time plot written to `--out`.

The reference is MC through the pixel centres at `--ref-spp`; the sweep renders SG at the three
quality presets and MC at lower spp, each scored by relative RMSE inside the object mask.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--size", type=int, default=64, help="view size in pixels (default: %(default)s)")
    parser.add_argument("--ref-spp", type=int, default=1024, help="reference spp (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default: %(default)s; 2 threads on 2 shared cores spin-wait under load)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from relight.bench.report import machine, plot_panels
    from relight.files import atomic_write_text
    from relight.errors import UserError
    from relight.lighting import envmap, fit
    from relight.render import reference, shading
    from relight.render import scene as sc

    if args.size < 8 or args.ref_spp < 4 or args.threads < 1:
        raise UserError("--size must be ≥ 8, --ref-spp ≥ 4 and --threads ≥ 1")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    start = time.perf_counter()
    sky = sc.demo_sky(128)
    light = fit.fit(torch.from_numpy(sky), levels=4)
    fit_s = time.perf_counter() - start
    scene = sc.Scene(sc.demo_mesh(), sc.Material((0.55, 0.42, 0.3), 0.25, 0.3))
    camera = sc.demo_cameras(1, args.size)[0]
    o, d = camera.pixel_rays()
    g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
    print(f"demo: light fitted ({len(light)} lobes, {len(light.meta['peaks'])} peak) in {fit_s:.1f} s; "
          f"reference MC {args.ref_spp} spp …", file=sys.stderr)
    t = time.perf_counter()
    ref_image, _ = reference.render(scene, camera, sky, args.ref_spp, seed=1)
    ref_s = time.perf_counter() - t
    ref = ref_image.reshape(-1, 3)[g.hit]

    def error(values):
        return float(np.sqrt(((values - ref) ** 2).sum(-1).mean() / (ref**2).sum(-1).mean()))

    rows, images = [], {}
    surface = sc.surface(g)
    for preset in ("draft", "default", "high"):
        t = time.perf_counter()
        xi, lam, (mu,), _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)],
                                               shading.PRESETS[preset].energy_tol)
        transfer = shading.precompute(surface, xi, lam, quality=preset)
        precompute_s = time.perf_counter() - t
        shading.relight(transfer, mu)  # warm-up: the first call pays one-off allocations
        t = time.perf_counter()
        values = shading.relight(transfer, mu).numpy()
        relight_s = time.perf_counter() - t
        images[preset] = values
        rows.append({"method": f"sg {preset}", "time_s": precompute_s + relight_s,
                     "precompute_s": precompute_s, "relight_s": relight_s, "lobes": len(lam),
                     "rel_rmse": error(values), "left_out": transfer.report["left_out"]})
    for spp in (4, 16, 64, 256):
        t = time.perf_counter()
        image, _ = reference.render(scene, camera, sky, spp, seed=2)
        rows.append({"method": f"mc {spp} spp", "time_s": time.perf_counter() - t,
                     "rel_rmse": error(image.reshape(-1, 3)[g.hit])})
    H = W = args.size

    def full(values):
        rgb = np.zeros((H * W, 3), np.float32)
        rgb[g.hit] = values
        return rgb.reshape(H, W, 3)

    sg_image = full(images["default"])
    side = np.concatenate([sg_image, ref_image, 4.0 * np.abs(sg_image - ref_image)], axis=1)
    exposure = 0.8 / max(float(np.percentile(ref[:, 1], 99)), 1e-6)
    envmap.write(out / "side_by_side.png", np.clip(side * exposure, 0.0, 1.0))
    envmap.write(out / "sg_default.exr", sg_image)
    envmap.write(out / "mc_reference.exr", ref_image)
    plot_panels(out / "error_vs_time.png", [("time (s)", "relative RMSE in the mask", {
        "SG presets": [(r["time_s"], r["rel_rmse"], r["method"][3:]) for r in rows[:3]],
        "SG relight only": [(r["relight_s"], r["rel_rmse"], r["method"][3:]) for r in rows[:3]],
        "Monte Carlo": [(r["time_s"], r["rel_rmse"], r["method"][3:]) for r in rows[3:]],
    })])
    table = ["| method | time (s) | precompute (s) | relight (s) | rel. RMSE |", "|---|---|---|---|---|"]
    for r in rows:
        pre = f"{r['precompute_s']:.2f}" if "precompute_s" in r else "–"
        rel = f"{r['relight_s']:.3f}" if "relight_s" in r else "–"
        table.append(f"| {r['method']} | {r['time_s']:.2f} | {pre} | {rel} | {100 * r['rel_rmse']:.2f} % |")
    m = machine()
    report = "\n".join([
        "# relight demo", "",
        (f"Procedural pebble ({len(scene.mesh.faces)} faces, albedo 0.55/0.42/0.30 + GGX specular 0.25, "
         f"α 0.3), procedural sky with a sun, one {W}×{H} view; light: {len(light)} SG lobes "
         f"({len(light.meta['peaks'])} peak), fitted in {fit_s:.1f} s. Reference: Monte Carlo "
         f"{args.ref_spp} spp through the pixel centres ({ref_s:.1f} s; its own noise is part of every "
         f"error below). Machine: {m['cpu']}, {m['cores']} cores, torch threads {m['torch_threads']}."), "",
        *table, "",
        "Left out by the SG default preset: " + "; ".join(rows[1]["left_out"]) + ".", "",
        "![side by side: SG default | MC reference | 4×|difference|](side_by_side.png)", "",
        "![error vs time](error_vs_time.png)", "",
    ])
    atomic_write_text(out / "report.md", report)
    return {"rows": rows, "fit_s": fit_s, "reference_s": ref_s, "reference_spp": args.ref_spp,
            "size": args.size, "time_s": time.perf_counter() - start, "out": str(out),
            "table": "\n".join(table)}


def summarize(result: dict) -> str:
    return f"{result['table']}\n{result['time_s']:.1f} s; report in {result['out']}/report.md"
