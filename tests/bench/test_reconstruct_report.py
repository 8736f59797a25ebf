"""`relight bench reconstruct`'s report of the synthetic run: which renderer made the clip, its
render time as a stage, and the targets judged from the metrics."""

from __future__ import annotations

from relight.bench import reconstruct


def _run(mask_iou: float, render: dict | None) -> dict:
    metrics = {"registered": 40, "matched": 40, "median_rotation_deg": 0.2, "max_rotation_deg": 0.4,
               "median_center_error_radii": 0.01, "max_center_error_radii": 0.02, "mesh_iou_mean": 0.93,
               "mesh_iou_min": 0.9, "mesh_iou_worst": "3.jpg", "mask_iou_mean": mask_iou, "mask_iou_min": mask_iou - 0.05,
               "mask_iou_worst": "3.png", "mask_area_given": 0.1,
               "hull_to_object_radii": {"mean": 0.05, "p95": 0.2, "max": 0.3}}
    run = {"wall_s": 100.0, "load_before": [5.0, 5.0, 5.0], "load_after": [6.0, 6.0, 6.0], "views": 40,
           "stage_times": {"sfm": 30.0, "masks": 20.0}, "metrics": metrics,
           "summary": {"masks_made": 40, "mask_area_mean": 0.1, "video_frames": 43, "frames_extracted": 40}}
    if render is not None:
        run["render"] = render
    return {"image_size": [800, 600], "views": 49, "scale": 0.5, "frames": 40, "size": [480, 360], "threads": 2,
            "options": [], "runs": {"synthetic": run}}


def test_report_names_the_renderer_and_judges_the_targets():
    render = {"renderer": "mitsuba", "object": "stanford-bunny", "variant": "scalar_rgb", "spp": 16,
              "envmap": "noon_grass_1k.hdr", "render_s": 321.0, "render_cpu_s": 150.0}
    text = reconstruct._markdown(_run(0.95, render), "Machine: test")
    assert "Mitsuba 3" in text and "stanford-bunny" in text and "16 spp" in text
    assert "| run | render (bench) | sfm | masks |" in text and "| 321.0 | 30.0 | 20.0 |" in text
    assert "mask_iou_mean ≥ 0.9 met" in text
    low = reconstruct._markdown(_run(0.85, render), "Machine: test")
    assert "mask_iou_mean ≥ 0.9 NOT met" in low
    raycast = reconstruct._markdown(_run(0.95, {"renderer": "raycast", "object": "brick-and-ball", "render_s": 9.0}),
                                    "Machine: test")
    assert "ray-cast brick-and-ball" in raycast and "Mitsuba" not in raycast
    # results written before the renderer was recorded read as the ray-cast clip
    assert "ray-cast brick-and-ball" in reconstruct._markdown(_run(0.95, None), "Machine: test")


def test_results_name_no_temporary_folder(tmp_path, monkeypatch):
    """The scene summaries name their capture (a folder inside the bench's temporary one, or
    --keep's); the results record such paths relative to it, never as absolute paths."""
    import argparse
    import json

    data = tmp_path / "dtu"
    data.mkdir()
    (data / "cameras_sphere.npz").write_bytes(b"")
    keep = tmp_path / "keep"

    def fake_synthetic(base, frames, size, threads, extra, keep_, renderer=None):
        run = _run(0.95, {"renderer": "raycast", "object": "brick-and-ball", "render_s": 1.0})["runs"]["synthetic"]
        run["summary"] |= {"capture": str(keep_ / "scene-synthetic"), "frames": [str(base / "clip.mp4"), 3]}
        return run

    monkeypatch.setattr(reconstruct, "_synthetic", fake_synthetic)
    parser = argparse.ArgumentParser()
    reconstruct.add_arguments(parser)
    args = parser.parse_args(["--runs", "synthetic", "--data", str(data), "--keep", str(keep)])
    args.out = tmp_path / "results"
    reconstruct.run(args)
    written = (tmp_path / "results" / "reconstruct.json").read_text()
    summary = json.loads(written)["runs"]["synthetic"]["summary"]
    assert summary["capture"] == "KEEP/scene-synthetic" and summary["frames"] == ["TMP/synthetic/clip.mp4", 3]
    assert str(tmp_path) not in written and "/tmp" not in written


def test_relative_paths_leave_other_values_alone(tmp_path):
    value = {"a": [str(tmp_path / "x" / "y"), "/elsewhere/z", "rel/p", 3.5, None], "b": {"c": str(tmp_path)}}
    assert reconstruct.relative_paths(value, {"TMP": tmp_path}) == {
        "a": ["TMP/x/y", "/elsewhere/z", "rel/p", 3.5, None], "b": {"c": "TMP"}}
