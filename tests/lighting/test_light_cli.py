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
