"""The Mitsuba-rendered synthetic capture (`geometry.mitsuba_capture`): the camera convention
against the project's ray caster, the textures against `synthetic.solid_texture`, the sun
rotation, the object's placement and a tiny capture's layout."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("embreex")
import mitsuba as mi  # noqa: E402  (a dev dependency: a missing one must fail, not skip)

from relight.errors import UserError  # noqa: E402
from relight.geometry import mitsuba_capture as mc  # noqa: E402
from relight.geometry import synthetic  # noqa: E402
from relight.geometry.cameras import Camera  # noqa: E402
from relight.geometry.rays import RayCaster  # noqa: E402


def _sphere():
    import trimesh

    sphere = trimesh.creation.icosphere(4, radius=0.55)
    sphere.apply_translation([0.35, 0.25, -0.1])  # off the optical axis: a flipped image lands elsewhere
    return sphere


def _coverage(mesh, camera, spp: int = 16) -> np.ndarray:
    """Mitsuba's fraction of the pixel's samples that hit `mesh` [H, W] (a unit area emitter on
    it, nothing else in the scene), through `mc.sensor`."""
    mi.set_variant("scalar_rgb")
    props = mi.Properties()
    props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": 1.0}})
    shape = mi.Mesh("sphere", len(mesh.vertices), len(mesh.faces), props)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.asarray(mesh.vertices, np.float32).ravel()
    params["faces"] = np.asarray(mesh.faces, np.uint32).ravel()
    params.update()
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 1}, "shape": shape})
    return np.array(mi.render(scene, sensor=mi.load_dict(mc.sensor(camera, spp, seed=3))))[..., 0]


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


CAMERAS = [
    synthetic.look_at([0.4, 0.9, 2.6], width=96, height=64, focal=90.0, name="centred.png"),
    synthetic.look_at([-2.2, 1.4, 1.2], width=80, height=100, focal=120.0, offset=(6.0, -9.0), name="offset.png"),
    synthetic.look_at([1.5, -1.8, 1.9], width=72, height=72, focal=70.0, name="below.png"),
]


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: c.name)
def test_sensor_sees_what_the_ray_caster_sees(camera):
    mesh = _sphere()
    origins, directions = camera.pixel_rays()
    hit = RayCaster(mesh.vertices, mesh.faces).occluded(origins.reshape(-1, 3), directions.reshape(-1, 3))
    hit = hit.reshape(camera.height, camera.width)
    assert 0.05 < hit.mean() < 0.6, "the sphere should fill part of the view"
    covered = _coverage(mesh, camera) > 0.5
    assert _iou(covered, hit) >= 0.98
    # the comparison can tell a mirrored or flipped image (or a wrong principal point) apart
    for wrong in (covered[:, ::-1], covered[::-1], np.roll(covered, 3, axis=1)):
        assert _iou(wrong, hit) < 0.9


def test_sensor_refuses_what_it_cannot_express():
    cam = CAMERAS[0]
    K = cam.K.copy()
    K[1, 1] *= 1.1
    with pytest.raises(UserError, match="square pixels"):
        mc.sensor(Camera(cam.name, cam.width, cam.height, K, cam.R, cam.t), 4)


@pytest.fixture(scope="module")
def small_scene():
    import trimesh

    obj = trimesh.creation.icosphere(3, radius=0.45)
    obj.apply_translation([0.1, 0.2, -0.05])
    light = np.full((16, 32, 3), 0.5, np.float32)
    light[3, 5] = 100.0
    return obj, mc.MitsubaCaptureScene.build(obj, light, grid=128, floor_texels=512, backdrop_texels=(64, 512))


def test_textures_are_the_solid_texture_at_the_surface(small_scene):
    """Mitsuba's albedo AOV against `solid_texture` at the ray-cast surface points, on pixels
    whose 4×4 sub-samples all see one texture cell of one surface (no edge inside them)."""
    import trimesh

    obj, scene = small_scene
    loaded = mi.load_dict(mc.scene_dict(scene, {"type": "aov", "aovs": "a:albedo"}))
    camera = synthetic.look_at([0.3, 1.0, 2.2], width=96, height=72, focal=110.0)
    albedo = np.array(mi.render(loaded, sensor=mi.load_dict(mc.sensor(camera, 16))))[..., :3].reshape(-1, 3)
    both = trimesh.util.concatenate([obj, scene.floor, scene.backdrop])
    k = 4
    o, d = camera.scaled(k).pixel_rays()
    hits = RayCaster(both.vertices, both.faces).intersect(o.reshape(-1, 3), d.reshape(-1, 3))
    p = o.reshape(-1, 3) + hits.t[:, None] * d.reshape(-1, 3)
    on_obj = hits.hit & (hits.face < len(obj.faces))
    ref = np.where(on_obj[:, None], synthetic.solid_texture(p, seed=0),
                   synthetic.solid_texture(0.6 * p, seed=7) * np.array(mc.BACKGROUND_TINT))
    ref = ref.reshape(camera.height, k, camera.width, k, 3)
    uniform = (np.ptp(ref, axis=(1, 3)).max(-1) < 1e-9).ravel()
    ref = ref[:, 0, :, 0].reshape(-1, 3)
    error = np.abs(albedo - ref).max(1)
    for part in (on_obj, hits.hit & ~on_obj):
        where = part.reshape(camera.height, k, camera.width, k).all((1, 3)).ravel() & uniform
        assert where.sum() > 300
        assert np.median(error[where]) < 0.005
        assert np.percentile(error[where], 90) < 0.05


def test_sun_rotation_turns_the_brightest_pixel_to_the_asked_direction():
    rng = np.random.default_rng(0)
    light = rng.uniform(0.0, 1.0, (32, 64, 3))
    i, j = 7, 50
    light[i, j] = 50.0
    R = mc.sun_rotation(light, 55.0, 75.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    theta, phi = np.pi * (i + 0.5) / 32, 2 * np.pi * (j + 0.5) / 64  # lighting.envmap's mapping
    a = np.array([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)])
    b = R @ a
    assert np.degrees(np.arcsin(b[1])) == pytest.approx(55.0)
    assert np.degrees(np.arctan2(b[0], b[2])) == pytest.approx(75.0)


def test_mesh_stands_where_the_brick_and_ball_stands(tmp_path):
    import trimesh

    path = tmp_path / "thing.obj"
    trimesh.creation.capsule(height=2.0, radius=0.7).export(path)
    obj, background = mc.mesh_on_floor(path)
    reference, _ = synthetic.object_on_floor()
    assert obj.extents.max() == pytest.approx(reference.extents.max())
    assert obj.bounds[0, 1] == pytest.approx(mc.FLOOR_Y)
    np.testing.assert_allclose(obj.bounds.mean(0)[[0, 2]], reference.bounds.mean(0)[[0, 2]], atol=1e-12)
    # the floor is at the floor's height, the backdrop's rim at its elevation
    floor_y = background.vertices[:97, 1]
    np.testing.assert_allclose(floor_y, mc.FLOOR_Y)
    band = background.vertices[97:]
    np.testing.assert_allclose(np.linalg.norm(band, axis=1), mc.BACKDROP_RADIUS)
    assert np.degrees(np.arcsin(band[:, 1] / mc.BACKDROP_RADIUS)).max() == pytest.approx(mc.BACKDROP_ELEVATION_DEG[1])
    # no view of the benchmark's handheld path sees out through the opening above the backdrop
    caster = RayCaster(background.vertices, background.faces)
    for cam in synthetic.handheld(40, width=480, height=360, focal=1.25 * 360):
        origins, directions = cam.pixel_rays(scale=0.1)
        assert caster.occluded(origins.reshape(-1, 3), directions.reshape(-1, 3)).all(), cam.name


def test_tiny_capture_layout_and_truth(tmp_path):
    import cv2
    import trimesh

    from relight.lighting import envmap

    mesh_path = tmp_path / "ball.obj"
    trimesh.creation.icosphere(2, radius=1.0).export(mesh_path)
    light = np.full((32, 64, 3), 0.2, np.float32)
    light[4, 20] = 200.0
    envmap.write(tmp_path / "map.exr", light)
    obj, background = mc.mesh_on_floor(mesh_path)
    cameras = synthetic.handheld(2, width=64, height=48, focal=60.0)
    truth, points, observations, flags, info = mc.write_capture(tmp_path / "cap", obj, background, cameras,
                                                                tmp_path / "map.exr", spp=4, step=4,
                                                                textures={"grid": 32, "floor_texels": 256,
                                                                          "backdrop_texels": (32, 256)})
    ref = synthetic.capture_truth(obj, background, cameras, step=4)
    for cam in cameras:
        image = cv2.imread(str(tmp_path / "cap" / "images" / cam.name))
        assert image.shape == (48, 64, 3)
        mask = truth[cam.name]
        assert mask.dtype == bool and mask.shape == (48, 64) and 0.02 < mask.mean() < 0.5
        np.testing.assert_array_equal(mask, ref[0][cam.name])
        assert image[mask].mean() > 20, "the object should be lit"
        xy, index = observations[cam.name]
        assert xy.shape == (len(index), 2) and index.max() < len(points)
    assert points.shape == (len(flags), 3) and flags.any() and not flags.all()
    assert not (tmp_path / "cap" / "masks").exists()
    assert info["spp"] == 4 and len(info["per_view_s"]) == 2 and info["renderer"] == "mitsuba"
