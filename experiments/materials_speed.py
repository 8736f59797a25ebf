"""Profile of `relight train`'s rounds at a mid size: the thesis-size scene (experiments/thesis_size.py:
the demo pebble, procedural materials with α in the basis, the demo sky at 4 levels) scaled down to
fit a few GiB and a few minutes, trained in this process under cProfile.

Writes `profile_LABEL.txt` (the cProfile listing, by cumulative and by own time) and
`result_LABEL.json` (phases_s and their CPU seconds, every `box_qp` call's CPU time, CPU and
wall time of `train`, the load average) into --work. The capture and train's transfer cache stay
in --work, so a second run (e.g. after a change to the solvers) profiles the rounds alone.

Usage: python experiments/materials_speed.py [--work DIR] [--views 3] [--width 480] [--height 270]
       [--resolution 640] [--iterations 2] [--label run]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import time
from pathlib import Path


def make_capture(work: Path, views: int, width: int, height: int, resolution: int) -> dict:
    import torch

    from relight.geometry import atlas
    from relight.inverse import synthetic
    from relight.lighting import fit
    from relight.render import scene as sc

    t0 = time.perf_counter()
    mesh, stats = atlas.parametrize(sc.demo_mesh(5), resolution)
    truth = synthetic.procedural_materials(mesh, seed=1, patches=10, alphas=ALPHAS)
    light = fit.fit(torch.from_numpy(sc.demo_sky(256)), levels=4)
    cams = synthetic.orbit_cameras(views, width, 0.0, "view_", elevations=(25.0, -5.0), distance=5.5,
                                   height=height)
    rendered = synthetic.render_views(mesh, truth, light, cams, "default")
    synthetic.write_capture(work / "capture", mesh, cams, rendered)
    info = {"texels": stats["texels"], "covered_pixels": sum(int(m.sum()) for _, m in rendered),
            "lobes": int(len(light.sharpness)), "seconds": round(time.perf_counter() - t0, 1)}
    (work / "capture.json").write_text(json.dumps(info))
    return info


ALPHAS = (0.08, 0.2, 0.5)


def _time_phases_in_cpu() -> dict[str, float]:
    """Make `Trainer.phase` also add each phase's CPU seconds (time.process_time) to the
    returned dict: wall times on a shared machine follow its load."""
    from contextlib import contextmanager

    from relight.inverse import train

    cpu: dict[str, float] = {}
    wall_phase = train.Trainer.phase

    @contextmanager
    def phase(self, name: str):
        c0 = time.process_time()
        with wall_phase(self, name):
            yield
        cpu[name] = cpu.get(name, 0.0) + time.process_time() - c0

    train.Trainer.phase = phase
    return cpu


def _time_box_qp() -> list[tuple[int, int, float]]:
    """Record (texels, K, CPU seconds) of every `solve.box_qp` call."""
    from relight.inverse import solve

    calls: list[tuple[int, int, float]] = []
    inner = solve.box_qp

    def box_qp(gram, rhs, upper):
        c0 = time.process_time()
        out = inner(gram, rhs, upper)
        calls.append((int(rhs.shape[0]), int(rhs.shape[1]), time.process_time() - c0))
        return out

    solve.box_qp = box_qp
    return calls


def _summarise_qp(calls: list[tuple[int, int, float]]) -> dict:
    by_k: dict[str, list] = {}
    for n, k, s in calls:
        entry = by_k.setdefault(f"K={k}", [0, 0, 0.0])
        entry[0] += 1
        entry[1] += n
        entry[2] = round(entry[2] + s, 2)
    return {k: {"calls": c, "problems": n, "cpu_s": s} for k, (c, n, s) in by_k.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="materials_speed_work")
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=270)
    parser.add_argument("--resolution", type=int, default=640)
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--label", default="run")
    args = parser.parse_args()
    import torch

    from relight.inverse.train import TrainConfig, train
    from relight import config as cfg

    torch.set_num_threads(1)
    cpu_phases = _time_phases_in_cpu()
    qp_calls = _time_box_qp()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "capture.json").exists():
        make_capture(work, args.views, args.width, args.height, args.resolution)
    capture = json.loads((work / "capture.json").read_text())
    config = cfg.load(TrainConfig, None, [f"data.texture_resolution={args.resolution}",
                                                 f"iterations={args.iterations}",
                                                 f"material.alphas=[{', '.join(map(str, ALPHAS))}]", "threads=1"])
    load0 = os.getloadavg()
    profile = cProfile.Profile()
    c0, w0 = time.process_time(), time.perf_counter()
    profile.enable()
    summary = train(work / "capture", work / "run", config, force=True)
    profile.disable()
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    text = io.StringIO()
    stats = pstats.Stats(profile, stream=text)
    stats.sort_stats("cumulative").print_stats(60)
    stats.sort_stats("tottime").print_stats(40)
    (work / f"profile_{args.label}.txt").write_text(text.getvalue())
    result = {"label": args.label, "capture": capture, "cpu_s": round(cpu, 1), "wall_s": round(wall, 1),
              "load_before": load0, "load_after": os.getloadavg(), "phases_s": summary["phases_s"],
              "phases_cpu_s": {k: round(v, 2) for k, v in cpu_phases.items()},
              "box_qp_cpu_s": _summarise_qp(qp_calls),
              "stages_s": summary["stages_s"], "train_psnr": summary["train_psnr"], "loss": summary["loss"],
              "pixels": summary["pixels"], "observed_texels": summary["observed_texels"], "texels": summary["texels"],
              "lobes": summary["lobes"], "peak_rss_gib": summary["peak_rss_gib"]}
    (work / f"result_{args.label}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
