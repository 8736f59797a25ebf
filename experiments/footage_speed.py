"""Frames/s of `relight footage`'s relighting at 960 × 540 after registration: the per-pixel
path (`relighting.render_run`, the renderer's transfer per frame) against the fast one
(`footage.fast.FrameRenderer`, tables per light: its compiled loop, `render`, and the eager
torch form it replaced, `render_reference` in float32), on the same run and frames, and the
error of fast against per-pixel.

Scene: `relight bench footage`'s (the procedural pebble, 128² atlas, 200 patches, basis α 0.12
/ 0.35, the demo sky with a soft sun as the capture light; the new light noon_grass_1k from
../shared/data/hdri fitted at `--levels`, the demo sky turned when absent), its clip path
(an arc at elevation 12° ± 4°) at 960 × 540 with the frames' poses given. The footage frame is
the per-pixel render under the capture light at the bench's exposure (99th percentile 0.9),
8-bit sRGB as a camera gives it.

Rows: per-frame render time of each path (old and new light in one call, as `footage` asks),
wall and CPU (`time.process_time`: the machine is shared); the split of a frame's relight
step (G-buffer, shading, ratio / soft mask / exposure, sRGB encode, PNG read + decode, the
stored result); `footage` end to end over a folder of `--pipeline-frames` frames with
`--cameras`, 1 and 2 worker processes (its `relight_frames_per_s`, and the workers' CPU
seconds); the fast path's build (once per light and process: per light frame of a light
video) and the light-video rate it implies; the error of fast against per-pixel — the renders
(per light, over the coverage, relative to the mean), and the 8-bit ratio/replace outputs;
the SG lobes per slice (1 vs the preset's 3) as the accuracy/speed knob; the compiled loop
against the eager float64 form; the diffuse alternative (texel-space pass gathered nearest)
against the per-pixel diffuse. Ray's rows are measured when Ray is installed.

    .venv/bin/python experiments/footage_speed.py [--fast-frames 12] [--old-frames 2] [--pipeline-frames 48]
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _stats(errors: np.ndarray) -> dict:
    return {"mean": float(errors.mean()), "p99": float(np.percentile(errors, 99)), "max": float(errors.max())}


def _render_error(got: np.ndarray, want: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Per covered pixel: max over channels of |got − want|, over the mean of `want` there."""
    return np.abs(got - want)[covered].max(-1) / max(float(want[covered].mean()), 1e-30)


def _texel_diffuse(run, light, camera):
    """The texel-space alternative for the diffuse term: `albedo · D μ` at every texel sample
    (the renderer's diffuse transfer at the sample's normal), gathered nearest per pixel."""
    from relight.geometry import atlas, gbuffer
    from relight.inverse.transfer import pack
    from relight.render import shading

    mesh = run.scene.mesh
    samples = atlas.texel_samples(mesh)
    xi, lam, (mu,), _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)], 1e-6)
    n = torch.from_numpy(samples.normal).float()
    surface = shading.Surface(n, n, torch.ones_like(n), torch.zeros_like(n[:, :1]), torch.ones_like(n[:, 0]))
    albedo = torch.from_numpy(run.materials.flat()[0])[torch.from_numpy(samples.texel)]
    with torch.no_grad():
        values = pack([surface], xi.float(), lam.float(), [], None).radiance(mu.float(), albedo, torch.zeros(len(n), 0))
    row = np.full(mesh.resolution ** 2, -1, np.int64)
    row[samples.texel] = np.arange(len(samples.texel))
    g = gbuffer.cast(mesh, [camera])[0]
    view = camera.center[None] - g.position.reshape(-1, 3)
    front = (g.normal.reshape(-1, 3) * view).sum(-1) > 0
    image = np.zeros((camera.height * camera.width, 3), np.float32)
    hit = g.hit.reshape(-1)
    image[hit] = values.numpy()[row[g.texel.reshape(-1)[hit]]] * front[hit, None]
    return image.reshape(camera.height, camera.width, 3)


DECISIONS = [
    "## Decisions",
    "",
    "- One compiled loop per frame (`footage._kernels.shade`, numba, one thread): per covered pixel the "
    "interpolated normal, position and texel, the diffuse table, per basis α the slice's lobes and the prefiltered "
    "light, and the bright lobes by the renderer's rule, in float64 from float32 tables; it replaced ~100 eager "
    "torch operations over the covered pixels (memory-bound), which stay as `render_reference`, the tests' oracle "
    "(the compiled frame against it in float64 above). What is left of a frame is the specular tables' lookups, "
    "six per pixel at ~100–160 ns each (in a micro-benchmark: coordinates 40 ns, the 8 corners × 6 channels and "
    "their interpolation 65 ns, one exp per channel 50 ns; scattered and coherent directions cost the same, so it "
    "is arithmetic, not cache misses, and visiting the pixels in 8–32 px tiles changed nothing); atan2/acos by a "
    "polynomial (4e-8 rad) took the coordinates from 40 to 23 ns. `prange` was not used: the footage runs one "
    "worker process per core.",
    "- The relight step after the render (`shade.combine`: ratio, soft mask, exposure; and the sRGB encode) is one "
    "float32 pass each (`_kernels.blend`, the same arithmetic as the numpy form, tested against it) and an exact "
    "8-bit encode by thresholds (`frames.encode_thresholds`: the first float32 of each code under the formula, "
    "tested at every threshold and its neighbours); 8-bit decoding is a 256-entry table of the formula's values.",
    "- The specular shading rate (one response per 2 × 2 block of agreeing normals) was removed with the eager "
    "render: it saved 1.5× of the eager chain at a 9 % 99th-percentile error on the new light, and the loop "
    "leaves it little to save.",
    "- Diffuse: irradiance/π over the normal (a 64 × 128 table of the renderer's clamped-cosine integral, "
    "bilinear) × the texel's albedo, not the texel-space pass `albedo · D μ` gathered nearest: the per-pixel path "
    "shades each pixel with its own interpolated normal and a texel spans several pixels at 960 × 540, so the texel "
    "pass is off by the normal's change inside a texel (largest at a sun's terminator; table above). The texel pass "
    "would carry per-texel visibility; runs with visibility instead scale the table by a per-texel shadowing factor "
    "(experiments/results/footage_visibility.md).",
    "- Specular: the light prefiltered by the slice's own SG lobes, F(b, λ) on lat-long grids over √2-spaced "
    "sharpness levels (trilinear in log F per lobe), × each lobe's horizon clip × the ratio of "
    "the exact slice's directional albedo to the lobes' at n·ωo (without it the table path was 1–4 % low in development runs: the "
    "renderer's exact route gives broad light the GGX tail the SG lobes miss). Chosen over per-texel view samples, "
    "which need thousands of view directions per texel for the 5°-wide slice of α = 0.12.",
    "- Bright compact lobes (≥ 2 % of a light's energy, narrower than ~11°, at most 4: a sun) per pixel by the "
    "renderer's own per-pair rule (exact GGX on its ring rule where the lobe is ≥ 4 × sharper than the slice, else SG "
    "products): in the tables such a lobe was the largest error (in a development run, 17 % mean on a sky whose sun "
    "the fit put into one λ = 205 lobe; per pixel 0.1 %; tests/footage/test_fast.py renders such a sun).",
    "- Per light, not per frame: the tables take the build time above, once per light (the recovered and the new "
    "one together) and per worker process; a light video rebuilds them per light frame, which then dominates (the "
    "light-video rate above).",
    "",
]


# The split of a frame before the compiled loops (commit f14e0db: eager torch shading, numpy
# post-processing), the same scene and first frame, timers around each call, measured once at
# load average 0.9–1.7 on this machine: (wall s, CPU s)
BEFORE = {"G-buffer (Embree primary rays)": (0.059, 0.054),
          "shading (the rest of the render: eager interpolation, tables, bright lobes)": (0.36, 0.36),
          "ratio, soft mask, exposure (`shade.combine`)": (0.10, 0.10),
          "sRGB encode": (0.044, 0.044), "decode (PNG read, sRGB decode)": (0.034, 0.034),
          "relight step (`relight_frame`)": (0.53, 0.49)}


# `relight footage --cameras`, 48 frames of 960 × 540, before the tables were built once in the
# parent (commit 8ba45ab: each worker built them and loaded the loop; float frames sent; the
# workers spawned at the stage's start), load average 0.3 at the start, 1.5 at the end:
# (stage s, frames/s, first result s, frames/s after it)
BEFORE_PIPELINE = {"1 process": (13.6, 3.53, 1.6, 3.92), "2 worker processes": (12.3, 3.91, 4.0, 5.54),
                   "Ray, 1 worker": (21.0, 2.29, 7.7, 3.53), "Ray, 2 workers": (15.1, 3.17, 7.5, 6.04)}


def _before_pipeline_lines() -> list[str]:
    return ["Before (commit 8ba45ab: every worker built the tables itself and loaded the loop, float32 frames sent, "
            "the workers spawned at the stage's start; load average 0.3–1.5):", "",
            "| engine | relight stage (s) | frames/s | first result after (s) | frames/s after it |",
            "|---|---|---|---|---|",
            *[f"| {k} | {a:.1f} | {b:.2f} | {c:.1f} | {d:.2f} |" for k, (a, b, c, d) in BEFORE_PIPELINE.items()], ""]


def _f(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _first_call_lines(r: dict) -> list[str]:
    fc = r.get("first_call")
    if not fc:
        return [f"The loop's first call in this process: {r['first_call_s']:.1f} s.", ""]
    load, compile_ = fc["cached"], fc["empty_cache"]
    return [
        "The compiled loop's first call in a fresh process (a subprocess: the run loaded, the tables built, then "
        "two renders of the first frame), with numba's cache as `relight footage` finds it and with an empty cache "
        "(`NUMBA_CACHE_DIR` a new folder: what a fresh checkout, or the first run after `footage/_kernels.py` "
        "changed, does):",
        "",
        "| numba cache | first render wall / CPU (s) | second render wall / CPU (s) | cache hits / misses (`shade`) |",
        "|---|---|---|---|",
        *[f"| {label} | {row['first_wall_s']:.2f} / {row['first_cpu_s']:.2f} | {row['second_wall_s']:.2f} / "
          f"{row['second_cpu_s']:.2f} | {row['hits']} / {row['misses']} |"
          for label, row in (("present", load), ("empty", compile_))],
        "",
        "The 8.8 s the first measurement gave as \"the loop's first call loads its compiled code from numba's cache\" "
        "was a compile: the cache lives beside the source (`__pycache__`, keyed by the source file's modification "
        "time and size), and that run's checkout had none; with two workers both compiled it at once. Now "
        "`relight footage` with workers loads (or compiles, once) every loop in its own process before the workers' "
        "first frames (`pipeline.warm`), so they load it from the cache.",
        "",
    ]


_FIRST_CALL = """
import json, sys, time
import torch
torch.set_num_threads(1)
from relight.footage import fast, _kernels
from relight.inverse.rundir import Run
from relight.geometry.cameras import read_colmap
run = Run.load(sys.argv[1])
camera = read_colmap(sys.argv[2])[0]
renderer = fast.FrameRenderer(run, [run.light, run.light])
out = {}
for name in ("first", "second"):
    t0, c0 = time.perf_counter(), time.process_time()
    renderer.render(camera)
    out[name + "_wall_s"], out[name + "_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
stats = _kernels.shade.stats
out["hits"], out["misses"] = sum(stats.cache_hits.values()), sum(stats.cache_misses.values())
print(json.dumps(out))
"""


def _first_call(run_dir: Path, cameras: Path, cache_dir: str | None) -> dict:
    """The compiled loop's first and second call in a fresh process (module `_FIRST_CALL`)."""
    import json
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    done = subprocess.run([sys.executable, "-c", _FIRST_CALL, str(run_dir), str(cameras)], env=env,
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _left(r: dict) -> list[str]:
    """The comparison with the split before, and what is left."""
    split = r["split"]
    step = r["relight_step_s"]
    p = r["pipeline"]
    one, two = p.get("1 process"), p.get("2 worker processes")
    cpu_frame = sum(split[k]["cpu_s"] for k in split if not k.startswith("relight step"))
    lines = [
        "## Before the compiled loops",
        "",
        "The same split measured before this change (commit f14e0db, the first frame, load average 0.9–1.7):",
        "",
        "| part | wall (s) | CPU (s) |",
        "|---|---|---|",
        *[f"| {k} | {w:.3f} | {c:.3f} |" for k, (w, c) in BEFORE.items()],
        "",
        "## What is left",
        "",
        f"- The issue's target is ≥ 5 frames/s at 960 × 540 (aim 30). A frame now costs {cpu_frame:.2f} CPU s end to "
        f"end ({step['cpu_s']:.2f} the relight step, {step['wall_s']:.2f} s of wall time with its shading in "
        f"{r.get('threads', 1)} threads; before the compiled loops: 0.49 + 0.03 decode). Measured here (load "
        f"{r['load_average'][0][0]:.1f}–{r['load_average'][1][0]:.1f}): "
        + (f"{one['relight_frames_per_s']:.2f} frames/s with 1 process and {two['relight_frames_per_s']:.2f} with 2 "
           f"worker processes over the whole stage of {r['pipeline_frames']} frames, the tables' build included "
           f"({one['steady_frames_per_s']:.2f} / {two['steady_frames_per_s']:.2f} after the first result): the target "
           + ("is met by the default (1 process)" if one["relight_frames_per_s"] >= 5 else "is not met over the stage")
           if one and two else "-")
        + ". 30 frames/s is not in reach of this design on these cores: the shading loop's table lookups "
        "(six per pixel, ~100 ns each of interpolation and exp) are ~0.15 CPU s a frame.",
        *([f"- 2 worker processes ({two['relight_frames_per_s']:.2f} frames/s) are slower than 1 process "
           f"({one['relight_frames_per_s']:.2f}), which shades each frame in both cores' threads: the workers' start "
           f"costs CPU, which on 2 cores is wall time ({two['cpu_s_per_frame']:.2f} against "
           f"{one['cpu_s_per_frame']:.2f} CPU s per frame, "
           f"{(two['cpu_s_per_frame'] - one['cpu_s_per_frame']) * r['pipeline_frames']:.1f} CPU s over the clip: the "
           "workers' imports, the context's hand-over, the loops' load), and the first result waits for them. "
           "Workers pay on more cores, or where the per-pixel path (`--renderer per-pixel`) makes a frame seconds long."]
          if one and two and two["relight_frames_per_s"] < one["relight_frames_per_s"] else []),
        "- Done since: the shading of a frame split over the process's cores (`FrameRenderer.render(camera, "
        "threads)`: the compiled loop releases the GIL; the same bits), the tables built once (in `footage`'s "
        "process) and handed to the workers with the run, the loops warmed there, the workers started before the "
        "poses, frames sent as 8-bit codes.",
        "- Next: fork the workers after the tables are built and the loops loaded (no imports, no copy of the context, the "
        "tables shared copy-on-write; needs care with the decode thread and Embree's threads in the parent); the "
        "parent relighting frames itself while the workers start. The G-buffer by a rasteriser (a z-buffer over the mesh's triangles in the loop, tested against "
        "`gbuffer.cast`) instead of Embree's primary rays. Decoding runs a few frames ahead in a thread (measured "
        "above without it: the split's decode row).",
        "- Runs with per-texel visibility take the fast path too, with per-texel shadowing factors built once per "
        "light (`fast.shadowing`): their error and frame time are in experiments/results/footage_visibility.md.",
        "",
    ]
    return lines


def markdown(r: dict) -> list[str]:
    """The results file's lines from the result `r` (what main writes to the JSON)."""
    from relight.report import machine_line

    w, h = r["size"]
    name = next(k for k in r["lights"] if k != "capture")
    default = "3 SG lobes (default)"

    def err(row):
        return f"{100 * row['mean']:.2f} % | {100 * row['p99']:.1f} % | {100 * row['max']:.0f} %"

    v = r["variants"]
    pp = r["per_pixel_render_s"]
    step = r["relight_step_s"]
    lines = [
        f"# relight footage: relighting speed at {w} × {h}",
        "",
        f"{machine_line(r['machine'], r['load_average'][1], r['load_average'][0], threads=1)} (shared machine: other "
        "jobs ran beside this one; CPU seconds are this process's `time.process_time`, which their load inflates less "
        "than the wall clock).",
        "",
        f"Run: `relight bench footage`'s scene (the procedural pebble, 128² atlas, 200 patches, basis α 0.12 / 0.35), "
        f"lights of {r['lights']['capture']} (capture, the demo sky) and {r['lights'][name]} lobes ({name}, {r['light_levels']} HEALPix levels"
        f" and peaks); frames on the bench's clip path at {w} × {h} with their poses given, "
        f"{r['covered_pixels']} covered pixels in the first. Per-pixel: `relighting.render_run` (the packed "
        "transfer of the frame's pixels, then one product per light). Fast: `footage.fast.FrameRenderer` (module notes: "
        "tables per light, bright lobes per pixel by the renderer's rule), by its compiled loop (`render`) and by the "
        "eager torch form it replaced (`render_reference` in float32: the fast path before the loop). All render the "
        "recovered and the new light in one call, as `relight footage` does; medians over the frames.",
        "",
        "## Frames/s",
        "",
        "| | per-pixel | fast, eager torch (before) | fast, compiled | compiled vs eager |",
        "|---|---|---|---|---|",
        f"| render of a frame, wall (s) | {np.median(pp):.1f} | {v['eager torch, 3 SG lobes (before)']['render_s']:.3f} | "
        f"{v[default]['render_s']:.3f} | {v['eager torch, 3 SG lobes (before)']['render_s'] / v[default]['render_s']:.1f}× |",
        f"| render of a frame, CPU (s) | - | {v['eager torch, 3 SG lobes (before)']['render_cpu_s']:.3f} | "
        f"{v[default]['render_cpu_s']:.3f} | {v['eager torch, 3 SG lobes (before)']['render_cpu_s'] / v[default]['render_cpu_s']:.1f}× |",
        f"| relight step of a frame (`pipeline.relight_frame`: render, ratio, soft mask, exposure, sRGB), wall / CPU (s) | "
        f"≈ {np.median(pp):.0f} (the render + the same steps) | - | {step['wall_s']:.3f} / {step['cpu_s']:.3f} | |",
        "",
        f"Build of the fast path's tables (once per light, old + new together; `relight footage` builds them in "
        f"its own process and hands them to its workers): "
        f"{r['build']['total_s']:.1f} s (diffuse {r['build']['diffuse_s']:.1f} s, specular {r['build']['specular_s']:.1f} s; "
        f"{r['build']['bright_lobes']} bright lobe(s) per pixel). A light video rebuilds the tables per light frame: "
        f"{r['light_video_frames_per_s']:.2f} frames/s when every frame has its own light (build + render).",
        "",
        *_first_call_lines(r),
        "",
        f"## Split of a frame's relight step (compiled path, {r.get('threads', 1)} shading thread(s) as `footage` in "
        "1 process, first frames, medians)",
        "",
        "| part | wall (s) | CPU (s) |",
        "|---|---|---|",
        *[f"| {part} | {row['wall_s']:.4f} | {row['cpu_s']:.4f} |" for part, row in r["split"].items()],
        "",
        "G-buffer: `gbuffer.primary_hits` (Embree, the rays of the mesh's screen box, one thread); shading: the rest "
        "of `FrameRenderer.render` (the loop, and the images' allocation); decode: what `relight footage` does per "
        "input frame before the relight step (PNG read, sRGB decode); store: its per-frame result file.",
        "",
        f"## `relight footage --cameras`, {r['pipeline_frames']} frames of {w} × {h}, relight stage",
        "",
        "| engine | relight stage (s) | frames/s | first result after (s) | frames/s after it | CPU s per frame | "
        "workers' start (s) | tables (s) | whole job (s) |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {label} | {row['relight_s']:.1f} | {row['relight_frames_per_s']:.2f} | {row['first_s']:.1f} | "
          f"{row['steady_frames_per_s']:.2f} | {row['cpu_s_per_frame']:.3f} | {_f(row.get('engine_start_s'), '.2f')} | "
          f"{_f(row.get('tables_s'), '.2f')} | {_f(row.get('time_s'), '.1f')} |"
          for label, row in r["pipeline"].items()],
        "",
        "The workers start before the poses (here `--cameras`: read in a moment, so the stage waits for the workers' "
        "imports); the stage is everything after the poses: the tables' build, once, in this process (the tables "
        "column), with workers the compiled loops loaded here once (`pipeline.warm`) and the context (run + tables) "
        "handed over once per worker (through a queue a local worker takes its copy from at its first frame; one object in Ray's store), "
        "then the frames, sent as their 8-bit codes. Each row: the engine's median of "
        f"{len(next(iter(r['pipeline'].values())).get('runs', [0]))} runs (by stage time; of an even count the slower "
        "middle one), the engines run in turn "
        "(1-minute load average at each run's start: "
        + "; ".join(f"{label} " + ", ".join(f"{x['load_1min']:.1f}" for x in row.get("runs", []))
                    for label, row in r["pipeline"].items()) + "). Workers' start: the time `footage` took to start them (they go on "
        "importing in the background). After the first result: (frames − workers) / (stage − first result's time). "
        "CPU s per frame: this process's and its finished children's (`getrusage`) over the run; Ray's workers are not "
        "this process's children, so Ray's rows count this process only. Whole job: `footage`'s `time_s` (loading, "
        "poses, stage, H.264/PNG output). " + (r["ray_note"] or ""),
        "",
        *_before_pipeline_lines(),
        "",
        "## Error of fast against per-pixel (first "
        f"{len(pp)} frames)",
        "",
        "Renders: per covered pixel, max over channels of |fast − per-pixel| / (per-pixel mean over the coverage); "
        "the fast path's knobs beside its default (render time per frame, median; build once per light).",
        "",
        "| fast path | render (s) | frames/s | CPU s per frame | build (s) | light | mean | 99th percentile | max |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {label} | {row['render_s']:.3f} | {1 / row['render_s']:.2f} | {row['render_cpu_s']:.3f} | "
          f"{row['build_s']:.1f} | {k} | {err(row[k])} |"
          for label, row in v.items() for k in row if k not in ("render_s", "render_cpu_s", "build_s")],
        "",
        "The compiled loop against the eager form in float64 on the same tables (all covered pixels of the first "
        "frames, relative to the mean): "
        + ", ".join(f"{k} max {row['max']:.1e}, mean {row['mean']:.1e}" for k, row in r["compiled_vs_float64"].items())
        + "; against the eager float32 form (before): "
        + ", ".join(f"{k} max {row['max']:.1e}" for k, row in r["compiled_vs_float32"].items()) + ".",
        "",
        "The relit 8-bit output (the footage frame is the per-pixel render under the capture light at the bench's "
        "exposure, sRGB-encoded), fast against per-pixel, over the coverage:",
        "",
        "| mode | mean abs. difference (8-bit levels) | pixels > 2 levels | max | PSNR (dB) |",
        "|---|---|---|---|---|",
        *[f"| {m} | {row['mean_levels']:.2f} | {100 * row['over_2_levels']:.2f} % | {row['max_levels']:.0f} | "
          f"{row['psnr_db']:.1f} |" for m, row in r['output_error_8bit'].items()],
        "",
        "Diffuse term alone (specular weights 0, the new light, first frame), against the per-pixel diffuse:",
        "",
        "| diffuse | mean | 99th percentile | max |",
        "|---|---|---|---|",
        *[f"| {k} | {err(row)} |" for k, row in r['diffuse_alternatives'].items()],
        "",
    ]
    return lines + DECISIONS + _left(r)


def _timed(f, *args):
    t0, c0 = time.perf_counter(), time.process_time()
    out = f(*args)
    return out, time.perf_counter() - t0, time.process_time() - c0


def _children_cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    s = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime + s.ru_utime + s.ru_stime


def main() -> None:
    from relight.bench.footage import _lights, _look_at, _spherical
    from relight.files import atomic_savez
    from relight.footage import fast, shade
    from relight.footage import frames as fio
    from relight.footage.pipeline import Context, Job, footage, relight_frame, usable_cores
    from relight.geometry import gbuffer
    from relight.geometry.atlas import parametrize
    from relight.geometry.cameras import write_colmap
    from relight.inverse import synthetic
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run, write_run
    from relight.lighting import fit
    from relight.render.scene import demo_sky
    from relight.report import machine, write_results

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast-frames", type=int, default=12)
    parser.add_argument("--old-frames", type=int, default=2)
    parser.add_argument("--pipeline-frames", type=int, default=48)
    parser.add_argument("--repeats", type=int, default=3, help="rounds of the `footage` rows (engines in turn)")
    parser.add_argument("--levels", type=int, default=2, help="HEALPix levels of the lights (the bench's: 2)")
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    parser.add_argument("--from-json", default=None, help="only rewrite the .md from this results .json")
    args = parser.parse_args()
    if args.from_json:
        import json

        result = json.loads(Path(args.from_json).read_text())
        write_results(args.out, "footage_speed", result, "\n".join(markdown(result)) + "\n")
        return
    torch.set_num_threads(1)
    cores = usable_cores()
    load_start = os.getloadavg()
    width, height = (int(v) for v in args.size.split("x"))
    import trimesh

    tmp = tempfile.TemporaryDirectory(prefix="footage-speed-")
    work = Path(tmp.name)
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = parametrize(mesh, 128)
    materials = synthetic.procedural_materials(am, seed=3, patches=200, alphas=(0.12, 0.35), variation=0.4)
    capture = fit.fit(torch.from_numpy(demo_sky(64, sun_radiance=3.0, sun_radius_deg=8.0)), levels=args.levels)
    train = [_look_at(f"v{i:02d}.png", _spherical(360.0 * i / 16, 30.0 if i % 2 else -5.0, 2.5), width, height)
             for i in range(16)]
    write_run(work / "run", am, train, capture, materials)
    run = Run.load(work / "run")
    name, new = _lights(["noon_grass_1k"], args.levels)[0]
    frames = max(args.fast_frames, args.old_frames, args.pipeline_frames)
    clip = [_look_at(f"{k:05d}.png", _spherical(10.0 + 120.0 * k / max(frames - 1, 1),
                                                12.0 + 4.0 * math.sin(2 * math.pi * k / max(frames - 1, 1)), 2.6),
                     width, height) for k in range(frames)]
    lights = [run.light, new]
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731

    # the fast path's build, and its renders: compiled (the default and one lobe), eager (before)
    default, before = "3 SG lobes (default)", "eager torch, 3 SG lobes (before)"
    variants = {default: {}, "1 SG lobe (--quality draft's count)": {"lobes": 1}}
    renderers, builds = {}, {}
    for label, kwargs in variants.items():
        t0 = time.perf_counter()
        renderers[label] = fast.FrameRenderer(run, lights, **kwargs)
        builds[label] = time.perf_counter() - t0
    renderer = renderers[default]
    _, first_call_s, _ = _timed(renderer.render, clip[0])
    for r in renderers.values():
        r.render(clip[0])
    build = {"total_s": builds[default], "diffuse_s": renderer.diffuse_s,
             "specular_s": renderer.specular_s, "lobes": int(sum(len(lt) for lt in lights)),
             "bright_lobes": int(len(renderer.bright[1]))}
    log("build", build)
    threaded = f"3 SG lobes, {cores} threads (what `footage` uses in 1 process)"
    renders = {**{label: r.render for label, r in renderers.items()},
               threaded: lambda camera: renderer.render(camera, cores),
               before: lambda camera: renderer.render_reference(camera, torch.float32)}
    builds[before] = builds[threaded] = builds[default]
    times = {label: [] for label in renders}
    cpu = {label: [] for label in renders}
    fast_out = {}
    for k, camera in enumerate(clip[:args.fast_frames]):
        for label, render in renders.items():
            out, wall, c = _timed(render, camera)
            times[label].append(wall)
            cpu[label].append(c)
            if k < args.old_frames or label == default:
                fast_out[(k, label)] = out
    fast_s = times[default]
    log("fast render s", {k: np.median(t) for k, t in times.items()})

    # the compiled loop against the eager float64 form
    vs64, vs32 = {0: [], 1: []}, {0: [], 1: []}
    for k, camera in enumerate(clip[:args.old_frames]):
        want, alpha = renderer.render_reference(camera, torch.float64)
        covered = alpha > 0
        for i in (0, 1):
            vs64[i].append(_render_error(fast_out[(k, default)][0][i], want[i], covered))
            vs32[i].append(_render_error(fast_out[(k, default)][0][i], fast_out[(k, before)][0][i], covered))
    light_names = {0: "capture light", 1: name}
    compiled_vs_float64 = {light_names[i]: _stats(np.concatenate(e)) for i, e in vs64.items()}
    compiled_vs_float32 = {light_names[i]: _stats(np.concatenate(e)) for i, e in vs32.items()}

    # the per-pixel path on the first frames, and the errors
    old_s, outputs = [], {"ratio": [], "replace": []}
    errors = {label: {0: [], 1: []} for label in renders}
    exposure = None
    for k, camera in enumerate(clip[:args.old_frames]):
        t0 = time.perf_counter()
        ref = render_run(run, [camera], lights)[0]
        old_s.append(time.perf_counter() - t0)
        log("old render s", old_s[-1])
        covered = ref.alpha > 0
        images, alpha = fast_out[(k, default)]
        assert np.array_equal(alpha > 0, covered), "the fast path's coverage differs"
        for label in renders:
            for i in (0, 1):
                errors[label][i].append(_render_error(fast_out[(k, label)][0][i], ref.images[i], covered))
        if exposure is None:
            exposure = 0.9 / float(np.percentile(ref.images[0][covered], 99))
        frame = fio.srgb_decode(fio.srgb_encode(exposure * ref.images[0]))
        for mode in outputs:
            options = shade.Options(mode=mode)
            a = fio.srgb_encode(shade.combine(frame, ref.images[0], ref.images[1], covered, True, options).image)
            b = fio.srgb_encode(shade.combine(frame, images[0], images[1], covered, True, options).image)
            d = np.abs(a.astype(np.int32) - b.astype(np.int32))[covered].max(-1)
            mse = float(((a.astype(np.float64) - b) ** 2).mean())
            outputs[mode].append({"mean_levels": float(d.mean()), "over_2_levels": float((d > 2).mean()),
                                  "max_levels": int(d.max()), "psnr_db": 10 * math.log10(255.0 ** 2 / max(mse, 1e-12))})
        if k == 0:
            matte = copy.copy(run)
            matte.materials = copy.copy(run.materials)
            matte.materials.weights = np.zeros_like(run.materials.weights)
            want = render_run(matte, [camera], [new])[0].images[0]
            diffuse = {"normal table (chosen)": _render_error(fast.FrameRenderer(matte, [new]).render(camera)[0][0], want,
                                                              covered),
                       "texel pass, nearest": _render_error(_texel_diffuse(matte, new, camera), want, covered)}
    variant_rows = {label: {"render_s": float(np.median(times[label])), "render_cpu_s": float(np.median(cpu[label])),
                            "build_s": builds[label],
                            "capture light (old)": _stats(np.concatenate(errors[label][0])),
                            f"{name} (new)": _stats(np.concatenate(errors[label][1]))} for label in renders}
    output_rows = {mode: {key: float(np.mean([r[key] for r in rows])) for key in rows[0]} for mode, rows in outputs.items()}
    diffuse_rows = {key: _stats(v) for key, v in diffuse.items()}

    # the relight step of a frame and its split, on the frames as `footage` reads them
    folder = work / "frames"
    for k in range(args.pipeline_frames):
        fio.write_frame(folder / f"{k:05d}.png", fio.srgb_encode(exposure * renderer.render(clip[k])[0][0]))
    ctx = Context(run, [new], [None], shade.Options(), True, "speed", threads=cores)
    source = fio.open_source(folder)
    relight_frame(ctx, 0, next(source.frames())[1], clip[0])  # the context's tables, built once
    parts = {p: {"wall_s": [], "cpu_s": []} for p in
             ("decode (PNG read, sRGB decode)", "G-buffer (Embree primary rays)", "shading (compiled loop)",
              "ratio, soft mask, exposure (`shade.combine`)", "sRGB encode", "store (the frame's result .npz)",
              "relight step (`relight_frame`, all of the above but decode and store)")}

    def add(part, wall, c):
        parts[part]["wall_s"].append(wall)
        parts[part]["cpu_s"].append(c)

    frames_iter = source.frames()
    count = min(args.fast_frames, args.pipeline_frames)
    for k in range(count):
        (_, image), wall, c = _timed(next, frames_iter)
        add("decode (PNG read, sRGB decode)", wall, c)
        camera = clip[k]
        _, wall_h, c_h = _timed(gbuffer.primary_hits, renderer.mesh, camera, renderer.caster)
        (imgs, alpha), wall, c = _timed(renderer.render, camera, cores)
        add("G-buffer (Embree primary rays)", wall_h, c_h)
        add("shading (compiled loop)", max(wall - wall_h, 0.0), max(c - c_h, 0.0))
        r_, wall, c = _timed(shade.combine, image, imgs[0], imgs[1], alpha > 0, True, shade.Options())
        add("ratio, soft mask, exposure (`shade.combine`)", wall, c)
        out, wall, c = _timed(fio.srgb_encode, r_.image)
        add("sRGB encode", wall, c)
        _, wall, c = _timed(lambda: atomic_savez(work / "step.npz", out=out, coverage=r_.coverage.astype(np.uint8)))
        add("store (the frame's result .npz)", wall, c)
        _, wall, c = _timed(relight_frame, ctx, k, image, camera)
        add("relight step (`relight_frame`, all of the above but decode and store)", wall, c)
    split = {p: {key: float(np.median(v)) for key, v in row.items()} for p, row in parts.items()}
    step = split["relight step (`relight_frame`, all of the above but decode and store)"]
    log("split", split)

    # `footage` end to end with the poses given: 1 and 2 worker processes (and Ray's, if installed)
    fit.save(work / "new.json", new)
    write_colmap(clip[:args.pipeline_frames], work / "cameras")
    engines = [("1 process", 1, None), ("2 worker processes", 2, None)]
    try:
        import ray  # noqa: F401

        engines += [("Ray, 1 worker", 1, "auto"), ("Ray, 2 workers", 2, "auto")]
        ray_note = ("Ray started a local cluster per run (`ray.init` blocks: in the workers' start and the whole "
                    "job, before the stage).")
    except ImportError:
        ray_note = "Ray was not installed here: its rows were not measured."
    runs = {label: [] for label, _, _ in engines}
    # the engines in turn, `--repeats` rounds: the other jobs' load drifts, so each engine sees
    # about the same; the row is each engine's median run (by stage time)
    for round_ in range(args.repeats):
        for label, workers, ray_address in engines:
            c0 = _children_cpu()
            load = os.getloadavg()[0]
            result = footage(Job(str(work / "run"), str(folder), str(work / "new.json"),
                                 str(work / f"out_{workers}_{ray_address}_{round_}"), str(work / "cameras"),
                                 shade.Options(), workers=workers, ray=ray_address, progress=False))
            n, first = args.pipeline_frames, result["relight_first_s"]
            runs[label].append({"frames": n, "relight_s": result["relight_s"], "first_s": first, "load_1min": load,
                                "engine_start_s": result.get("engine_start_s"), "tables_s": result.get("tables_s"),
                                "time_s": result["time_s"],
                                "relight_frames_per_s": result["relight_frames_per_s"], "renderer": result["renderer"],
                                "steady_frames_per_s": (n - workers) / max(result["relight_s"] - first, 1e-9),
                                "cpu_s_per_frame": (_children_cpu() - c0) / n})
            log("pipeline", label, runs[label][-1])
    pipeline = {label: {**sorted(rows, key=lambda row: row["relight_s"])[len(rows) // 2], "runs": rows}
                for label, rows in runs.items()}

    # the compiled loop's first call in a fresh process: numba's cache present, and empty
    with tempfile.TemporaryDirectory(prefix="numba-empty-") as empty:
        first_call = {"cached": _first_call(work / "run", work / "cameras", None),
                      "empty_cache": _first_call(work / "run", work / "cameras", empty)}
    log("first call", first_call)

    load_end = os.getloadavg()
    info = machine()
    light_video_fps = 1.0 / (build["total_s"] + float(np.median(fast_s)))
    result = {
        "machine": info, "load_average": [list(load_start), list(load_end)], "size": [width, height], "threads": cores,
        "light_levels": args.levels, "lights": {"capture": len(run.light), name: len(new)},
        "covered_pixels": int((fast_out[(0, default)][1] > 0).sum()),
        "build": build, "first_call_s": first_call_s, "first_call": first_call, "fast_render_s": fast_s, "per_pixel_render_s": old_s,
        "variants": variant_rows, "relight_step_s": step, "split": split, "pipeline": pipeline,
        "pipeline_frames": args.pipeline_frames, "ray_note": ray_note,
        "light_video_frames_per_s": light_video_fps, "output_error_8bit": output_rows,
        "compiled_vs_float64": compiled_vs_float64, "compiled_vs_float32": compiled_vs_float32,
        "diffuse_alternatives": diffuse_rows,
    }
    lines = markdown(result)
    written = write_results(args.out, "footage_speed", result, "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(written, file=sys.stderr)
    tmp.cleanup()


if __name__ == "__main__":
    main()
