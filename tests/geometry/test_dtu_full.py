"""The issue's checks on the whole DTU scan 37 capture (slow: ~10 min on 2 quiet cores; opt in
with `-m slow`). The same run, with timings, is experiments/reconstruct_dtu.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from relight.cli import main
from relight.files import shared_data

ROOT = Path(__file__).resolve().parents[2]
DTU = shared_data("capture", "dtu_scan37")


@pytest.mark.slow
@pytest.mark.skipif(not DTU.is_dir(), reason="shared DTU capture not present")
def test_dtu_reconstruction_meets_the_targets(tmp_path):
    spec = importlib.util.spec_from_file_location("reconstruct_dtu", ROOT / "experiments" / "reconstruct_dtu.py")
    experiment = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(experiment)
    assert main(["reconstruct", str(DTU), "--out", str(tmp_path / "scene"), "--gbuffer-scale", "0.25"]) == 0
    metrics = experiment.evaluate(tmp_path / "scene")
    assert metrics["registered"] >= 45
    assert metrics["median_rotation_deg"] <= 1.0
    assert metrics["median_center_error_radii"] <= 0.01  # the unit-sphere frame: radius 1
    assert metrics["iou_mean"] >= 0.95


@pytest.mark.slow
@pytest.mark.skipif(not DTU.is_dir(), reason="shared DTU capture not present")
def test_dtu_without_masks_meets_the_targets(tmp_path):
    """DTU scan 37 at 400×300, masks hidden and given (`relight bench reconstruct`'s DTU runs,
    ≈ 5 min): the masks made, the cameras and the mesh against the given ones. At this scale
    SfM alone is worse than the 0.5° target (≈ 0.8° with or without masks; the bench meets it
    at 800×600), so the cameras must be as good as with the masks."""
    import json

    code = main(["bench", "reconstruct", "--scale", "0.25", "--runs", "hidden,given", "--out", str(tmp_path / "results"),
                 "--options=--texture 256 --gbuffer-scale 0", "--json"])
    assert code == 0
    runs = json.loads((tmp_path / "results" / "reconstruct.json").read_text())["runs"]
    hidden, given = runs["hidden"]["metrics"], runs["given"]["metrics"]
    assert hidden["registered"] >= 45
    assert hidden["mask_iou_mean"] >= 0.90, hidden["mask_iou"]
    assert hidden["median_rotation_deg"] <= max(0.5, 1.25 * given["median_rotation_deg"])
    assert hidden["mesh_iou_mean"] >= 0.90
