"""`relight intrinsic`: outputs at the input size, one JSON object, exit 2 on user errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from relight.cli import main
from relight.intrinsic import io
from relight.lighting import fit

from .test_optimise import render_sphere

QUICK = ["--set", "max_size=24", "levels=2", "iterations=4", "parsimony_samples=64"]


def _write_png16(path, image):
    data = np.round(np.clip(image, 0, 1) * 65535).astype(np.uint16)
    cv2.imwrite(str(path), data[..., ::-1] if data.ndim == 3 else data)


@pytest.fixture
def scene(tmp_path):
    image, mask, _, _ = render_sphere(40)
    _write_png16(tmp_path / "image.png", image)
    _write_png16(tmp_path / "mask.png", mask.astype(float))
    return tmp_path, image, mask


def test_outputs_and_json(scene, capsys):
    folder, image, mask = scene
    out = folder / "out"
    code = main(["intrinsic", str(folder / "image.png"), "--mask", str(folder / "mask.png"),
                 "--out", str(out), "--json", *QUICK])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("time_s", "iterations", "energy", "terms", "working_size"):
        assert key in result
    r = io.read_image(out / "reflectance.exr")
    s = io.read_image(out / "shading.exr")
    assert r.shape == s.shape == image.shape
    read = io.read_image(folder / "image.png")  # 16-bit PNG: linear
    assert np.allclose((r * s)[mask], read[mask], rtol=1e-4, atol=1e-6)
    n = io._read_raw(out / "normals.exr")  # signed: not an image read_image accepts
    assert np.allclose(np.linalg.norm(n[mask], axis=-1), 1.0, atol=1e-5) and not n[~mask].any()
    assert len(fit.load(out / "light.json")) == 12
    for name in ("normals.exr", "depth.exr", "reflectance.png", "shading.png", "normals.png", "config.yaml"):
        assert (out / name).is_file()
    assert "max_size: 24" in (out / "config.yaml").read_text()
    assert not list(out.glob(".staging-*"))


@pytest.mark.parametrize("case, message", [
    ("mask_size", "mask is 20×20 but the image is 40×40"),
    ("missing", "nope.png: no such file"),
    ("bad_key", "unknown config key"),
    ("empty_mask", "mask is empty"),
])
def test_user_errors(scene, capsys, case, message):
    folder, _, _ = scene
    args = ["intrinsic", str(folder / "image.png"), "--mask", str(folder / "mask.png"), "--out", str(folder / "out")]
    if case == "mask_size":
        _write_png16(folder / "mask.png", np.ones((20, 20)))
    elif case == "missing":
        args[1] = str(folder / "nope.png")
    elif case == "bad_key":
        args += ["--set", "weights.nonsense=1"]
    elif case == "empty_mask":
        _write_png16(folder / "mask.png", np.zeros((40, 40)))
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (folder / "out").exists()


def test_srgb_decoding(tmp_path):
    value = np.full((4, 4, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), value)
    srgb = io.read_image(tmp_path / "a.png")
    linear = io.read_image(tmp_path / "a.png", "linear")
    assert srgb[0, 0, 0] == pytest.approx(0.2158605, rel=1e-5)  # the sRGB curve at 128/255
    assert linear[0, 0, 0] == pytest.approx(128 / 255, rel=1e-6)
