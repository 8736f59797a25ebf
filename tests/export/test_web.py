"""`relight export --web`: the static viewer in headless Chromium (Debian's package, driven by
Playwright, served on 127.0.0.1) against onnxruntime in Python on the same graph, map and
rotation: the page's linear output (WebAssembly onnxruntime) and its canvas pixels (the page's
tone mapping) against `envio.tonemap` of the Python output; dragging turns the light; the
page fetches nothing but the export folder and reports its frame time.

Needs `make web` (onnxruntime-web from npm) and `apt-get install chromium`; without them the
browser tests skip, except under CI=true where they fail (CI installs both)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from relight.errors import UserError
from relight.export import envio, web

from .conftest import ENV


def _require_browser():
    missing = []
    try:
        web.ort_dist()
    except UserError as error:
        missing.append(str(error))
    if not Path(web.CHROMIUM).is_file():
        missing.append(f"{web.CHROMIUM} missing (apt-get install -y chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright (the dev extra) not installed")
    if missing:
        if os.environ.get("CI"):
            pytest.fail("; ".join(missing))
        pytest.skip("; ".join(missing))


@pytest.fixture(scope="module")
def web_export(small_run, tmp_path_factory):
    _require_browser()
    from relight import cli

    out = tmp_path_factory.mktemp("web") / "app"
    code = cli.main(["export", str(small_run), "--cameras", str(small_run / "scene/sparse"), "--out", str(out),
                     "--env-size", f"{ENV[0]}x{ENV[1]}", "--web", "--no-nnls-check"])
    assert code == 0
    return out


def test_missing_onnxruntime_web_is_a_user_error_before_any_output(small_run, tmp_path, monkeypatch, capsys):
    from relight import cli

    monkeypatch.setenv(web.ORT_ENV, str(tmp_path / "nowhere"))
    out = tmp_path / "app"
    code = cli.main(["export", str(small_run), "--cameras", str(small_run / "scene/sparse"), "--out", str(out),
                     "--env-size", "16x32", "--web"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "onnxruntime-web not installed" in err[0] and "make web" in err[0]
    assert not out.exists()


def test_export_writes_a_self_contained_viewer(web_export):
    info = json.loads((web_export / "relighter.json").read_text())
    assert info["external_data"] is False and not list(web_export.glob("*.data"))
    assert info["web"]["execution_provider"] == "wasm" and info["web"]["onnxruntime_web"]
    for name in info["web"]["files"]:
        assert (web_export / name).is_file(), name
    maps = json.loads((web_export / "maps/maps.json").read_text())["maps"]
    assert [m["name"] for m in maps] == ["demo_sky", "sunny sky", "sunset", "studio"]
    for m in maps:
        data = np.fromfile(web_export / m["file"], "<f4")
        assert data.size == ENV[0] * ENV[1] * 3 and np.isfinite(data).all() and data.min() >= 0 and data.max() > 0
    html = (web_export / "index.html").read_text()
    assert "http" not in html.replace("http-equiv", "")  # nothing fetched from elsewhere


def test_viewer_pixels_match_onnxruntime_in_python(web_export, tmp_path):
    session = ort.InferenceSession(str(web_export / "relighter.onnx"), providers=["CPUExecutionProvider"])
    maps = json.loads((web_export / "maps/maps.json").read_text())["maps"]
    poses = [dict(yaw=0, pitch=0, map=0, view=0), dict(yaw=73, pitch=-25, map=1, view=1),
             dict(yaw=-150, pitch=89, map=2, view=0), dict(yaw=20, pitch=10, map=3, view=1, stops=-3.5)]
    with web.HeadlessViewer(web_export) as viewer:
        for pose in poses:
            got = viewer.render(**pose)
            env = np.fromfile(web_export / maps[pose["map"]]["file"], "<f4").reshape(*ENV, 3)
            # the page's rotation is Ry(yaw) Rx(pitch), row-major
            a, b = np.radians(pose["yaw"]), np.radians(pose["pitch"])
            Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
            np.testing.assert_allclose(got["rotation"], Ry @ Rx, atol=1e-6)
            want = session.run(None, {"env": env, "rotation": got["rotation"]})[0][pose["view"]]
            linear = got["linear"]
            assert np.array_equal(linear[..., 3], want[..., 3])
            rel = np.sqrt(((linear - want) ** 2).sum() / (want**2).sum())
            assert rel <= 1e-5, (pose, rel)
            if "stops" in pose:
                assert got["exposure"] == pytest.approx(2 ** pose["stops"])
            else:  # auto: the 99th luminance percentile of the covered pixels to 0.9
                lum = want[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
                assert got["exposure"] == pytest.approx(0.9 / np.percentile(lum[want[..., 3] > 0], 99), rel=1e-4)
            expected = envio.tonemap(want.astype(np.float64), got["exposure"], got["background"])
            diff = np.abs(got["pixels"][..., :3].astype(int) - expected.astype(int))
            assert diff.max() <= 1 and (diff > 0).mean() < 0.01, (pose, diff.max(), (diff > 0).mean())
            assert (got["pixels"][..., 3] == 255).all()
            assert len(np.unique(got["pixels"][..., :3])) > 20  # an image, not a flat fill

        # dragging on the image turns the light and renders a new frame
        before = viewer.page.evaluate("() => [window.relightViewer.state.yaw, window.relightViewer.state.frames]")
        box = viewer.page.locator("#image").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        viewer.page.mouse.move(x, y)
        viewer.page.mouse.down()
        viewer.page.mouse.move(x + 60, y, steps=4)
        viewer.page.mouse.up()
        viewer.page.wait_for_function(f"() => window.relightViewer.state.frames > {before[1]}")
        viewer.page.wait_for_function("() => !document.querySelector('#stats').textContent.includes('NaN')")
        after = viewer.page.evaluate("() => window.relightViewer.state.yaw")
        assert after == pytest.approx(before[0] + 60 * 0.5)

        timing = viewer.benchmark(frames=10, warmup=2)
        assert 0 < timing["runMs"] <= timing["frameMs"] and timing["threads"] == 1
        stats = viewer.page.locator("#stats").text_content()
        assert "frames/s" in stats and "session.run" in stats
        assert viewer.page.evaluate("() => window.relightViewer.state.error") is None
        viewer.page.screenshot(path=str(tmp_path / "viewer.png"))
        assert all(url.startswith(viewer.url) for url in viewer.requests), viewer.requests
        assert not [m for m in viewer.console if m.startswith(("error", "pageerror"))], viewer.console
