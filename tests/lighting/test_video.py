"""HDR video → lights.jsonl: frame order, warm start, temporal coherence, resume, video files."""

from __future__ import annotations

import itertools
import json

import cv2
import numpy as np
import pytest
import torch

from relight.cli import main
from relight.errors import UserError
from relight.lighting import envmap, fit, video

H, W = 32, 64


def _frames(folder, count, noise=0.0, seed=0):
    """A sky with a sun moving one pixel per frame (or a static one with per-pixel noise)."""
    rng = np.random.default_rng(seed)
    folder.mkdir()
    for i in range(count):
        image = np.full((H, W, 3), 0.5, np.float32)
        image[: H // 2] *= 2.0
        image[10, 20 + (0 if noise else i)] = 2e3
        if noise:
            image *= 1.0 + noise * rng.standard_normal(image.shape).astype(np.float32)
        envmap.write(folder / f"frame_{i:03d}.exr", image)
    return folder


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_folder_to_lights_jsonl(tmp_path):
    source = _frames(tmp_path / "frames", 3)
    out = tmp_path / "lights.jsonl"
    summary = video.fit_sequence(source, out, levels=2)
    lines = _lines(out)
    assert [line["frame"] for line in lines] == [0, 1, 2] and summary["frames"] == 3
    assert [line["meta"]["warm_start"] for line in lines] == [False, True, True]
    assert lines[0]["meta"]["irradiance_change"] is None and lines[1]["meta"]["irradiance_change"] > 0
    assert all(len(line["meta"]["peaks"]) == 1 for line in lines)
    assert not (tmp_path / "lights.jsonl.partial").exists()
    # Each line is a light; the sun's lobe follows the sun.
    suns = [fit.from_dict(line).axes[-1] for line in lines]
    assert float(suns[0] @ suns[2]) < float(suns[0] @ suns[1]) < 1.0


def test_static_scene_does_not_flicker_and_warm_equals_cold(tmp_path):
    source = _frames(tmp_path / "frames", 4, noise=0.02)
    warm = video.fit_sequence(source, tmp_path / "warm.jsonl", levels=3)
    cold = video.fit_sequence(source, tmp_path / "cold.jsonl", levels=3, warm=False)
    # The maps' own irradiance changes from frame to frame (the noise, the sun's pixel
    # included); the fit's change must be no larger, warm or cold.
    maps = [torch.from_numpy(envmap.read(p)) for p in sorted(source.iterdir())]
    data = max(fit.errors(a, b, alphas=())["irradiance_rel_err"] for a, b in itertools.pairwise(maps))
    assert warm["irradiance_change_max"] < 1.2 * data and cold["irradiance_change_max"] < 1.2 * data
    for a, b in zip(_lines(tmp_path / "warm.jsonl"), _lines(tmp_path / "cold.jsonl")):
        assert video.irradiance_change(fit.from_dict(b), fit.from_dict(a)) < 2e-4


def test_resume_skips_done_frames_and_drops_a_cut_line(tmp_path):
    source = _frames(tmp_path / "frames", 4)
    out = tmp_path / "lights.jsonl"
    video.fit_sequence(source, out, levels=2)
    full = out.read_text().splitlines()
    out.unlink()
    partial = tmp_path / "lights.jsonl.partial"
    partial.write_text("\n".join(full[:2]) + "\n" + full[2][: len(full[2]) // 2])
    summary = video.fit_sequence(source, out, levels=2)
    assert summary["skipped"] == 2 and summary["fitted"] == 2 and not partial.exists()
    lines = _lines(out)
    assert [line["frame"] for line in lines] == [0, 1, 2, 3] and lines[2]["meta"]["warm_start"]
    # A finished file is kept; a grown folder gets only its new frames fitted.
    envmap.write(source / "frame_004.exr", np.full((H, W, 3), 0.5, np.float32))
    assert video.fit_sequence(source, out, levels=2)["fitted"] == 1 and len(_lines(out)) == 5
    with pytest.raises(UserError, match="fitted with"):
        video.fit_sequence(source, out, levels=3)


def test_video_file_is_srgb_decoded(tmp_path):
    path = tmp_path / "sky.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    if not writer.isOpened():
        pytest.skip("OpenCV has no MJPG writer here")
    for _ in range(3):
        writer.write(np.full((H, W, 3), 128, np.uint8))
    writer.release()
    decoded = [image for _, _, image in video.frames(path)]
    assert len(decoded) == 3
    np.testing.assert_allclose(decoded[0].mean(), envmap.srgb_to_linear(np.array(128 / 255)), rtol=0.03)
    summary = video.fit_sequence(path, tmp_path / "lights.jsonl", levels=1)
    assert summary["frames"] == 3


def test_cli_sequence_json_and_bad_sources(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _frames(tmp_path / "frames", 2)
    assert main(["fit-light", "frames", "--levels", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 2 and result["out"] == "lights.jsonl"
    assert len(_lines(tmp_path / "lights.jsonl")) == 2
    (tmp_path / "empty").mkdir()
    for args, message in [(["empty"], "no frames"), (["missing.mp4"], "no such file"),
                          (["frames", "--preview", "p.exr"], "--preview")]:
        assert main(["fit-light", *args, "--out", "x.jsonl"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
        assert not list(tmp_path.glob("x.jsonl*"))
