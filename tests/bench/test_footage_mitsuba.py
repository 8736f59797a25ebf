"""`relight bench footage --capture`'s pure parts (`bench.footage_mitsuba`): the clip's cameras
against the capture's, level scaling, the render cache, the noise estimate and the one-line
errors for bad input. Nothing here renders with Mitsuba or trains."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relight.bench import footage_mitsuba as fm


def test_clip_cameras_orbit_the_origin_off_the_capture_path():
    from relight.inverse.captures import DISTANCE, FOV_DEG, sphere_cameras

    frames, size = 61, (128, 96)
    clip = fm.clip_cameras(frames, size, 120.0, FOV_DEG)
    assert [c.name for c in clip] == [f"{k:05d}.png" for k in range(frames)]
    centres = np.stack([c.center for c in clip])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), fm.DISTANCE, rtol=1e-9)
    for c in clip:
        assert (c.width, c.height) == size
        # the origin projects to the image centre, in front of the camera
        x = c.K @ (c.R @ np.zeros(3) + c.t)
        assert x[2] > 0
        np.testing.assert_allclose(x[:2] / x[2], [size[0] / 2, size[1] / 2], atol=1e-9)
        # the field of view across the height is the one asked for
        assert math.degrees(2 * math.atan(0.5 * size[1] / c.K[1, 1])) == pytest.approx(FOV_DEG)
    # azimuth sweeps the arc in order, elevation stays in its band
    azimuth = np.degrees(np.unwrap(np.arctan2(centres[:, 0], centres[:, 2])))
    assert np.all(np.diff(azimuth) > 0)
    assert azimuth[-1] - azimuth[0] == pytest.approx(120.0)
    elevation = np.degrees(np.arcsin(centres[:, 1] / fm.DISTANCE))
    lo, hi = fm.ELEVATION[0] - fm.ELEVATION[1], fm.ELEVATION[0] + fm.ELEVATION[1]
    assert elevation.min() >= lo - 1e-9 and elevation.max() <= hi + 1e-9
    assert elevation.max() - elevation.min() > fm.ELEVATION[1]  # the path is not a flat circle
    # no clip camera stands where a capture camera stood: another distance, other directions
    capture = sphere_cameras(24, 128)
    gaps = np.linalg.norm(centres[:, None] - np.stack([c.center for c in capture])[None], axis=-1)
    assert gaps.min() >= abs(fm.DISTANCE - DISTANCE) - 1e-9 > 0
    assert fm.separation_deg(clip, capture) > 0.5


def test_separation_deg_is_the_smallest_angle_between_centres():
    from relight.geometry.synthetic import look_at

    def at(azimuth_deg, distance):
        a = math.radians(azimuth_deg)
        return look_at(distance * np.array([math.sin(a), 0.0, math.cos(a)]), width=8, height=8)

    a = [at(0.0, 2.0)]
    b = [at(d, 5.0) for d in (40.0, 25.0, -70.0)]
    assert fm.separation_deg(a, b) == pytest.approx(25.0)
    assert fm.separation_deg(b, b) == pytest.approx(0.0, abs=1e-5)


def test_level_scales_bring_every_level_to_the_first():
    rng = np.random.default_rng(0)
    levels = list(rng.uniform(0.01, 10.0, 5))
    scales = fm.level_scales(levels)
    np.testing.assert_allclose(np.array(levels) * scales, levels[0], rtol=1e-12)
    assert scales[0] == 1.0
    for bad in ([1.0, 0.0], [1.0, -2.0], [1.0, math.inf], [math.nan, 1.0]):
        with pytest.raises(ValueError):
            fm.level_scales(bad)


def test_noise_gain_matches_independent_noise():
    # two renders with variances σa², σb² ∝ 1/spp: the pair's MSE is σa² + σb²; the gain is
    # the ratio of that to σa², in dB — checked on simulated noise
    rng = np.random.default_rng(1)
    a_spp, b_spp = 256, 64
    a = rng.normal(0.0, 1.0 / math.sqrt(a_spp), 400_000)
    b = rng.normal(0.0, 1.0 / math.sqrt(b_spp), 400_000)
    measured = 10 * math.log10(np.mean((a - b) ** 2) / np.mean(a ** 2))
    assert fm.noise_gain_db(a_spp, b_spp) == pytest.approx(measured, abs=0.05)
    assert fm.noise_gain_db(100, 100) == pytest.approx(10 * math.log10(2))


def test_cache_key_follows_every_setting_and_not_their_order():
    settings = {"map": ["/x/a.hdr", 10, 5], "spp": 128, "frames": 60, "arc": 120.0, "size": [128, 128]}
    key = fm.cache_key(settings)
    assert fm.cache_key(dict(reversed(list(settings.items())))) == key
    changed = [{**settings, "spp": 256}, {**settings, "frames": 61}, {**settings, "arc": 121.0},
               {**settings, "size": [128, 96]}, {**settings, "map": ["/x/a.hdr", 10, 6]}]
    keys = {fm.cache_key(s) for s in changed}
    assert key not in keys and len(keys) == len(changed)


class _Scene:
    """Stands in for `captures.MitsubaScene`: an image that depends on the camera and seed."""

    def __init__(self):
        self.calls = 0
        self.spp = None

    def render(self, camera, spp, seed=0):
        self.calls += 1
        self.spp = spp + 4  # as multijitter rounds up
        return np.full((camera.height, camera.width, 3), seed % 997 + spp, np.float32)


def test_render_clip_is_read_back_from_its_cache(tmp_path):
    cameras = fm.clip_cameras(4, (6, 4), 90.0, 40.0)
    path = tmp_path / "renders" / "m_key.npz"
    scene = _Scene()
    first = fm.render_clip(scene, cameras, 8, 100, path, lambda text: None)
    assert scene.calls == len(cameras) + 1 and not first["cached"] and path.is_file()
    assert first["images"].shape == (4, 4, 6, 3) and first["spp"] == 12
    assert not np.array_equal(first["again"], first["images"][0])  # another seed
    other = _Scene()
    again = fm.render_clip(other, cameras, 8, 100, path, lambda text: None)
    assert other.calls == 0 and again["cached"]
    for k in ("images", "again"):
        np.testing.assert_array_equal(again[k], first[k])
    assert again["spp"] == first["spp"] and again["seconds"] == pytest.approx(first["seconds"])


def _bench(argv):
    from relight.cli import main

    return main(["bench", "footage", *argv])


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
    not_capture = tmp_path / "photos"
    not_capture.mkdir()
    assert _bench(["--capture", str(not_capture), "--work", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "photos" in err[0] and "not a capture" in err[0]

    # a capture-shaped folder (only what is checked before any work) and a run that is missing
    capture = tmp_path / "cap"
    (capture / "truth").mkdir(parents=True)
    (capture / "sparse").mkdir()
    (capture / "mesh.ply").write_text("")
    (capture / "truth" / "materials.safetensors").write_text("")
    (capture / "truth" / "truth.json").write_text('{"train_map": "a", "test_maps": ["b"], "alphas": [0.1]}')
    hdri = tmp_path / "hdri"
    hdri.mkdir()
    (hdri / "a.hdr").write_text("")
    common = ["--capture", str(capture), "--hdri", str(hdri), "--work", str(tmp_path / "w")]
    assert _bench([*common, "--run", str(tmp_path / "no_run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b.hdr" in err[0]  # the held-out map is missing first
    (hdri / "b.hdr").write_text("")
    assert _bench([*common, "--run", str(tmp_path / "no_run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_run" in err[0]
    assert _bench([*common, "--run", str(tmp_path / "no_run"), "--frames", "2"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()  # nothing was made


@pytest.mark.parametrize("relight_change, met", [(0.02, True), (0.04, False)])
def test_flicker_target_is_ratios_relight_change_against_the_inputs(relight_change, met):
    """The issue's flicker: the frame-to-frame change of output − input against the input's
    own change; `ratio`'s is judged, `replace`'s (whose output is the render) is not."""
    def row(mode, m, change):
        return {"mode": mode, "map": m, "psnr_h": {"mean": 30.0}, "flicker_input": 0.03,
                "flicker_output": 0.05, "flicker_relight": change}

    result = {"relit": [row("ratio", "a", 0.01), row("ratio", "b", relight_change), row("replace", "a", 0.09)],
              "registration": {"rate": 1.0, "rotation_error_deg": {"median": 0.1}},
              "reference": {"inverse_bench_psnr_h": None}}
    t = fm.targets(result)["ratio_flicker_not_above_input"]
    assert t["met"] is met and set(t["value"]) == {"a", "b"}
