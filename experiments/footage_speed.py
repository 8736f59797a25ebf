"""Frames/s of `relight footage`'s relighting at 960 × 540 after registration: the per-pixel
path (`relighting.render_run`, the renderer's transfer per frame) against the fast one
(`footage.fast.FrameRenderer`, tables per light), on the same run and frames, and the error of
fast against per-pixel.

Scene: `relight bench footage`'s (the procedural pebble, 128² atlas, 200 patches, basis α 0.12
/ 0.35, the demo sky with a soft sun as the capture light; the new light noon_grass_1k from
../shared/data/hdri fitted at `--levels`, the demo sky turned when absent), its clip path
(an arc at elevation 12° ± 4°) at 960 × 540 with the frames' poses given. The footage frame is
the per-pixel render under the capture light at the bench's exposure (99th percentile 0.9),
8-bit sRGB as a camera gives it.

Rows: per-frame render time of each path (old and new light in one call, as `footage` asks),
the whole relight step of a frame (`pipeline.relight_frame`: render, ratio, soft mask,
exposure, sRGB), `footage` end to end over a folder of frames with `--cameras` (its
`relight_frames_per_s`); the fast path's build (once per light: per light frame of a light
video) and the light-video rate it implies; the error of fast against per-pixel — the renders
(per light, over the coverage, relative to the mean), and the 8-bit ratio/replace outputs;
the SG lobes per slice (1 vs the preset's 3) as the accuracy/speed knob; the diffuse
alternative (texel-space pass gathered nearest) against the per-pixel diffuse.

    .venv/bin/python experiments/footage_speed.py [--fast-frames 12] [--old-frames 2] [--levels 2]
"""

from __future__ import annotations

import argparse
import copy
import math
import os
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
    "- Diffuse: irradiance/π over the normal (a 64 × 128 table of the renderer's clamped-cosine integral, "
    "bilinear) × the texel's albedo, not the texel-space pass `albedo · D μ` gathered nearest: the per-pixel path "
    "shades each pixel with its own interpolated normal and a texel spans several pixels at 960 × 540, so the texel "
    "pass is off by the normal's change inside a texel (largest at a sun's terminator; table above). The texel pass "
    "would carry per-texel visibility; runs with visibility take the per-pixel path instead (`fast.supported`).",
    "- Specular: the light prefiltered by the slice's own SG lobes, F(b, λ) on lat-long grids over √2-spaced "
    "sharpness levels (one trilinear `grid_sample` of log F per lobe), × each lobe's horizon clip × the ratio of "
    "the exact slice's directional albedo to the lobes' at n·ωo (without it the table path was 1–4 % low in development runs: the "
    "renderer's exact route gives broad light the GGX tail the SG lobes miss). Chosen over per-texel view samples, "
    "which need thousands of view directions per texel for the 5°-wide slice of α = 0.12.",
    "- Bright compact lobes (≥ 2 % of a light's energy, narrower than ~11°, at most 4: a sun) per pixel by the "
    "renderer's own per-pair rule (exact GGX on its ring rule where the lobe is ≥ 4 × sharper than the slice, else SG "
    "products): in the tables such a lobe was the largest error (in a development run, 17 % mean on a sky whose sun "
    "the fit put into one λ = 205 lobe; per pixel 0.1 %; tests/footage/test_fast.py renders such a sun).",
    "- Per light, not per frame: the tables take the build time above, once per light (the recovered and the new "
    "one together); a light video rebuilds them per light frame, which then dominates (the light-video rate above).",
    "",
    "## What is left",
    "",
    "- The issue's target is ≥ 5 frames/s at 960 × 540 (aim 30): not reached. The fast path renders a frame in "
    "~0.5 CPU s (≈ 2 frames/s on an idle core, ≈ 4 with `--workers 2` on both cores before the ratio/encode step's "
    "~0.25 s), against ~140 s for the per-pixel path; under this machine's load the wall clock is about twice the "
    "CPU time. Per frame it is a G-buffer (Embree, ~300 k primary rays on one thread) and ~100 elementwise torch "
    "operations over the ~230 k covered pixels, a few ms each.",
    "- Measured and not taken as the default: one SG lobe per slice (1.5× faster, errors ×3) and a specular "
    "shading rate of 2 (1.5× faster, but the sun's highlight flanks move: new-light 99th percentile 9 %). Next: "
    "fuse the per-pixel chain into one compiled kernel or an onnxruntime graph (the elementwise chain is memory-bound "
    "in eager torch), and a rasterised G-buffer in place of one ray per pixel.",
    "- Runs with per-texel visibility take the per-pixel path: the fast path needs per-lobe visibility in its "
    "specular tables (a texel-space diffuse pass would carry it for the diffuse term).",
    "",
]


def markdown(r: dict) -> list[str]:
    """The results file's lines from the result `r` (what main writes to the JSON)."""
    from relight.report import machine_line

    w, h = r["size"]
    name = next(k for k in r["lights"] if k != "capture")

    def err(row):
        return f"{100 * row['mean']:.2f} % | {100 * row['p99']:.1f} % | {100 * row['max']:.0f} %"

    lines = [
        f"# relight footage: relighting speed at {w} × {h}",
        "",
        f"{machine_line(r['machine'], r['load_average'][1], r['load_average'][0], threads=1)} (shared machine: other jobs ran beside this one).",
        "",
        f"Run: `relight bench footage`'s scene (the procedural pebble, 128² atlas, 200 patches, basis α 0.12 / 0.35), "
        f"lights of {r['lights']['capture']} (capture, the demo sky) and {r['lights'][name]} lobes ({name}, {r['light_levels']} HEALPix levels"
        f" and peaks); frames on the bench's clip path at {w} × {h} with their poses given, "
        f"{r['covered_pixels']} covered pixels in the first. Per-pixel: `relighting.render_run` (the packed "
        "transfer of the frame's pixels, then one product per light). Fast: `footage.fast.FrameRenderer` (module notes: "
        "tables per light, bright lobes per pixel by the renderer's rule). Both render the recovered and the new light "
        "in one call, as `relight footage` does; medians over the frames.",
        "",
        "## Frames/s",
        "",
        "| | per-pixel | fast | speed-up |",
        "|---|---|---|---|",
        f"| render of a frame (s) | {np.median(r['per_pixel_render_s']):.1f} | {np.median(r['fast_render_s']):.2f} | "
        f"{np.median(r['per_pixel_render_s']) / np.median(r['fast_render_s']):.0f}× |",
        f"| relight step of a frame (`pipeline.relight_frame`: render, ratio, soft mask, exposure, sRGB) (s) | "
        f"{r['relight_step_s']['per-pixel']:.1f} | {r['relight_step_s']['fast']:.2f} | {r['relight_step_s']['per-pixel'] / r['relight_step_s']['fast']:.0f}× |",
        f"| `relight footage --cameras` relight stage, frames/s ({r['pipeline']['per-pixel']['frames']} / "
        f"{r['pipeline']['fast']['frames']} frames) | {r['pipeline']['per-pixel']['relight_frames_per_s']:.3f} | "
        f"{r['pipeline']['fast']['relight_frames_per_s']:.2f} | "
        f"{r['pipeline']['fast']['relight_frames_per_s'] / r['pipeline']['per-pixel']['relight_frames_per_s']:.0f}× |",
        "",
        f"Build of the fast path's tables (once per light, old + new together): "
        f"{r['build']['total_s']:.1f} s (diffuse {r['build']['diffuse_s']:.1f} s, specular {r['build']['specular_s']:.1f} s; "
        f"{r['build']['bright_lobes']} bright lobe(s) per pixel). A light video rebuilds them per light frame: "
        f"{r['light_video_frames_per_s']:.2f} frames/s when every frame has its own light (build + render). The "
        "per-pixel rows of the relight step and of `relight footage` are one frame each (~2 min a frame).",
        "",
        "## Error of fast against per-pixel (first "
        f"{len(r['per_pixel_render_s'])} frames)",
        "",
        "Renders: per covered pixel, max over channels of |fast − per-pixel| / (per-pixel mean over the coverage); "
        "the fast path's knobs beside its default (render time per frame, median; build once per light).",
        "",
        "| fast path | render (s) | frames/s | CPU s per frame | build (s) | light | mean | 99th percentile | max |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {label} | {v['render_s']:.2f} | {1 / v['render_s']:.2f} | {v.get('render_cpu_s', float('nan')):.2f} | "
          f"{v['build_s']:.1f} | {k} | {err(v[k])} |"
          for label, v in r['variants'].items() for k in v if k not in ("render_s", "render_cpu_s", "build_s")],
        "",
        "CPU s per frame: this process's CPU time (`time.process_time`), which the other jobs' load does not "
        "inflate as it does the wall clock; 1 / it is the rate on an idle core.",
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
        *[f"| {k} | {err(v)} |" for k, v in r['diffuse_alternatives'].items()],
        "",
    ]

    return lines + DECISIONS


def main() -> None:
    from relight.bench.footage import _lights, _look_at, _spherical
    from relight.footage import fast, shade
    from relight.footage import frames as fio
    from relight.footage.pipeline import Context, Job, footage, relight_frame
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
    frames = max(args.fast_frames, args.old_frames)
    clip = [_look_at(f"{k:05d}.png", _spherical(10.0 + 120.0 * k / max(frames - 1, 1),
                                                12.0 + 4.0 * math.sin(2 * math.pi * k / max(frames - 1, 1)), 2.6),
                     width, height) for k in range(frames)]
    lights = [run.light, new]
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731

    # the fast path's build, and its renders: the default and the two knobs
    variants = {"3 SG lobes (default)": {}, "1 SG lobe (--quality draft's count)": {"lobes": 1},
                "3 SG lobes, specular shading rate 2": {"rate": 2}, "1 SG lobe, shading rate 2": {"lobes": 1, "rate": 2}}
    renderers, builds = {}, {}
    for label, kwargs in variants.items():
        t0 = time.perf_counter()
        renderers[label] = fast.FrameRenderer(run, lights, **kwargs)
        builds[label] = time.perf_counter() - t0
    renderer = renderers["3 SG lobes (default)"]
    build = {"total_s": builds["3 SG lobes (default)"], "diffuse_s": renderer.diffuse_s,
             "specular_s": renderer.specular_s, "lobes": int(sum(len(lt) for lt in lights)),
             "bright_lobes": int(len(renderer.bright[1]))}
    log("build", build)
    times = {label: [] for label in variants}
    cpu = {label: [] for label in variants}  # this process's CPU seconds: what the load does not inflate
    fast_out = {}
    for k, camera in enumerate(clip[:args.fast_frames]):
        for label, r in renderers.items():
            t0, c0 = time.perf_counter(), time.process_time()
            out = r.render(camera)
            times[label].append(time.perf_counter() - t0)
            cpu[label].append(time.process_time() - c0)
            if k < args.old_frames or label == "3 SG lobes (default)":
                fast_out[(k, label)] = out
    fast_s = times["3 SG lobes (default)"]
    log("fast render s", times)

    # the per-pixel path on the first frames, and the errors
    old_s, outputs = [], {"ratio": [], "replace": []}
    errors = {label: {0: [], 1: []} for label in variants}
    exposure = None
    for k, camera in enumerate(clip[:args.old_frames]):
        t0 = time.perf_counter()
        ref = render_run(run, [camera], lights)[0]
        old_s.append(time.perf_counter() - t0)
        log("old render s", old_s[-1])
        covered = ref.alpha > 0
        images, alpha = fast_out[(k, "3 SG lobes (default)")]
        assert np.array_equal(alpha > 0, covered), "the fast path's coverage differs"
        for label in variants:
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
                            f"{name} (new)": _stats(np.concatenate(errors[label][1]))} for label in variants}
    output_rows = {mode: {key: float(np.mean([r[key] for r in rows])) for key in rows[0]} for mode, rows in outputs.items()}
    diffuse_rows = {key: _stats(v) for key, v in diffuse.items()}

    # the whole relight step of a frame, and `footage` end to end with the poses given
    frame0 = fio.srgb_decode(fio.srgb_encode(exposure * fast_out[(0, "3 SG lobes (default)")][0][0]))
    step = {}
    for renderer_name, count in (("fast", args.fast_frames), ("per-pixel", 1)):
        ctx = Context(run, [new], [None], shade.Options(renderer=renderer_name), True, f"speed-{renderer_name}")
        times = []
        for k in range(count):
            t0 = time.perf_counter()
            relight_frame(ctx, k, frame0, clip[k])
            times.append(time.perf_counter() - t0)
        step[renderer_name] = float(np.median(times[1:] if len(times) > 2 else times))
        log("relight_frame", renderer_name, times)
    fit.save(work / "new.json", new)
    write_colmap(clip, work / "cameras")
    pipeline = {}
    for renderer_name, count in (("fast", args.fast_frames), ("per-pixel", 1)):
        folder = work / f"frames_{count}"
        if not folder.exists():
            for k in range(count):
                fio.write_frame(folder / f"{k:05d}.png", fio.srgb_encode(exposure * fast_out[(k, "3 SG lobes (default)")][0][0]))
        result = footage(Job(str(work / "run"), str(folder), str(work / "new.json"), str(work / f"out_{renderer_name}"),
                             str(work / "cameras"), shade.Options(renderer=renderer_name), progress=False))
        pipeline[renderer_name] = {"frames": count, "relight_s": result["relight_s"],
                                   "relight_frames_per_s": result["relight_frames_per_s"], "renderer": result["renderer"]}
        log("pipeline", renderer_name, pipeline[renderer_name])

    load_end = os.getloadavg()
    info = machine()
    fps = {"fast render": 1.0 / float(np.median(fast_s)), "per-pixel render": 1.0 / float(np.median(old_s)),
           "fast relight step": 1.0 / step["fast"], "per-pixel relight step": 1.0 / step["per-pixel"]}
    light_video_fps = 1.0 / (build["total_s"] + float(np.median(fast_s)))
    result = {
        "machine": info, "load_average": [list(load_start), list(load_end)], "size": [width, height],
        "light_levels": args.levels, "lights": {"capture": len(run.light), name: len(new)},
        "covered_pixels": int((fast_out[(0, "3 SG lobes (default)")][1] > 0).sum()),
        "build": build, "fast_render_s": fast_s, "per_pixel_render_s": old_s, "variants": variant_rows,
        "relight_step_s": step, "pipeline": pipeline, "frames_per_s": fps, "light_video_frames_per_s": light_video_fps,
        "output_error_8bit": output_rows,
        "diffuse_alternatives": diffuse_rows,
    }
    lines = markdown(result)
    written = write_results(args.out, "footage_speed", result, "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(written, file=sys.stderr)
    tmp.cleanup()


if __name__ == "__main__":
    main()
