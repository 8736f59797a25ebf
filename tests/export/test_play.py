"""`relight play`: onnxruntime only (torch never imported), H.264 MP4 that PyAV decodes with
the right frame count, EXR frames equal to the session's output; user errors of export and
play exit with status 2 and one line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest


def _hdr(path, h=16):
    from relight.render.scene import demo_sky

    cv2.imwrite(str(path), np.ascontiguousarray(demo_sky(h)[..., ::-1]))
    return path


def _relight(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "relight.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_play_writes_mp4_without_importing_torch(exported, tmp_path):
    import av

    out, _ = exported
    env = _hdr(tmp_path / "sky.hdr", 32)
    video = tmp_path / "turn.mp4"
    code = (
        "import sys, json\n"
        "from relight import cli\n"
        f"rc = cli.main(['play', {str(out / 'relighter.onnx')!r}, '--env', {str(env)!r}, '--rotate', '30',"
        f" '--frames', '7', '--out', {str(video)!r}])\n"
        "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules}))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    status = json.loads(result.stdout.strip().splitlines()[-1])
    assert status == {"rc": 0, "torch": False}
    assert "7/7" in result.stderr  # progress on stderr
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 7
    assert frames[0].shape == (20, 40, 3)  # two 20 × 20 views side by side
    assert frames[0].max() > 50 and not np.array_equal(frames[0], frames[3])  # lit, and the light turns


def test_play_exr_frames_equal_the_session(exported, tmp_path):
    import onnxruntime as ort

    from relight.export import envio, player

    out, _ = exported
    frames_dir = tmp_path / "frames"
    src = tmp_path / "video"
    src.mkdir()
    for k in range(3):
        _hdr(src / f"f{k}.hdr", 16 + 16 * (k % 2))
    result = player.play(str(out / "relighter.onnx"), str(frames_dir), env_video=str(src), progress=False)
    assert result["frames"] == 3
    session = ort.InferenceSession(str(out / "relighter.onnx"), providers=["CPUExecutionProvider"])
    env = envio.resize(envio.read(src / "f1.hdr"), 16, 32)
    want = session.run(None, {"env": env, "rotation": np.eye(3, dtype=np.float32)})[0]
    got = envio_exr(frames_dir / "00001.exr")
    np.testing.assert_allclose(got, player.tile(want), rtol=1e-6, atol=1e-6)


def envio_exr(path):
    import OpenEXR

    channels = OpenEXR.File(str(path), separate_channels=True).channels()
    return np.stack([channels[c].pixels for c in "RGBA"], -1)


def _one_line_error(result, needle):
    assert result.returncode == 2, result.stderr
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and needle in lines[0], result.stderr


def test_export_user_errors(small_run, tmp_path, capsys):
    from relight import cli

    broken = tmp_path / "broken"
    shutil.copytree(small_run, broken)
    (broken / "materials/materials.safetensors").unlink()
    out = tmp_path / "out"
    cases = [
        (["export", str(broken), "--cameras", str(broken / "scene/sparse"), "--out", str(out)], "materials.safetensors"),
        (["export", str(small_run), "--cameras", str(small_run / "scene/sparse"), "--out", str(out),
          "--env-size", "64x100"], "--env-size"),
        (["export", str(small_run), "--cameras", str(tmp_path / "nope"), "--out", str(out)], "nope"),
    ]
    for argv, needle in cases:
        assert cli.main(argv) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and "error" in lines[0] and needle in lines[0], captured.err
    assert not out.exists()


def test_play_user_errors(exported, tmp_path):
    out, _ = exported
    model = str(out / "relighter.onnx")
    bad = tmp_path / "bad.hdr"
    bad.write_bytes(b"#?RADIANCE\nnot really\n")
    _one_line_error(_relight("play", model, "--env", str(bad), "--out", str(tmp_path / "a.mp4")), "bad.hdr")
    _one_line_error(_relight("play", str(tmp_path / "none.onnx"), "--env", str(bad), "--out", str(tmp_path / "a.mp4")),
                    "none.onnx")
    square = tmp_path / "square.hdr"
    cv2.imwrite(str(square), np.ones((8, 8, 3), np.float32))
    _one_line_error(_relight("play", model, "--env", str(square), "--out", str(tmp_path / "b.mp4")), "2:1")
    assert not (tmp_path / "a.mp4").exists() and not (tmp_path / "b.mp4").exists()


@pytest.mark.parametrize("args", [("--frames", "0"), ("--exposure", "-1")])
def test_play_bad_values(exported, tmp_path, args):
    out, _ = exported
    env = _hdr(tmp_path / "sky.hdr")
    _one_line_error(_relight("play", str(out / "relighter.onnx"), "--env", str(env), "--out", str(tmp_path / "c.mp4"),
                             *args), args[0])
