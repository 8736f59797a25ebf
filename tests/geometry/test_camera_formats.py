"""Camera conversions COLMAP ⇄ OpenCV ⇄ IDR/NeuS ⇄ NeRF, Umeyama alignment, pose errors.

Every format is checked against an independent statement of its convention (a projection
matrix applied by hand, OpenGL's camera looking down −z), not only against its own reader."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relight.errors import UserError
from relight.files import shared_data
from relight.geometry import camera_formats as cf
from relight.geometry.cameras import Camera, read_colmap, write_colmap

DTU = shared_data("capture", "dtu_scan37")


def _random_cameras(n=5, seed=0) -> list[Camera]:
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n):
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        K = np.array([[rng.uniform(300, 900), 0, rng.uniform(150, 250)],
                      [0, rng.uniform(300, 900), rng.uniform(100, 200)], [0, 0, 1]])
        cameras.append(Camera(f"{i:03d}.png", 400, 300, K, R, rng.normal(size=3) * 2))
    return cameras


def _points_in_front(cam: Camera, n=50, seed=1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x_cam = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(1, 5, n)])
    return (x_cam - cam.t) @ cam.R  # Rᵀ(x − t)


def _assert_same(a: list[Camera], b: list[Camera], atol=1e-9):
    assert [c.name for c in a] == [c.name for c in b]
    for x, y in zip(a, b, strict=True):
        assert (x.width, x.height) == (y.width, y.height)
        for u, v in ((x.K, y.K), (x.R, y.R), (x.t, y.t)):
            np.testing.assert_allclose(u, v, atol=atol, rtol=0)


def test_colmap_text_round_trip(tmp_path):
    cameras = _random_cameras()
    write_colmap(cameras, tmp_path / "sparse")
    _assert_same(read_colmap(tmp_path / "sparse"), cameras, atol=1e-9)


def test_colmap_binary_model_reads_the_same(tmp_path):
    import pycolmap

    cameras = _random_cameras()
    write_colmap(cameras, tmp_path / "text")
    model = pycolmap.Reconstruction(str(tmp_path / "text"))
    (tmp_path / "bin").mkdir()
    model.write_binary(str(tmp_path / "bin"))
    assert (tmp_path / "bin" / "images.bin").is_file()
    _assert_same(read_colmap(tmp_path / "bin"), cameras, atol=1e-9)


def test_opencv_projection_convention():
    """A point on the optical axis lands on the principal point; +x_cam goes right (+u)."""
    cam = _random_cameras(1)[0]
    on_axis = cam.center + 3.0 * cam.R[2]
    right = on_axis + 0.1 * cam.R[0]
    pixels, depth = cam.project(np.stack([on_axis, right]))
    np.testing.assert_allclose(pixels[0], cam.K[:2, 2], atol=1e-9)
    np.testing.assert_allclose(depth, [3.0, 3.0], atol=1e-12)
    assert pixels[1, 0] > pixels[0, 0] and abs(pixels[1, 1] - pixels[0, 1]) < 1e-9


def test_idr_round_trip_and_projection(tmp_path):
    cameras = _random_cameras()
    S = np.diag([2.5, 2.5, 2.5, 1.0])
    S[:3, 3] = [0.3, -1.0, 4.0]
    cf.write_idr(cameras, tmp_path / "cameras_sphere.npz", scale_mat=S)
    back = cf.read_idr(tmp_path / "cameras_sphere.npz", 400, 300, names=[c.name for c in cameras])
    _assert_same(back, cameras, atol=1e-7)
    # Independent: world_mat projects capture-world points; unit-sphere x maps to S·x.
    data = np.load(tmp_path / "cameras_sphere.npz")
    for i, cam in enumerate(cameras):
        x = _points_in_front(cam)
        world = np.column_stack([x, np.ones(len(x))]) @ S.T
        uvw = world @ data[f"world_mat_{i}"][:3].T
        np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], cam.project(x)[0], atol=1e-6)
    world_frame = cf.read_idr(tmp_path / "cameras_sphere.npz", 400, 300, unit_sphere=False)
    np.testing.assert_allclose(world_frame[0].center, S[:3, :3] @ cameras[0].center + S[:3, 3], atol=1e-7)


def test_idr_bad_file(tmp_path):
    np.savez(tmp_path / "c.npz", foo=np.eye(4))
    with pytest.raises(UserError, match="c.npz"):
        cf.read_idr(tmp_path / "c.npz", 10, 10)


@pytest.mark.skipif(not DTU.is_dir(), reason="shared DTU capture not present")
def test_dtu_cameras_reproject_like_world_mat():
    names = [f"{i:06d}.png" for i in range(49)]
    cameras = cf.read_idr(DTU / "cameras_sphere.npz", 1600, 1200, names=names)
    data = np.load(DTU / "cameras_sphere.npz")
    for i in (0, 24, 48):
        P = data[f"world_mat_{i}"] @ data[f"scale_mat_{i}"]
        x = np.random.default_rng(i).uniform(-0.5, 0.5, (20, 3))  # inside the unit sphere
        uvw = np.column_stack([x, np.ones(20)]) @ P[:3].T
        pixels, depth = cameras[i].project(x)
        np.testing.assert_allclose(pixels, uvw[:, :2] / uvw[:, 2:], atol=1e-4)
        assert (depth > 0).all()
        assert np.isclose(np.linalg.det(cameras[i].R), 1.0)


def test_nerf_round_trip_and_opengl_axes(tmp_path):
    cameras = _random_cameras()
    cf.write_nerf(cameras, tmp_path / "transforms.json")
    _assert_same(cf.read_nerf(tmp_path / "transforms.json"), cameras, atol=1e-9)
    frame = json.loads((tmp_path / "transforms.json").read_text())["frames"][0]
    c2w = np.array(frame["transform_matrix"])
    x = _points_in_front(cameras[0])
    x_gl = (np.column_stack([x, np.ones(len(x))]) @ np.linalg.inv(c2w).T)[:, :3]
    assert (x_gl[:, 2] < 0).all(), "OpenGL cameras look down −z"
    u = frame["fl_x"] * x_gl[:, 0] / -x_gl[:, 2] + frame["cx"]
    v = frame["fl_y"] * -x_gl[:, 1] / -x_gl[:, 2] + frame["cy"]  # image v grows downwards, GL y up
    np.testing.assert_allclose(np.column_stack([u, v]), cameras[0].project(x)[0], atol=1e-6)


def test_nerf_blender_style_fov():
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 4]  # at +z looking at the origin down −z
    data = {"camera_angle_x": 2 * np.arctan(0.5), "w": 200, "h": 100,
            "frames": [{"file_path": "./a", "transform_matrix": c2w.tolist()}]}
    (cam,) = cf.from_nerf(data)
    assert np.isclose(cam.K[0, 0], 200.0) and np.allclose(cam.K[:2, 2], [100, 50])
    pixels, depth = cam.project(np.zeros((1, 3)))
    np.testing.assert_allclose(pixels[0], [100, 50]) and np.testing.assert_allclose(depth, [4.0])


def test_nerf_bad_inputs():
    with pytest.raises(UserError, match="frames"):
        cf.from_nerf({"frames": []})
    with pytest.raises(UserError, match="lacks"):
        cf.from_nerf({"frames": [{"transform_matrix": np.eye(4).tolist()}]})
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(UserError, match="rotation"):
        cf.from_nerf({"w": 4, "h": 4, "fl_x": 4, "frames": [{"transform_matrix": bad.tolist()}]})


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    R = Rotation.random(random_state=4).as_matrix()
    dst = 3.7 * src @ R.T + [1.0, -2.0, 0.5]
    s, R_est, t = cf.umeyama(src, dst)
    assert np.isclose(s, 3.7) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])
    # A reflection in the data is never returned as a rotation matrix with det −1.
    s, R_est, _ = cf.umeyama(src, src * [1, 1, -1])
    assert np.isclose(np.linalg.det(R_est), 1.0)


@pytest.mark.parametrize("align", ["centers", "poses"])
def test_pose_errors_vanish_after_a_similarity_and_see_noise(align):
    reference = _random_cameras(8)
    R = Rotation.random(random_state=5).as_matrix()
    moved = cf.transform_cameras(reference, 0.3, R, np.array([2.0, 0.0, -1.0]))
    errors = cf.pose_errors(moved, reference, align=align)
    assert errors["median_rotation_deg"] < 1e-5 and errors["median_center_error"] < 1e-9
    assert np.isclose(errors["scale"], 1 / 0.3)
    # 1° about a random axis on one camera shows as ~1° on that camera.
    tilt = Rotation.from_rotvec(np.radians(1.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    bad = moved[0]
    moved[0] = Camera(bad.name, bad.width, bad.height, bad.K, tilt @ bad.R, tilt @ bad.t)
    errors = cf.pose_errors(moved, reference, align=align)
    assert abs(errors["rotation_deg"][0] - 1.0) < 0.2 and errors["median_rotation_deg"] < 0.2
