"""Synthetic object-centric captures: a textured object on a textured floor before a textured
backdrop, seen on a handheld-like camera path, ray cast (Embree) with a directional light. The
truth (masks, cameras, surface points and which of them are the object's) comes with the
images, for the reconstruction benchmark and the geometry tests. `geometry.mitsuba_capture`
renders a shared mesh in the same setting with Mitsuba 3 and takes its truth from
`capture_truth`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relight.geometry.cameras import Camera


def brick_and_ball():
    """A box with a ball resting on it, like DTU's objects on their brick: flat textured faces
    SIFT matches well across views, and a curved part."""
    import trimesh

    brick = trimesh.creation.box([1.4, 0.5, 1.0])
    ball = trimesh.creation.icosphere(3, radius=0.4)
    ball.apply_translation([0.2, 0.6, 0.0])
    return trimesh.util.concatenate([brick, ball])


def look_at(centre, target=(0.0, 0.0, 0.0), width=96, height=72, focal=110.0, offset=(0.0, 0.0),
            name="view.png") -> Camera:
    """An OpenCV camera at `centre` looking at `target` with world +Y up in the image."""
    centre = np.asarray(centre, np.float64)
    z = np.asarray(target, np.float64) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    K = np.array([[focal, 0, width / 2 + offset[0]], [0, focal, height / 2 + offset[1]], [0, 0, 1]])
    return Camera(name=name, width=width, height=height, K=K, R=R, t=-R @ centre)


def solid_texture(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """RGB in [0.05, 0.95] from world positions [N, 3]: random grey levels and tints on 3D cells
    at two scales, so the surface has the corners and blobs SIFT needs, without uv seams."""
    rng = np.random.default_rng(seed)
    brightness, tint = rng.uniform(0.0, 1.0, 4096), rng.uniform(0.6, 1.0, (4096, 3))
    colour = np.zeros((len(points), 3))
    for frequency, weight in ((5.0, 0.5), (13.0, 0.5)):
        cell = np.floor(points * frequency + 0.37).astype(np.int64)  # cell walls off the box faces
        key = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)) % 4096
        colour += weight * brightness[key, None] * tint[key]  # SIFT sees grey levels: vary them
    return 0.05 + 0.9 * colour


def object_on_floor():
    """A brick with a ball on it standing on a floor (y = −0.25) inside a backdrop sphere
    (radius 6): returns (object mesh, background mesh: the floor disc and the sphere, facing in)."""
    import trimesh

    obj = brick_and_ball()
    obj.apply_scale(0.7)
    obj.apply_translation([0.0, -0.25 - obj.bounds[0, 1], 0.0])
    floor = trimesh.creation.cylinder(radius=5.0, height=0.02, sections=48)
    floor.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    floor.apply_translation([0.0, -0.26, 0.0])
    sky = trimesh.creation.icosphere(3, radius=6.0)
    sky.invert()
    return obj, trimesh.util.concatenate([floor, sky])


def write_cluttered_capture(folder, obj, background, cameras, step: int = 5, samples: int = 2,
                            shadow: float | None = None, light=(0.3, 0.8, 0.5)):
    """A capture of `obj` before a textured `background` (floor and walls of other colours),
    no masks/. Returns (true masks {name: bool [H, W]}, points [N, 3] seen on the surfaces
    every `step` pixels, observations {name: (xy [M, 2] COLMAP pixels, point index [M])},
    object flag per point [N]). `shadow`: the object casts a hard shadow on the background
    (seen from `light`, a direction), which it darkens to this fraction; None: no shadows."""
    import cv2
    import trimesh

    from relight.geometry.rays import RayCaster

    folder = Path(folder)
    (folder / "images").mkdir(parents=True)
    both = trimesh.util.concatenate([obj, background])
    caster = RayCaster(both.vertices, both.faces)
    n_obj = len(obj.faces)
    light = np.asarray(light, np.float64) / np.linalg.norm(light)
    obj_caster = RayCaster(obj.vertices, obj.faces) if shadow is not None else None
    truth, points, flags, observations = {}, [], [], {}
    for cam in cameras:
        fine = cam.scaled(float(samples))  # samples × samples rays per pixel
        origins, directions = fine.pixel_rays()
        hits = caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3))
        p = origins.reshape(-1, 3) + hits.t[:, None] * directions.reshape(-1, 3)
        face = np.where(hits.hit, hits.face, 0)
        on_obj = hits.hit & (face < n_obj)
        shade = 0.35 + 0.65 * np.abs(both.face_normals[face] @ light)
        colour = solid_texture(p, seed=0) * shade[:, None]
        backdrop = solid_texture(0.6 * p, seed=7) * np.array([1.0, 0.75, 0.45]) * (0.5 + 0.5 * shade[:, None])
        if obj_caster is not None:  # background points the object hides from the light
            lit = hits.hit & ~on_obj
            dark = np.zeros(len(p), bool)
            dark[lit] = obj_caster.occluded(p[lit] + 1e-4 * light, np.broadcast_to(light, (int(lit.sum()), 3)).copy(),
                                            unit=True)
            backdrop = np.where(dark[:, None], shadow * backdrop, backdrop)
        image = np.where(on_obj[:, None], colour, backdrop).reshape(cam.height, samples, cam.width, samples, 3).mean((1, 3))
        cv2.imwrite(str(folder / "images" / cam.name), (255 * np.clip(image, 0, 1)).round().astype(np.uint8))
        truth[cam.name] = on_obj.reshape(cam.height, samples, cam.width, samples).mean((1, 3)) >= 0.5
        _sparse_features(caster, cam, step, n_obj, points, flags, observations)
    return truth, np.concatenate(points), observations, np.concatenate(flags)


def _sparse_features(caster, cam, step: int, n_obj: int, points: list, flags: list, observations: dict) -> None:
    """Sparse "features" of one view: the surface points at every `step`-th pixel, appended to
    `points` (with their object flag: face id < `n_obj`) and recorded as observed by `cam`."""
    o, d = cam.pixel_rays()
    o, d = o[::step, ::step].reshape(-1, 3), d[::step, ::step].reshape(-1, 3)
    h = caster.intersect(o, d)
    v, u = np.mgrid[0:cam.height:step, 0:cam.width:step]
    xy = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)[h.hit]
    start = sum(len(q) for q in points)
    points.append(o[h.hit] + h.t[h.hit, None] * d[h.hit])
    flags.append(h.face[h.hit] < n_obj)
    observations[cam.name] = (xy, start + np.arange(len(xy)))


def capture_truth(obj, background, cameras, step: int = 5, samples: int = 2):
    """The truth of a capture of `obj` before `background` (trimeshes) by `cameras`, ray cast
    as `write_cluttered_capture` does, whatever rendered the images: (true masks {name: bool
    [H, W]}: at least half of the `samples` × `samples` rays of the pixel hit the object first,
    points [N, 3] seen on the surfaces every `step` pixels, observations {name: (xy [M, 2]
    COLMAP pixels, point index [M])}, object flag per point [N])."""
    import trimesh

    from relight.geometry.rays import RayCaster

    both = trimesh.util.concatenate([obj, background])
    caster = RayCaster(both.vertices, both.faces)
    n_obj = len(obj.faces)
    truth, points, flags, observations = {}, [], [], {}
    for cam in cameras:
        origins, directions = cam.scaled(float(samples)).pixel_rays()
        hits = caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3))
        on_obj = hits.hit & (hits.face < n_obj)
        truth[cam.name] = on_obj.reshape(cam.height, samples, cam.width, samples).mean((1, 3)) >= 0.5
        _sparse_features(caster, cam, step, n_obj, points, flags, observations)
    return truth, np.concatenate(points), observations, np.concatenate(flags)


def handheld(count: int, arc_deg: float = 150.0, radius: float = 2.6, width: int = 320, height: int = 240,
             focal: float = 300.0, seed: int = 0) -> list[Camera]:
    """`count` cameras on a handheld-like path around the origin: an arc of `arc_deg`° of
    azimuth at a wobbling elevation (20° ± 8°) and distance, the aim jittered by a few cm."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(count):
        s = i / max(1, count - 1)
        az = np.radians(arc_deg * s)
        el = np.radians(20.0 + 8.0 * np.sin(2 * np.pi * s * 1.5))
        r = radius * (1.0 + 0.05 * np.sin(2 * np.pi * s * 2.3))
        centre = r * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        cameras.append(look_at(centre + rng.normal(0, 0.02, 3), target=rng.normal(0, 0.04, 3), width=width,
                               height=height, focal=focal, name=f"{i:05d}.png"))
    return cameras

