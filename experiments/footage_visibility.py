"""`footage.fast` on a run with per-texel visibility: its error against the per-pixel path
(`relighting.render_run`, exact for the SG model with visibility) and its frame time.

RUN is a trained run whose run.json has "visibility" other than "off" (e.g. `bench inverse`'s
`ours` of a Mitsuba capture). It is copied first (the new light's visibility is cached in the
run's `cache/`, and the run is left as it was). Views: 2 of 256² around the object at
`--distance` (azimuth 30° / elevation 15°, 200° / −10°), under the run's own light and under
`--map` fitted at 4 levels; then one 960 × 540 frame under the map. Error per covered pixel:
max over channels of |fast − per-pixel| / the per-pixel mean over the coverage, as
experiments/footage_speed.py; beside it the fast path with the shadowing left out
(visibility "off"), which is what the factors correct.

    .venv/bin/python experiments/footage_visibility.py RUN [--map hilly_terrain_01_1k] [--distance 3.2]
"""

from __future__ import annotations

import argparse
import copy
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _stats(e: np.ndarray) -> dict:
    return {"mean": float(e.mean()), "p99": float(np.percentile(e, 99)), "max": float(e.max())}


def _error(got: np.ndarray, want: np.ndarray, covered: np.ndarray) -> np.ndarray:
    return np.abs(got - want)[covered].max(-1) / want[covered].mean()


def main() -> int:
    sys.path.insert(0, str(ROOT))
    from relight.bench.footage import _look_at, _spherical
    from relight.files import shared_data
    from relight.footage import fast
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run
    from relight.lighting import envmap, fit
    from relight.report import machine, machine_line, write_results

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--map", default="hilly_terrain_01_1k")
    parser.add_argument("--distance", type=float, default=3.2)
    parser.add_argument("--label", default=None, help="what the run is, for the results file (default: its name)")
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_start = os.getloadavg()
    tmp = tempfile.TemporaryDirectory(prefix="footage-visibility-")
    shutil.copytree(args.run, Path(tmp.name) / "run", ignore=shutil.ignore_patterns("checkpoints"))
    run = Run.load(Path(tmp.name) / "run")
    if run.info.get("visibility", "off") == "off":
        print(f"{args.run}: the run has no per-texel visibility", file=sys.stderr)
        return 2
    new = fit.fit(torch.from_numpy(envmap.read(shared_data("hdri", f"{args.map}.hdr"))), levels=4)
    views = [_look_at("a", _spherical(30.0, 15.0, args.distance), 256, 256),
             _look_at("b", _spherical(200.0, -10.0, args.distance), 256, 256)]
    plain = copy.copy(run)
    plain.info = {**run.info, "visibility": "off"}
    rows = {}
    for name, light in (("the run's own light", run.light), (args.map, new)):
        t0 = time.perf_counter()
        renderer = fast.FrameRenderer(run, [light])
        build_s = time.perf_counter() - t0
        unshadowed = fast.FrameRenderer(plain, [light])
        errors, errors_off, per_pixel_s = [], [], []
        for camera in views:
            t0 = time.perf_counter()
            want = render_run(run, [camera], [light])[0]
            per_pixel_s.append(time.perf_counter() - t0)
            covered = want.alpha > 0
            got, alpha = renderer.render(camera)
            assert np.array_equal(alpha > 0, covered), "the fast path's coverage differs"
            errors.append(_error(got[0], want.images[0], covered))
            errors_off.append(_error(unshadowed.render(camera)[0][0], want.images[0], covered))
        rows[name] = {"build_s": build_s, "shadowing_s": renderer.shadow_s, "per_pixel_256_s": per_pixel_s,
                      "fast": _stats(np.concatenate(errors)), "fast_unshadowed": _stats(np.concatenate(errors_off))}
        print(name, rows[name], file=sys.stderr, flush=True)
    frame = _look_at("t", _spherical(30.0, 15.0, args.distance), 960, 540)
    renderer.render(frame)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        got, _ = renderer.render(frame)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    unshadowed.render(frame)
    unshadowed_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    want = render_run(run, [frame], [new])[0]
    per_pixel_s = time.perf_counter() - t0
    big = _stats(_error(got[0], want.images[0], want.alpha > 0))
    load_end = os.getloadavg()
    m = machine()
    result = {"machine": m, "load": [list(load_start), list(load_end)], "run": args.label or args.run.name,
              "visibility": run.info["visibility"], "map": args.map, "rows": rows,
              "frame_960x540": {"fast_s": min(times), "fast_unshadowed_s": unshadowed_s, "per_pixel_s": per_pixel_s,
                                "fast_error": big}}
    pct = lambda s: f"{100 * s['mean']:.1f} % | {100 * s['p99']:.1f} % | {100 * s['max']:.0f} %"  # noqa: E731
    lines = [
        "# footage.fast on a run with per-texel visibility (experiments/footage_visibility.py)", "",
        machine_line(m, load_end, load_start) + ".", "",
        f"Run: {args.label or args.run.name} (visibility \"{run.info['visibility']}\"). Views: 2 of 256² at distance {args.distance}; "
        "error per covered pixel: max over channels of |fast − per-pixel| / the per-pixel mean over the coverage.", "",
        "| light | fast: mean | p99 | max | shadowing left out: mean | p99 | max | build (s) | of it the factors (s) |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {k} | {pct(r['fast'])} | {pct(r['fast_unshadowed'])} | {r['build_s']:.1f} | {r['shadowing_s']:.1f} |"
          for k, r in rows.items()], "",
        f"One 960 × 540 frame under {args.map}: fast {min(times):.3f} s ({unshadowed_s:.3f} s with the shadowing left "
        f"out), per-pixel {per_pixel_s:.1f} s; the fast frame's error: {pct(big)} (mean | p99 | max).", "",
    ]
    write_results(args.out, "footage_visibility", result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
