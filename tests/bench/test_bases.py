"""`relight bench bases` on one tiny synthetic map, and the linear/non-linear wavelet truncation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from relight import cli
from relight.bench import bases
from relight.lighting import envmap
from relight.wavelets import forward, inverse


def _synthetic_map(h: int = 32) -> np.ndarray:
    """A sky gradient with a small bright sun: smooth part plus a peak."""
    dirs = envmap.directions(h, 2 * h).numpy()
    sky = 0.5 + 0.4 * dirs[..., 1:2] * np.array([0.6, 0.8, 1.0])
    sun = np.array([0.3, 0.8, 0.52]) / np.linalg.norm([0.3, 0.8, 0.52])
    lobe = 200.0 * np.exp(300.0 * (dirs @ sun - 1.0))[..., None]
    return (sky + lobe).astype(np.float32)


def test_bench_bases_smoke(tmp_path, capsys):
    maps = tmp_path / "maps"
    maps.mkdir()
    envmap.write(maps / "tiny.exr", _synthetic_map())
    out = tmp_path / "results"
    status = cli.main([
        "bench", "bases", "--maps", str(maps), "--budgets", "16,64", "--wavelet-res", "16",
        "--metric-width", "64", "--srbf-full-max", "16", "--srbf-subset", "tiny", "--json",
        "--out", str(out),
    ])
    assert status == 0
    result = json.loads(capsys.readouterr().out)  # stdout is exactly one JSON object
    saved = json.loads((out / "bases.json").read_text())
    assert (out / "bases.md").exists() and (out / "bases.png").exists()
    rows = saved["rows"]
    methods = {r["method"] for r in rows}
    assert methods == {"sh", "haar lin", "haar nonlin", "db2 (D4) lin", "db2 (D4) nonlin", "srbf"}
    assert len(rows) == 6 * 2
    for r in rows:
        for key in bases.METRICS:
            assert math.isfinite(r[key]) and r[key] >= 0.0, (r["method"], key)
        assert r["project_s"] >= 0.0 and r["eval_s"] >= 0.0
    sh = {r["budget"]: r for r in rows if r["method"] == "sh"}
    assert sh[64]["irradiance_rel_err"] < sh[16]["irradiance_rel_err"]
    srbf = {r["budget"]: r for r in rows if r["method"] == "srbf"}
    assert srbf[16]["coefficients"] >= 12 and srbf[64]["coefficients"] >= 60
    assert {e["method"] for e in result["summary"]} == methods


def test_truncation_linear_haar_is_the_box_image_and_nonlinear_is_l2_optimal():
    g = torch.Generator().manual_seed(0)
    square = torch.rand(3, 16, 16, generator=g, dtype=torch.float64)
    coeffs = forward(square, "haar").T  # [256, 3]
    box = inverse(bases._wavelet_truncate(coeffs, 16, nonlinear=False).T, "haar")
    blocks = square.reshape(3, 4, 4, 4, 4).mean(dim=(2, 4))
    assert torch.allclose(box, blocks.repeat_interleave(4, 1).repeat_interleave(4, 2), atol=1e-12)
    kept = bases._wavelet_truncate(coeffs, 64, nonlinear=True)
    assert int((kept.abs().sum(-1) > 0).sum()) == 64
    random = torch.zeros_like(coeffs)
    pick = torch.randperm(256, generator=g)[:64]
    random[pick] = coeffs[pick]
    for other in (bases._wavelet_truncate(coeffs, 64, nonlinear=False), random):
        assert (coeffs - kept).square().sum() <= (coeffs - other).square().sum()


@pytest.mark.parametrize("text", ["100", "256,x", "8"])
def test_bad_budgets_are_user_errors(text):
    from relight.errors import UserError

    with pytest.raises(UserError, match="--budgets"):
        bases._budgets(text)
