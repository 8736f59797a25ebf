"""Peak memory (RSS) and wall time of every command at its default size, each run as its own
process (`os.wait4`'s `ru_maxrss` of the child), and the estimate `relight.memory` gives for
the thesis's inverse-problem size. Writes experiments/results/memory.{md,json}.

The inputs are made here: the demo pebble with a 256² atlas, the procedural sky fitted on 4
HEALPix levels (1020 lobes), known procedural materials written as a run, two 256² views; a
10-view 128² capture of the same pebble for `train` (default config but 5 iterations, as the
demo); for `reconstruct`, 24 handheld photos of 480×360 of an object on a textured floor
before a textured backdrop (`relight.geometry.synthetic`, as `bench reconstruct`).

Usage: python experiments/peak_rss.py [--only train,relight] [--out experiments/results]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cameras(n: int, size: int, elevation: float, prefix: str):
    from relight.inverse import synthetic

    return synthetic.orbit_cameras(n, size, elevation, prefix)


def make_inputs(root: Path) -> None:
    import numpy as np
    import torch

    from relight.geometry import atlas
    from relight.geometry.cameras import write_colmap
    from relight.inverse import synthetic
    from relight.inverse.rundir import write_run
    from relight.lighting import envmap, fit
    from relight.render import scene as sc

    torch.set_num_threads(1)
    mesh, _ = atlas.parametrize(sc.demo_mesh(4), 256)
    sky = sc.demo_sky(128)
    light = fit.fit(torch.from_numpy(sky), levels=4)
    materials = synthetic.procedural_materials(mesh, seed=1, patches=8, alphas=(0.12, 0.35))
    views = _cameras(2, 256, 0.3, "view_")
    write_run(root / "run", mesh, views, light, materials)
    write_colmap(views, root / "cameras")
    envmap.write(root / "sky.exr", sky.astype(np.float32))
    fit.save(root / "light.json", light)
    mesh.to_trimesh().export(root / "mesh.ply")

    small, _ = atlas.parametrize(sc.demo_mesh(4), 128)
    truth = synthetic.procedural_materials(small, seed=1, patches=8, alphas=(0.12, 0.35))
    capture_cameras = _cameras(10, 128, 0.0, "view_")
    shots = synthetic.render_views(small, truth, fit.fit(torch.from_numpy(sky), levels=3), capture_cameras, "default")
    synthetic.write_capture(root / "capture", small, capture_cameras, shots)
    envmap.write(root / "photo.exr", np.asarray(shots[0][0], np.float32))

    from relight.geometry import synthetic as scenes

    obj, background = scenes.object_on_floor()
    handheld = scenes.handheld(24, width=480, height=360, focal=1.25 * 360)
    scenes.write_cluttered_capture(root / "photos", obj, background, handheld, step=5, samples=2)


def commands(root: Path) -> dict[str, tuple[list[str], str]]:
    r = str(root)
    return {
        "fit-light": (["fit-light", f"{r}/sky.exr", "--out", f"{r}/out/fit/light.json"], "128×256 map, 4 levels"),
        "render": (["render", "--mesh", f"{r}/mesh.ply", "--cameras", f"{r}/cameras", "--light", f"{r}/light.json",
                    "--out", f"{r}/out/render"], "pebble, 2 views of 256², SG"),
        "relight": (["relight", f"{r}/run", "--light", f"{r}/light.json", "--cameras", f"{r}/cameras", "--out",
                     f"{r}/out/relight"], "run: 256² atlas, 1020 lobes, 2 views of 256²"),
        "export": (["export", f"{r}/run", "--cameras", f"{r}/cameras", "--out", f"{r}/out/export"],
                   "same run, env 64×128"),
        "play": (["play", f"{r}/out/export/relighter.onnx", "--env", f"{r}/sky.exr", "--rotate", "4", "--out",
                  f"{r}/out/play.mp4"], "90 frames of a 64×128 env → MP4"),
        "intrinsic": (["intrinsic", f"{r}/photo.exr", "--out", f"{r}/out/intrinsic"], "one 128² view"),
        "train": (["train", f"{r}/capture", "--out", f"{r}/out/train", "--set", "iterations=5"],
                  "10 views of 128², default config, 5 iterations"),
        "reconstruct": (["reconstruct", f"{r}/photos", "--out", f"{r}/out/scene"],
                        "24 photos of 480×360, no masks, no mesh: SfM, auto masks, hull, atlas"),
    }


def measure(argv: list[str], env: dict) -> tuple[int, float, float, str]:
    """(exit status, peak RSS in GiB, wall s, last stderr line) of `relight ARGV` in a child.
    The child's high-water mark counts its pages from before the exec too, so this process
    stays small (no torch: the inputs are made in a child of their own)."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "relight.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env, text=True)
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    last = (err.strip().splitlines() or [""])[-1]
    return os.waitstatus_to_exitcode(status), usage.ru_maxrss / 2**20, wall, last


def write(result: dict, out: Path) -> None:
    """memory.{json,md} in `out` from the measured rows, with the thesis-size estimate and the
    machine header (taken now: torch is imported only after the children are done)."""
    from relight import memory
    from relight.report import machine_line, write_results

    thesis = memory.train_estimate(texels=900_000, lobes=1020, views=5, pixels_per_view=960 * 540, alphas=3,
                                   coverage=1 / 3)
    result = {**result, "thesis_estimate_gib": round(thesis.total / 2**30, 1),
              "thesis_parts_gib": {p.name: round(p.bytes / 2**30, 2) for p in thesis.parts},
              "available_gib": round(memory.available_bytes() / 2**30, 1)}
    result["header"] = machine_line(load=result["load_after"], load_start=result["load_before"], threads=1)
    lines = ["# Peak memory of each command (experiments/peak_rss.py)", "",
             f"{result['header']}. One process per command (its high-water RSS from `wait4`).", "",
             "| command | size | peak RSS | wall | exit |", "|---|---|---:|---:|---:|"]
    lines += [f"| `{r['command']}` | {r['size']} | {r['peak_rss_gib']:.2f} GiB | {r['wall_s']:.0f} s | {r['status']} |"
              for r in result["rows"]]
    parts = ", ".join(f"{k} {v} GiB" for k, v in result["thesis_parts_gib"].items())
    lines += ["", f"Thesis size (5 × 960 × 540 views, a third of each on the object, 900k texels, 1020 lobes, 3 basis "
              f"α): `relight.memory.train_estimate` gives {result['thesis_estimate_gib']} GiB ({parts}); "
              f"{result['available_gib']} GiB was available here, so `train` stops before it allocates "
              "(`check_fits`: 80 % of it).", ""]
    write_results(out, "memory", result, "\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="comma-separated commands (default: all)")
    parser.add_argument("--out", default="experiments/results")
    parser.add_argument("--rewrite", action="store_true", help="only rewrite memory.md from memory.json's rows")
    parser.add_argument("--make-inputs", metavar="DIR", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.make_inputs:
        make_inputs(Path(args.make_inputs))
        return
    if args.rewrite:
        old = json.loads((Path(args.out) / "memory.json").read_text())
        write({k: old[k] for k in ("rows", "load_before", "load_after")}, Path(args.out))
        return
    env = {**os.environ, "RELIGHT_THREADS": "1"}
    load = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        subprocess.run([sys.executable, __file__, "--make-inputs", str(root)], check=True, env=env)
        for name, (argv, size) in commands(root).items():
            if args.only and name not in args.only.split(","):
                continue
            code, rss, wall, last = measure(argv, env)
            rows.append({"command": name, "size": size, "status": code, "peak_rss_gib": round(rss, 2),
                         "wall_s": round(wall, 1), "note": "" if code == 0 else last})
            print(f"{name:12s} {size:45s} exit {code}  {rss:6.2f} GiB  {wall:7.1f} s  {rows[-1]['note']}",
                  file=sys.stderr)
    write({"rows": rows, "load_before": load, "load_after": os.getloadavg()}, Path(args.out))


if __name__ == "__main__":
    main()
