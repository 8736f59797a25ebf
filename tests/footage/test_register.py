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


def test_predict_from_both_neighbours():
    """The start of a frame between two registered ones is their interpolation at its time
    (on a steady orbit: its own pose to the chord's sag), then the nearer one's pose."""
    truth, _ = _orbit_poses(9, step_deg=3.0)
    poses = [register.Pose(R, t, 30, 40) for R, t in truth]
    for k in (3, 4, 5):
        poses[k] = register.Pose(None, None, 4, 20, "4 inliers")
    starts = register.predict(poses, 4)
    assert len(starts) == 3
    assert register.rotation_error_deg(starts[0].R, truth[4][0]) < 1e-6
    centre = -starts[0].R.T @ starts[0].t
    assert np.linalg.norm(centre - (-truth[4][0].T @ truth[4][1])) < 0.02
    assert starts[1] is poses[2] or starts[1] is poses[6]
    # frame 3: nearer to 2 than to 6; beyond max_gap nothing is predicted
    assert register.predict(poses, 3)[1] is poses[2]
    assert register.predict(poses, 4, max_gap=1) == []


def _truth_poses(clip):
    return [register.Pose(c.R, c.t, 40, 50) for c in clip]


def _refs_and_renderer(root):
    from relight.geometry.rays import RayCaster
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run

    run = Run.load(root / "run")
    refs = register.build_references(run, 112)
    caster = RayCaster(run.scene.mesh.vertices, run.scene.mesh.faces)
    return refs, caster, lambda camera: render_run(run, [camera], [run.light], quality="draft")[0].images[0]


def test_a_pose_the_render_contradicts_falls_back_to_tracking(textured_clip):
    """References whose points are turned by 25° about the object's axis give RANSAC a
    consistent but wrong pose with many inliers; render-and-compare must reject it (before,
    a wrong pose with ≥ min_inliers inliers was kept when its check failed, and the previous
    frame's pose was never tried), and the previous frame's pose must give the right one."""
    from scipy.spatial.transform import Rotation

    from relight.footage import frames as fio

    root, clip = textured_clip
    refs, caster, render = _refs_and_renderer(root)
    turn = Rotation.from_rotvec([0.0, math.radians(25.0), 0.0]).as_matrix()
    turned = register.References(refs.centres @ turn.T, refs.descriptors, refs.points @ turn.T, refs.owner)
    images = dict(fio.open_source(root / "frames").frames())
    k = 3
    coarse = register.register_frame(images[k], clip[k].K, turned, None, min_inliers=15)
    assert coarse.ok and register.rotation_error_deg(coarse.R, clip[k].R) > 10, "the setup needs a wrong hypothesis"
    alone = register.register_frame(images[k], clip[k].K, turned, None, render=render, caster=caster)
    assert not alone.ok and "render-and-compare" in alone.reason
    tracked = register.register_frame(images[k], clip[k].K, turned, _truth_poses(clip)[k - 1], render=render,
                                      caster=caster)
    # one pixel is 0.36° at 112 px: the end-to-end test's bound for a single frame
    assert tracked.ok and register.rotation_error_deg(tracked.R, clip[k].R) < 2.0


def test_second_pass_registers_from_neighbours(textured_clip):
    """Frames missed by the first pass are registered from their neighbours' poses on both
    sides (a run of two, and the clip's last frame from one side); the noise frame is not."""
    from relight.footage import frames as fio

    root, clip = textured_clip
    _, caster, render = _refs_and_renderer(root)
    images = dict(fio.open_source(root / "frames").frames())
    poses = _truth_poses(clip)
    for k in (2, 3, 4, 7):
        poses[k] = register.Pose(None, None, 5, 30, "5 inliers (< 15)")
    asked = []

    def image_of(ks):
        asked.append(list(ks))
        return {k: images[k] for k in ks}

    tried = register.retry(poses, image_of, clip[0].K, render, caster)
    assert sorted(tried) == [2, 3, 4, 7]
    for k in (2, 3, 7):
        assert tried[k].ok and register.rotation_error_deg(tried[k].R, clip[k].R) < 2.0, (k, tried[k].reason)
    assert not tried[4].ok and tried[4].reason.startswith("5 inliers (< 15) (second pass")
    assert register.retry(poses, image_of, clip[0].K, render, caster, skip={2, 3, 4, 7}) == {}
