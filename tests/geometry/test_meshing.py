"""Visual hull meshing: the signed silhouette distance, the hull of a known object seen by
known cameras (contains it, reprojects onto its masks), mask tolerance, cleaning."""

from __future__ import annotations

import numpy as np
import pytest

from relight.errors import UserError
from relight.geometry import meshing
from relight.geometry.rays import RayCaster
from tests.geometry import scenes


def _masks(mesh, cameras):
    caster = RayCaster(mesh.vertices, mesh.faces)
    out = []
    for cam in cameras:
        origins, directions = cam.pixel_rays()
        out.append(caster.intersect(origins.reshape(-1, 3), directions.reshape(-1, 3)).hit.reshape(cam.height, cam.width))
    return out


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_silhouette_distance_of_a_disk():
    h, w, r = 60, 80, 17.3
    v, u = np.mgrid[0:h, 0:w] + 0.5
    radius = np.hypot(u - 40.2, v - 29.7)
    sd = meshing.silhouette_distance(radius < r)
    # Exact Euclidean transform to the nearest pixel of the other side, half a pixel back: the
    # zero crossing sits on the pixel edge, so sd ≈ r − |x| within a pixel.
    assert np.abs(sd - (r - radius)).max() < 1.0
    assert ((sd > 0) == (radius < r)).all()


@pytest.fixture(scope="module")
def hull_scene():
    mesh, _ = scenes.blob_and_ball()
    cameras = scenes.ring(12, width=160, height=120, focal=180.0)
    return mesh, cameras, _masks(mesh, cameras)


def test_visual_hull_contains_the_object_and_matches_its_masks(hull_scene):
    mesh, cameras, masks = hull_scene
    lo, hi = meshing.bounds_from_cameras(cameras)
    hull = meshing.visual_hull(cameras, masks, lo, hi, resolution=64, min_views=6)
    hull = meshing.clean(hull)
    assert hull.is_watertight and hull.volume > 0
    # An outer bound: every object point lies inside (up to the sub-voxel placement of the
    # surface, ~h/4 here) and the hull is not much larger than the object.
    h = np.ptp(hull.bounds, axis=0).max() / 64
    probe = mesh.vertices - 0.3 * h * mesh.vertex_normals
    assert hull.contains(probe).all()
    assert not hull.contains(mesh.vertices + 0.1 * mesh.vertex_normals).all()
    assert mesh.volume <= hull.volume * 1.01 < 1.15 * mesh.volume
    iou = [_iou(a, b) for a, b in zip(masks, _masks(hull, cameras), strict=True)]
    assert min(iou) > 0.98, iou


def test_tolerance_survives_one_bad_mask(hull_scene):
    _, cameras, masks = hull_scene
    masks = [m.copy() for m in masks]
    masks[3][:] = False  # a failed segmentation
    lo, hi = meshing.bounds_from_cameras(cameras)
    with pytest.raises(UserError, match="empty"):
        meshing.visual_hull(cameras, masks, lo, hi, resolution=32, min_views=6)
    hull = meshing.visual_hull(cameras, masks, lo, hi, resolution=48, tolerance=1, min_views=6)
    good = [_iou(a, b) for i, (a, b) in enumerate(zip(masks, _masks(hull, cameras), strict=True)) if i != 3]
    assert min(good) > 0.95


def test_field_is_near_a_distance(hull_scene):
    """φ is ~1-Lipschitz (what the narrow band relies on): compare with the exact distance
    to a sphere seen by many views, whose hull is nearly the sphere."""
    import trimesh

    sphere = trimesh.creation.icosphere(4, radius=0.7)
    cameras = scenes.ring(24, width=128, height=96, focal=120.0, elevation=0.1) + scenes.ring(
        8, width=128, height=96, focal=120.0, elevation=0.8)
    field = meshing.HullField(cameras, _masks(sphere, cameras), min_views=8)
    points = np.random.default_rng(0).uniform(-0.69, 0.69, (4000, 3))
    points = points[np.linalg.norm(points, axis=1) < 0.68]
    phi = field(points)
    assert (phi > 0).all()
    np.testing.assert_allclose(phi, 0.7 - np.linalg.norm(points, axis=1), atol=0.03)


def test_clean_drops_specks_and_decimates():
    import trimesh

    big = trimesh.creation.icosphere(4)
    speck = trimesh.creation.icosphere(0, radius=0.01)
    speck.apply_translation([3.0, 0, 0])
    degenerate = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    mesh = trimesh.util.concatenate([big, speck, degenerate])
    cleaned = meshing.clean(mesh, face_count=1000)
    assert len(cleaned.faces) <= 1000 and cleaned.is_watertight
    assert np.abs(cleaned.vertices).max() < 1.1  # the speck and the sliver are gone
    assert abs(cleaned.volume - big.volume) < 0.03 * big.volume
