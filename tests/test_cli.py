"""The command-line conventions of DESIGN.md: --version, --json, one-line errors with status 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from relight import __version__, cli
from relight.errors import UserError


def _relight(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "relight.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_version():
    out = _relight("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"relight {__version__}"


@pytest.mark.parametrize(
    "args", [("no-such-command",), ("bench", "no-such-bench"), ("bench", "sphere", "--batch", "x")]
)
def test_bad_arguments_give_one_line_and_status_2(args):
    out = _relight(*args)
    assert out.returncode == 2
    assert out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and "error" in out.stderr


def test_user_error_is_one_line_status_2_without_traceback(monkeypatch, capsys):
    def failing_run(args):
        raise UserError("scene.yaml: key 'lights' must be a list")

    monkeypatch.setattr("relight.demo.run", failing_run)
    assert cli.main(["demo"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip() == "relight demo: error: scene.yaml: key 'lights' must be a list"


def test_json_flag_prints_exactly_one_object(tmp_path):
    out = _relight("bench", "sphere", "--batch", "2000", "--repeats", "1", "--json", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)  # the whole of stdout is one JSON object
    names = [row["method"] for row in result["rows"]]
    assert names[0].startswith("naive") and len(names) == 3
    stable = [row for row in result["rows"] if "stable" in row["method"]]
    assert all(row["stiff_failures"] == 0 for row in stable)
    assert result["rows"][0]["stiff_failures"] > 0  # the naive formula does fail on the grid
    assert (tmp_path / "sphere.json").exists() and (tmp_path / "sphere.md").exists()
    assert json.loads((tmp_path / "sphere.json").read_text())["machine"]["cores"] >= 1


def test_demo_runs_and_writes_its_results(tmp_path):
    out = _relight("demo", "--out", str(tmp_path), "--size", "24", "--views", "4", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert set(result["relit_psnr"]) == {"low_sun", "overcast"}
    assert all(len(v) == 2 and all(p > 5 for p in v) for v in result["relit_psnr"].values())
    for name in ("report.md", "relit.png", "light.png", "run/views.png", "run/run.json", "capture/sparse/images.txt"):
        assert (tmp_path / name).exists(), name


def _seen_by_the_command(monkeypatch, argv, env=None):
    """(torch threads, OMP_NUM_THREADS, args.device) as the command's run() sees them."""
    import torch

    seen = {}

    def run(args):
        seen.update(threads=torch.get_num_threads(), omp=os.environ["OMP_NUM_THREADS"], device=args.device)

    monkeypatch.setattr("relight.render.cli.run", run)
    for key in ("RELIGHT_THREADS", "RELIGHT_DEVICE"):
        monkeypatch.delenv(key, raising=False)
    for key, value in (env or {}).items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("OMP_NUM_THREADS", "7")  # restored after the test, as torch's count below
    before = torch.get_num_threads()
    try:
        assert cli.main(argv) == 0
    finally:
        torch.set_num_threads(before)
    return seen["threads"], seen["omp"], seen["device"]


RENDER = ["render", "--mesh", "m.obj", "--cameras", "c", "--light", "l.hdr", "--out", "o"]


def test_threads_and_device_are_resolved_once_for_every_command(monkeypatch):
    assert _seen_by_the_command(monkeypatch, RENDER) == (1, "1", "auto")  # the defaults
    assert _seen_by_the_command(monkeypatch, ["--threads", "2", "--device", "cpu", *RENDER]) == (2, "2", "cpu")
    env = {"RELIGHT_THREADS": "2", "RELIGHT_DEVICE": "cpu"}
    assert _seen_by_the_command(monkeypatch, RENDER, env) == (2, "2", "cpu")
    # the flag beats the environment; a command's own --device beats the global one
    assert _seen_by_the_command(monkeypatch, ["--threads", "1", *RENDER, "--device", "cuda"], env) == (1, "1", "cuda")


@pytest.mark.parametrize("args, env", [(("--threads", "0"), {}), ((), {"RELIGHT_THREADS": "two"}),
                                       ((), {"RELIGHT_DEVICE": "tpu"})])
def test_bad_threads_or_device_is_one_line_and_status_2(args, env):
    out = subprocess.run([sys.executable, "-m", "relight.cli", *args, "fit-light", "x.hdr"], capture_output=True,
                         text=True, timeout=120, env={**os.environ, **env})
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1
    assert "RELIGHT_" in out.stderr or "--threads" in out.stderr
