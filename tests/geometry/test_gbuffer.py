"""G-buffers by Embree ray casting against Mitsuba 3's `aov` integrator (position, normal, uv),
and the compact storage round trip."""

from __future__ import annotations

import numpy as np
import pytest

from relight.errors import UserError
from relight.geometry import atlas, gbuffer
from tests.geometry import scenes

SPP = 64


def _mitsuba_aov(mesh: atlas.AtlasMesh, camera):
    """Mitsuba's pixel averages (box filter, SPP samples): coverage [H, W] and, over covered
    samples, position [H, W, 3], shading normal [H, W, 3], uv [H, W, 2]."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    props = mi.Properties()
    # A unit area emitter on the mesh makes the nested path integrator's RGB the coverage.
    props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": 1.0}})
    shape = mi.Mesh("mesh", len(mesh.vertices), len(mesh.faces), props=props,
                    has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(shape)
    params["vertex_positions"] = mesh.vertices.astype(np.float32).ravel()
    params["faces"] = mesh.faces.astype(np.uint32).ravel()
    params["vertex_normals"] = mesh.normals.astype(np.float32).ravel()
    params["vertex_texcoords"] = mesh.uv.astype(np.float32).ravel()
    params.update()
    w, h, K = camera.width, camera.height, camera.K
    assert K[0, 0] == K[1, 1], "Mitsuba's perspective camera has square pixels"
    to_world = np.eye(4)
    to_world[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])  # Mitsuba's camera: x left, y up
    to_world[:3, 3] = camera.center
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "p:position,n:sh_normal,uv:uv",
                       "coverage": {"type": "path", "max_depth": 1}},
        "shape": shape,
        "sensor": {
            "type": "perspective", "fov_axis": "x",
            "fov": float(np.degrees(2 * np.arctan(w / 2 / K[0, 0]))),
            # Mitsuba measures the principal point offset in film widths/heights, opposite sign.
            "principal_point_offset_x": -(K[0, 2] - w / 2) / w,
            "principal_point_offset_y": -(K[1, 2] - h / 2) / h,
            "to_world": mi.ScalarTransform4f(to_world),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": SPP, "seed": 1},
        },
    })
    image = np.array(mi.render(scene), np.float64)
    coverage = image[..., 0]
    per_hit = image[..., 3:] / np.maximum(coverage, 1e-12)[..., None]
    return coverage, per_hit[..., 0:3], per_hit[..., 3:6], per_hit[..., 6:8]


def _smooth(values: np.ndarray, hit: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels whose 3×3 neighbourhood is all hit and varies by < threshold in `values`
    (excludes silhouettes, depth edges and uv seams, where a pixel average is no point sample)."""
    from scipy import ndimage

    ok = ndimage.binary_erosion(hit, np.ones((3, 3)))
    for c in range(values.shape[-1]):
        v = np.where(hit, values[..., c], 0.0)
        spread = ndimage.maximum_filter(v, 3) - ndimage.minimum_filter(v, 3)
        ok &= spread < threshold
    return ok


def _footprint(values: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """How far `values` move between neighbouring pixels (max over x and y, central differences)."""
    v = np.where(hit[..., None], values, 0.0)
    dx = np.abs(np.roll(v, -1, 1) - np.roll(v, 1, 1)).max(-1) / 2
    dy = np.abs(np.roll(v, -1, 0) - np.roll(v, 1, 0)).max(-1) / 2
    return np.maximum(np.maximum(dx, dy), 1e-12)


@pytest.fixture(scope="module")
def scene():
    mesh, _ = scenes.blob_and_ball()
    atlas_mesh, _ = atlas.parametrize(mesh, resolution=128)
    cameras = [
        scenes.look_at([0.4, 0.6, 3.0], offset=(5.0, -3.0), name="a.png"),
        scenes.look_at([-2.5, 1.5, 1.0], offset=(-7.0, 4.0), name="b.png"),
        scenes.look_at([1.0, -2.0, 2.2], focal=90.0, name="c.png"),  # from below, wider
    ]
    return atlas_mesh, cameras, gbuffer.cast(atlas_mesh, cameras)


def test_gbuffer_matches_mitsuba_aov(scene):
    mesh, cameras, buffers = scene
    for camera, g in zip(cameras, buffers, strict=True):
        coverage, position, normal, uv = _mitsuba_aov(mesh, camera)
        assert 0.1 < g.hit.mean() < 0.9, "the object should fill part of the view"
        # Coverage: a pixel centre inside the silhouette ↔ most of Mitsuba's samples hit.
        assert ((coverage > 0.5) != g.hit).mean() <= 0.005
        inside = (coverage == 1.0) & _smooth(g.depth[..., None], g.hit, 0.15)
        assert inside.sum() > 0.5 * g.hit.sum()
        n = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        angle = np.degrees(np.arccos(np.clip((n * g.normal).sum(-1), -1, 1)))[inside]
        assert np.percentile(angle, 99) < 1.0, f"{camera.name}: normals {np.percentile(angle, [50, 99])}°"
        # Mitsuba averages SPP random points of the pixel; its noise is ~0.29 / √SPP ≈ 4 % of
        # the footprint per coordinate, a half-pixel shift would be 50 %: allow 20 %.
        for ours, theirs, where in ((g.position, position, inside), (g.uv, uv, inside & _smooth(g.uv, g.hit, 0.05))):
            error = np.abs(theirs - ours).max(-1)[where]
            footprint = _footprint(ours, g.hit)[where]
            assert np.percentile(error / footprint, 99) < 0.2, f"{camera.name}: {np.percentile(error / footprint, [50, 99])}"
        # Depth is camera z of the position.
        z = g.position[g.hit] @ camera.R[2] + camera.t[2]
        np.testing.assert_allclose(g.depth[g.hit], z, rtol=1e-5)


def test_texel_index_follows_uv(scene):
    mesh, _, buffers = scene
    g = buffers[0]
    r = mesh.resolution
    row, col = np.divmod(g.texel[g.hit], r)
    np.testing.assert_array_equal(col, np.floor(g.uv[g.hit, 0] * r).astype(int).clip(0, r - 1))
    np.testing.assert_array_equal(row, np.floor(g.uv[g.hit, 1] * r).astype(int).clip(0, r - 1))
    assert (g.texel[~g.hit] == -1).all() and np.isinf(g.depth[~g.hit]).all()


def test_save_load_round_trip(scene, tmp_path):
    mesh, cameras, buffers = scene
    g = buffers[1]
    gbuffer.save(g, tmp_path / "b.npz")
    back = gbuffer.load(mesh, tmp_path / "b.npz")
    assert back.camera.name == "b.png" and np.array_equal(back.camera.K, cameras[1].K)
    np.testing.assert_array_equal(back.hit, g.hit)
    np.testing.assert_array_equal(back.face, g.face)
    # float16 barycentrics: a point moves by < 1e-3 of its triangle's edge.
    edge = np.linalg.norm(np.ptp(mesh.vertices[mesh.faces], axis=1), axis=-1).max()
    assert np.abs(back.position - g.position).max() < 1e-3 * edge
    assert (tmp_path / "b.npz").stat().st_size < 8 * g.hit.sum() + 2000


def test_load_rejects_other_files(scene, tmp_path):
    mesh, _, _ = scene
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(UserError, match="x.npz"):
        gbuffer.load(mesh, tmp_path / "x.npz")


def test_primary_hits_match_cast(scene):
    """The box-limited float32 cast finds the same pixels and faces as `cast` (barycentrics
    to float32 rounding), for a framed view, a view with vertices behind the camera (the whole
    image is cast) and one looking away (no hits)."""
    from relight.geometry.cameras import Camera
    from relight.geometry.rays import RayCaster

    mesh, cameras = scene[0], scene[1]
    caster = RayCaster(mesh.vertices, mesh.faces)
    base = cameras[0]
    inside = Camera("inside", base.width, base.height, base.K, base.R, base.R @ -mesh.vertices.mean(0))
    away = Camera("away", base.width, base.height, base.K, np.diag([-1.0, 1.0, -1.0]) @ base.R, base.t * [-1, 1, -1])
    seen = 0
    for camera in [*cameras[:3], inside, away]:
        g = gbuffer.cast(mesh, [camera], caster)[0]
        h = gbuffer.primary_hits(mesh, camera, caster)
        pixels = np.flatnonzero(g.hit.ravel())
        assert np.array_equal(h.pixel, pixels), camera.name
        assert np.array_equal(h.face, g.face.ravel()[pixels])
        np.testing.assert_allclose(h.bary, g.bary.reshape(-1, 2)[pixels], atol=2e-3)
        seen += len(pixels)
    assert seen > 0 and len(gbuffer.primary_hits(mesh, away, caster).pixel) == 0
