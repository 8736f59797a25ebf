"""`relight render --scene`: the scene folder's G-buffers and texel ids against the mesh path,
a per-texel albedo texture, and the per-texel visibility cached in the scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relight import cli
from relight.geometry import atlas, gbuffer
from relight.geometry.cameras import write_colmap
from relight.lighting import envmap
from relight.render import scene as sc

RESOLUTION = 64


def _read(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGBA" in channels:
            return np.asarray(channels["RGBA"].pixels, np.float64)
        return np.stack([np.asarray(channels[c].pixels, np.float64) for c in "RGBA"], -1)


def _folder(root, mesh, cameras):
    """A scene folder as `relight reconstruct` writes it (mesh with atlas, sparse/, scene.json,
    a stored G-buffer for the first camera)."""
    atlas_mesh, _ = atlas.parametrize(mesh, resolution=RESOLUTION)
    root.mkdir()
    atlas_mesh.to_trimesh().export(root / "mesh.ply")
    write_colmap(cameras, root / "sparse")
    (root / "scene.json").write_text(json.dumps({"texture_resolution": RESOLUTION}))
    gbuffer.save(gbuffer.cast(atlas_mesh, cameras[:1])[0], root / "gbuffers" / "view_00.npz")
    return atlas_mesh


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    import trimesh

    root = tmp_path_factory.mktemp("scene-render")
    cameras = sc.demo_cameras(2, 20)
    pebble = _folder(root / "pebble", sc.demo_mesh(2), cameras)
    # a ball resting on a slab: the ball shadows the slab
    slab = trimesh.creation.box([1.8, 0.3, 1.8])
    ball = trimesh.creation.icosphere(2, radius=0.5)
    ball.apply_translation([0.0, 0.65, 0.0])
    _folder(root / "shadow", trimesh.util.concatenate([slab, ball]), cameras)
    envmap.write(root / "sky.exr", sc.demo_sky(32))
    return root, pebble, cameras


def _render(capsys, *args):
    capsys.readouterr()
    status = cli.main(["render", *args, "--json"])
    out = capsys.readouterr()
    assert status == 0, out.err
    return json.loads(out.out)


def test_scene_matches_the_mesh_path(inputs, tmp_path, capsys):
    root, _, _ = inputs
    common = ["--light", str(root / "sky.exr"), "--specular", "0.3", "--alpha", "0.2"]
    a = _render(capsys, "--scene", str(root / "pebble"), "--out", str(tmp_path / "scene"), *common)
    b = _render(capsys, "--mesh", str(root / "pebble" / "mesh.ply"), "--cameras", str(root / "pebble" / "sparse"),
                "--out", str(tmp_path / "mesh"), *common)
    assert a["source"] == "scene" and a["views"] == 2 and a["visibility"] == "off"
    for x, y in zip(sorted(a["images"]), sorted(b["images"]), strict=True):
        got, want = _read(x), _read(y)
        np.testing.assert_array_equal(got[..., 3], want[..., 3])
        assert got[..., 3].mean() > 0.1
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4 * want[..., :3].max())


def test_atlas_texture_is_read_per_texel(inputs, tmp_path, capsys):
    import cv2

    root, pebble, cameras = inputs
    rng = np.random.default_rng(0)
    texture = rng.integers(40, 255, (RESOLUTION, RESOLUTION, 3)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "albedo.png"), texture[..., ::-1])
    common = ["--scene", str(root / "pebble"), "--light", str(root / "sky.exr")]
    textured = _render(capsys, *common, "--albedo-texture", str(tmp_path / "albedo.png"), "--out", str(tmp_path / "t"))
    white = _render(capsys, *common, "--albedo", "1,1,1", "--out", str(tmp_path / "w"))
    g = gbuffer.cast(pebble, cameras[:1])[0]
    ratio = _read(sorted(textured["images"])[0])[..., :3][g.hit] / _read(sorted(white["images"])[0])[..., :3][g.hit]
    expected = envmap.srgb_to_linear(texture.reshape(-1, 3)[g.texel[g.hit]] / 255.0)
    np.testing.assert_allclose(ratio, expected, rtol=1e-4)


def test_texel_visibility_is_cached_in_the_scene_and_matches_per_view_shadows(inputs, tmp_path, capsys):
    root, _, _ = inputs
    common = ["--light", str(root / "sky.exr")]
    first = _render(capsys, "--scene", str(root / "shadow"), "--out", str(tmp_path / "a"), *common)
    assert first["visibility"] == "shared" and any("per texel" in note for note in first["left_out"])
    assert list((root / "shadow" / "cache").glob("texel-visibility-*.npz"))
    again = _render(capsys, "--scene", str(root / "shadow"), "--out", str(tmp_path / "b"), *common)
    assert again["texel_visibility_s"] < first["texel_visibility_s"]
    unshadowed = _render(capsys, "--scene", str(root / "shadow"), "--out", str(tmp_path / "c"), "--visibility", "off",
                         *common)
    per_view = _render(capsys, "--mesh", str(root / "shadow" / "mesh.ply"), "--cameras", str(root / "shadow" / "sparse"),
                       "--out", str(tmp_path / "d"), *common)
    for a, b, off, view in zip(*(sorted(r["images"]) for r in (first, again, unshadowed, per_view)), strict=True):
        a, b, off, view = _read(a), _read(b), _read(off), _read(view)
        # the cache holds what was computed, as float16 (V to 2.5e-4)
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * a[..., :3].max())
        hit = a[..., 3] > 0
        assert (a[..., :3][hit] <= off[..., :3][hit] * (1 + 1e-4) + 1e-6).all()  # shadows only darken
        darkened = 1 - a[..., :3][hit].sum() / off[..., :3][hit].sum()
        assert darkened > 0.02
        # texel centres against the view's own surface points: the same shadows to a few %
        assert abs(a[..., :3][hit].sum() / view[..., :3][hit].sum() - 1) < 0.03


def test_bad_scene_or_missing_cameras_exit_2_with_one_line(inputs, tmp_path, capsys):
    root, _, _ = inputs
    for args in (["--scene", str(tmp_path / "nothing")], ["--mesh", str(root / "pebble" / "mesh.ply")]):
        capsys.readouterr()
        status = cli.main(["render", *args, "--light", str(root / "sky.exr"), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert not (tmp_path / "out").exists()
