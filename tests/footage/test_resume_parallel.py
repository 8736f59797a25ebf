"""Resuming after `kill -9`, and local processes / Ray workers, give the uninterrupted
single-process output exactly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _command(f, out, *extra):
    return [sys.executable, "-m", "relight.cli", "footage", str(f.run), "--input", str(f.frames), "--light",
            str(f.new_light), "--out", str(out), "--cameras", str(f.cameras), "--json", *map(str, extra)]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _in_process(f, out, *extra):
    from relight.cli import main

    assert main(_command(f, out, *extra)[3:]) == 0


@pytest.fixture(scope="module")
def reference(tiny_footage, tmp_path_factory):
    """The uninterrupted single-process outputs: frames and an MP4."""
    out = tmp_path_factory.mktemp("reference")
    for name in ("frames", "clip.mp4"):
        _in_process(tiny_footage, out / name)
    return out


def test_kill_and_resume(tiny_footage, reference, tmp_path):
    """A real SIGKILL between frames; the resumed MP4 is byte-identical to an uninterrupted one."""
    name = "clip.mp4"
    out = tmp_path / name
    work = tmp_path / f".{name}.work" / "frames"
    process = subprocess.Popen(_command(tiny_footage, out), env=_env(), stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        # finished frames only: an atomic write's hidden temporary (.NNNNN.xyz.npz) also matches *.npz
        if work.is_dir() and len([p for p in work.glob("*.npz") if p.stem.isdigit()]) >= 2:
            break
        time.sleep(0.01)
    assert process.poll() is None, "the job ended before it could be killed"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    done_before = len([p for p in work.glob("*.npz") if p.stem.isdigit()])
    assert 2 <= done_before < 6 and not out.exists()
    (work / ".00005.k1ll3d.npz").write_bytes(b"half a frame")  # what a kill inside a write leaves
    resumed = subprocess.run(_command(tiny_footage, out), env=_env(), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    summary = json.loads(resumed.stdout)
    assert summary["resumed_frames"] >= done_before and summary["relit_this_run"] == 6 - summary["resumed_frames"]
    assert out.read_bytes() == (reference / name).read_bytes()


def test_local_workers_match(tiny_footage, reference, tmp_path, capsys):
    out = tmp_path / "frames"
    _in_process(tiny_footage, out, "--workers", 2)
    assert json.loads(capsys.readouterr().out)["workers"] == 2
    assert _files(out) == _files(reference / "frames")


@pytest.mark.slow  # a Ray cluster starts in ~10 s and its 2 workers import torch: ~25 s on 2 cores
def test_ray_workers_match(tiny_footage, reference, tmp_path):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'relight[ray]'); not installed")
    out = tmp_path / "frames"
    done = subprocess.run(_command(tiny_footage, out, "--ray", "auto", "--workers", 2), env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["ray"] == "auto"
    assert _files(out) == _files(reference / "frames")
