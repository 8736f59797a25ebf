"""The `relight render` job as a library: `RenderConfig` (every knob of the command, also the
keys of its `--config` YAML) and `render(cfg, out)`, which the command, the benchmarks and the
tests call (`relight.render.cli` holds only the arguments). Module notes on what is rendered
and how: `relight.render.cli`."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from relight.errors import UserError
from relight.render.lights import load_light
from relight.render.shadows import lobe_visibility, visibility_mode

log = logging.getLogger(__name__)

MC_MAP_HEIGHT = 256


@dataclass
class RenderConfig:
    """The knobs of `relight render` (the flags of the same names; module notes)."""

    mesh: Path | None = None  # triangle mesh (OBJ/PLY/GLB/OFF); or `scene`
    scene: Path | None = None  # scene folder of `relight reconstruct`; or `mesh`
    light: list[Path] = field(default_factory=list)  # HDR maps (.hdr/.exr) or light.json files
    cameras: Path | None = None  # COLMAP model folder; with `scene` default SCENE/sparse
    albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)  # linear RGB (unless albedo_texture)
    albedo_texture: Path | None = None  # sRGB albedo texture (PNG/JPG), looked up by the mesh's UVs
    specular: float = 0.0  # GGX specular weight
    alpha: float = 0.3  # GGX alpha in [1e-4, 1]
    method: Literal["sg", "mc"] = "sg"  # SG triple products or the Monte Carlo reference
    quality: Literal["draft", "default", "high"] = "default"  # SG tolerances
    visibility: Literal["auto", "shared", "cones", "rays", "off"] = "auto"  # SG shadows
    spp: int = 64  # Monte Carlo samples per pixel
    device: str = "auto"  # SG device: auto|cpu|cuda

    def check(self) -> None:
        """UserError naming the first missing or out-of-range option (as its flag)."""
        if (self.mesh is None) == (self.scene is None):
            given = "both" if self.mesh is not None else "neither"
            raise UserError(f"--mesh or --scene: give exactly one (config keys mesh, scene), got {given}")
        if not self.light:
            raise UserError("--light: required (config key light: a list of maps or light.json files)")
        if self.mesh is not None and self.cameras is None:
            raise UserError("--cameras: required with --mesh")
        if len(self.albedo) != 3 or not all(np.isfinite(self.albedo)) or min(self.albedo) < 0:
            raise UserError(f"--albedo: expected three non-negative numbers R,G,B, got {','.join(map(str, self.albedo))!r}")
        if self.specular < 0 or not np.isfinite(self.specular):
            raise UserError(f"--specular: must be ≥ 0, got {self.specular}")
        if not 1e-4 <= self.alpha <= 1.0:
            raise UserError(f"--alpha: must lie in [1e-4, 1], got {self.alpha}")
        if self.spp < 1:
            raise UserError(f"--spp: must be ≥ 1, got {self.spp}")
        stems = [p.stem for p in self.light]
        if len(set(stems)) != len(stems):
            raise UserError(f"--light: light names must differ (output folders), got {stems}")


def _texture(path: Path) -> np.ndarray:
    import cv2

    from relight.lighting.envmap import srgb_to_linear

    if not Path(path).is_file():
        raise UserError(f"{path}: no such texture file")
    from relight.files import native_output_held

    with native_output_held():
        data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None or data.ndim not in (2, 3):
        raise UserError(f"{path}: cannot read texture image")
    if data.ndim == 2:
        data = data[..., None].repeat(3, -1)
    scale = 65535.0 if data.dtype == np.uint16 else 255.0
    return srgb_to_linear(data[..., 2::-1].astype(np.float64) / scale)


def _device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") or (name == "cuda" and not torch.cuda.is_available()):
        raise UserError(f"--device: expected auto, cpu or cuda (available), got {name!r}")
    return torch.device(name)


class _Views:
    """Per camera, the pixels a renderer shades: the mesh path traces the mesh (`render.scene`),
    the scene path reads the scene's G-buffers (`geometry.scene`, texel ids)."""

    def __init__(self, cfg: RenderConfig, material):
        from relight.geometry.cameras import read_colmap
        from relight.render.scene import ShadedMesh

        self.material, self.scene = material, None
        if cfg.scene is not None:
            from relight.geometry.scene import Scene as SceneFolder

            self.scene = SceneFolder.load(cfg.scene)
            self.mesh = self.scene.mesh.to_trimesh()
            self.cameras = read_colmap(cfg.cameras) if cfg.cameras else self.scene.cameras
            r = self.scene.mesh.resolution
            if material.texture is not None and material.texture.shape[:2] != (r, r):
                log.info("albedo texture %s² ≠ the atlas %d²: looked up bilinearly at the atlas UVs",
                         "×".join(map(str, material.texture.shape[:2])), r)
            # the Monte Carlo renderer reads UVs as OBJ (v up): the atlas's v runs down
            import trimesh

            a = self.scene.mesh
            mc_mesh = trimesh.Trimesh(a.vertices, a.faces, vertex_normals=a.normals, process=False,
                                      visual=trimesh.visual.TextureVisuals(uv=np.column_stack([a.uv[:, 0], 1.0 - a.uv[:, 1]])))
        else:
            from relight.geometry.mesh import load_mesh

            self.mesh = mc_mesh = load_mesh(cfg.mesh)
            if material.texture is not None and getattr(mc_mesh.visual, "uv", None) is None:
                raise UserError(f"{cfg.mesh}: the mesh has no UV coordinates (--albedo-texture needs them)")
            self.cameras = read_colmap(cfg.cameras)
        self.tracer = ShadedMesh(mc_mesh, material)

    def view(self, camera, dtype, device):
        """(hit [H·W] bool, positions [M, 3], `shading.Surface` of the M hits, texel ids [M] or None)."""
        import torch

        from relight.render import shading
        from relight.render.scene import surface

        if self.scene is None:
            o, d = camera.pixel_rays()
            g = self.tracer.trace(o.reshape(-1, 3), d.reshape(-1, 3))
            return g.hit, g.position, surface(g, dtype, device), None
        g = self.scene.gbuffers([camera])[0]
        hit = g.hit.reshape(-1)
        position = g.position.reshape(-1, 3)[hit].astype(np.float64)
        view = camera.center[None] - position
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-30)
        texel = g.texel.reshape(-1)[hit]
        m, r = self.material, self.scene.mesh.resolution
        if m.texture is not None and m.texture.shape[:2] == (r, r):
            albedo = m.texture.reshape(-1, 3)[texel]
        else:  # Material.albedo_at reads v up (OBJ); the atlas's v runs down
            uv = g.uv.reshape(-1, 2)[hit].astype(np.float64)
            albedo = m.albedo_at(np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]), len(texel))

        def t(x):
            return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)

        n = len(texel)
        s = shading.Surface(t(g.normal.reshape(-1, 3)[hit]), t(view), t(albedo), t(np.full((n, 1), m.specular)),
                            t(np.full(n, m.alpha)).clamp(1e-4, 1.0))
        return hit, position, s, torch.from_numpy(texel)


def _scene_visibility(views: _Views, xi, lam, method: str):
    """The scene's per-texel table for `method`, cached in SCENE/cache/ when writable."""
    import os

    from relight import visibility
    from relight.render.shadows import occluder

    cache = views.scene.root / "cache"
    if not os.access(views.scene.root, os.W_OK):
        log.warning("%s: not writable, texel visibility is not cached", views.scene.root)
        cache = None
    return visibility.texel_visibility(views.scene.mesh, xi, lam, method=method, cache=cache,
                                       occluder=occluder(views.mesh))


def render(cfg: RenderConfig, out: str | Path) -> dict:
    """Render as `cfg` says into the folder `out` (module notes) and write the resolved config
    to `out/config.yaml` after the images; returns the summary `--json` prints. Writes over
    what is there (the command refuses a non-empty `out` without --force)."""
    import torch

    from relight import config
    from relight.files import check_folder
    from relight.lighting import envmap, fit
    from relight.render import reference, shading
    from relight.render.scene import Material
    from relight.render.shadows import occluder, texel_lookup

    start = time.perf_counter()
    cfg.check()
    device = _device(cfg.device)
    texture = _texture(cfg.albedo_texture) if cfg.albedo_texture else None
    material = Material(tuple(cfg.albedo), cfg.specular, cfg.alpha, texture)
    stems = [p.stem for p in cfg.light]
    check_folder(out)
    views = _Views(cfg, material)
    mesh, cameras = views.mesh, views.cameras
    t = time.perf_counter()
    lights = [load_light(p) for p in cfg.light]
    light_s = time.perf_counter() - t
    vis_method, vis_note = visibility_mode(cfg.visibility, mesh) if cfg.method == "sg" else ("rays", None)
    out = Path(out)
    images, first_view_s = [], None
    seconds = {"visibility": 0.0, "precompute": 0.0, "texel_visibility": 0.0}
    relight_s, per_light_s = [], []
    left_out = [] if vis_note is None else [vis_note]
    quality = shading.PRESETS[cfg.quality]
    lobes, table = None, None
    if cfg.method == "sg":
        xi, lam, amplitudes, union = shading.lobe_union(
            [(lt.axes, lt.sharpness, lt.amplitudes) for lt, _ in lights], quality.energy_tol
        )
        lobes = union["basis_lobes"]
        left_out.append(f"energy: {union['energy_left_out_lobes']} lobes below {quality.energy_tol:g} of their light")
        for lt, _ in lights:
            left_out += [f"light: {note}" for note in lt.meta.get("left_out", [])]
        if views.scene is not None and vis_method != "off":
            t = time.perf_counter()
            table = _scene_visibility(views, xi, lam, vis_method)
            seconds["texel_visibility"] = time.perf_counter() - t
            left_out.append(f"visibility: per texel of the scene ({len(table[0])} texels, {vis_method}), "
                            f"gathered by the G-buffers' texel ids")
    else:
        maps = [image if image is not None else fit.render(lt, MC_MAP_HEIGHT, 2 * MC_MAP_HEIGHT).numpy()
                for lt, image in lights]
        samplers = [reference.EnvironmentSampler(m) for m in maps]
    fallback_pixels = 0
    for c, camera in enumerate(cameras):
        log.info("view %d/%d: %s", c + 1, len(cameras), camera.name)
        hit, position, s, texel = views.view(camera, torch.float32, device)
        alpha = hit.reshape(camera.height, camera.width).astype(np.float32)
        name = Path(camera.name).with_suffix(".exr")

        def write(k, radiance, hit=hit, alpha=alpha, camera=camera, name=name):
            rgb = np.zeros((camera.height * camera.width, 3), np.float32)
            rgb[hit] = radiance
            path = out / name if len(lights) == 1 else out / stems[k] / name
            rgba = np.concatenate([rgb.reshape(camera.height, camera.width, 3), alpha[..., None]], -1)
            envmap.write(path, rgba)  # linear RGBA EXR, atomically
            images.append(str(path))

        if cfg.method == "sg":
            t = time.perf_counter()
            vis = None
            if table is not None:
                points = torch.as_tensor(position, dtype=torch.float32)
                normals = s.normals.detach().cpu()

                def at_pixels(index, points=points, normals=normals):
                    from relight import visibility

                    return visibility.lobe_visibility(occluder(mesh), points[index], normals[index], xi, lam,
                                                      method=vis_method)

                vis, missing = texel_lookup(table, texel, at_pixels)
                vis = vis.to(dtype=s.normals.dtype, device=s.normals.device)
                fallback_pixels += missing
            elif vis_method != "off":
                vis = lobe_visibility(mesh, position, s, xi, lam, vis_method)
            seconds["visibility"] += time.perf_counter() - t
            t = time.perf_counter()
            transfer = shading.precompute(s, xi, lam, vis, quality)
            seconds["precompute"] += time.perf_counter() - t
            for k in range(len(lights)):
                t = time.perf_counter()
                radiance = shading.relight(transfer, amplitudes[k]).cpu().numpy()
                relight_s.append(time.perf_counter() - t)
                write(k, radiance)
                per_light_s.append(time.perf_counter() - t)
                first_view_s = first_view_s or time.perf_counter() - start
            if c == 0:
                left_out += transfer.report["left_out"]
        else:
            for k in range(len(lights)):
                t = time.perf_counter()
                image, _ = reference.render(views.tracer, camera, maps[k], cfg.spp, seed=c, sampler=samplers[k])
                write(k, image.reshape(-1, 3)[hit])
                per_light_s.append(time.perf_counter() - t)
                first_view_s = first_view_s or time.perf_counter() - start
    if fallback_pixels:
        left_out.append(f"visibility: {fallback_pixels} pixels on texels outside the atlas's samples, computed there")
    config.save(cfg, out / "config.yaml")
    sg = cfg.method == "sg"
    return {
        "images": images,
        "config": str(out / "config.yaml"),
        "method": cfg.method,
        "source": "scene" if views.scene is not None else "mesh",
        "quality": cfg.quality if sg else None,
        "visibility": vis_method if sg else "rays",
        "spp": cfg.spp if cfg.method == "mc" else None,
        "time_s": time.perf_counter() - start,
        "first_image_s": first_view_s,
        "light_load_s": light_s,
        "texel_visibility_s": seconds["texel_visibility"] if sg else None,
        "visibility_s": seconds["visibility"] / len(cameras) if sg and cameras else None,
        "precompute_s": seconds["precompute"] / len(cameras) if sg and cameras else None,
        "relight_s_per_light": float(np.mean(relight_s)) if relight_s else None,
        "image_s_per_light": float(np.mean(per_light_s)) if per_light_s else None,
        "lobes": lobes,
        "lights": len(lights),
        "views": len(cameras),
        "left_out": left_out,
    }
