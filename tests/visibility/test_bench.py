"""`relight bench visibility` end to end on a small generated scene (the real meshes are in the bench)."""

import json

import numpy as np

from relight.cli import main


def test_bench_visibility_small(tmp_path, capsys):
    import trimesh

    # A ball over a floor: real shadows, few triangles.
    scene = trimesh.util.concatenate([
        trimesh.creation.icosphere(subdivisions=3, radius=0.3).apply_translation([0, 0.4, 0]),
        trimesh.creation.box([2.0, 0.05, 2.0]),
    ])  # fmt: skip
    path = tmp_path / "scene.obj"
    scene.export(path)
    out = tmp_path / "results"
    argv = ["bench", "visibility", "--json", "--out", str(out), "--meshes", str(path), "--points", "6",
            "--levels", "1", "--reference-rays", "256", "--resolutions", "32", "--nsides", "2", "--rays", "4,16"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    (summary,) = result["meshes"]
    assert summary["lobes"] == 12 and summary["pairs"] == 72
    methods = {(r["method"], r.get("resolution"), r.get("nside"), r.get("rays")) for r in result["rows"]}
    assert ("cones", 128, 8, None) in methods and ("rays", None, None, 16) in methods
    assert all(0 <= r["mae"] <= 1 and np.isfinite(r["s_per_mpair"]) for r in result["rows"])
    assert result["convex_ball"]["unoccluded"] and len(result["binning"]) == 7
    assert {p.rsplit("/", 1)[-1] for p in result["files"]} == {"visibility.json", "visibility.md", "visibility.png"}


def test_bench_visibility_missing_mesh_is_a_user_error(tmp_path, capsys):
    assert main(["bench", "visibility", "--out", str(tmp_path), "--meshes", str(tmp_path / "none.obj")]) == 2
    assert "none.obj" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
