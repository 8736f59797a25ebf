"""`relight train` at the thesis's size: 5 views of 960 × 540, an atlas of ≥ 900k texels, 1020
lobes, 3 basis α — peak RSS, the phase times next to the thesis's (GPU, 2016), and the time to
relight one 960 × 540 view once its plan is built.

The capture is the demo's pebble (it cannot occlude itself, so `train` skips visibility; the
thesis's phase times do not include its precompute either) with procedural materials whose α
lie in the training basis (0.08, 0.2, 0.5), rendered by the SG renderer under the demo sky fitted
at 4 levels (1020 lobes), so the truth is in the model and the scores measure the optimiser.
`train` runs in a child process (its high-water RSS from `wait4`); this process makes the
capture in a child of its own first, so its pages do not count.

Usage: python experiments/thesis_size.py [--work DIR] [--out experiments/results] [--iterations 6]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

WIDTH, HEIGHT, VIEWS, RESOLUTION = 960, 540, 5, 1280
ALPHAS = (0.08, 0.2, 0.5)
# train's guard (`relight.memory.check_fits`) counts the transfer at full density and the
# visibility the pebble skips (21.9 GiB at this size; 80 % of the limit is allowed): the measured
# peak, not the bound, is what this experiment is for
MEMORY_LIMIT = "30G"
THESIS = {"lighting step": 10.2, "materials step": 7.0, "BRDF weights": 180.8, "one iteration": 201.0,
          "full optimisation": 29 * 60.0, "relight one view": 0.022}


def cameras(count: int, prefix: str, offset: float = 0.0, distance: float = 5.5):
    """`count` 960 × 540 cameras on an orbit, 40° horizontal field of view; at `distance` the
    pebble covers about a third of each frame."""
    from relight.inverse.synthetic import orbit_cameras

    return orbit_cameras(count, WIDTH, offset, prefix, elevations=(25.0, -5.0), distance=distance, height=HEIGHT)


def make_capture(work: Path) -> None:
    import torch

    from relight.geometry import atlas
    from relight.inverse import synthetic
    from relight.lighting import fit
    from relight.render import scene as sc

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    mesh, stats = atlas.parametrize(sc.demo_mesh(5), RESOLUTION)
    truth = synthetic.procedural_materials(mesh, seed=1, patches=10, alphas=ALPHAS)
    light = fit.fit(torch.from_numpy(sc.demo_sky(256)), levels=4)
    views = synthetic.render_views(mesh, truth, light, cameras(VIEWS, "view_"), "default")
    synthetic.write_capture(work / "capture", mesh, cameras(VIEWS, "view_"), views)
    covered = sum(int(m.sum()) for _, m in views)
    (work / "capture.json").write_text(json.dumps({"texels": stats["texels"], "covered_pixels": covered,
                                                   "lobes": int(len(light.sharpness)),
                                                   "seconds": round(time.perf_counter() - t0, 1)}))


def train(work: Path, iterations: int) -> dict:
    run = work / "run"
    argv = [sys.executable, "-m", "relight.cli", "train", str(work / "capture"), "--out", str(run), "--force",
            "--json", "--set", f"data.texture_resolution={RESOLUTION}", "--set", f"iterations={iterations}",
            "--set", f"material.alphas=[{', '.join(map(str, ALPHAS))}]"]
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=None, text=True,
                            env={**os.environ, "RELIGHT_THREADS": "1", "RELIGHT_MEMORY_LIMIT": MEMORY_LIMIT})
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    summary = json.loads(out) if code == 0 and out.strip() else {}
    return {"status": code, "peak_rss_gib": round(usage.ru_maxrss / 2**20, 2),
            "wall_s": round(time.perf_counter() - start, 1), "summary": summary}


def relight_one_view(work: Path) -> dict:
    """Plan (G-buffer + packed transfer) of one held-out 960 × 540 view, then the time of one
    new light's radiance on that plan (the median of 5)."""
    import numpy as np
    import torch

    from relight.inverse import rundir
    from relight.inverse.relighting import render_run
    from relight.lighting import fit
    from relight.render import scene as sc

    torch.set_num_threads(1)
    run = rundir.Run.load(work / "run")
    new = fit.fit(torch.from_numpy(sc.demo_sky(128, sun_elevation_deg=8.0, sun_azimuth_deg=200.0)), levels=4)
    t0 = time.perf_counter()
    r = render_run(run, cameras(1, "test_", 0.5), [new], keep_plan=True)[0]
    plan = time.perf_counter() - t0
    albedo, weights = (torch.from_numpy(a) for a in run.materials.flat())
    mu = r.amplitudes[0].float()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        with torch.no_grad():
            r.transfer.radiance(mu, albedo[r.texel], weights[r.texel])
        times.append(time.perf_counter() - t0)
    return {"plan_s": round(plan, 2), "relight_s": round(float(np.median(times)), 4),
            "pixels": int((r.alpha > 0).sum()), "transfer_gib": round(r.transfer.nbytes() / 2**30, 2)}


def export_one_view(work: Path) -> dict:
    """The app's relighter for the same held-out view (`relight export`, clustered PCA 256 × 16):
    the median frame time of onnxruntime on 1 thread over 20 frames after 3 warm-up, and the
    compression's error against the uncompressed relight (relighter.json)."""
    import statistics

    import numpy as np

    from relight.export.player import Relighter
    from relight.geometry.cameras import write_colmap
    from relight.render import scene as sc

    sparse, out = work / "test_sparse", work / "export"
    write_colmap(cameras(1, "test_", 0.5), sparse)
    argv = [sys.executable, "-m", "relight.cli", "export", str(work / "run"), "--cameras", str(sparse), "--out", str(out),
            "--clusters", "256", "--rank", "16", "--visibility", "off", "--no-nnls-check", "--force", "--json"]
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, env={**os.environ, "RELIGHT_THREADS": "1"})
    if done.returncode != 0:
        return {"status": done.returncode, "error": done.stderr.strip().splitlines()[-1:]}
    export_s = time.perf_counter() - start
    player = Relighter(out / "relighter.onnx", threads=1)
    env = sc.demo_sky(player.he, sun_elevation_deg=8.0, sun_azimuth_deg=200.0)[:, : player.we].astype(np.float32)
    env = np.ascontiguousarray(np.broadcast_to(env, (player.he, player.we, 3)))
    times = []
    for i in range(23):
        t0 = time.perf_counter()
        player.run(env)
        if i >= 3:
            times.append(time.perf_counter() - t0)
    info = player.info.get("compression", {})
    return {"status": 0, "export_s": round(export_s, 1), "frame_s": round(statistics.median(times), 4),
            "rank_rel_rmse": info.get("rank_rel_rmse_max"), "parity_rel_rmse": player.info.get("parity_rel_rmse_max")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="thesis_size_work")
    parser.add_argument("--out", default="experiments/results")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--note", default="", help="a line for the results file (e.g. what an earlier attempt measured)")
    parser.add_argument("--no-relight", action="store_true", help="train only: leave out the relight and export steps")
    parser.add_argument("--step", choices=["capture", "relight", "export"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    work = Path(args.work)
    if args.step == "capture":
        make_capture(work)
        return
    if args.step in ("relight", "export"):
        print(json.dumps((relight_one_view if args.step == "relight" else export_one_view)(work)))
        return
    work.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    if not (work / "capture.json").exists():
        subprocess.run([sys.executable, __file__, "--work", str(work), "--step", "capture"], check=True)
    capture = json.loads((work / "capture.json").read_text())
    print(f"capture: {capture}", file=sys.stderr)
    result = {"capture": capture, "train": train(work, args.iterations)}
    if result["train"]["status"] == 0 and not args.no_relight:
        done = subprocess.run([sys.executable, __file__, "--work", str(work), "--step", "relight"],
                              capture_output=True, text=True, check=True)
        result["relight"] = json.loads(done.stdout)
        done = subprocess.run([sys.executable, __file__, "--work", str(work), "--step", "export"],
                              capture_output=True, text=True, check=True)
        result["export"] = json.loads(done.stdout)
    result["load_before"], result["load_after"] = load, os.getloadavg()
    result["note"] = args.note
    write(result, Path(args.out))


def write(result: dict, out: Path) -> None:
    from relight.report import machine_line, write_results

    header = machine_line(load=result["load_after"], load_start=result["load_before"], threads=1)
    t, c = result["train"], result["capture"]
    lines = ["# `relight train` at the thesis's size (experiments/thesis_size.py)", "", f"{header}.", "",
             f"Capture: the demo pebble, {VIEWS} views of {WIDTH} × {HEIGHT} ({c['covered_pixels']} pixels on the "
             f"object), atlas {RESOLUTION}² ({c['texels']} texels), light {c['lobes']} lobes, basis α {ALPHAS}; "
             f"made in {c['seconds']} s.", "",
             f"`train`: exit {t['status']}, peak RSS **{t['peak_rss_gib']} GiB**, wall {t['wall_s']} s.", ""]
    if t["status"] == 0:
        s = t["summary"]
        rounds = max(1, s.get("steps", 1))
        phases, stages = s.get("phases_s", {}), s.get("stages_s", {})
        lines += [f"Training PSNR {s.get('train_psnr')}, loss {s.get('loss')}, {rounds} rounds, "
                  f"{s.get('pixels')} training pixels, {s.get('observed_texels')} observed texels; "
                  f"transfer: {s.get('transfer')}.", "",
                  "| phase | ours (s) | thesis (s, GPU 2016) |", "|---|---:|---:|"]
        thesis_of = {"light step": "lighting step", "materials step": "materials step",
                     "reduced step (with its material solves)": "BRDF weights"}
        for name, total in phases.items():
            ref = THESIS.get(thesis_of.get(name, ""), "")
            lines.append(f"| {name}, per round | {total / rounds:.1f} | {ref} |")
        lines.append(f"| one round (alternation / rounds) | {stages.get('alternation', 0) / rounds:.1f} | "
                     f"{THESIS['one iteration']} |")
        for name in ("observations", "visibility", "transfer"):
            if name in stages:
                lines.append(f"| {name} (once) | {stages[name]:.1f} | |")
        lines += [f"| full optimisation (all stages) | {sum(stages.values()):.0f} | {THESIS['full optimisation']:.0f} |",
                  ]
        r = result.get("relight")
        if r:
            lines.append(f"| relight one {WIDTH} × {HEIGHT} view after the plan | {r['relight_s']:.3f} | "
                         f"{THESIS['relight one view']} |")
        e = result.get("export", {})
        if e.get("status") == 0:
            lines.append(f"| the same view, exported relighter (onnxruntime, CPCA 256 × 16) | {e['frame_s']:.3f} | "
                         f"{THESIS['relight one view']} |")
        lines += ["", (f"Plan of that view: {r['plan_s']} s, {r['pixels']} pixels, transfer {r['transfer_gib']} GiB. "
                       if r else "Relighting a held-out view: not run (`--no-relight`). ")
                  + "The thesis's BRDF weights are its basis materials' α by gradient; ours is the reduced "
                  "Gauss–Newton light step, the nearest counterpart in cost.", "",
                  f"Thesis phases: {', '.join(f'{k} {v} s' for k, v in THESIS.items())}.", ""]
        if e.get("status") == 0:
            lines += [f"Exported relighter: `relight export` took {e['export_s']} s; compression error {e['rank_rel_rmse']} "
                      f"(relative RMSE against the uncompressed relight), onnxruntime parity {e['parity_rel_rmse']}.", ""]
        elif e:
            lines += [f"Exported relighter: failed ({e}).", ""]
    if result.get("note"):
        lines += [result["note"], ""]
    write_results(out, "thesis_size", result, "\n".join(lines))


if __name__ == "__main__":
    main()
