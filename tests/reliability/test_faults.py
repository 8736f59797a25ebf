"""Faults: a full disk when an output is published (in-process, the atomic writer's publish
fails with ENOSPC), and real `kill -9` at a random moment of `fit-light`'s sequence mode and of
`reconstruct`, then the same command again: it completes, its outputs equal an uninterrupted
run's, and nothing half-written was ever visible under a final name. (`train` and `footage`
have their own kill tests in tests/inverse and tests/footage.)"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from relight.bench import reliability as rel
from relight.cli import main


@pytest.mark.parametrize("fault", [pytest.param(f, id=f"{f.command}: {f.name}") for f in rel.FAULTS])
def test_disk_full_gives_the_clear_error_and_keeps_the_previous_outputs(kit, fault):
    outcome = rel.run_fault(fault, kit, kit.root)
    assert outcome.injected, "the fault was never reached"
    assert outcome.survived, outcome


def test_disk_full_is_not_hidden_from_the_judge(kit, tmp_path):
    """The fault really fires: without the atomic writer's clean-up the temporary would stay."""
    out = tmp_path / "light.json"
    with rel.disk_full_after(1, tmp_path) as seen:
        assert main(["fit-light", str(kit.sky), "--levels", "1", "--out", str(out)]) == 2
    assert seen[0] == 1 and not out.exists() and not list(tmp_path.iterdir())


def _env():
    root = Path(__file__).resolve().parents[2]
    return {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
            "RELIGHT_THREADS": "1"}


def _kill_at_random(command: list[str], ready: str, window_s: float, seed: int, watch=None):
    """Start `relight COMMAND`, wait for the stderr line containing `ready`, then kill -9 it at a
    random moment of the next `window_s` seconds. `watch()` runs every few ms until the kill and
    checks what is visible. Returns True when the process was killed before it finished."""
    process = subprocess.Popen([sys.executable, "-m", "relight.cli", *command], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=_env(), start_new_session=True)
    seen = threading.Event()

    def read():
        for line in process.stderr:
            if ready in line:
                seen.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert seen.wait(120), "the command never got going"
        deadline = time.monotonic() + random.Random(seed).uniform(0.05, window_s)
        while time.monotonic() < deadline and process.poll() is None:
            if watch:
                watch()
            time.sleep(0.005)
        killed = process.poll() is None
        if killed:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(30)
        return killed
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(30)
        reader.join(5)


def _lobes(path: Path) -> list:
    """The fitted lobes of each frame of a lights.jsonl (what must equal bit for bit; the meta
    holds timings)."""
    return [{k: v for k, v in json.loads(line).items() if k != "meta"} for line in path.read_text().splitlines()]


def _sky_sequence(folder: Path, frames: int) -> Path:
    from relight.render.scene import demo_sky

    for k in range(frames):
        sky = demo_sky(32, sun_azimuth_deg=20.0 * k, sun_radiance=50.0, sun_radius_deg=6.0)
        rel.image_file(folder / f"{k:03d}.exr", sky)
    return folder


def test_fit_light_sequence_survives_kill_9(tmp_path):
    frames = _sky_sequence(tmp_path / "sky", 6)
    args = ["--levels", "3", "--peaks", "off"]
    assert main(["fit-light", str(frames), *args, "--out", str(tmp_path / "full.jsonl")]) == 0
    out = tmp_path / "killed" / "lights.jsonl"
    seed = int.from_bytes(os.urandom(2), "little")

    def final_name_complete_or_absent():
        if out.exists():  # published: it must be the whole sequence
            assert len(out.read_text().splitlines()) == 6

    killed = False
    for attempt in range(3):  # a loaded machine may finish before the moment drawn
        shutil.rmtree(out.parent, ignore_errors=True)
        killed = _kill_at_random(["fit-light", str(frames), *args, "--out", str(out)], "frame 0", 1.5,
                                 seed + attempt, final_name_complete_or_absent)
        if killed:
            break
    assert killed, "the sequence finished before every kill"
    assert not out.exists(), "a killed sequence was published under its final name"
    assert main(["fit-light", str(frames), *args, "--out", str(out)]) == 0
    assert _lobes(out) == _lobes(tmp_path / "full.jsonl"), f"seed {seed}"
    assert sorted(p.name for p in out.parent.iterdir()) == ["lights.jsonl"]


def _scene_files(scene: Path) -> dict[str, bytes]:
    """A scene folder's files, scene.json without its timings."""
    files = {}
    for path in sorted(p for p in scene.rglob("*") if p.is_file()):
        data = path.read_bytes()
        if path.name == "scene.json":
            info = json.loads(data)
            info = {k: v for k, v in info.items() if k not in ("time_s", "stage_times", "capture", "out")}
            data = json.dumps(info, sort_keys=True).encode()
        files[str(path.relative_to(scene))] = data
    return files


def test_reconstruct_survives_kill_9(kit, tmp_path):
    capture = kit.copy("capture", tmp_path / "capture")
    (capture / "mesh.ply").unlink()  # the visual hull path: mesh, cleaning, atlas, G-buffers
    args = ["--resolution", "48", "--faces", "3000", "--texture", "32", "--gbuffer-scale", "1"]
    start = time.perf_counter()
    assert main(["reconstruct", str(capture), "--out", str(tmp_path / "full"), *args]) == 0
    window = max(0.3, time.perf_counter() - start)
    out = tmp_path / "killed" / "scene"
    seed = int.from_bytes(os.urandom(2), "little")

    def never_half_visible():
        assert not out.exists() or (out / "scene.json").is_file(), "a scene folder without its scene.json"

    killed = False
    for attempt in range(3):
        shutil.rmtree(out.parent, ignore_errors=True)
        killed = _kill_at_random(["reconstruct", str(capture), "--out", str(out), *args], "[capture]", window,
                                 seed + attempt, never_half_visible)
        if killed:
            break
    assert killed, "reconstruct finished before every kill"
    assert not out.exists(), "a killed reconstruction was published under its final name"
    stale = [p.name for p in out.parent.iterdir()] if out.parent.exists() else []
    assert all(name.startswith(".") for name in stale), stale  # only hidden temporaries
    assert main(["reconstruct", str(capture), "--out", str(out), *args]) == 0
    assert _scene_files(out) == _scene_files(tmp_path / "full"), f"seed {seed}"
