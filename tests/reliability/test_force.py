"""`--force` writes over an existing output, and `fit-light --resume` extends a sequence; the
refusals without them are cases of the bad-input corpus (`EXISTING_OUT`)."""

from __future__ import annotations

import json
import shutil

import pytest

from relight.bench import reliability as rel


def _ok(argv, cwd):
    status, lines, crash, _ = rel.run_cli(argv, cwd)
    assert crash is None and status == 0, (argv, lines, crash)


def _refused(argv, cwd, name):
    status, lines, crash, _ = rel.run_cli(argv, cwd)
    assert crash is None and status == 2 and len(lines) == 1 and name in lines[0] and "--force" in lines[0], lines


def test_fit_light_force_writes_over_the_light_and_the_preview(kit, tmp_path):
    out, preview = tmp_path / "light.json", tmp_path / "p.exr"
    out.write_text("mine\n")
    preview.write_text("mine\n")
    argv = ["fit-light", str(kit.sky), "--levels", "1", "--out", str(out), "--preview", str(preview)]
    _refused(argv, tmp_path, "light.json")
    out.unlink()
    _refused(argv, tmp_path, "p.exr")  # the preview is an output too: checked before any work
    assert not out.exists()
    _ok([*argv, "--force"], tmp_path)
    assert len(json.loads(out.read_text())["lobes"]) >= 12  # level 0, and peaks where the sky has one
    assert preview.read_bytes()[:4] == b"v/1\x01"  # an OpenEXR file, not the old text


def test_an_empty_output_folder_is_taken(kit, tmp_path):
    (tmp_path / "out").mkdir()
    _ok(["relight", str(kit.run), "--light", str(kit.light), "--cameras", str(kit.cameras), "--out",
         str(tmp_path / "out"), "--quality", "draft"], tmp_path)
    assert any((tmp_path / "out").glob("*.exr"))


def test_relight_force_writes_over_its_images_and_leaves_other_files(kit, tmp_path):
    argv = ["relight", str(kit.run), "--light", str(kit.light), "--cameras", str(kit.cameras), "--out",
            str(tmp_path / "out"), "--quality", "draft"]
    _ok(argv, tmp_path)
    images = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out").glob("*.exr")}
    (tmp_path / "out" / "keep.txt").write_text("mine\n")
    _refused(argv, tmp_path, "out")
    _ok([*argv, "--force"], tmp_path)
    assert (tmp_path / "out" / "keep.txt").read_text() == "mine\n"
    again = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out").glob("*.exr")}
    assert again.keys() == images.keys() and all(again[k] != images[k] for k in images)


@pytest.mark.parametrize("mode", ["resume", "force"])
def test_fit_light_sequence_resume_fits_only_new_frames_and_force_fits_all(kit, tmp_path, mode):
    frames = tmp_path / "frames"
    shutil.copytree(kit.sequence, frames)
    out = tmp_path / "lights.jsonl"
    argv = ["fit-light", str(frames), "--levels", "1", "--out", str(out)]
    _ok(argv, tmp_path)
    first = out.read_text().splitlines()
    assert len(first) == len(list(frames.iterdir()))
    shutil.copy(frames / sorted(p.name for p in frames.iterdir())[-1], frames / "999.exr")  # the folder grew
    _refused(argv, tmp_path, "lights.jsonl")
    status, lines, crash, _ = rel.run_cli([*argv, "--json", f"--{mode}"], tmp_path)
    assert status == 0 and crash is None, lines
    summary = json.loads(lines[-1])
    lines_now = out.read_text().splitlines()
    assert len(lines_now) == len(first) + 1 and summary["frames"] == len(first) + 1
    if mode == "resume":
        assert summary["fitted"] == 1 and lines_now[: len(first)] == first
    else:
        assert summary["fitted"] == len(first) + 1
