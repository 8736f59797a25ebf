"""`relight fit-light`: one JSON object with --json, light.json and preview written, exit 2 on
user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relight.cli import main
from relight.lighting import envmap, fit


def _sun_sky(path):
    image = np.full((64, 128, 3), 0.5, np.float32)
    image[20, 40] = 1e6
    envmap.write(path, image)


def test_fit_light_json_and_files(tmp_path, capsys):
    _sun_sky(tmp_path / "sky.exr")
    out, preview = tmp_path / "light.json", tmp_path / "preview.exr"
    code = main([
        "fit-light", str(tmp_path / "sky.exr"), "--levels", "2", "--out", str(out),
        "--preview", str(preview), "--json",
    ])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("lobes", "levels", "peaks", "time_s", "rel_l2", "irradiance_rel_err", "glossy_rel_err"):
        assert key in result
    assert result["lobes"] == 61 and result["peaks"] == 1
    assert len(fit.load(out)) == 61
    assert envmap.read(preview).shape == (64, 128, 3)


@pytest.mark.parametrize("args, message", [
    (["missing.hdr"], "missing.hdr: no such file"),
    (["sky.exr", "--levels", "0"], "--levels"),
])
def test_fit_light_user_errors(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    _sun_sky(tmp_path / "sky.exr")
    assert main(["fit-light", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "light.json").exists()


def test_fit_light_adaptive_and_free_lobes(tmp_path, capsys):
    _sun_sky(tmp_path / "sky.exr")
    out = tmp_path / "light.json"
    code = main([
        "fit-light", str(tmp_path / "sky.exr"), "--budget", "120", "--max-level", "3",
        "--free-lobes", "2", "--out", str(out), "--json",
    ])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["peaks"] == 1 and result["lobes"] <= 120 and result["free_lobes"] > 0
    assert sum(result["lobes_per_level"].values()) + 1 >= result["lobes"]
    light = fit.load(out)
    assert len(light) == result["lobes"] and (light.amplitudes >= 0).all()


@pytest.mark.parametrize("args, message", [
    (["sky.exr", "--budget", "10"], "--budget"),
    (["sky.exr", "--tolerance", "-1"], "--tolerance"),
    (["sky.exr", "--error-grid", "2"], "--error-grid"),
])
def test_fit_light_adaptive_user_errors(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    _sun_sky(tmp_path / "sky.exr")
    assert main(["fit-light", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "light.json").exists()


def test_fit_light_adaptive_options_refused_for_a_sequence(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        _sun_sky(frames / f"f{i}.exr")
    assert main(["fit-light", str(frames), "--budget", "200", "--out", str(tmp_path / "l.jsonl")]) == 2
    assert "--budget" in capsys.readouterr().err
    assert not (tmp_path / "l.jsonl").exists()
