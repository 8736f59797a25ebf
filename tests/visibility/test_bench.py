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
            "--levels", "1", "--reference-rays", "256", "--resolutions", "32", "--nsides", "2", "--rays", "4,16",
            "--shared-nsides", "4,8", "--view-size", "24", "--view-probes", "4", "--texels", "300",
            "--texel-density", "3000", "--texel-faces", "2000", "--texel-probes", "4", "--steps", "2", "--texel-nsides", "4",
            "--tolerances", "0.2"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    (summary,) = result["meshes"]
    assert summary["lobes"] == 12 and summary["pairs"] == 72
    methods = {(r["method"], r.get("resolution"), r.get("nside"), r.get("rays")) for r in result["rows"]}
    assert ("cones", 128, 8, None) in methods and ("rays", None, None, 16) in methods
    assert {r["ray_nside"] for r in result["rows"] if r["method"] == "shared"} == {4, 8}
    (view,) = result["views"]
    assert view["points"] > 0 and 0 <= view["render_mae"] <= 1 and view["render_s"] > 0
    (texels,) = result["texels"]
    assert [(r["step"], r["tolerance"]) for r in texels["runs"]] == [(1, None), (2, 0.2)]
    assert texels["patch"] == 300 and all(0 <= r["mae"] <= 1 for r in texels["runs"])
    assert texels["cache"]["texels"] > 0
    assert all(0 <= r["mae"] <= 1 and np.isfinite(r["s_per_mpair"]) for r in result["rows"])
    assert result["convex_ball"]["unoccluded"] and len(result["binning"]) == 7
    assert {p.rsplit("/", 1)[-1] for p in result["files"]} == {"visibility.json", "visibility.md", "visibility.png"}


def test_bench_visibility_missing_mesh_is_a_user_error(tmp_path, capsys):
    assert main(["bench", "visibility", "--out", str(tmp_path), "--meshes", str(tmp_path / "none.obj")]) == 2
    assert "none.obj" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_render_end_to_end_equal_error_interpolation():
    """`bench render --end-to-end`: Mitsuba's time at our error, log-log between the bracketing spp."""
    from relight.bench.render import _equal_error_time

    # Monte Carlo: error ∝ t^-1/2, so the interpolation is exact on such points
    points = [(t, 0.4 / t**0.5) for t in (1.0, 4.0, 16.0)]
    assert abs(_equal_error_time(points, 0.4 / 3.0) - 9.0) < 1e-9
    assert _equal_error_time(points, 0.01) is None  # not reached: not bracketed
    assert _equal_error_time(points, 0.5) is None
