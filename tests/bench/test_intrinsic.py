"""`relight bench intrinsic` on a tiny synthetic set: every method scored, results written."""

from __future__ import annotations

import json

from relight import cli
from tests.intrinsic.test_cli import _write_png16
from tests.intrinsic.test_optimise import render_sphere


def test_bench_intrinsic_smoke(tmp_path, capsys):
    for name, two_tone in (("ball", True), ("plain", False)):
        folder = tmp_path / "data" / "toy" / name
        folder.mkdir(parents=True)
        image, mask, r, s = render_sphere(40, two_tone)
        _write_png16(folder / "diffuse.png", image)
        _write_png16(folder / "mask.png", mask.astype(float))
        _write_png16(folder / "reflectance.png", r)
        _write_png16(folder / "shading.png", s[..., 0])
    code = cli.main([
        "bench", "intrinsic", "--data", str(tmp_path / "data"), "--sets", "toy", "--out", str(tmp_path / "res"),
        "--json", "--set", "max_size=24", "levels=2", "iterations=4", "parsimony_samples=64",
    ])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    summary = result["sets"]["toy"]["summary"]
    assert set(summary) == {"ours", "ours_config", "ours_model", "retinex", "constant"}
    assert all(0.0 <= summary[m]["mean"] < 1.0 for m in summary)
    assert len(result["sets"]["toy"]["objects"]) == 2
    assert (tmp_path / "res" / "intrinsic.md").read_text().count("| toy |") == 5
    assert json.loads((tmp_path / "res" / "intrinsic.json").read_text())["machine"]["cores"] >= 1
