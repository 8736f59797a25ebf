"""Mesh loading, Embree ray casting and pinhole cameras against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from relight.errors import UserError
from relight.geometry.cameras import Camera, read_colmap, write_colmap
from relight.geometry.mesh import load_mesh, unit_ball
from relight.geometry.rays import RayCaster, offset_origins


def _random_camera(rng, name="view.png", width=64, height=48) -> Camera:
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    K = np.array([[70.0, 0.0, 31.0], [0.0, 72.0, 25.0], [0.0, 0.0, 1.0]])
    return Camera(name, width, height, K, R, rng.normal(size=3))


def test_colmap_text_round_trip_through_pycolmap(tmp_path):
    rng = np.random.default_rng(0)
    cams = [_random_camera(rng, f"{i:03d}.png") for i in range(4)]
    points = rng.normal(size=(5, 3))
    write_colmap(cams, tmp_path, points)
    back = read_colmap(tmp_path)
    assert [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(b.K, a.K, atol=1e-12)
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        np.testing.assert_allclose(b.t, a.t, atol=1e-12)
    import pycolmap

    model = pycolmap.Reconstruction(str(tmp_path))
    np.testing.assert_allclose(sorted(p.xyz[0] for p in model.points3D.values()), np.sort(points[:, 0]))


def test_colmap_errors(tmp_path):
    with pytest.raises(UserError, match="no such COLMAP model"):
        read_colmap(tmp_path / "missing")
    (tmp_path / "cameras.txt").write_text("1 OPENCV 10 10 5 5 5 5 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(UserError, match="distorted model OPENCV"):
        read_colmap(tmp_path)


def test_pixel_rays_project_back_to_pixel_centres():
    rng = np.random.default_rng(1)
    cam = _random_camera(rng)
    origins, dirs = cam.pixel_rays()
    assert origins.shape == dirs.shape == (48, 64, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-12)
    pixels, depth = cam.project((origins + 2.5 * dirs).reshape(-1, 3))
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    np.testing.assert_allclose(pixels, np.stack([u, v], -1).reshape(-1, 2), atol=1e-9)
    assert (depth > 0).all()
    # pycolmap's own projection is the independent reference
    import pycolmap

    pc = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, cam.width, cam.height)
    pc.params = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]]
    x_cam = (origins + 2.5 * dirs).reshape(-1, 3) @ cam.R.T + cam.t
    np.testing.assert_allclose(np.asarray(pc.img_from_cam(x_cam)), pixels, atol=1e-9)


def test_scaled_camera_keeps_the_image_plane():
    cam = _random_camera(np.random.default_rng(2))
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (32, 24)
    x = np.array([[0.3, -0.2, 4.0]]) @ cam.R  # a world point in front of the camera
    p1, _ = cam.project(x - cam.R.T @ cam.t)
    p2, _ = half.project(x - cam.R.T @ cam.t)
    np.testing.assert_allclose(p2, p1 * 0.5, atol=1e-12)


def test_embree_hits_a_sphere_like_the_analytic_intersection():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    caster = RayCaster.from_mesh(sphere)
    rng = np.random.default_rng(3)
    origins = rng.normal(size=(2000, 3)) * 0.2 + np.array([0.0, 0.0, 3.0])
    dirs = -origins + rng.normal(size=origins.shape) * 0.3
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = caster.intersect(origins, dirs)
    # analytic ray/sphere: t = −b − sqrt(b² − c); the mesh is inscribed, so within its sagitta
    b = (origins * dirs).sum(1)
    disc = b * b - ((origins**2).sum(1) - 1.0)
    inner = disc > 0.05  # away from the silhouette, where polygon and sphere disagree
    assert hits.hit[inner].all()
    t_exact = -b[inner] - np.sqrt(disc[inner])
    assert np.abs(hits.t[inner] - t_exact).max() < 5e-3
    # agreement with trimesh's independent (numpy) triangle intersector on hit/miss and face
    ref_loc, ref_ray, ref_tri = sphere.ray.intersects_location(origins, dirs, multiple_hits=False)
    assert set(ref_ray) == set(np.flatnonzero(hits.hit))
    np.testing.assert_array_equal(hits.face[ref_ray], ref_tri)
    points = caster.interpolate(hits, sphere.vertices)
    np.testing.assert_allclose(points[ref_ray], ref_loc, atol=1e-5)


def test_offset_shadow_rays_do_not_self_intersect_and_occlusion_works():
    big = 1e3  # far from the origin float32 spacing is large: the offset must scale with it
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation([big, 0.0, 0.0])
    caster = RayCaster.from_mesh(box)
    rng = np.random.default_rng(4)
    points, faces = trimesh.sample.sample_surface(box, 4000, seed=5)
    n = box.face_normals[faces]
    d = n + rng.normal(size=n.shape) * 0.3
    d *= np.sign((d * n).sum(1, keepdims=True))  # leaving the convex box: never occluded
    origins = offset_origins(points, n, d, caster.scale)
    assert not caster.occluded(origins, d).any()
    # rays into the box hit it; a shorter t_max than the distance sees nothing
    inward = caster.offset_origins(points, n, -d)
    assert caster.occluded(inward, -d).all()
    assert not caster.occluded(inward, -d, t_max=1e-6).any()
    # per-ray limits: half the rays stop short of the far wall they would otherwise reach
    limits = np.where(np.arange(len(d)) % 2 == 0, 1e-6, np.inf)
    np.testing.assert_array_equal(caster.occluded(inward, -d, t_max=limits), np.arange(len(d)) % 2 == 1)


def test_load_mesh_triangulates_and_rejects_bad_files(tmp_path):
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 5 5 5\nf 1 2 3 4\n")
    mesh = load_mesh(quad)
    assert mesh.faces.shape == (2, 3) and len(mesh.vertices) == 4
    centred, centre, scale = unit_ball(mesh)
    assert np.linalg.norm(centred.vertices, axis=1).max() == pytest.approx(1.0)
    np.testing.assert_allclose((mesh.vertices - centre) * scale, centred.vertices)
    with pytest.raises(UserError, match="no such mesh"):
        load_mesh(tmp_path / "none.obj")
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(UserError, match="degenerate"):
        load_mesh(flat)
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat nonsense\n")
    with pytest.raises(UserError, match="bad.ply"):
        load_mesh(bad)
