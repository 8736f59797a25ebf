"""Synthetic captures with known materials and light, rendered by Mitsuba 3 (`scalar_rgb`), for
`relight bench inverse` and the tests (`tools/make_capture.py` is the command line).

A mesh is normalised to the unit ball (`geometry.mesh.unit_ball`), given an xatlas atlas
(`geometry.atlas.parametrize`) and painted with known per-texel materials
(`synthetic.procedural_materials`: albedo RGB and the weights of M basis GGX lobes of shared α_m).
Views lie on a sphere around the object (`sphere_cameras`), 40° field of view.

The BRDF in Mitsuba (`mitsuba_bsdf`): DESIGN.md's `f = albedo/π + Σ_m w_m·GGX(α_m)` (Fresnel 1)
as nested `blendbsdf`s — blend(1/(k+1), [mean of the first k], component k) is the mean of
k + 1 components — of N = M + 1 components `diffuse(N·albedo/b)` and
`roughconductor(material='none', ggx, α_m, specular_reflectance = N·w_m/b)`, so the mean is
exactly f/b; the emitter is multiplied by b = max(1, N·max albedo, N·max w) (Mitsuba rejects
reflectances above 1). Textures are looked up nearest-texel (`filter_type='nearest'`), i.e. the
per-texel model itself; Mitsuba's bitmap has v = 0 at the top row, the atlas convention, so UVs
go in unchanged. Tests check the construction pointwise against `relight.brdf.DEFAULT` and a
rendered view against the Monte Carlo reference renderer.

Light: the lat-long map as `envmap` (identity transform = DESIGN.md's mapping), repeated k×
nearest in both axes (as `bench.render.mitsuba_render`, so Mitsuba's bilinear reconstruction
converges to our piecewise-constant cells). Integrator `path` with max_depth 2 (direct light,
the model every renderer of this project computes) and hidden emitters (black background).
Film: box filter (Mitsuba samples the pixel area; the masks and albedo truth are at the pixel
centres, as the G-buffer of `geometry.gbuffer.cast`).

Sampler: `multijitter` (stratified; it rounds spp up to a product a·b, truth.json has the count
used). Measured at 128² on Suzanne, two renders of one view with different seeds, PSNR-H
(`metrics.relit_scores`) independent → multijitter: noon_grass 36.9 → 45.6 dB at 64 spp,
43.4 → 52.4 dB at 256; studio_small_05 36.6 → 41.9 at 64, 42.0 → 48.5 at 256. Maps with many
small lights need more: at 256², 132 spp, a Suzanne test view under dancing_hall measured 38.7 dB
(hilly_terrain 44.6), hence the held-out truth at 4 × the training spp by default.

Cost (2 shared cores at load ≈ 4, i.e. about 0.6 of a core for us): 256², 132 spp, 17–25 s a
view; 24 training views 376–601 s; the truth at 528 spp 388–414 s per map of 5 views (bunny),
at 399 spp 116–270 s. User CPU ≈ 15 s per 132-spp view, so an idle 2-core machine makes a
default capture (24 + noise check + 2 × 5 × 4 spp-equivalents) in about 8 minutes.

Capture folder (`make_capture`; written as `out`.partial and renamed when complete):
    images/view_NNN.exr       linear RGB [H, W, 3] float32 (background 0), training map
    images_ldr/view_NNN.png   the same, sRGB 8-bit, one exposure for all views (truth.json)
                              chosen so that ≤ 1 % of each view's object pixels saturate
    masks/view_NNN.png        255 = object (primary ray through the pixel centre hits), else 0
    sparse/                   COLMAP text model of the training views (names view_NNN.exr)
    mesh.ply                  the atlas mesh (unit ball), atlas UVs (v down from the top row)
    truth/materials.safetensors   `rundir.save_materials` (albedo, weights, alphas, observed)
    truth/truth.json          maps, spp / test_spp (used; `*_asked` as given), seed, sizes,
                              LDR exposure, noise checks, timings (s), load average, atlas stats
    truth/sparse/             COLMAP text model of the held-out views (names test_NNN.exr)
    truth/<map stem>/test_NNN.exr  held-out views under each test map (linear RGB), test_spp
    truth/albedo/test_NNN.exr      their albedo: the texel under each pixel centre (G-buffer
                                   of the atlas mesh, `materials.albedo`), 0 off the object
    truth/masks/test_NNN.png       their masks (as masks/)
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
from jaxtyping import Float

from relight.errors import UserError

log = logging.getLogger(__name__)

__all__ = ["MitsubaScene", "make_capture", "mitsuba_bsdf", "render_truth", "render_view", "rerender_truth",
           "sphere_cameras"]

FOV_DEG = 40.0
DISTANCE = 3.0  # camera distance from the origin (unit ball: asin(1/3) = 19.5° < 20° half FOV)
MAP_WIDTH = 4096  # the map is repeated (nearest) to at least this width for Mitsuba
SATURATED = 0.01  # the LDR exposure lets at most this fraction of object pixels saturate
LDR_TOP = ((254.5 / 255 + 0.055) / 1.055) ** 2.4  # the linear value that sRGB 8-bit rounds to 255
SAMPLER = "multijitter"  # Mitsuba sampler: stratified, 6–9 dB less noise than independent at equal spp


def sphere_cameras(count: int, size: int, prefix: str = "view", phase: float = 0.0,
                   elevation_deg: tuple[float, float] = (-15.0, 60.0), distance: float = DISTANCE,
                   fov_deg: float = FOV_DEG) -> list:
    """`count` square `size`² pinhole cameras (`geometry.cameras.Camera`, OpenCV axes) looking
    at the origin from `distance`, +Y up: azimuths by the golden angle (+ `phase` radians),
    elevations even in sin(elevation) over the band `elevation_deg` (a Fibonacci spiral);
    names `prefix_NNN.exr`."""
    from relight.geometry.cameras import Camera

    focal = 0.5 * size / math.tan(math.radians(fov_deg / 2))
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    lo, hi = elevation_deg
    golden = math.pi * (3.0 - math.sqrt(5.0))
    cameras = []
    for i in range(count):
        az = phase + i * golden
        s = math.sin(math.radians(lo)) + (math.sin(math.radians(hi)) - math.sin(math.radians(lo))) * (i + 0.5) / count
        el = math.asin(s)  # a Fibonacci spiral on the band: even in area
        centre = distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        cameras.append(Camera(f"{prefix}_{i:03d}.exr", size, size, K, R, -R @ centre))
    return cameras


def _mitsuba():
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    return mi


def _boost(materials) -> float:
    n = materials.weights.shape[-1] + 1
    return max(1.0, n * float(materials.albedo.max()), n * float(materials.weights.max(initial=0.0)))


def mitsuba_bsdf(materials, boost: float | None = None) -> dict:
    """The Mitsuba dict of `materials` (`rundir.Materials`) as 1/`boost` × DESIGN.md's BRDF sum
    (module notes); `boost` defaults to the smallest that keeps reflectances ≤ 1."""
    mi = _mitsuba()
    boost = _boost(materials) if boost is None else boost
    m = materials.weights.shape[-1]
    n = m + 1

    def texture(values):
        return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(values, np.float32)), "raw": True,
                "filter_type": "nearest", "wrap_mode": "clamp"}

    parts = [{"type": "diffuse", "reflectance": texture(n * materials.albedo / boost)}]
    for k in range(m):
        w = np.repeat(n * materials.weights[..., k:k + 1] / boost, 3, axis=-1)
        parts.append({"type": "roughconductor", "material": "none", "distribution": "ggx",
                      "alpha": float(materials.alphas[k]), "specular_reflectance": texture(w)})
    bsdf = parts[0]
    for k in range(1, n):
        bsdf = {"type": "blendbsdf", "weight": 1.0 / (k + 1), "a": bsdf, "b": parts[k]}
    return bsdf


def _shape(mesh, bsdf: dict):
    mi = _mitsuba()
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    shape = mi.Mesh("mesh", len(mesh.vertices), len(mesh.faces), props,
                    has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.asarray(mesh.vertices, np.float32).ravel()
    params["vertex_normals"] = np.asarray(mesh.normals, np.float32).ravel()
    params["faces"] = np.asarray(mesh.faces, np.uint32).ravel()
    params["vertex_texcoords"] = np.asarray(mesh.uv, np.float32).ravel()  # atlas v down = Mitsuba's
    params.update()
    return shape


def _sensor(camera, spp: int, seed: int) -> dict:
    mi = _mitsuba()
    # OpenCV camera (x right, y down, z forward) → Mitsuba (x left, y up, z forward)
    c2w = np.eye(4)
    c2w[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])
    c2w[:3, 3] = camera.center
    fov = math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.K[0, 0])))
    return {"type": "perspective", "fov": fov, "fov_axis": "x", "to_world": mi.ScalarTransform4f(c2w.tolist()),
            "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": SAMPLER, "sample_count": spp, "seed": seed}}


class MitsubaScene:
    """The atlas mesh with `materials` under the lat-long map `light` [He, We, 3] (linear),
    ready to render any camera (`render`)."""

    def __init__(self, mesh, materials, light: Float[np.ndarray, "He We 3"]):
        mi = _mitsuba()
        self.boost = _boost(materials)
        self.shape = _shape(mesh, mitsuba_bsdf(materials, self.boost))
        light = np.asarray(light, np.float32)
        k = max(1, -(-MAP_WIDTH // light.shape[1]))
        self.emitter = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(
            self.boost * np.repeat(np.repeat(light, k, 0), k, 1), np.float32))})

    def render(self, camera, spp: int, seed: int = 0) -> Float[np.ndarray, "H W 3"]:
        """Direct illumination seen by `camera`: linear RGB [H, W, 3] float32, background 0."""
        mi = _mitsuba()
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 2, "hide_emitters": True},
                              "sensor": _sensor(camera, spp, seed), "emitter": self.emitter, "shape": self.shape})
        self.spp = scene.sensors()[0].sampler().sample_count()  # multijitter rounds spp up (to a·b)
        return np.array(mi.render(scene, seed=seed), dtype=np.float32)[..., :3]


def render_view(mesh, materials, light, camera, spp: int, seed: int = 0) -> Float[np.ndarray, "H W 3"]:
    """One Mitsuba view (see `MitsubaScene`); for many views build the scene once."""
    return MitsubaScene(mesh, materials, light).render(camera, spp, seed)


def _positive_int(value, name: str, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise UserError(f"{name}: expected an integer ≥ {low}, got {value!r}")
    return int(value)


def _read_map(path: Path) -> np.ndarray:
    from relight.lighting import envmap

    if not path.is_file():
        raise UserError(f"{path}: no such environment map")
    return envmap.read(path)


def _write_mask(path: Path, hit: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), hit.astype(np.uint8) * 255):
        raise UserError(f"{path}: could not write mask")


def _write_ldr(path: Path, image: np.ndarray, exposure: float) -> None:
    import cv2

    from relight.inverse.metrics import srgb

    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.round(srgb(exposure * image.astype(np.float64)) * 255.0).astype(np.uint8)
    if not cv2.imwrite(str(path), np.ascontiguousarray(data[..., ::-1])):
        raise UserError(f"{path}: could not write image")


def _albedo_image(gbuffer, materials) -> np.ndarray:
    flat = materials.albedo.reshape(-1, 3)
    out = np.zeros(gbuffer.hit.shape + (3,), np.float32)
    out[gbuffer.hit] = flat[gbuffer.texel[gbuffer.hit]]
    return out


def _test_maps(test_envmaps) -> tuple[list[Path], list[str]]:
    if not test_envmaps:
        raise UserError("test_envmaps: at least one test map is needed")
    paths = [Path(p) for p in test_envmaps]
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems) or any(s in ("albedo", "sparse", "masks") for s in stems):
        raise UserError(f"test_envmaps: map stems must be distinct and not albedo/sparse/masks, got {stems}")
    return paths, stems


def render_truth(root: str | os.PathLike, test_envmaps: list[str | os.PathLike], spp: int, seed: int = 0,
                 noise_check: bool = True, progress: bool = True, maps: list[np.ndarray] | None = None,
                 _say=None) -> dict:
    """Render the held-out truth of the capture `root` (its `mesh.ply`, `truth/sparse`,
    `truth/materials.safetensors`): `truth/<map stem>/NAME.exr` under each of `test_envmaps` at
    `spp`, `truth/albedo/NAME.exr` and `truth/masks/NAME.png`. The mesh is the one read back from
    `mesh.ply`, exactly what a benchmark loads. Returns {test_maps, test_spp, test_spp_asked,
    noise_test (per map, see `make_capture`), times_s}; `maps` (already read, in the order of
    `test_envmaps`) saves reading them again. `noise_test[stem]`: the scores of test view 0
    against a second render at spp/4 (`pair`) and the estimate of the truth's own PSNRs against
    the converged image (`est_vs_converged`, in the code's notes)."""
    import sys

    from relight.geometry import gbuffer as gb
    from relight.geometry.atlas import AtlasMesh
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.inverse.metrics import relit_scores
    from relight.inverse.rundir import load_materials
    from relight.lighting import envmap as em

    root = Path(root)
    paths, stems = _test_maps(test_envmaps)
    maps = maps if maps is not None else [_read_map(p) for p in paths]
    materials = load_materials(root / "truth" / "materials.safetensors")
    mesh = AtlasMesh.from_trimesh(load_mesh(root / "mesh.ply"), materials.resolution)
    cameras = read_colmap(root / "truth" / "sparse")
    say = _say or (lambda text: print(f"render_truth {root.name}: {text}", file=sys.stderr) if progress else None)
    gbuffers = gb.cast(mesh, cameras)
    for cam, g in zip(cameras, gbuffers):
        em.write(root / "truth" / "albedo" / cam.name, _albedo_image(g, materials))
        _write_mask(root / "truth" / "masks" / f"{Path(cam.name).stem}.png", g.hit)
    t = time.perf_counter()
    times, noise, used = {}, {}, spp
    for path, light in zip(paths, maps):
        t_map = time.perf_counter()
        scene = MitsubaScene(mesh, materials, light)
        first = None
        for i, cam in enumerate(cameras):
            image = scene.render(cam, spp, seed=seed * 100003 + 50000 + i)
            first = image if i == 0 else first
            em.write(root / "truth" / path.stem / cam.name, image)
        used = scene.spp
        times[path.stem] = time.perf_counter() - t_map
        if noise_check and gbuffers[0].hit.any():
            # the second render at a quarter of the samples (4 × cheaper): with MSE(a, b) =
            # σ_a² + σ_b² and σ² ∝ 1/spp, σ_a² = MSE / (1 + n_a/n_b), so the PSNR of the truth
            # against the converged image is the pair's + 10 log10(1 + n_a/n_b)
            t_noise = time.perf_counter()
            again = scene.render(cameras[0], max(1, spp // 4), seed=seed * 100003 + 77777)
            try:
                pair = relit_scores(first, again, gbuffers[0].hit)
            except ValueError:  # an object too small for the eroded mask
                pair = None
            if pair is not None:
                gain = 10.0 * math.log10(1.0 + used / scene.spp)
                noise[path.stem] = {"pair": pair, "spp_pair": [used, scene.spp],
                                    "est_vs_converged": {k: v + gain for k, v in pair.items() if k.startswith("psnr")},
                                    "seconds": time.perf_counter() - t_noise}
        say(f"test views under {path.stem}")
    return {"test_maps": stems, "test_spp": used, "test_spp_asked": spp, "noise_test": noise,
            "times_s": {"test_render": time.perf_counter() - t, "test_render_per_map": times}}


def rerender_truth(root: str | os.PathLike, test_envmaps: list[str | os.PathLike], spp: int,
                   noise_check: bool = True, progress: bool = True) -> dict:
    """Render the held-out truth of an existing capture `root` again (`render_truth`), e.g. at
    more samples or under other maps, and update `truth/truth.json` (maps no longer listed lose
    their folder). Returns the new truth.json contents."""
    import shutil

    from relight.files import atomic_write_text, read_json

    root = Path(root)
    spp = _positive_int(spp, "spp")
    paths, stems = _test_maps(test_envmaps)
    for p in paths:
        if not p.is_file():
            raise UserError(f"{p}: no such environment map")
    truth_path = root / "truth" / "truth.json"
    if not truth_path.is_file():
        raise UserError(f"{truth_path}: no such file (not a capture made by make_capture)")
    truth = read_json(truth_path)
    start = time.perf_counter()
    part = render_truth(root, paths, spp, seed=int(truth["seed"]), noise_check=noise_check, progress=progress)
    part["times_s"]["rerender_total"] = time.perf_counter() - start  # `total` stays make_capture's
    for old in truth.get("test_maps", []):
        if old not in stems and (root / "truth" / old).is_dir():
            shutil.rmtree(root / "truth" / old)
    times = {**truth.get("times_s", {}), **part.pop("times_s")}
    truth.update(part)
    truth["times_s"] = times
    truth["load_average_rerender"] = list(os.getloadavg())
    atomic_write_text(truth_path, json.dumps(truth, indent=2) + "\n")
    return truth


def make_capture(
    mesh_path: str | os.PathLike,
    out: str | os.PathLike,
    envmap: str | os.PathLike,
    test_envmaps: list[str | os.PathLike],
    views: int = 24,
    test_views: int = 5,
    size: int = 256,
    spp: int = 128,
    test_spp: int | None = None,
    seed: int = 0,
    texture_resolution: int = 512,
    patches: int = 12,
    alphas: tuple[float, ...] = (0.12, 0.35),
    noise_check: bool = True,
    progress: bool = True,
) -> dict:
    """Render a synthetic capture folder `out` (layout in the module notes) of the mesh file
    `mesh_path` with procedural known materials (seeded by `seed`), `views` training views under
    the map `envmap` and `test_views` held-out views under each of `test_envmaps`, at `size`²
    pixels and `spp` samples per pixel, the held-out truth at `test_spp` (default 4 × `spp`:
    those are the references every score is taken against; 10 views cost as much as 40 training
    views). Mitsuba seeds derive from `seed`. With `noise_check` the first training view is
    rendered once more with another seed and the scores of one render against the other
    (`metrics.relit_scores`) go to truth.json's `noise_two_renders` (the noise of two renders,
    about 3 dB below that of one render against the converged image); the first test view under
    each test map likewise at a quarter of `test_spp` (`noise_test`, see `render_truth`).

    Returns the contents of `truth/truth.json`. Raises `UserError` for a missing mesh or map, a
    bad number, or an `out` that exists and is not an empty folder."""
    views = _positive_int(views, "views")
    test_views = _positive_int(test_views, "test_views")
    size = _positive_int(size, "size", 8)
    spp = _positive_int(spp, "spp")
    seed = _positive_int(seed, "seed", 0)
    texture_resolution = _positive_int(texture_resolution, "texture_resolution", 16)
    patches = _positive_int(patches, "patches")
    if not alphas or any(not (0.0 < float(a) <= 1.0) for a in alphas):
        raise UserError(f"alphas: expected GGX α values in (0, 1], got {list(alphas)!r}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out}: exists and is not an empty folder")
    mesh_path, train_path = Path(mesh_path), Path(envmap)
    test_paths, stems = _test_maps(test_envmaps)
    test_spp = 4 * spp if test_spp is None else _positive_int(test_spp, "test_spp")
    for path, what in [(mesh_path, "mesh file"), (train_path, "environment map")] + [(p, "environment map") for p in test_paths]:
        if not path.is_file():  # before the slow imports below
            raise UserError(f"{path}: no such {what}")
    import torch

    from relight.geometry import gbuffer as gb
    from relight.geometry.atlas import parametrize
    from relight.geometry.cameras import write_colmap
    from relight.geometry.mesh import load_mesh, unit_ball
    from relight.inverse.rundir import save_materials
    from relight.inverse.synthetic import procedural_materials
    from relight.lighting import envmap as em

    torch.set_num_threads(1)
    start = time.perf_counter()
    raw = load_mesh(mesh_path)
    train_map = _read_map(train_path)
    test_maps = [_read_map(p) for p in test_paths]

    t = time.perf_counter()
    mesh, stats = parametrize(unit_ball(raw)[0], texture_resolution)
    materials = procedural_materials(mesh, seed=seed, patches=patches, alphas=tuple(float(a) for a in alphas))
    prepare_s = time.perf_counter() - t

    train_cams = sphere_cameras(views, size, "view")
    test_cams = sphere_cameras(test_views, size, "test", phase=0.5 * math.pi * (3.0 - math.sqrt(5.0)),
                               elevation_deg=(-5.0, 50.0))
    centres = lambda cams: np.stack([c.center / np.linalg.norm(c.center) for c in cams])  # noqa: E731
    separation = float(np.degrees(np.arccos(np.clip((centres(train_cams) @ centres(test_cams).T).max(), -1, 1))))

    # everything is written under `out`.partial and renamed at the end: no half capture is left
    final, out = out, out.with_name(out.name + ".partial")
    if out.exists():
        import shutil

        shutil.rmtree(out)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    mesh.to_trimesh().export(out / "mesh.ply")
    write_colmap(train_cams, out / "sparse")
    write_colmap(test_cams, out / "truth" / "sparse")
    save_materials(out / "truth" / "materials.safetensors", materials)

    from relight.geometry.rays import RayCaster

    caster = RayCaster(mesh.vertices, mesh.faces)
    train_g = gb.cast(mesh, train_cams, caster)

    def say(text):
        if progress:
            import sys

            print(f"make_capture {final.name}: {text} ({time.perf_counter() - start:.0f} s)", file=sys.stderr)

    t = time.perf_counter()
    scene = MitsubaScene(mesh, materials, train_map)
    images = []
    for i, (cam, g) in enumerate(zip(train_cams, train_g)):
        image = scene.render(cam, spp, seed=seed * 100003 + i)
        images.append(image)
        em.write(out / "images" / cam.name, image)
        _write_mask(out / "masks" / f"{Path(cam.name).stem}.png", g.hit)
        say(f"train view {i + 1}/{views}")
    train_s = time.perf_counter() - t
    noise = None
    if noise_check and train_g[0].hit.any():
        from relight.inverse.metrics import relit_scores

        t = time.perf_counter()
        again = scene.render(train_cams[0], spp, seed=seed * 100003 + 99991)
        try:
            noise = {**relit_scores(images[0], again, train_g[0].hit), "seconds": time.perf_counter() - t}
        except ValueError:  # an object too small for the eroded mask
            noise = None
    # one exposure for all views: the largest that saturates ≤ 1 % of every view's object pixels
    # (a pixel saturates when a channel encodes to 255: linear ≥ LDR_TOP)
    def largest_allowed(values):  # the (k+1)-th largest value: only the k above it may saturate
        values = np.sort(values)[::-1]
        return float(values[min(len(values) - 1, int(SATURATED * len(values)))])

    exposure = min((LDR_TOP / max(largest_allowed(img[g.hit].max(-1)), 1e-12) if g.hit.any() else np.inf)
                   for img, g in zip(images, train_g))
    exposure = 1.0 if not np.isfinite(exposure) else 0.999 * exposure
    saturated = [float((exposure * img[g.hit].max(-1) >= LDR_TOP).mean()) if g.hit.any() else 0.0
                 for img, g in zip(images, train_g)]
    for cam, img in zip(train_cams, images):
        _write_ldr(out / "images_ldr" / f"{Path(cam.name).stem}.png", img, exposure)

    truth_part = render_truth(out, test_paths, test_spp, seed=seed, noise_check=noise_check, progress=progress,
                              maps=test_maps, _say=say)
    train_spp = scene.spp

    truth = {
        "mesh": mesh_path.name, "train_map": train_path.stem, "test_maps": stems,
        "views": views, "test_views": test_views, "size": size, "spp": train_spp, "spp_asked": spp, "seed": seed,
        "texture_resolution": texture_resolution, "patches": patches, "alphas": [float(a) for a in alphas],
        "fov_deg": FOV_DEG, "camera_distance": DISTANCE, "min_train_test_separation_deg": separation,
        "renderer": "mitsuba scalar_rgb, path max_depth=2 (direct light), box filter, envmap repeated nearest "
                    f"to width ≥ {MAP_WIDTH}, BSDF nearest-texel textures",
        "albedo_truth": "texel under each pixel centre (G-buffer of mesh.ply), not Mitsuba's aov",
        "sampler": SAMPLER, "noise_two_renders": noise, **{k: v for k, v in truth_part.items() if k != "times_s"},
        "ldr_exposure": exposure, "ldr_saturated_max": max(saturated),
        "object_pixels_mean": float(np.mean([g.hit.mean() for g in train_g])),
        "atlas": {k: (float(v) if isinstance(v, (float, np.floating)) else int(v)) for k, v in stats.items()},
        "times_s": {"prepare": prepare_s, "train_render": train_s, "noise_check": noise["seconds"] if noise else 0.0,
                    **truth_part["times_s"], "total": time.perf_counter() - start},
        "load_average": list(os.getloadavg()),
    }
    from relight.files import atomic_write_text

    atomic_write_text(out / "truth" / "truth.json", json.dumps(truth, indent=2) + "\n")
    if final.exists():
        final.rmdir()  # checked empty above
    out.rename(final)
    return truth
