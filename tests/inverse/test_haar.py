"""The Haar (piecewise-constant) lighting basis of `relight train`: its transfer against
closed forms and an importance-sampled Monte Carlo estimate, and a training run on it."""

from __future__ import annotations

import math

import pytest
import torch

from relight.inverse import haar
from relight.render.shading import Surface


def _surface(normals, views):
    n = torch.nn.functional.normalize(normals, dim=-1)
    v = torch.nn.functional.normalize(views, dim=-1)
    return Surface(n, v, torch.ones_like(n), torch.ones_like(n[:, :1]), torch.ones_like(n[:, 0]))


def test_cells_cover_the_sphere():
    dirs, omega = haar.cell_quadrature(8, 3)
    assert dirs.shape == (64, 9, 3) and omega.shape == (64, 9)
    assert abs(float(omega.sum()) - 4 * math.pi) < 1e-9
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(64, 9, dtype=dirs.dtype))


def test_constant_light_gives_irradiance_and_ggx_albedo():
    g = torch.Generator().manual_seed(0)
    normals = torch.randn(6, 3, generator=g, dtype=torch.float64)
    tangent = torch.randn(6, 3, generator=g, dtype=torch.float64)
    n = torch.nn.functional.normalize(normals, dim=-1)
    # views 10°…75° from the normal
    t = torch.nn.functional.normalize(tangent - (tangent * n).sum(-1, keepdim=True) * n, dim=-1)
    angles = torch.deg2rad(torch.linspace(10, 75, 6, dtype=torch.float64))[:, None]
    views = torch.cos(angles) * n + torch.sin(angles) * t
    s = _surface(n.float(), views.float())
    alpha = 0.4
    tr = haar.pack([s], [None], [alpha], 32, 4)
    one = torch.ones(tr.lobes, 3)
    d, spec = tr.responses(one)
    # ∫ cos/π over the hemisphere = 1; the quadrature is exact up to the cells cut by the horizon
    assert torch.allclose(d[:, 0], torch.ones(6), atol=4e-3)
    # directional albedo of the Fresnel-free GGX lobe, by importance sampling (independent path)
    from relight.brdf.models import DEFAULT_SPECULAR

    params = {"specular": torch.ones(1, dtype=torch.float64), "alpha": torch.tensor(alpha, dtype=torch.float64)}
    u = torch.rand(60_000, 2, generator=g, dtype=torch.float64)
    for p in range(6):
        nn, wo = n[p].expand(len(u), 3), views[p].expand(len(u), 3)
        wi, pdf = DEFAULT_SPECULAR.sample(nn, wo, params, u)
        f = DEFAULT_SPECULAR.evaluate(nn, wi, wo, params)[..., 0]
        cos = (wi * nn).sum(-1).clamp_min(0)
        ok = pdf > 0
        estimate = float((f[ok] * cos[ok] / pdf[ok]).sum() / len(u))
        assert abs(float(spec[0, p, 0]) - estimate) < 0.02 * estimate + 2e-3, (p, float(spec[0, p, 0]), estimate)


def test_one_cell_is_its_solid_angle_times_cosine():
    n = 16
    dirs, omega = haar.cell_quadrature(n, 4)
    j = 5 * n + 3
    centre = torch.nn.functional.normalize(dirs[j].mean(0), dim=-1)
    s = _surface(centre[None].float(), centre[None].float())
    tr = haar.pack([s], [None], [], n, 4)
    mu = torch.zeros(tr.lobes, 3)
    mu[j] = 1.0
    d, _ = tr.responses(mu)
    expected = float((omega[j] * (dirs[j] @ centre).clamp_min(0)).sum()) / math.pi
    assert abs(float(d[0, 0]) - expected) < 1e-6
    assert abs(expected - float(omega[j].sum()) / math.pi) < 0.02 * expected


def test_back_facing_and_occluded_points_receive_nothing():
    s = _surface(torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]), torch.tensor([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]))
    vis = torch.zeros(2, 16, 4, dtype=torch.uint8)
    vis[1] = 1
    tr = haar.pack([s], [vis], [0.3], 4, 2)
    d, spec = tr.responses(torch.ones(16, 3))
    assert float(d[0].abs().max()) == 0 and float(spec[:, 0].abs().max()) == 0
    assert float(d[1, 0]) > 0.9


def test_train_on_the_haar_basis(tiny_capture, tmp_path, capsys):
    import json

    from relight import cli

    capture, *_ = tiny_capture
    out = tmp_path / "run"
    code = cli.main(["train", str(capture), "--out", str(out), "--json", "--set", "light.basis=haar",
                     "light.haar_size=8", "iterations=2", "refine.steps=0"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["lobes"] == 64
    assert summary["train_psnr"] > 25.0 and math.isfinite(summary["loss"])
    assert (out / "light" / "light.json").is_file() and (out / "mesh.glb").is_file()


@pytest.mark.parametrize("value", ["3", "128"])
def test_bad_haar_size_is_a_clear_error(tiny_capture, tmp_path, capsys, value):
    from relight import cli

    capture, *_ = tiny_capture
    code = cli.main(["train", str(capture), "--out", str(tmp_path / "run"), "--set", "light.basis=haar",
                     f"light.haar_size={value}"])
    assert code == 2
    assert "light.haar_size" in capsys.readouterr().err


def test_cell_visibility_sees_a_neighbouring_sphere():
    """Shadow rays from the point of one sphere that faces a second sphere: the cell towards
    it is blocked, the cell 45° off it (outside its ±19.5° and above the tangent plane) is free."""
    from types import SimpleNamespace

    import numpy as np
    import trimesh

    from relight.geometry.rays import RayCaster

    a, b = trimesh.creation.icosphere(4), trimesh.creation.icosphere(4)
    b.apply_translation([3.0, 0.0, 0.0])
    caster = RayCaster.from_mesh(trimesh.util.concatenate([a, b]))
    samples = SimpleNamespace(position=np.array([[1.0, 0.0, 0.0]]), normal=np.array([[1.0, 0.0, 0.0]]))
    n, sub = 16, 2
    V = haar.texel_cell_visibility(caster, samples, n, sub)
    assert V.shape == (1, n * n, sub * sub) and V.dtype == torch.uint8
    centres = haar.cell_centres(n)
    towards = int(torch.argmax(centres @ torch.tensor([1.0, 0.0, 0.0], dtype=centres.dtype)))
    away = int(torch.argmax(centres @ torch.tensor([0.7071, 0.0, 0.7071], dtype=centres.dtype)))
    assert V[0, towards].sum() == 0  # the other sphere subtends ±19.5°: the whole cell is blocked
    assert V[0, away].sum() == sub * sub
