"""Render a mesh under HDR lights for the cameras of a COLMAP model, with SG triple products
(`--method sg`, precompute once per view, relight per light) or the Monte Carlo reference
(`--method mc`, environment + BRDF sampling with MIS, ray-traced shadows), of a mesh (`--mesh`)
or of a reconstructed scene folder (`--scene`, `relight reconstruct`).

LIGHT is an `.hdr`/`.exr` map (fitted on the fly: 4 HEALPix levels and peaks) or a light.json
(`relight fit-light`); for `--method mc` a light.json is rendered to a 256 × 512 map first.
Writes one linear RGBA EXR per image of the model, `DIR/<image>.exr` (`DIR/<light stem>/…`
when several lights are given), alpha = coverage of the pixel centre. The BRDF is DESIGN.md's
`albedo/π + specular·GGX(α)`; an albedo texture is sRGB-decoded and looked up by the mesh's UVs.

With `--scene`, shading reads the scene's G-buffers (stored ones where the camera matches, cast
otherwise; `--cameras` defaults to the scene's own), the texture is an image of the scene's atlas
(an R × R one is read per texel by the G-buffer's texel ids, any other size bilinearly at the
atlas UVs), and visibility is computed once per scene at the texel centres
(`relight.visibility.texel_visibility`, cached in `SCENE/cache/`) and gathered by texel id.

Every knob is also a key of `RenderConfig` (the flag's name with `_` for `-`; `--light` is
the list `light`): `--config FILE` reads them from YAML, `--set key=value` overrides, and a
flag given explicitly wins over the file. The resolved config is written to `DIR/config.yaml`,
so `relight render --config DIR/config.yaml --out OTHER` renders the same images again. An
existing non-empty `DIR` is refused unless `--force` (then the images and config.yaml made
are written over, other files are left).

Example: relight render --mesh ../shared/data/mesh/suzanne.obj --cameras sparse/ \\
             --light ../shared/data/hdri/noon_grass_1k.hdr --out renders/ --json
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from relight.errors import UserError
from relight.render.lights import FIT_LEVELS, load_light  # noqa: F401  (the old names)
from relight.render.shadows import VIEW_STEP, VIEW_TOLERANCE, lobe_visibility, visibility_mode  # noqa: F401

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


# the flags that are config keys (argparse leaves them at None unless given; --device at auto)
FLAGS = ("mesh", "scene", "light", "cameras", "albedo", "albedo_texture", "specular", "alpha", "method", "quality",
         "visibility", "spp", "device")
# flags of which one is given at a time: one given explicitly clears the others the file may set
EXCLUSIVE = (("mesh", "scene"), ("albedo", "albedo_texture"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_force_flag, add_json_flag
    from relight.config import add_config_arguments

    d = RenderConfig()
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--mesh", help="triangle mesh (OBJ/PLY/GLB/OFF; quads are triangulated)")
    source.add_argument("--scene", help="scene folder of `relight reconstruct` (mesh with atlas, G-buffers, cameras)")
    parser.add_argument(
        "--light", action="append", help="HDR map (.hdr/.exr) or light.json; repeat for several (required)"
    )
    parser.add_argument("--cameras", help="COLMAP model folder (text or binary, pinhole); with --scene default "
                        "SCENE/sparse")
    parser.add_argument("--out", required=True, help="output folder (config.yaml and the images)")
    add_force_flag(parser, "write over the outputs in an existing non-empty --out")
    albedo = parser.add_mutually_exclusive_group()
    albedo.add_argument("--albedo", help=f"linear RGB albedo R,G,B (default: {','.join(map(str, d.albedo))})")
    albedo.add_argument("--albedo-texture", help="sRGB albedo texture (PNG/JPG), looked up by the mesh's UVs")
    parser.add_argument("--specular", type=float, help=f"GGX specular weight (default: {d.specular})")
    parser.add_argument("--alpha", type=float, help=f"GGX alpha in [1e-4, 1] (default: {d.alpha})")
    parser.add_argument("--method", choices=("sg", "mc"), help=f"renderer (default: {d.method})")
    parser.add_argument("--quality", choices=("draft", "default", "high"), help=f"SG tolerances (default: {d.quality})")
    parser.add_argument(
        "--visibility", choices=("auto", "shared", "cones", "rays", "off"),
        help=f"SG shadows: auto = none when nothing occludes, else shared rays (default: {d.visibility})",
    )
    parser.add_argument("--spp", type=int, help=f"Monte Carlo samples per pixel (default: {d.spp})")
    parser.add_argument("--device", default="auto", help="SG device: auto|cpu|cuda (default: %(default)s)")
    add_config_arguments(parser)
    add_json_flag(parser)


def config_from_args(args: argparse.Namespace) -> RenderConfig:
    """The resolved config: the --config file, the flags given over it, --set over both."""
    from relight import config

    flags = [name for name in FLAGS if name != "device" or args.device != "auto"]
    if args.albedo is not None:
        args = argparse.Namespace(**{**vars(args), "albedo": _albedo(args.albedo)})
    return config.from_args(RenderConfig, args, flags, EXCLUSIVE)


def _albedo(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)) or min(values) < 0:
        raise UserError(f"--albedo: expected three non-negative numbers R,G,B, got {text!r}")
    return values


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


def run(args: argparse.Namespace) -> dict:
    from relight.files import check_folder, refuse_existing

    check_folder(args.out)
    refuse_existing(args.out, args.force)
    return render(config_from_args(args), args.out)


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


def summarize(result: dict) -> str:
    if result["method"] == "sg":
        timing = (f"visibility {result['visibility_s']:.2f} s/view, precompute {result['precompute_s']:.2f} s/view, "
                  f"relight {1e3 * result['relight_s_per_light']:.1f} ms/light")
    else:
        timing = f"{result['spp']} spp"
    return f"{len(result['images'])} images ({result['method']}, {timing}) in {result['time_s']:.1f} s"
