"""The command-line conventions of DESIGN.md: --version, --json, one-line errors with status 2."""

from __future__ import annotations

import json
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
