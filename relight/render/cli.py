"""Render a mesh under HDR lights for the cameras of a COLMAP model, with SG triple products
(`--method sg`, precompute once per view, relight per light) or the Monte Carlo reference
(`--method mc`, environment + BRDF sampling with MIS, ray-traced shadows).

LIGHT is an `.hdr`/`.exr` map (fitted on the fly: 4 HEALPix levels and peaks) or a light.json
(`relight fit-light`); for `--method mc` a light.json is rendered to a 256 × 512 map first.
Writes one linear RGBA EXR per image of the model, `DIR/<image>.exr` (`DIR/<light stem>/…`
when several lights are given), alpha = coverage of the pixel centre. The BRDF is DESIGN.md's
`albedo/π + specular·GGX(α)`; an albedo texture is sRGB-decoded and looked up by the mesh's UVs.

Example: relight render --mesh ../shared/data/mesh/suzanne.obj --cameras sparse/ \\
             --light ../shared/data/hdri/noon_grass_1k.hdr --out renders/ --json
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from relight.errors import UserError

log = logging.getLogger(__name__)

FIT_LEVELS = 4
MC_MAP_HEIGHT = 256


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_json_flag

    parser.add_argument("--mesh", required=True, help="triangle mesh (OBJ/PLY/GLB/OFF; quads are triangulated)")
    parser.add_argument(
        "--light", required=True, action="append", help="HDR map (.hdr/.exr) or light.json; repeat for several"
    )
    parser.add_argument("--cameras", required=True, help="COLMAP model folder (text or binary, pinhole)")
    parser.add_argument("--out", required=True, help="output folder")
    albedo = parser.add_mutually_exclusive_group()
    albedo.add_argument("--albedo", default="0.5,0.5,0.5", help="linear RGB albedo R,G,B (default: %(default)s)")
    albedo.add_argument("--albedo-texture", help="sRGB albedo texture (PNG/JPG), looked up by the mesh's UVs")
    parser.add_argument("--specular", type=float, default=0.0, help="GGX specular weight (default: %(default)s)")
    parser.add_argument("--alpha", type=float, default=0.3, help="GGX alpha in [1e-4, 1] (default: %(default)s)")
    parser.add_argument("--method", choices=("sg", "mc"), default="sg", help="renderer (default: %(default)s)")
    parser.add_argument(
        "--quality", choices=("draft", "default", "high"), default="default", help="SG tolerances (default: %(default)s)"
    )
    parser.add_argument(
        "--visibility", choices=("auto", "shared", "cones", "rays", "off"), default="auto",
        help="SG shadows: auto = none when nothing occludes, else shared rays (default: %(default)s)",
    )
    parser.add_argument("--spp", type=int, default=64, help="Monte Carlo samples per pixel (default: %(default)s)")
    parser.add_argument("--device", default="auto", help="SG device: auto|cpu|cuda (default: %(default)s)")
    add_json_flag(parser)


def _albedo(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)) or min(values) < 0:
        raise UserError(f"--albedo: expected three non-negative numbers R,G,B, got {text!r}")
    return values


def _texture(path: str) -> np.ndarray:
    import cv2

    from relight.lighting.envmap import srgb_to_linear

    if not Path(path).is_file():
        raise UserError(f"{path}: no such texture file")
    data = cv2.imread(path, cv2.IMREAD_UNCHANGED)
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


def load_light(path: str):
    """(light, map or None): a light.json as is, an HDR map fitted (and kept for MC)."""
    import torch

    from relight.lighting import envmap, fit

    if Path(path).suffix.lower() == ".json":
        return fit.load(path), None
    image = envmap.read(path)
    return fit.fit(torch.from_numpy(image), levels=FIT_LEVELS), image


# Subsampling of a view's surface points for --visibility shared (relight.visibility.adaptive).
VIEW_STEP = 2
VIEW_TOLERANCE = 0.1
_OCCLUDER: dict[int, tuple] = {}


def _occluder(mesh):
    """The mesh's `Occluder`, built once per mesh (every view reuses its Embree scene)."""
    from relight import visibility

    held = _OCCLUDER.get(id(mesh))
    if held is None or held[0] is not mesh:
        _OCCLUDER.clear()
        held = _OCCLUDER[id(mesh)] = (mesh, visibility.Occluder.from_mesh(mesh))
    return held[1]


def visibility_mode(mode: str, mesh) -> tuple[str, str | None]:
    """The visibility actually used and a note saying which and why (None when given explicitly).

    auto: off for a closed convex mesh, or when `Occluder.is_unoccluded` finds (almost) no
    hemisphere ray from the mesh's vertices blocked; otherwise "shared" (every lobe from one set
    of Embree rays per point: on this project's CPUs it met the error target at a fraction of
    the time of per-lobe rays and of cones, see experiments/results/visibility.md). Rays run on
    the CPU whatever --device says; cones on a GPU were not measured against it.
    """
    if mode == "off":
        return "off", "visibility: off (--visibility off)"
    if mode == "auto" and mesh.is_watertight and mesh.is_convex:
        return "off", "visibility: convex closed mesh, nothing occludes"
    try:
        import torch

        import relight.visibility  # noqa: F401
    except ImportError:
        if mode == "auto":
            return "off", "visibility: relight.visibility not available, rendered unoccluded"
        raise UserError(f"--visibility {mode}: relight.visibility is not available in this installation") from None
    if mode != "auto":
        return mode, None
    report = _occluder(mesh).is_unoccluded(
        torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32),
        torch.tensor(np.asarray(mesh.vertex_normals), dtype=torch.float32),
    )
    if report:
        return "off", f"visibility: auto, {report.message}"
    return "shared", (
        f"visibility: auto chose shared rays (one ray grid per point for all lobes, subsampled where "
        f"smooth; the fastest method at the error target on the CPU) because {report.message}"
    )


def lobe_visibility(mesh, points: np.ndarray, surface, xi, lam, method: str):
    """[P, J] visible fraction of each lobe at the surface points (`relight.visibility`).

    "shared" computes it at a subset of the points and interpolates where neighbours agree
    (`relight.visibility.adaptive`, VIEW_STEP, VIEW_TOLERANCE); the other methods at every point.
    """
    import torch

    from relight import visibility
    from relight.visibility import adaptive

    occluder = _occluder(mesh)
    points = torch.as_tensor(points, dtype=torch.float32)
    normals = surface.normals.detach().cpu()
    if method == "shared":

        def compute(index):
            index = torch.as_tensor(index, dtype=torch.int64)
            return visibility.lobe_visibility(occluder, points[index], normals[index], xi, lam, method="shared")

        v, stats = adaptive.adaptive_visibility(compute, points, normals, len(xi), VIEW_STEP, VIEW_TOLERANCE)
        log.info("visibility: shared rays at %d of %d points (%d coarse, %d refined), the rest interpolated",
                 stats.coarse + stats.refined, stats.samples, stats.coarse, stats.refined)  # fmt: skip
    else:
        v = visibility.lobe_visibility(occluder, points, normals, xi, lam, method=method)
    return torch.as_tensor(v, dtype=surface.normals.dtype, device=surface.normals.device)


def run(args: argparse.Namespace) -> dict:
    import torch

    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.lighting import envmap, fit
    from relight.render import reference, shading
    from relight.render.scene import Material, Scene, surface

    start = time.perf_counter()
    if args.specular < 0 or not np.isfinite(args.specular):
        raise UserError(f"--specular: must be ≥ 0, got {args.specular}")
    if not 1e-4 <= args.alpha <= 1.0:
        raise UserError(f"--alpha: must lie in [1e-4, 1], got {args.alpha}")
    if args.spp < 1:
        raise UserError(f"--spp: must be ≥ 1, got {args.spp}")
    device = _device(args.device)
    texture = _texture(args.albedo_texture) if args.albedo_texture else None
    material = Material(_albedo(args.albedo), args.specular, args.alpha, texture)
    mesh = load_mesh(args.mesh)
    cameras = read_colmap(args.cameras)
    stems = [Path(p).stem for p in args.light]
    if len(set(stems)) != len(stems):
        raise UserError(f"--light: light names must differ (output folders), got {stems}")
    scene = Scene(mesh, material)
    lights = [load_light(p) for p in args.light]
    vis_method, vis_note = visibility_mode(args.visibility, mesh) if args.method == "sg" else ("rays", None)
    out = Path(args.out)
    images, precompute_s, relight_s = [], 0.0, []
    left_out = [] if vis_note is None else [vis_note]
    quality = shading.PRESETS[args.quality]
    lobes = None
    if args.method == "sg":
        xi, lam, amplitudes, union = shading.lobe_union(
            [(lt.axes, lt.sharpness, lt.amplitudes) for lt, _ in lights], quality.energy_tol
        )
        lobes = union["basis_lobes"]
        left_out.append(f"energy: {union['energy_left_out_lobes']} lobes below {quality.energy_tol:g} of their light")
        for lt, _ in lights:
            left_out += [f"light: {note}" for note in lt.meta.get("left_out", [])]
    else:
        maps = [image if image is not None else fit.render(lt, MC_MAP_HEIGHT, 2 * MC_MAP_HEIGHT).numpy()
                for lt, image in lights]
        samplers = [reference.EnvironmentSampler(m) for m in maps]
    for c, camera in enumerate(cameras):
        log.info("view %d/%d: %s", c + 1, len(cameras), camera.name)
        o, d = camera.pixel_rays()
        g = scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))
        alpha = g.hit.reshape(camera.height, camera.width).astype(np.float32)
        results = []
        if args.method == "sg":
            s = surface(g, torch.float32, device)
            t = time.perf_counter()
            vis = None if vis_method == "off" else lobe_visibility(mesh, g.position, s, xi, lam, vis_method)
            transfer = shading.precompute(s, xi, lam, vis, quality)
            precompute_s += time.perf_counter() - t
            for k in range(len(lights)):
                t = time.perf_counter()
                radiance = shading.relight(transfer, amplitudes[k]).cpu().numpy()
                relight_s.append(time.perf_counter() - t)
                results.append(radiance)
            if c == 0:
                left_out += transfer.report["left_out"]
        else:
            for k in range(len(lights)):
                image, alpha = reference.render(scene, camera, maps[k], args.spp, seed=c, sampler=samplers[k])
                results.append(image.reshape(-1, 3)[g.hit])
        for k, radiance in enumerate(results):
            rgb = np.zeros((camera.height * camera.width, 3), np.float32)
            rgb[g.hit] = radiance
            name = Path(camera.name).with_suffix(".exr")
            path = out / name if len(lights) == 1 else out / stems[k] / name
            rgba = np.concatenate([rgb.reshape(camera.height, camera.width, 3), alpha[..., None]], -1)
            envmap.write(path, rgba)  # linear RGBA EXR, atomically
            images.append(str(path))
    return {
        "images": images,
        "method": args.method,
        "quality": args.quality if args.method == "sg" else None,
        "visibility": vis_method if args.method == "sg" else "rays",
        "spp": args.spp if args.method == "mc" else None,
        "time_s": time.perf_counter() - start,
        "precompute_s": precompute_s / len(cameras) if args.method == "sg" else None,
        "relight_s_per_light": float(np.mean(relight_s)) if relight_s else None,
        "lobes": lobes,
        "lights": len(lights),
        "views": len(cameras),
        "left_out": left_out,
    }


def summarize(result: dict) -> str:
    timing = (
        f"precompute {result['precompute_s']:.2f} s/view, relight {result['relight_s_per_light']:.3f} s/light"
        if result["method"] == "sg"
        else f"{result['spp']} spp"
    )
    return f"{len(result['images'])} images ({result['method']}, {timing}) in {result['time_s']:.1f} s"
