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


def test_outliers_is_smooths_rule():
    """`outliers` names the frames `smooth` drops (one rule, factored out), worst first: the
    neighbours of a wrong pose are not dropped with it."""
    truth, Rotation = _orbit_poses(12)
    poses = [register.Pose(R, t, 30, 40) for R, t in truth]
    turned = Rotation.from_rotvec([0.0, math.radians(6.0), 0.0]).as_matrix() @ truth[5][0]
    poses[5] = register.Pose(turned, truth[5][1], 30, 40)
    assert register.outliers(poses) == [5]
    out = register.smooth(poses, sigma=0)
    assert [k for k, p in enumerate(out) if not p.ok] == [5] and out[5].reason == register.OUTLIER


def test_recheck_keeps_only_confirmed_poses_that_agree(monkeypatch):
    """The third pass tries an outlier from its neighbours' poses; a pose the render confirms
    but that still disagrees with the neighbours is not kept (nor is an unconfirmed one)."""
    from scipy.spatial.transform import Rotation

    truth, _ = _orbit_poses(12)
    poses = [register.Pose(R, t, 30, 40) for R, t in truth]
    wrong = Rotation.from_rotvec([0.0, math.radians(8.0), 0.0]).as_matrix() @ truth[5][0]
    poses[5] = register.Pose(wrong, truth[5][1], 30, 40)
    starts_seen = []

    def confirms(answer):
        def fake(image, K, starts, render, caster, *args, **kwargs):
            starts_seen.append(starts[0])
            return answer(starts[0])
        return fake

    image_of = lambda ks: {k: None for k in ks}  # noqa: E731
    # the render confirms the neighbours' interpolation: kept, close to the truth
    monkeypatch.setattr(register, "refine", confirms(lambda s: register.Pose(s.R, s.t, 30, 40)))
    tried = register.recheck(poses, image_of, np.eye(3), None, None)
    assert list(tried) == [5] and tried[5].ok
    assert register.rotation_error_deg(tried[5].R, truth[5][0]) < 0.1
    assert register.rotation_error_deg(starts_seen[0].R, truth[5][0]) < 0.1  # the interpolation first
    # the render "confirms" the wrong pose again from every start: not kept, not registered
    monkeypatch.setattr(register, "refine", confirms(lambda s: register.Pose(wrong, truth[5][1], 30, 40)))
    tried = register.recheck(poses, image_of, np.eye(3), None, None)
    assert not tried[5].ok and tried[5].reason.startswith(register.OUTLIER) and "still disagrees" in tried[5].reason
    # the render confirms nothing
    monkeypatch.setattr(register, "refine", confirms(lambda s: register.Pose(None, None, 0, 9, "9 matches (< 15)")))
    tried = register.recheck(poses, image_of, np.eye(3), None, None)
    assert not tried[5].ok and "9 matches" in tried[5].reason
    assert register.recheck(poses, image_of, np.eye(3), None, None, skip={5}) == {}


def test_recheck_recovers_an_outlier_by_render_and_compare(textured_clip):
    """Real render-and-compare: frame 3's first-pass pose is 6° off (an outlier), the noise
    frame 4 has a wrong pose too; the third pass registers frame 3 from its neighbours' poses
    and leaves frame 4 unregistered; smoothing then keeps frame 3."""
    from scipy.spatial.transform import Rotation

    from relight.footage import frames as fio

    root, clip = textured_clip
    _, caster, render = _refs_and_renderer(root)
    images = dict(fio.open_source(root / "frames").frames())
    poses = _truth_poses(clip)
    for k, deg in ((3, 6.0), (4, -9.0)):
        R = Rotation.from_rotvec([0.0, math.radians(deg), 0.0]).as_matrix() @ clip[k].R
        poses[k] = register.Pose(R, clip[k].t, 20, 30)
    assert register.outliers(poses) == [3, 4]
    tried = register.recheck(poses, lambda ks: {k: images[k] for k in ks}, clip[0].K, render, caster)
    assert sorted(tried) == [3, 4]
    assert tried[3].ok and register.rotation_error_deg(tried[3].R, clip[3].R) < 2.0, tried[3].reason
    assert not tried[4].ok and tried[4].reason.startswith(register.OUTLIER + " (rechecked")
    poses[3], poses[4] = tried[3], tried[4]
    assert register.smooth(poses, 1.0)[3].ok


def test_register_all_resumes_without_redoing_passes(tmp_path, monkeypatch):
    """poses.jsonl marks the second (`retried`) and third (`rechecked`) passes' frames: a
    job resumed after them tries nothing again; one cut after the second runs only the third
    (before, a job whose frames were all registered returned at once, outliers and all); a
    frame the third pass rejected stays unregistered when resumed."""
    import types

    import trimesh

    from relight.footage import pipeline

    truth, _ = _orbit_poses(10)
    poses = [register.Pose(R, t, 30, 40) for R, t in truth]
    poses[2] = register.Pose(None, None, 5, 12, "12 matches (< 15)")
    from scipy.spatial.transform import Rotation

    poses[6] = register.Pose(Rotation.from_rotvec([0.0, 0.2, 0.0]).as_matrix() @ truth[6][0], truth[6][1], 30, 40)
    work = tmp_path / "work"
    work.mkdir()
    (work / "poses.jsonl").write_text("".join(json.dumps({"frame": k, **p.to_dict()}) + "\n"
                                              for k, p in enumerate(poses)))
    np.savez(work / "references.npz", centres=np.zeros((1, 3)), descriptors=np.zeros((0, 128), np.float32),
             points=np.zeros((0, 3)), owner=np.zeros(0, np.int64))
    box = trimesh.creation.box()
    camera = types.SimpleNamespace(width=64, height=64, K=np.diag([60.0, 60.0, 1.0]))
    run = types.SimpleNamespace(scene=types.SimpleNamespace(mesh=box, cameras=[camera]), light=None)
    source = types.SimpleNamespace(names=[f"{k:05d}" for k in range(10)], size=(64, 64),
                                   frames=lambda only=None: ((k, np.zeros((64, 64, 3), np.float32)) for k in range(10)
                                                             if only is None or k in only))
    job = pipeline.Job("run", "in", "light", "out", progress=False)
    calls = []
    accept = {"on": True}

    def fake_refine(image, K, starts, render, caster, *args, **kwargs):
        calls.append(starts[0])
        if accept["on"]:
            return register.Pose(starts[0].R, starts[0].t, 30, 40)
        return register.Pose(None, None, 0, 9, "9 matches (< 15)")

    monkeypatch.setattr(register, "refine", fake_refine)
    out = pipeline.register_all(run, source, work, job)
    assert len(calls) == 2 and out[2].ok and out[6].ok
    assert register.rotation_error_deg(out[6].R, truth[6][0]) < 0.1
    lines = [json.loads(t) for t in (work / "poses.jsonl").read_text().splitlines()]
    assert [k for k, d in enumerate(lines) if d.get("retried")] == [2]
    assert [k for k, d in enumerate(lines) if d.get("rechecked")] == [6]
    calls.clear()
    again = pipeline.register_all(run, source, work, job)
    assert calls == [] and all(np.allclose(a.R, b.R) for a, b in zip(out, again))
    # cut after the second pass: only the third runs, and it rejects frame 6
    lines[6] = {"frame": 6, **register.Pose(poses[6].R, poses[6].t, 30, 40).to_dict()}
    (work / "poses.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    accept["on"] = False
    out = pipeline.register_all(run, source, work, job)
    assert len(calls) >= 1 and out[2].ok and not out[6].ok and "rechecked" in out[6].reason
    calls.clear()
    out = pipeline.register_all(run, source, work, job)
    assert calls == [] and not out[6].ok
