"""relight.files: where the shared data is found."""

from __future__ import annotations

from pathlib import Path

from relight import files


def test_shared_data_is_beside_the_source_tree_not_the_working_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("RELIGHT_DATA", raising=False)
    monkeypatch.chdir(tmp_path)
    root = Path(files.__file__).resolve().parents[1]
    assert files.shared_data() == root.parent / "shared" / "data"
    assert files.shared_data("hdri", "noon_grass_1k.hdr") == root.parent / "shared" / "data" / "hdri" / "noon_grass_1k.hdr"


def test_shared_data_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RELIGHT_DATA", str(tmp_path))
    assert files.shared_data("mesh") == tmp_path / "mesh"
