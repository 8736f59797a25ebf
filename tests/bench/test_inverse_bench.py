"""`relight bench inverse` end to end on a tiny Mitsuba capture: every row trained and scored,
results written after every row (a bench stopped midway keeps what it measured), the
oracle above the trivial baseline."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    import trimesh

    from relight.inverse import captures
    from relight.lighting import envmap
    from relight.render import scene as sc

    root = tmp_path_factory.mktemp("bench_inverse")
    maps = root / "hdri"
    maps.mkdir()
    trimesh.creation.icosphere(2).export(root / "ball.obj")
    envmap.write(maps / "sky.hdr", sc.demo_sky(32))
    envmap.write(maps / "dim.hdr", 0.3 * sc.demo_sky(32, sun_azimuth_deg=200.0))
    captures.make_capture(root / "ball.obj", root / "cap", maps / "sky.hdr", [maps / "dim.hdr"], views=4,
                          test_views=1, size=24, spp=4, texture_resolution=32, patches=3, progress=False)
    return root


def _args(root, **kw):
    base = dict(captures=[str(root / "cap")], merge=[], work=str(root / "work"), image_scale=1.0, train_scale=None,
                overrides=["iterations=1", "light.levels=1"], test_views=1, maps=str(root / "hdri"),
                out=str(root / "results"))
    base.update(kw)
    return argparse.Namespace(**base)


def test_every_row_is_trained_scored_and_written(tiny):
    from relight.bench import inverse

    result = inverse.run(_args(tiny))
    rows = {r["row"]: r for r in result["rows"]}
    assert list(rows) == ["oracle", "trivial", "ours", "ours + refinement", "haar 1024"]
    assert all(np.isfinite(r["psnr_h"]) and np.isfinite(r["albedo_psnr"]) for r in rows.values())
    assert rows["oracle"]["psnr_h"] > rows["trivial"]["psnr_h"]
    written = json.loads((tiny / "results" / "inverse.json").read_text())
    assert [r["row"] for r in written["rows"]] == list(rows) and written["train_scale"] == 1.0


def test_a_bench_stopped_midway_keeps_its_rows(tiny, monkeypatch):
    from relight.bench import inverse
    from relight.inverse import train as train_module

    calls = []

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    real = train_module.train
    monkeypatch.setattr(train_module, "train", failing)
    out = tiny / "stopped"
    with pytest.raises(KeyboardInterrupt):
        inverse.run(_args(tiny, out=str(out), work=str(tiny / "work_stopped")))
    written = json.loads((out / "inverse.json").read_text())
    assert [r["row"] for r in written["rows"]] == ["oracle", "trivial"]
