"""SG precompute and per-light relight time for full-size views (the renderer issue's 256²
target), without the Monte Carlo and Mitsuba parts of `relight bench render` that make a 256²
sweep take over an hour on 2 cores.

Scenes: the demo pebble under its procedural sky, and Suzanne (`../shared/data/mesh`) under
noon_grass with ray-traced lobe visibility (traced once, timed apart as in the bench); the
bench's four materials; presets draft / default / high (Suzanne: default). Precompute and relight are each the
best of `--repeats` runs (wall clock, 1 torch thread). Writes
experiments/results/render_precompute.{md,json}.

    .venv/bin/python experiments/render_precompute.py [--size 256] [--repeats 2] [--no-suzanne]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def best(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> None:
    from relight.bench.render import MATERIALS, _camera, _scenes
    from relight.report import machine, machine_line, write_results
    from relight.lighting import fit
    from relight.render import scene as sc
    from relight.render import shading
    from relight.render.cli import lobe_visibility

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-suzanne", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_start = os.getloadavg()
    scenes = _scenes(argparse.Namespace(meshes="" if args.no_suzanne else "suzanne", maps="noon_grass_1k"))
    camera = _camera(args.size)
    rows = []
    for name, mesh, image in scenes:
        light = fit.fit(torch.from_numpy(image), levels=4)
        visibility, visibility_s = None, 0.0
        # a mesh's lobe visibility takes minutes per lobe basis at 256²: the default preset only
        presets = ("draft", "default", "high") if name == "demo" else ("default",)
        for material, params in MATERIALS.items():
            scene = sc.Scene(mesh, sc.Material(**params))
            o, d = camera.pixel_rays()
            g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
            surface = sc.surface(g)
            for preset in presets:
                q = shading.PRESETS[preset]
                xi, lam, (mu,), _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)], q.energy_tol)
                V = None
                if name != "demo":
                    if visibility is None:
                        t = time.perf_counter()
                        visibility = lobe_visibility(mesh, g.position, surface, xi, lam, "rays")
                        visibility_s = time.perf_counter() - t
                    V = visibility
                pre_s, transfer = best(lambda: shading.precompute(surface, xi, lam, V, q), args.repeats)
                shading.relight(transfer, mu)
                rel_s, _ = best(lambda: shading.relight(transfer, mu), args.repeats)
                rows.append({"scene": name, "material": material, "preset": preset, "points": len(surface),
                             "lobes": len(lam), "precompute_s": pre_s, "relight_s": rel_s,
                             "exact_pairs": transfer.report["exact_pairs"], "pairs": transfer.report["pairs"],
                             "visibility_s": visibility_s if V is not None else 0.0})
                print(f"{name} {material} {preset}: precompute {pre_s:.2f} s, relight {rel_s:.3f} s",
                      file=sys.stderr, flush=True)
    info, load_end = machine(), os.getloadavg()
    lines = ["| scene | material | preset | points | lobes | exact pairs | precompute (s) | relight (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['material']} | {r['preset']} | {r['points']} | {r['lobes']} |"
                     f" {100 * r['exact_pairs'] / max(r['pairs'], 1):.1f} % | {r['precompute_s']:.2f} |"
                     f" {r['relight_s']:.4f} |")
    vis = [r["visibility_s"] for r in rows if r["visibility_s"]]
    markdown = "\n".join([
        "# SG precompute and relight at full view size", "",
        (f"{machine_line(info, load_end, load_start, threads=1)}. View {args.size}², "
         f"best of {args.repeats}."
         + (f" Suzanne's ray-traced lobe visibility (once per lobe basis, not in the precompute): "
            f"{max(vis):.0f} s." if vis else "")), "",
        *lines, "", __doc__, "",
    ])
    write_results(ROOT / "experiments" / "results", "render_precompute",
                  {"machine": info, "load_average": [list(load_start), list(load_end)], "size": args.size,
                   "rows": rows}, markdown)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
