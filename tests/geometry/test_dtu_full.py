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
    """DTU scan 37 at 400×300 with its masks hidden (`relight bench reconstruct`'s hidden run):
    the masks made, the cameras and the mesh against the given ones (≈ 3 min)."""
    import json

    code = main(["bench", "reconstruct", "--scale", "0.25", "--runs", "hidden", "--out", str(tmp_path / "results"),
                 "--options=--texture 256 --gbuffer-scale 0", "--json"])
    assert code == 0
    result = json.loads((tmp_path / "results" / "reconstruct.json").read_text())
    metrics = result["runs"]["hidden"]["metrics"]
    assert metrics["registered"] >= 45
    assert metrics["mask_iou_mean"] >= 0.90, metrics["mask_iou"]
    assert metrics["median_rotation_deg"] <= 0.5
    assert metrics["mesh_iou_mean"] >= 0.90
