"""Registration without --cameras (pycolmap against renders of the run) and pose smoothing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from relight.footage import register


def _orbit_poses(n, step_deg=4.0, distance=3.3):
    from scipy.spatial.transform import Rotation

    out = []
    for i in range(n):
        az = math.radians(step_deg * i)
        c = distance * np.array([math.sin(az), 0.2, math.cos(az)])
        f = -c / np.linalg.norm(c)
        r = np.cross(f, [0, 1, 0])
        r /= np.linalg.norm(r)
        R = np.stack([r, np.cross(f, r), f])
        out.append((R, -R @ c))
    return out, Rotation


def test_smooth_drops_outlier_and_reduces_noise():
    truth, Rotation = _orbit_poses(20)
    rng = np.random.default_rng(0)
    noisy = []
    for k, (R, t) in enumerate(truth):
        dR = Rotation.from_rotvec(rng.normal(scale=math.radians(0.3), size=3)).as_matrix()
        Rn = dR @ R
        c = -R.T @ t + rng.normal(scale=0.01, size=3)
        noisy.append(register.Pose(Rn, -Rn @ c, 50, 80))
    R5 = Rotation.from_rotvec([0.0, math.radians(20.0), 0.0]).as_matrix() @ truth[9][0]
    noisy[9] = register.Pose(R5, truth[9][1], 20, 40)  # RANSAC accepted a wrong pose
    noisy[14] = register.Pose(None, None, 3, 10, "3 inliers")
    out = register.smooth(noisy, sigma=1.5)
    assert not out[9].ok and "neighbours" in out[9].reason and not out[14].ok
    kept = [k for k in range(20) if out[k].ok]
    assert len(kept) == 18
    before = [register.rotation_error_deg(noisy[k].R, truth[k][0]) for k in kept]
    after = [register.rotation_error_deg(out[k].R, truth[k][0]) for k in kept]
    assert np.mean(after) < 0.7 * np.mean(before)
    # steady motion is not biased at the ends of the clip (a local linear fit, not an average)
    assert after[0] < 0.4 and after[-1] < 0.4
    # σ = 0: outliers dropped, the rest untouched
    raw = register.smooth(noisy, sigma=0)
    assert not raw[9].ok and np.array_equal(raw[3].R, noisy[3].R)


@pytest.fixture(scope="module")
def textured_clip(tmp_path_factory):
    """A run with a busy texture (200 patches on a 64² atlas) and 8 frames of 112² on a 40° arc,
    frame 4 replaced by noise (nothing of the object: it must not register)."""
    import trimesh

    from relight.footage import frames as fio
    from relight.geometry import atlas
    from relight.geometry.cameras import Camera
    from relight.inverse import rundir, synthetic
    from relight.lighting import fit
    from relight.render.scene import demo_sky

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("register")
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = atlas.parametrize(mesh, 64)
    materials = synthetic.procedural_materials(am, seed=3, patches=200, alphas=(0.3,), variation=0.4)
    old = fit.fit(torch.from_numpy(demo_sky(32, sun_radiance=3.0, sun_radius_deg=8.0)), levels=2, peaks="off")
    new = fit.fit(torch.from_numpy(demo_sky(32, sun_elevation_deg=60.0, sun_azimuth_deg=-100.0)), levels=2,
                  peaks="off")
    rundir.write_run(root / "run", am, synthetic.orbit_cameras(12, 64, prefix="v", elevations=(25.0, -15.0)),
                     old, materials)
    fit.save(root / "new.json", new)
    size = 112
    focal = 0.5 * size / math.tan(math.radians(20.0))
    K = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    clip = []
    for i in range(8):
        az, el = math.radians(20.0 + 5.0 * i), math.radians(10.0 + 3.0 * math.sin(i))
        c = 3.3 * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        f = -c / np.linalg.norm(c)
        r = np.cross(f, [0, 1, 0])
        r /= np.linalg.norm(r)
        R = np.stack([r, np.cross(f, r), f])
        clip.append(Camera(f"{i:05d}.png", size, size, K, R, -R @ c))
    views = synthetic.render_views(am, materials, old, clip, "draft")
    rng = np.random.default_rng(0)
    for k, (image, _) in enumerate(views):
        pixels = fio.srgb_encode(0.7 * image)
        if k == 4:
            pixels = rng.integers(0, 256, pixels.shape, dtype=np.uint8)
        fio.write_frame(root / "frames" / f"{k:05d}.png", pixels)
    return root, clip


@pytest.mark.slow  # ~25 s of rendering and ~25 s of registration and relighting on 2 cores
def test_registration_end_to_end(textured_clip, tmp_path, capsys):
    import cv2

    from relight.cli import main

    root, clip = textured_clip
    out = tmp_path / "out"
    assert main(["footage", str(root / "run"), "--input", str(root / "frames"), "--light", str(root / "new.json"),
                 "--out", str(out), "--quality", "draft", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["poses"] == "pycolmap"
    assert [p["frame"] for p in summary["passed_through"]] == [4]
    assert summary["frames_relit"] == 7
    errors = [register.rotation_error_deg(np.array(d["R"]), clip[d["frame"]].R)
              for d in summary["poses_detail"] if "R" in d]
    centres = [np.linalg.norm(-np.array(d["R"]).T @ np.array(d["t"]) - clip[d["frame"]].center)
               for d in summary["poses_detail"] if "R" in d]
    # one pixel is 0.36° at 112 px (the benchmark measures larger frames against the 0.5° target)
    assert len(errors) == 7 and np.median(errors) < 1.0 and max(errors) < 2.0, errors
    assert max(centres) < 0.1, centres
    noise = cv2.imread(str(root / "frames" / "00004.png"))
    assert np.array_equal(cv2.imread(str(out / "00004.png")), noise)


def test_frames_that_do_not_register_pass_through(tiny_footage, tmp_path, capsys):
    """The tiny pebble (6 patches, 48² frames) has too little texture to register: every frame
    must come out unchanged and be reported, none relit with a wrong pose."""
    from relight.cli import main

    f = tiny_footage
    out = tmp_path / "out"
    assert main(["footage", str(f.run), "--input", str(f.frames), "--light", str(f.new_light), "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["poses"] == "pycolmap" and summary["frames_passed_through"] == summary["frames"] - summary["frames_relit"]
    import cv2

    for p in summary["passed_through"]:
        assert p["reason"]
        name = f"{p['name']}.png"
        assert np.array_equal(cv2.imread(str(out / name)), cv2.imread(str(f.frames / name)))
    assert summary["frames_passed_through"] == summary["frames"] == 6 and summary["registered"] == 0
