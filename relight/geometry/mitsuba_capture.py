"""Synthetic object-centric captures rendered by Mitsuba 3 (`scalar_rgb`): a shared mesh with a
solid texture on a textured floor inside a textured backdrop, lit by an HDR environment map,
for the reconstruction benchmark (`bench.reconstruct`, the synthetic run). The truth (masks,
surface points and which of them are the object's) is ray cast from the same meshes and
cameras by `synthetic.capture_truth`, so it keeps `synthetic.write_cluttered_capture`'s
contract.

Scene (`mesh_on_floor`, `write_capture`), in the world frame of `synthetic.object_on_floor`:
- the object: a mesh file (e.g. ../shared/data/mesh/stanford-bunny.obj) moved and scaled to
  where the brick-and-ball stands (its largest bounding-box extent, its bottom on the floor,
  its bounding-box centre over the same point), smooth vertex normals; a `principled` BSDF
  (GGX, roughness 0.35, specular 0.5) whose base colour is `synthetic.solid_texture(p, seed=0)`
  sampled on a voxel grid over the object's bounding box (Mitsuba's `volume` texture,
  trilinear): the meshes have no UVs, and a 3-D texture needs none (no xatlas atlas: that
  takes minutes for the 70k-face bunny);
- the floor: a disc at y = −0.25 (radius 6, meeting the backdrop) with planar UVs, and the
  backdrop: the band of the sphere of radius 6 between −5° and 35° of elevation (seen from the
  origin) with lat-long UVs, facing in; both two-sided diffuse with bitmap textures baked from
  `0.6 · solid_texture(0.6 p, seed=7) · (1, 0.75, 0.45)`-like colours (the ray-cast
  background's texture, `solid_texture` at the surface point of each texel centre). The
  sphere is open above 35° so that the environment map lights the scene through the top; no
  view of `synthetic.handheld` sees the opening (their frames end below 10° of elevation, the
  wall's rim is ≥ 17° up from any of them);
- light: the lat-long map as `envmap` (`lighting.envmap`'s mapping, +Y up, which is Mitsuba's),
  rotated so that its brightest pixel (the sun of an outdoor map) shines from `SUN_DEG`
  (elevation 55°, azimuth 75°: through the opening, from behind the middle of the handheld
  arc, so that it lights the floor, the object and the inside of the wall the cameras look at;
  straight from above, as in noon_grass, it would leave that wall to the dim sky), hidden from
  the camera; integrator `direct` with one emitter
  sample and no BSDF sample per camera sample (`INTEGRATOR`: direct light only, two rays a
  sample — Mitsuba's scalar variant manages ~0.3 M such samples a second on two busy cores;
  `path` with MIS costs 1.6×, one bounce more 3×);
- film: box filter over the pixel, `multijitter` sampler; linear RGB × one exposure for all
  views (set on the first view: its 99.5th percentile of luminance at 0.9), sRGB, 8-bit PNG.

Cost (the benchmark's clip: 40 views 480×360, 16 spp, the 70k-face bunny under noon_grass, 2
shared cores at load ≈ 5): 403 s wall, 156 s process CPU (6–16 s a view), textures baked in
7 s; an idle 2-core machine should take about 80–160 s.

Camera convention (`sensor`): an OpenCV/COLMAP camera (x right, y down, z forward,
x_c = R·X + t, pixel centres at +0.5) is Mitsuba's `perspective` sensor with
to_world = [Rᵀ·diag(−1, −1, 1) | centre] (Mitsuba's camera looks along +z with x left and
y up), the horizontal field of view 2·atan(W / 2f_x) and the principal point offset
−(c_x − W/2)/W, −(c_y − H/2)/H (Mitsuba measures it in film sizes, opposite sign). Square
pixels only (f_x = f_y), no skew. The tests render a sphere at both conventions' cameras and
compare the coverage with the ray caster's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from relight.errors import UserError

__all__ = ["MitsubaCaptureScene", "backdrop_band", "floor_disc", "mesh_on_floor", "render", "scene_dict", "sensor",
           "sun_rotation", "write_capture"]

FLOOR_Y = -0.25  # the floor of `synthetic.object_on_floor`
BACKDROP_RADIUS = 6.0
BACKDROP_ELEVATION_DEG = (-5.0, 35.0)
OBJECT_GRID = 160  # voxels of the object's texture grid along its longest side
FLOOR_TEXELS = 2048
BACKDROP_TEXELS = (512, 4096)  # rows × columns of the backdrop's lat-long texture
BACKGROUND_TINT = (1.0, 0.75, 0.45)
SUN_DEG = (55.0, 75.0)  # (elevation, azimuth atan2(x, z)) the map's brightest pixel is turned to
INTEGRATOR = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0, "hide_emitters": True}


def _mitsuba():
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    return mi


def sensor(camera, spp: int, seed: int = 0, sampler: str = "multijitter") -> dict:
    """Mitsuba's `perspective` sensor dict (box-filtered `hdrfilm`, RGB) seeing exactly what the
    OpenCV/COLMAP `camera` (`geometry.cameras.Camera`) sees (module notes). Raises `UserError`
    for non-square pixels or skew, which the sensor cannot express."""
    mi = _mitsuba()
    K = np.asarray(camera.K, np.float64)
    if not math.isclose(K[0, 0], K[1, 1], rel_tol=1e-9) or K[0, 1] != 0.0:
        raise UserError(f"{camera.name}: Mitsuba's perspective sensor needs square pixels and no skew (K = {K.tolist()})")
    w, h = camera.width, camera.height
    to_world = np.eye(4)
    to_world[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])  # OpenCV → Mitsuba camera axes
    to_world[:3, 3] = camera.center
    return {
        "type": "perspective", "fov_axis": "x", "fov": math.degrees(2.0 * math.atan(w / (2.0 * K[0, 0]))),
        "principal_point_offset_x": -(K[0, 2] - w / 2) / w,
        "principal_point_offset_y": -(K[1, 2] - h / 2) / h,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
    }


def floor_disc(radius: float = BACKDROP_RADIUS, y: float = FLOOR_Y, segments: int = 96):
    """A disc at height `y` facing up (+Y), trimesh with planar UVs in `visual.uv`:
    u = (x + r)/2r, v = (z + r)/2r (v down from the top row of its texture, Mitsuba's bitmap
    convention), so texel (row, col) centres lie at x = r(2(col + ½)/W − 1), z = r(2(row + ½)/H − 1)."""
    import trimesh

    a = 2 * np.pi * np.arange(segments) / segments
    vertices = np.concatenate([[[0.0, y, 0.0]], np.stack([radius * np.cos(a), np.full(segments, y), radius * np.sin(a)], 1)])
    k = np.arange(segments)
    faces = np.stack([np.zeros(segments, np.int64), 1 + (k + 1) % segments, 1 + k], 1)  # counter-clockwise seen from +Y
    uv = np.stack([(vertices[:, 0] + radius) / (2 * radius), (vertices[:, 2] + radius) / (2 * radius)], 1)
    return trimesh.Trimesh(vertices, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)


def backdrop_band(radius: float = BACKDROP_RADIUS, elevation_deg=BACKDROP_ELEVATION_DEG, rows: int = 16,
                  cols: int = 256):
    """The band of the sphere of `radius` about the origin between the elevations
    `elevation_deg` (degrees, lo < hi), facing in; trimesh with lat-long UVs in `visual.uv`:
    u = azimuth/2π with azimuth = atan2(x, z) ∈ [0, 2π) (the seam's vertices duplicated),
    v = (hi − elevation)/(hi − lo) (v = 0 at the top row)."""
    import trimesh

    lo, hi = np.radians(elevation_deg)
    el = hi - (hi - lo) * np.arange(rows + 1) / rows
    az = 2 * np.pi * np.arange(cols + 1) / cols
    E, A = np.meshgrid(el, az, indexing="ij")
    vertices = radius * np.stack([np.cos(E) * np.sin(A), np.sin(E), np.cos(E) * np.cos(A)], -1).reshape(-1, 3)
    uv = np.stack([A / (2 * np.pi), (hi - E) / (hi - lo)], -1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    p = (i * (cols + 1) + j).ravel()
    q, r, s = p + 1, p + cols + 1, p + cols + 2  # right, below, below-right
    faces = np.concatenate([np.stack([p, r, q], 1), np.stack([q, r, s], 1)])  # normals towards the origin
    return trimesh.Trimesh(vertices, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)


def _background_colour(points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
    from relight.geometry.synthetic import solid_texture

    return solid_texture(0.6 * points, seed=7) * np.array(BACKGROUND_TINT)


def _floor_texture(radius: float, y: float, size: int) -> np.ndarray:
    c = radius * (2 * (np.arange(size) + 0.5) / size - 1)
    Z, X = np.meshgrid(c, c, indexing="ij")  # row ↔ z, column ↔ x
    p = np.stack([X, np.full_like(X, y), Z], -1).reshape(-1, 3)
    return _background_colour(p).reshape(size, size, 3)


def _band_texture(radius: float, elevation_deg, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    lo, hi = np.radians(elevation_deg)
    el = hi - (hi - lo) * (np.arange(rows) + 0.5) / rows
    az = 2 * np.pi * (np.arange(cols) + 0.5) / cols
    E, A = np.meshgrid(el, az, indexing="ij")
    p = radius * np.stack([np.cos(E) * np.sin(A), np.sin(E), np.cos(E) * np.cos(A)], -1).reshape(-1, 3)
    return _background_colour(p).reshape(rows, cols, 3)


def mesh_on_floor(path: str | Path):
    """The mesh file `path` standing where `synthetic.object_on_floor`'s brick-and-ball stands
    (same largest bounding-box extent, bounding-box centre over the same floor point, bottom on
    the floor y = −0.25), with the floor and backdrop of this module. Returns (object trimesh,
    background trimesh: floor disc and backdrop band, both with `visual.uv`)."""
    from relight.geometry.mesh import load_mesh
    from relight.geometry.synthetic import object_on_floor

    reference, _ = object_on_floor()
    obj = load_mesh(path)
    obj.apply_translation(-obj.bounds.mean(0))
    obj.apply_scale(reference.extents.max() / obj.extents.max())
    centre = reference.bounds.mean(0)
    obj.apply_translation([centre[0], FLOOR_Y - obj.bounds[0, 1], centre[2]])
    import trimesh

    background = trimesh.util.concatenate([floor_disc(), backdrop_band()])
    return obj, background


@dataclass
class MitsubaCaptureScene:
    """What `scene_dict` builds the Mitsuba scene from: the object (vertices [V, 3], faces
    [F, 3], unit vertex normals [V, 3]; its texture `object_grid` [Z, Y, X, 3] over the box
    `object_box` [2, 3] (min, max corners), voxel (k, j, i) at the box point of fraction
    ((i + ½)/X, (j + ½)/Y, (k + ½)/Z)), the floor and backdrop trimeshes (with `visual.uv`) and
    their textures [H, W, 3] (row 0 at v = 0), the environment map `envmap` [He, We, 3]
    (linear RGB, float32) and its rotation `envmap_to_world` [3, 3] (map directions → world).
    Colours are linear reflectances in [0, 1]."""

    vertices: Float[np.ndarray, "V 3"]
    faces: np.ndarray
    normals: Float[np.ndarray, "V 3"]
    object_grid: Float[np.ndarray, "Z Y X 3"]
    object_box: Float[np.ndarray, "2 3"]
    floor: object
    floor_texture: Float[np.ndarray, "Hf Wf 3"]
    backdrop: object
    backdrop_texture: Float[np.ndarray, "Hb Wb 3"]
    envmap: Float[np.ndarray, "He We 3"]
    envmap_to_world: Float[np.ndarray, "3 3"]

    @classmethod
    def build(cls, obj, envmap: np.ndarray, grid: int = OBJECT_GRID, floor_texels: int = FLOOR_TEXELS,
              backdrop_texels: tuple[int, int] = BACKDROP_TEXELS, sun_deg=SUN_DEG) -> MitsubaCaptureScene:
        """From the object trimesh `obj` (placed by `mesh_on_floor`) and a lat-long map [He, We, 3]:
        bakes the object's solid texture on a `grid`-voxel grid (longest side) and the
        background's textures, turns the map's brightest pixel to `sun_deg` (module notes)."""
        from relight.geometry.synthetic import solid_texture

        lo, hi = obj.bounds
        pad = 2.0 * (hi - lo).max() / grid  # a voxel or two around the surface
        lo, hi = lo - pad, hi + pad
        n = np.maximum(2, np.ceil(grid * (hi - lo) / (hi - lo).max()).astype(int))
        axes = [lo[a] + (hi[a] - lo[a]) * (np.arange(n[a]) + 0.5) / n[a] for a in range(3)]
        Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        colour = solid_texture(np.stack([X, Y, Z], -1).reshape(-1, 3), seed=0).reshape(n[2], n[1], n[0], 3)
        return cls(np.asarray(obj.vertices, np.float64), np.asarray(obj.faces, np.int64),
                   np.asarray(obj.vertex_normals, np.float64), colour.astype(np.float32), np.stack([lo, hi]),
                   floor_disc(), _floor_texture(BACKDROP_RADIUS, FLOOR_Y, floor_texels).astype(np.float32),
                   backdrop_band(), _band_texture(BACKDROP_RADIUS, BACKDROP_ELEVATION_DEG, backdrop_texels).astype(np.float32),
                   np.asarray(envmap, np.float32), sun_rotation(envmap, *sun_deg))


def sun_rotation(envmap: np.ndarray, elevation_deg: float, azimuth_deg: float) -> Float[np.ndarray, "3 3"]:
    """The rotation [3, 3] (map directions → world) that turns the direction of the brightest
    pixel of the lat-long map [H, W, 3] (`lighting.envmap` mapping) to elevation/azimuth
    (degrees, azimuth atan2(x, z)), keeping "up" as up as far as it can (the smallest rotation)."""
    luminance = np.asarray(envmap, np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    h, w = luminance.shape
    i, j = np.unravel_index(int(luminance.argmax()), luminance.shape)
    theta, phi = math.pi * (i + 0.5) / h, 2 * math.pi * (j + 0.5) / w
    a = np.array([math.sin(theta) * math.sin(phi), math.cos(theta), -math.sin(theta) * math.cos(phi)])
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    b = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)  # Rodrigues: R a = b


def _mesh(name: str, vertices, faces, bsdf: dict, normals=None, uv=None):
    mi = _mitsuba()
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    shape = mi.Mesh(name, len(vertices), len(faces), props, has_vertex_normals=normals is not None,
                    has_vertex_texcoords=uv is not None)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.asarray(vertices, np.float32).ravel()
    params["faces"] = np.asarray(faces, np.uint32).ravel()
    if normals is not None:
        params["vertex_normals"] = np.asarray(normals, np.float32).ravel()
    if uv is not None:
        params["vertex_texcoords"] = np.asarray(uv, np.float32).ravel()
    params.update()
    return shape


def _bitmap(image: np.ndarray) -> dict:
    mi = _mitsuba()
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(image, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "clamp"}


def scene_dict(scene: MitsubaCaptureScene, integrator: dict | None = None) -> dict:
    """The Mitsuba scene dict of `scene` without a sensor (pass one to `mi.render`, see
    `sensor`; module notes): shapes `object`, `floor`, `backdrop`, the `envmap` emitter and
    `integrator` (default `INTEGRATOR`)."""
    mi = _mitsuba()
    lo, hi = scene.object_box
    to_world = np.eye(4)
    to_world[:3, :3] = np.diag(hi - lo)
    to_world[:3, 3] = lo
    base_colour = {"type": "volume", "volume": {"type": "gridvolume", "grid": mi.VolumeGrid(np.ascontiguousarray(
        scene.object_grid, np.float32)), "filter_type": "trilinear", "to_world": mi.ScalarTransform4f(to_world.tolist())}}
    obj = _mesh("object", scene.vertices, scene.faces, {"type": "principled", "base_color": base_colour,
                                                          "roughness": 0.35, "specular": 0.5},
                normals=scene.normals)

    def background(name, mesh, texture):
        bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _bitmap(texture)}}
        return _mesh(name, mesh.vertices, mesh.faces, bsdf, uv=np.asarray(mesh.visual.uv))

    return {
        "type": "scene",
        "integrator": dict(INTEGRATOR if integrator is None else integrator),
        "object": obj,
        "floor": background("floor", scene.floor, scene.floor_texture),
        "backdrop": background("backdrop", scene.backdrop, scene.backdrop_texture),
        "light": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(scene.envmap, np.float32)),
                  "to_world": mi.ScalarTransform4f(np.pad(scene.envmap_to_world, ((0, 1), (0, 1))) + np.diag([0, 0, 0, 1.0]))},
    }


def render(scene, camera, spp: int, seed: int = 0) -> Float[np.ndarray, "H W 3"]:
    """One view by `camera` (OpenCV convention, `sensor`) of `scene`: a `MitsubaCaptureScene`,
    a `scene_dict` or a loaded Mitsuba scene (load it once for many views). Returns linear RGB
    [H, W, 3] float32, row 0 at the top."""
    mi = _mitsuba()
    if isinstance(scene, MitsubaCaptureScene):
        scene = scene_dict(scene)
    if isinstance(scene, dict):
        scene = mi.load_dict(scene)
    return np.array(mi.render(scene, sensor=mi.load_dict(sensor(camera, spp, seed)), seed=seed), np.float32)[..., :3]


def write_capture(folder, obj, background, cameras, envmap_path, spp: int = 16, step: int = 5, samples: int = 2,
                  integrator: dict | None = None, seed: int = 0, progress=None, textures: dict | None = None):
    """A capture folder `folder`/images/ (8-bit sRGB PNG named by the cameras, no masks/) of
    `obj` on the floor of `background` (both from `mesh_on_floor`) seen by `cameras`
    (OpenCV/COLMAP, `geometry.cameras.Camera`), rendered by Mitsuba at `spp` samples per pixel
    under the lat-long map file `envmap_path` (module notes). Returns (true masks {name: bool
    [H, W]}, points [N, 3], observations {name: (xy [M, 2] COLMAP pixels, point index [M])},
    object flag per point [N], info {render_s (wall, scene build included), render_cpu_s
    (process CPU time of the views), per_view_s, exposure, spp (as used), ...}):
    the truth as `synthetic.write_cluttered_capture` returns it, ray cast from the same meshes
    and cameras (`synthetic.capture_truth` with `step`, `samples`). `progress(i, n)` is called
    after each view; `textures`: texture sizes for `MitsubaCaptureScene.build` (grid,
    floor_texels, backdrop_texels)."""
    import cv2

    from relight.colour import linear_to_srgb
    from relight.geometry.synthetic import capture_truth
    from relight.lighting import envmap

    folder = Path(folder)
    (folder / "images").mkdir(parents=True)
    start = time.perf_counter()
    scene = MitsubaCaptureScene.build(obj, envmap.read(Path(envmap_path)), **(textures or {}))
    mi = _mitsuba()
    loaded = mi.load_dict(scene_dict(scene, integrator))
    build_s = time.perf_counter() - start
    exposure, times, used, cpu = None, [], None, time.process_time()
    for i, cam in enumerate(cameras):
        t = time.perf_counter()
        view = mi.load_dict(sensor(cam, spp, seed + i))
        used = view.sampler().sample_count()
        image = np.array(mi.render(loaded, sensor=view, seed=seed + i), dtype=np.float64)[..., :3]
        if exposure is None:
            luminance = image @ np.array([0.2126, 0.7152, 0.0722])
            exposure = 0.9 / max(float(np.percentile(luminance, 99.5)), 1e-9)
        ldr = np.round(255.0 * linear_to_srgb(np.clip(exposure * image, 0.0, 1.0))).astype(np.uint8)
        if not cv2.imwrite(str(folder / "images" / cam.name), np.ascontiguousarray(ldr[..., ::-1])):
            raise UserError(f"{folder / 'images' / cam.name}: could not write image")
        times.append(time.perf_counter() - t)
        if progress is not None:
            progress(i + 1, len(cameras))
    render_s, cpu = time.perf_counter() - start, time.process_time() - cpu
    t = time.perf_counter()
    truth, points, observations, flags = capture_truth(obj, background, cameras, step=step, samples=samples)
    info = {"renderer": "mitsuba", "variant": "scalar_rgb", "spp": int(used), "spp_asked": int(spp),
            "integrator": dict(INTEGRATOR if integrator is None else integrator), "envmap": Path(envmap_path).name,
            "exposure": float(exposure), "scene_build_s": build_s, "render_s": render_s,
            "render_cpu_s": cpu, "per_view_s": [float(x) for x in times],
            "truth_s": time.perf_counter() - t, "object_faces": int(len(obj.faces)),
            "object_grid": list(scene.object_grid.shape[:3])}
    return truth, points, observations, flags, info
