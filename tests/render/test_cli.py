"""`relight render`: outputs per image (and per light), RGBA EXR, JSON keys, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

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


def _images(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.exr"))}


def test_saved_config_replays_the_render(inputs, tmp_path, capsys):
    """OUT/config.yaml holds the resolved values (defaults, flags); `--config` of it renders
    the same images byte for byte, and a flag given beside it wins over the file."""
    import yaml

    status, stdout, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--out", str(tmp_path / "a"),
                                     "--specular", "0.2", "--alpha", "0.15", "--albedo", "0.5,0.4,0.3",
                                     "--quality", "draft", "--json")
    assert status == 0, stderr
    saved = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    assert json.loads(stdout)["config"] == str(tmp_path / "a" / "config.yaml")
    assert saved["mesh"] == str(inputs / "pebble.ply") and saved["scene"] is None
    assert saved["light"] == [str(inputs / "sky.exr")] and saved["albedo"] == [0.5, 0.4, 0.3]
    assert (saved["specular"], saved["alpha"], saved["quality"], saved["spp"]) == (0.2, 0.15, "draft", 64)
    capsys.readouterr()
    assert cli.main(["render", "--config", str(tmp_path / "a" / "config.yaml"), "--out", str(tmp_path / "b")]) == 0
    assert _images(tmp_path / "b") == _images(tmp_path / "a") and len(_images(tmp_path / "a")) == 2
    assert (tmp_path / "b" / "config.yaml").read_text() == (tmp_path / "a" / "config.yaml").read_text()
    # explicit flags and --set over the file; --albedo-texture would clear the file's albedo
    assert cli.main(["render", "--config", str(tmp_path / "a" / "config.yaml"), "--out", str(tmp_path / "c"),
                     "--alpha", "0.5", "--set", "specular=0.0"]) == 0
    again = yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())
    assert (again["alpha"], again["specular"], again["quality"]) == (0.5, 0.0, "draft")
    assert _images(tmp_path / "c") != _images(tmp_path / "a")


def test_scene_given_on_the_command_line_clears_the_files_mesh(tmp_path):
    import argparse

    from relight import config
    from relight.render import cli as render_cli

    parser = argparse.ArgumentParser()
    render_cli.add_arguments(parser)
    config.save(render_cli.RenderConfig(mesh=tmp_path / "m.obj", light=[tmp_path / "l.json"]), tmp_path / "c.yaml")
    args = parser.parse_args(["--config", str(tmp_path / "c.yaml"), "--scene", "s", "--out", "o"])
    cfg = render_cli.config_from_args(args)
    assert cfg.scene == Path("s") and cfg.mesh is None and cfg.light == [tmp_path / "l.json"]


@pytest.mark.parametrize(
    "text, extra, message",
    [
        ("mesh: pebble.ply\nlight: [sky.exr]\nroughness: 0.3\n", (), "c.yaml: roughness: unknown config key"),
        ("albedo_texture: [a, b]\n", (), "c.yaml: albedo_texture: expected a path"),
        ("spp: many\n", (), "c.yaml: spp: expected an integer"),
        ("albedo: [0.5, 0.5]\n", (), "c.yaml: albedo: expected 3 values"),
        ("mesh: 3\n", (), "c.yaml: mesh: expected a path"),
        ("", ("--set", "alpha=rough"), "alpha: expected a number"),
        ("", ("--set", "quality=best"), "quality: expected one of"),
        ("", ("--set", "alpha=2"), "--alpha: must lie in"),
        ("scene: s\n", ("--set", "scene=s"), "--mesh or --scene: give exactly one"),
        ("light: []\n", ("--set", "mesh=null", "scene=null"), "--mesh or --scene"),
    ],
)
def test_bad_configs_are_one_line_naming_the_file_or_key(inputs, tmp_path, capsys, text, extra, message):
    (tmp_path / "c.yaml").write_text(text)
    status, stdout, stderr = _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--config",
                                     str(tmp_path / "c.yaml"), *extra, "--out", str(tmp_path / "out"))
    assert status == 2 and stdout == "", stderr
    assert len(stderr.strip().splitlines()) == 1 and message in stderr, stderr
    assert not (tmp_path / "out").exists()


def test_an_existing_output_is_refused_unless_force(inputs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine\n")
    args = ("--light", str(inputs / "sky.exr"), "--out", str(out), "--quality", "draft")
    status, stdout, stderr = _render(capsys, inputs, *args)
    assert status == 2 and "--out exists and is not empty (use --force" in stderr
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    status, _, stderr = _render(capsys, inputs, *args, "--force")
    assert status == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "keep.txt", "view_00.exr", "view_01.exr"]
    first = _images(out)
    status, _, stderr = _render(capsys, inputs, *args, "--force", "--albedo", "0.9,0.9,0.9")
    assert status == 0, stderr
    assert _images(out) != first and (out / "keep.txt").read_text() == "mine\n"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _render(capsys, inputs, "--light", str(inputs / "sky.exr"), "--out", str(empty), "--quality", "draft")[0] == 0
