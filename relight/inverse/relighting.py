"""Render a run directory's object (its mesh, per-texel materials) under any SG lights for any
cameras: the library behind `relight relight`, the benchmark and the demo.

Per camera: the G-buffer of the run's mesh (`relight.geometry.gbuffer.cast`), the packed
transfer of the covered pixels for the union of the lights' lobes (`transfer.pack`, one
precompute per camera — the plan — then one product per light), the materials at each pixel's
texel. Visibility follows the run: when training needed it (`run.json` "visibility"), the new
lobes' visibility is computed per texel the same way and cached in the run's `cache/`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

AOVS = ("albedo", "specular", "alpha", "normal")


@dataclass
class Rendered:
    """One camera: `images` per light `[H, W, 3]` linear, `alpha [H, W]` coverage, `aovs`
    {name: [H, W, 3]}, and the plan / per-light times (s)."""

    images: list[np.ndarray]
    alpha: np.ndarray
    aovs: dict
    plan_s: float
    relight_s: list[float]
    # the plan (with keep_plan), to evaluate other materials on the same pixels: the packed
    # transfer of the covered pixels (row-major order), their texel ids, the lights' amplitudes
    transfer: object = None
    texel: object = None
    amplitudes: list | None = None


def render_run(run, cameras, lights, aovs=(), quality: str = "default", progress=None,
               keep_plan: bool = False) -> list[Rendered]:
    """`run`: `rundir.Run`; `lights`: `relight.lighting.fit.Light` list; returns one `Rendered`
    per camera (module notes); `keep_plan` keeps each camera's packed transfer in its
    `Rendered` (memory grows with the cameras: `relight_views` streams them instead)."""
    out = []
    for c, rendered in enumerate(relight_views(run, cameras, lights, aovs, quality, keep_plan)):
        out.append(rendered)
        if progress is not None:
            progress(c)
    return out


def relight_views(run, cameras, lights, aovs=(), quality: str = "default", keep_plan: bool = False):
    """`render_run`, one camera at a time: yields each camera's `Rendered` as it is done, so
    only one view's transfer is alive at once. Before a view's transfer is built its size is
    checked against the memory available (`relight.memory.check_fits`, a `UserError` naming
    the knob)."""
    from relight import memory
    from relight.geometry import atlas
    from relight.inverse.train import scene_visibility
    from relight.inverse.transfer import pack, view_surface
    from relight.render.shading import PRESETS, lobe_union

    mesh = run.scene.mesh
    xi, lam, amplitudes, _ = lobe_union([(lt.axes, lt.sharpness, lt.amplitudes) for lt in lights],
                                        PRESETS[quality].energy_tol)
    V = None
    texel_row = None
    if run.info.get("visibility", "off") != "off":
        samples = atlas.texel_samples(mesh)
        memory.check_fits(memory.relight_estimate(len(samples.texel), len(lam), 0, 0))
        V, _ = scene_visibility(mesh, samples, xi, lam, run.info["visibility"], run.root / "cache")
        texel_row = np.full(mesh.resolution ** 2, -1, np.int64)
        texel_row[samples.texel] = np.arange(len(samples.texel))
    albedo, weights = (torch.from_numpy(a) for a in run.materials.flat())
    alphas = [float(a) for a in run.materials.alphas]
    for camera in cameras:
        t0 = time.perf_counter()
        g, surface, texel = view_surface(mesh, camera)
        hit = g.hit.reshape(-1)
        memory.check_fits(memory.relight_estimate(0 if V is None else V.shape[0], len(lam), int(hit.sum()),
                                                  len(alphas)))
        vis = None
        if V is not None:
            rows = torch.from_numpy(texel_row[texel.numpy()])
            vis = torch.where((rows >= 0)[:, None], V[rows.clamp_min(0)], torch.ones(1, V.shape[1]))
        transfer = pack([surface], xi.float(), lam.float(), alphas, [vis], quality)
        plan_s = time.perf_counter() - t0
        a, w = albedo[texel], weights[texel]
        images, times = [], []
        for mu in amplitudes:
            t1 = time.perf_counter()
            with torch.no_grad():
                rgb = transfer.radiance(mu.float(), a, w).numpy()
            times.append(time.perf_counter() - t1)
            image = np.zeros((camera.height * camera.width, 3), np.float32)
            image[hit] = rgb
            images.append(image.reshape(camera.height, camera.width, 3))
        maps = {}
        for name in aovs:
            values = {
                "albedo": a.numpy(),
                "specular": np.repeat(w.sum(-1, keepdim=True).numpy(), 3, -1),
                "alpha": np.repeat(run.materials.alpha.reshape(-1)[texel.numpy()][:, None], 3, -1),
                "normal": surface.normals.numpy(),
            }[name]
            image = np.zeros((camera.height * camera.width, 3), np.float32)
            image[hit] = values
            maps[name] = image.reshape(camera.height, camera.width, 3)
        plan = (transfer, texel, amplitudes) if keep_plan else (None, None, None)
        yield Rendered(images, g.hit.astype(np.float32), maps, plan_s, times, *plan)
