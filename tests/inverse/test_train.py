"""`relight train` and `relight relight` end to end on the tiny synthetic capture: the run
directory, recovery with a known light, resume after kill -9, stiff settings, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from relight.cli import main

FAST = ["light.levels=2", "data.texture_resolution=32", "material.alphas=[0.3]", "light.peaks=0"]


def _train(capture, out, *overrides, extra=()):
    return main(["train", str(capture), "--out", str(out), *extra, "--set", *FAST, *overrides])


def _albedo_psnr(run_dir: Path, truth) -> float:
    """Image-space albedo PSNR over the training views (per-channel scale-aligned)."""
    from relight.geometry import gbuffer
    from relight.inverse.rundir import Run

    run = Run.load(run_dir)
    a, b = [], []
    for g in gbuffer.cast(run.scene.mesh, run.scene.cameras):
        a.append(run.materials.albedo.reshape(-1, 3)[g.texel[g.hit]])
        b.append(truth.albedo.reshape(-1, 3)[g.texel[g.hit]])
    a, b = np.concatenate(a), np.concatenate(b)
    scale = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-30)
    return float(10 * np.log10(1.0 / np.mean((np.clip(a * scale, 0, 1) - b) ** 2)))


def test_train_writes_the_run_directory(tiny_capture, tmp_path, capsys):
    capture, truth, _, _ = tiny_capture
    out = tmp_path / "run"
    assert _train(capture, out, "iterations=3", "refine.steps=10", extra=["--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["train_psnr"] > 30.0  # the model is exact here: the fit must reproduce the images
    for name in ("config.yaml", "run.json", "metrics.jsonl", "light/light.json", "light/env.exr", "report.md", "mesh.glb",
                 "materials/materials.safetensors", "materials/albedo.png", "materials/roughness.exr",
                 "scene/mesh.ply", "scene/sparse/images.txt", "views.png", "metrics.png"):
        assert (out / name).is_file(), name
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records][:3] == [1, 2, 3] and records[-1]["step"] == 13
    assert all({"time_s", "loss", "data", "train_psnr"} <= set(r) for r in records)
    assert "visibility: left out" in " ".join(summary["notes"])  # a convex pebble occludes nothing


def test_memory_check_leaves_out_the_visibility_of_an_unoccluded_mesh(tiny_capture, tmp_path, monkeypatch):
    """The convex pebble needs no visibility table: the memory check before the big allocations
    must not charge for one (it refused runs that fit), yet still counts the transfer."""
    from relight import memory

    seen = []
    check = memory.check_fits
    monkeypatch.setattr(memory, "check_fits", lambda estimate, *a, **k: (seen.append(estimate), check(estimate, *a, **k)))
    capture, _, _, _ = tiny_capture
    assert _train(capture, tmp_path / "run", "iterations=1", "refine.steps=0") == 0
    parts = {p.name: p.bytes for p in seen[0].parts}
    assert seen[0].what == "train" and parts["visibility"] == 0 and parts["transfer"] > 0
    assert _train(capture, tmp_path / "run_vis", "iterations=1", "refine.steps=0", "visibility=rays") == 0
    parts = {p.name: p.bytes for p in seen[-1].parts}
    assert parts["visibility"] > 0  # asked for: the table is built and counted


def test_known_light_recovers_albedo(tiny_capture, tmp_path):
    """With the true light fixed (the oracle's light), the materials step recovers the albedo."""
    capture, truth, _, _ = tiny_capture
    out = tmp_path / "oracle"
    assert _train(capture, out, "iterations=2", "refine.steps=0", f"light.fixed={capture / 'truth_light.json'}") == 0
    assert _albedo_psnr(out, truth) > 28.0


def test_robust_weights_resist_pixels_the_model_cannot_explain(tiny_capture, tmp_path):
    """A few object pixels per view far off the model (bright specks, as a pixel that mixes two
    albedos or surfaces is for a model that shades its centre): least squares lets them bias
    their texels, the Cauchy reweighting (data.robust) must not. Material priors off: the
    pebble's texels are seen by a few pixels each, and the test is of the data term alone."""
    import shutil

    from relight.lighting import envmap

    capture, truth, _, _ = tiny_capture
    spoilt = tmp_path / "spoilt"
    shutil.copytree(capture, spoilt)
    rng = np.random.default_rng(0)
    for path in sorted((spoilt / "images").glob("*.exr")):
        image = envmap.read_image(path)
        on = np.flatnonzero(image.sum(-1).reshape(-1) > 0)
        pick = rng.choice(on, size=len(on) // 30, replace=False)
        image.reshape(-1, 3)[pick] *= 4.0
        envmap.write(path, image)
    light = f"light.fixed={capture / 'truth_light.json'}"
    priors_off = ("material.prior_albedo=0", "material.prior_weights=0")
    scores = {}
    for robust in (0.0, 1.0):
        out = tmp_path / f"robust_{robust}"
        assert _train(spoilt, out, "iterations=4", "refine.steps=0", light, f"data.robust={robust}", *priors_off) == 0
        scores[robust] = _albedo_psnr(out, truth)
    assert scores[1.0] > scores[0.0] + 3.0, scores


def test_relight_cli_renders_the_run(tiny_capture, tmp_path):
    capture, _, _, _ = tiny_capture
    out = tmp_path / "run"
    assert _train(capture, out, "iterations=2", "refine.steps=0") == 0
    relit = tmp_path / "relit"
    code = main(["relight", str(out), "--light", str(out / "light/light.json"), "--light", str(capture / "truth_light.json"),
                 "--cameras", str(capture / "sparse"), "--out", str(relit), "--aov", "albedo,normal"])
    assert code == 0
    from relight.lighting import envmap

    image = envmap.read_image(relit / "light" / "v00.exr")
    training = envmap.read_image(capture / "images" / "v00.exr")
    mask = training.sum(-1) > 0
    # under its own recovered light the run reproduces its training view
    assert np.abs(image[mask] - training[mask]).mean() < 0.1 * training[mask].mean()
    assert (relit / "truth_light" / "v07.exr").is_file() and (relit / "albedo" / "v00.exr").is_file()


def test_split_views_holds_out_stems_and_every_kth_view():
    from relight.errors import UserError
    from relight.inverse.synthetic import orbit_cameras
    from relight.inverse.train import DataConfig, split_views

    cameras = orbit_cameras(8, 16, prefix="v")[::-1]  # v07 … v00: every k-th counts in name order
    train, held = split_views(cameras, DataConfig(hold_out_every=4, hold_out=("v05",)))
    assert [c.name[:3] for c in held] == ["v05", "v04", "v00"]  # the given order kept
    assert [c.name[:3] for c in train] == ["v07", "v06", "v03", "v02", "v01"]
    assert split_views(cameras, DataConfig()) == (cameras, [])
    with pytest.raises(UserError, match=r"data\.hold_out: no camera for image 'v9'"):
        split_views(cameras, DataConfig(hold_out=("v9",)))
    with pytest.raises(UserError, match="none is left to train on"):
        split_views(cameras[:2], DataConfig(hold_out=("v07", "v06")))


def test_held_out_views_stay_out_of_training_and_are_recorded(tiny_capture, tmp_path, capsys):
    from relight import config as cfg
    from relight.geometry.cameras import read_colmap
    from relight.inverse.train import TrainConfig

    capture, _, _, _ = tiny_capture
    out = tmp_path / "run"
    assert _train(capture, out, "iterations=1", "refine.steps=0", "data.hold_out_every=4", "data.image_scale=0.5",
                  'data.hold_out=["v03"]', extra=["--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    held = ["v00.png", "v03.png", "v04.png"]
    assert summary["views"] == 5 and summary["held_out"] == held
    assert json.loads((out / "run.json").read_text())["held_out"] == held
    assert sorted(c.name for c in read_colmap(out / "held_out" / "sparse")) == held
    trained = read_colmap(out / "scene" / "sparse")
    assert not {c.name for c in trained} & set(held) and len(trained) == 5
    assert {(c.width, c.height) for c in read_colmap(out / "held_out" / "sparse")} == {(20, 20)}  # training scale
    saved = cfg.load(TrainConfig, out / "config.yaml")
    assert saved.data.hold_out == ("v03",) and saved.data.hold_out_every == 4


@pytest.mark.parametrize("override, message", [
    ('data.hold_out=["v99"]', "data.hold_out: no camera for image 'v99'"),
    ("data.hold_out_every=1", "data.hold_out_every: must be 0 (none) or ≥ 2"),
    ('data.hold_out=["images/v01.exr"]', "data.hold_out: expected image stems"),
    ("data.hold_out=[1]", "data.hold_out[0]: expected a string"),
    ("data.weight_eps=0", "data.weight_eps: must lie in (0, 1e6]"),
])
def test_bad_data_keys_are_one_line_exit_2(tiny_capture, tmp_path, capsys, override, message):
    capture, _, _, _ = tiny_capture
    assert _train(capture, tmp_path / "run", "iterations=1", override) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "run" / "run.json").exists()


@pytest.mark.parametrize("overrides", [
    ["material.prior_albedo=0", "material.prior_weights=0", "light.ridge=0", "light.chroma=0"],
    ["material.prior_albedo=1e6", "material.prior_weights=1e6", "light.ridge=1e6", "light.chroma=1e6"],
    ["refine.lr=10"], ["refine.lr=1e-6"], ["material.alphas=[0.001,1.0]"], ["data.robust=1e-6"], ["data.robust=1e6"],
])
def test_stiff_settings_stay_finite(tiny_capture, tmp_path, overrides, capsys):
    capture, _, _, _ = tiny_capture
    assert _train(capture, tmp_path / "run", "iterations=2", "refine.steps=6", *overrides, extra=["--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert np.isfinite(summary["loss"]) and np.isfinite(summary["train_psnr"])


def test_black_images_train_without_nan(tiny_capture, tmp_path, capsys):
    import shutil

    from relight.lighting import envmap

    capture, _, _, _ = tiny_capture
    black = tmp_path / "black"
    shutil.copytree(capture, black)
    for path in (black / "images").glob("*.exr"):
        envmap.write(path, np.zeros_like(envmap.read_image(path)))
    assert _train(black, tmp_path / "run", "iterations=2", "refine.steps=5", extra=["--json"]) == 0
    assert np.isfinite(json.loads(capsys.readouterr().out)["loss"])


def test_resume_after_kill_matches_uninterrupted(tiny_capture, tmp_path):
    capture, _, _, _ = tiny_capture
    args = ["iterations=3", "refine.steps=40", "checkpoint_every=2"]
    full = tmp_path / "full"
    assert _train(capture, full, *args) == 0
    final = json.loads((full / "run.json").read_text())["loss"]
    killed = tmp_path / "killed"
    command = [sys.executable, "-m", "relight.cli", "train", str(capture), "--out", str(killed), "--set", *FAST, *args]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:
        steps = sorted((killed / "checkpoints").glob("step_*.safetensors")) if (killed / "checkpoints").is_dir() else []
        if steps and int(steps[-1].stem.split("_")[1]) >= 6:
            break
        time.sleep(0.05)
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    assert not (killed / "run.json").is_file(), "the run finished before it could be killed"
    assert _train(capture, killed, *args, extra=["--resume"]) == 0
    resumed = json.loads((killed / "run.json").read_text())["loss"]
    assert abs(resumed - final) <= 1e-3 * abs(final)
    steps = [json.loads(line)["step"] for line in (killed / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # no step logged twice


def test_bad_input_is_one_line_exit_2(tiny_capture, tmp_path, capsys):
    capture, _, _, _ = tiny_capture
    assert main(["train", str(tmp_path / "missing"), "--out", str(tmp_path / "a")]) == 2
    assert "no such capture folder" in capsys.readouterr().err
    assert _train(capture, tmp_path / "b", "light.levelz=3") == 2
    assert "light.levelz: unknown config key" in capsys.readouterr().err
    assert _train(capture, tmp_path / "c", "refine.lr=-1") == 2
    assert "refine.lr" in capsys.readouterr().err
    existing = tmp_path / "d"
    existing.mkdir()
    (existing / "keep.txt").write_text("x")
    assert _train(capture, existing) == 2
    assert "--resume" in capsys.readouterr().err and (existing / "keep.txt").is_file()
    assert main(["relight", str(tmp_path / "nope"), "--light", "x.hdr", "--cameras", str(capture / "sparse"),
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "no such run directory" in err and err.count("\n") == 1


@pytest.mark.slow
def test_refinement_continues_a_finished_alternation(tiny_capture, tmp_path):
    """What `bench inverse` does for "ours + refinement": a run trained without refinement,
    copied, given a config with refinement steps and resumed, runs only the refinement — and
    ends where one uninterrupted run with that config ends."""
    from relight import config as cfg
    from relight.bench.inverse import _copy_run
    from relight.inverse.train import TrainConfig, train

    capture, *_ = tiny_capture
    base = ["iterations=2", "checkpoint_every=1"]
    train(capture, tmp_path / "ours", cfg.load(TrainConfig, None, base + ["refine.steps=0"]))
    _copy_run(tmp_path / "ours", tmp_path / "refined")
    config = cfg.load(TrainConfig, None, base + ["refine.steps=5"])
    cfg.save(config, tmp_path / "refined" / "config.yaml")
    continued = train(capture, tmp_path / "refined", config, resume=True)
    whole = train(capture, tmp_path / "whole", config)
    assert continued["steps"] == whole["steps"] == 7
    assert continued["loss"] == pytest.approx(whole["loss"], rel=1e-3)


def test_a_job_that_will_not_fit_stops_before_allocating(tiny_capture, tmp_path, capsys, monkeypatch):
    """train estimates its memory after reading the views (relight.memory) and stops with the
    knob to turn, leaving no run directory behind."""
    monkeypatch.setenv("RELIGHT_MEMORY_LIMIT", "1M")
    capture, *_ = tiny_capture
    assert _train(capture, tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert "train: needs about" in err and "lower" in err
    assert not (tmp_path / "run").exists()
