"""`relight render`: outputs per image (and per light), RGBA EXR, JSON keys, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relight import cli
from relight.geometry.cameras import write_colmap
from relight.lighting import envmap
from relight.render import scene as sc


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    sc.demo_mesh(2).export(root / "pebble.ply")
    write_colmap(sc.demo_cameras(2, 16), root / "sparse")
    envmap.write(root / "sky.exr", sc.demo_sky(32))
    envmap.write(root / "dusk.hdr", sc.demo_sky(32, sun_elevation_deg=10.0))
    return root


def _render(capsys, root, *extra):
    """`relight render …` in-process (the same `cli.main` as the console script; a subprocess
    would spend 5 s per call importing torch): (status, stdout, stderr)."""
    capsys.readouterr()
    status = cli.main(["render", "--mesh", str(root / "pebble.ply"), "--cameras", str(root / "sparse"), *extra])
    out = capsys.readouterr()
    return status, out.out, out.err


def _read_exr(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        return {name: np.asarray(channels[name].pixels) for name in channels}


def test_sg_two_lights_write_one_folder_per_light(inputs, tmp_path, capsys):
    status, stdout, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--light",
                                     str(inputs / "dusk.hdr"), "--out", str(tmp_path), "--specular", "0.2", "--json")
    assert status == 0, stderr
    result = json.loads(stdout)
    for key in ("images", "time_s", "precompute_s", "relight_s_per_light", "lobes", "left_out"):
        assert key in result
    assert sorted(p.split("/")[-2] for p in result["images"]) == ["dusk", "dusk", "sky", "sky"]
    channels = _read_exr(tmp_path / "sky" / "view_00.exr")
    alpha = channels["A"] if "A" in channels else channels["RGBA"][..., 3]
    assert alpha.shape == (16, 16) and 0 < alpha.mean() < 1
    assert any("convex" in note for note in result["left_out"])


def test_mc_writes_rgba_exr_matching_sg_roughly(inputs, tmp_path, capsys):
    status, _, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--out", str(tmp_path / "mc"),
                                "--method", "mc", "--spp", "16", "--albedo", "0.5,0.4,0.3")
    assert status == 0, stderr
    status, _, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--out", str(tmp_path / "sg"),
                                "--albedo", "0.5,0.4,0.3")
    assert status == 0, stderr
    a, b = _read_exr(tmp_path / "mc" / "view_01.exr"), _read_exr(tmp_path / "sg" / "view_01.exr")
    key = "R" if "R" in a else "RGBA"
    ratio = float(a[key].sum() / b[key].sum())
    assert abs(ratio - 1.0) < 0.05


@pytest.mark.parametrize(
    "extra, message",
    [
        (("--light", "missing.hdr"), "missing.hdr"),
        (("--light", "{sky}", "--albedo", "1,2"), "--albedo"),
        (("--light", "{sky}", "--alpha", "3"), "--alpha"),
        (("--light", "{sky}", "--visibility", "rays", "--spp", "0"), "--spp"),
    ],
)
def test_bad_input_is_one_line_status_2_and_writes_nothing(inputs, tmp_path, capsys, extra, message):
    extra = [e.format(sky=inputs / "sky.exr") for e in extra]
    status, stdout, stderr = _render(capsys, inputs, *extra, "--out", str(tmp_path / "out"))
    assert status == 2 and stdout == ""
    assert len(stderr.strip().splitlines()) == 1 and message in stderr
    assert not (tmp_path / "out").exists()


def test_visibility_auto_picks_shared_rays_or_skips_and_says_why():
    import trimesh

    from relight.render.cli import visibility_mode

    ball_on_floor = trimesh.util.concatenate([
        trimesh.creation.icosphere(subdivisions=2, radius=0.3).apply_translation([0, 0.35, 0]),
        trimesh.creation.box([1.5, 0.05, 1.5]),
    ])  # fmt: skip
    method, note = visibility_mode("auto", ball_on_floor)
    assert method == "shared" and "shared" in note and "occluded" in note
    assert visibility_mode("shared", ball_on_floor) == ("shared", None)
    # An open, flat sheet: not a closed convex mesh, but nothing can occlude it.
    sheet = trimesh.Trimesh([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], [[0, 2, 1], [0, 3, 2]], process=False)
    method, note = visibility_mode("auto", sheet)
    assert method == "off" and "skipped" in note


def test_sg_with_shared_visibility(inputs, tmp_path, capsys):
    status, stdout, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--out", str(tmp_path),
                                     "--visibility", "shared", "--json")
    assert status == 0, stderr
    result = json.loads(stdout)
    assert result["visibility"] == "shared" and len(result["images"]) == 2
