"""`relight.memory`: the estimate of a job's memory against what it allocates, and the clear
error naming the knob when it will not fit."""

from __future__ import annotations

import pytest

from relight import memory
from relight.errors import UserError


def test_healpix_lobes_match_the_basis():
    from relight.lighting.light import level_lobes

    for levels in range(1, 5):
        assert memory.healpix_lobes(levels) == sum(len(level_lobes(level)[1]) for level in range(levels))
    assert memory.healpix_lobes(4) == 1020


def test_transfer_estimate_bounds_what_pack_allocates():
    """The transfer term against the bytes of a real packed transfer (no culling at all: a
    bound that holds; within a small factor of it with the renderer's culling)."""
    import torch

    from relight.inverse.transfer import pack
    from relight.render import shading

    torch.manual_seed(0)
    torch.set_num_threads(1)
    points, lobes, alphas = 400, memory.healpix_lobes(2), [0.2, 0.5]
    normals = torch.nn.functional.normalize(torch.randn(points, 3), dim=-1)
    view = torch.nn.functional.normalize(normals + 0.3 * torch.randn(points, 3), dim=-1)
    surface = shading.Surface(normals, view, torch.ones(points, 3), torch.zeros(points, 1), torch.full((points,), 0.3))
    from relight.lighting.light import level_lobes

    xi = torch.cat([level_lobes(level)[0] for level in range(2)]).float()
    lam = torch.cat([level_lobes(level)[1] for level in range(2)]).float()
    packed = pack([surface], xi, lam, alphas)
    nbytes = sum(m.nbytes() for m in [packed.diffuse, *packed.specular])
    estimate = memory.train_estimate(texels=0, lobes=lobes, views=1, pixels_per_view=points, alphas=len(alphas))
    transfer = next(p for p in estimate.parts if p.name == "transfer").bytes
    assert nbytes <= transfer * 1.05  # crow indices aside, full density (stored dense) is the bound
    assert nbytes >= transfer / 20  # and not a vacuous one


def test_the_thesis_size_does_not_fit_16_gib_and_names_the_knob():
    """5 views of 960 × 540 (a third of each on the object), 900k texels, 1020 lobes, 3 α."""
    estimate = memory.train_estimate(texels=900_000, lobes=1020, views=5, pixels_per_view=960 * 540,
                                     alphas=3, coverage=1 / 3)
    assert estimate.total > 16 << 30
    with pytest.raises(UserError, match=r"train: needs about .* GiB .*transfer.*lower light.levels"):
        memory.check_fits(estimate, available=16 << 30)
    memory.check_fits(memory.train_estimate(texels=32 * 32, lobes=84, views=8, pixels_per_view=40 * 40),
                      available=24 << 30)  # the tests' tiny capture fits


def test_the_largest_part_decides_the_knob():
    estimate = memory.train_estimate(texels=4096 ** 2, lobes=1020, views=1, pixels_per_view=100)
    with pytest.raises(UserError, match="visibility .*lower data.texture_resolution"):
        memory.check_fits(estimate, available=8 << 30)


def test_a_run_without_visibility_is_not_charged_for_it():
    with_table = memory.train_estimate(texels=4096 ** 2, lobes=1020, views=1, pixels_per_view=100)
    without = memory.train_estimate(texels=4096 ** 2, lobes=1020, views=1, pixels_per_view=100, visibility=False)
    assert with_table.total - without.total == 4096 ** 2 * 1020 * 4
    memory.check_fits(without, available=8 << 30)  # the 64 GiB table was all of it


def test_available_memory_and_its_override(monkeypatch):
    monkeypatch.delenv("RELIGHT_MEMORY_LIMIT", raising=False)
    assert 0 < memory.available_bytes() < 1 << 50
    monkeypatch.setenv("RELIGHT_MEMORY_LIMIT", "2G")
    assert memory.available_bytes() == 2 << 30
    assert memory.parse_bytes("512MiB") == 512 << 20 and memory.parse_bytes("1000") == 1000
    for bad in ("lots", "-1G", "0", "nanG"):
        with pytest.raises(UserError, match="RELIGHT_MEMORY_LIMIT"):
            memory.parse_bytes(bad)


@pytest.mark.parametrize("command", ["relight", "export"])
def test_relight_and_export_stop_before_a_transfer_that_does_not_fit(kit, tmp_path, monkeypatch, command):
    """With 1 KiB available (the kit is tiny), the view's transfer (relight) or all views' (export) does not fit:
    exit 2, one line naming the command's largest part and its knob, and nothing written."""
    from relight.bench import reliability as rel

    monkeypatch.setenv("RELIGHT_MEMORY_LIMIT", "1K")
    out = tmp_path / "out"
    argv = {"relight": ["relight", str(kit.run), "--light", str(kit.light), "--cameras", str(kit.cameras),
                        "--out", str(out), "--quality", "draft"],
            "export": ["export", str(kit.run), "--cameras", str(kit.cameras), "--out", str(out),
                       "--env-size", "8x16", "--no-nnls-check"]}[command]
    status, lines, crash, _ = rel.run_cli(argv, tmp_path)
    knob = {"relight": "cameras' size", "export": "--levels"}[command]
    assert crash is None and status == 2 and len(lines) == 1, lines
    assert f"{command}: needs about" in lines[0] and knob in lines[0], lines[0]
    assert not out.exists() or not any(out.iterdir())


def test_relight_and_export_estimates_bound_a_real_view():
    """The transfer parts against the bytes of one real view's packed transfer."""
    relit = memory.relight_estimate(texels=0, lobes=84, pixels=1000, alphas=2)
    exported = memory.export_estimate(pixels=3000, largest_view=1000, lobes=84, alphas=2)
    assert next(p for p in relit.parts if p.name == "transfer").bytes == 1000 * 84 * 3 * 4
    assert exported.largest().name == "transfers" and exported.total > 3 * relit.parts[1].bytes
