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
        "--metric-width", "64", "--srbf-full-max", "16", "--srbf-subset", "tiny", "--meshes", "", "--json",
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
    assert saved["render_rows"] == []


def test_bench_bases_renders_a_mesh(tmp_path, capsys):
    """The rendered part end to end on a tiny occluding mesh: every basis, budget and material."""
    maps, meshes = tmp_path / "maps", tmp_path / "meshes"
    maps.mkdir()
    meshes.mkdir()
    envmap.write(maps / "tiny.exr", _synthetic_map())
    _occluding_mesh().export(meshes / "blocks.obj")
    out = tmp_path / "results"
    status = cli.main([
        "bench", "bases", "--maps", str(maps), "--budgets", "16,64", "--wavelet-res", "16",
        "--metric-width", "64", "--srbf-full-max", "64", "--meshes", "blocks", "--mesh-dir", str(meshes),
        "--render-maps", "tiny", "--view-size", "12", "--points", "8", "--transfer-res", "256",
        "--ng-res", "4,8", "--mc-spp", "64", "--json", "--out", str(out),
    ])
    assert status == 0
    json.loads(capsys.readouterr().out)
    saved = json.loads((out / "bases.json").read_text())
    rows = saved["render_rows"]
    methods = {r["method"] for r in rows}
    assert methods == {"sh", "haar lin", "haar nonlin", "db2 (D4) lin", "db2 (D4) nonlin", "srbf",
                       "ng haar4", "ng haar8", "sg default"}
    assert {r["material"] for r in rows} == set(bases.RENDER_MATERIALS)
    for r in rows:
        assert math.isfinite(r["rel_rmse"]) and r["rel_rmse"] >= 0.0 and r["points"] == 8, r
    ng = {r["budget"] for r in rows if r["method"] == "ng haar4"}
    assert ng == {16}  # a 4 × 4 Haar light holds 16 coefficients: no 64-coefficient row
    check = saved["render"]["mc_check"]
    assert check["quadrature_vs_mc"] < 3.0 * check["mc_noise"] + 0.01
    assert "Rendered error on meshes" in (out / "bases.md").read_text()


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


# --- rendered error on meshes ------------------------------------------------------------------


def _occluding_mesh():
    """A non-convex closed mesh: a sphere with a tall box beside it that shadows part of its sky."""
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    wall = trimesh.creation.box(extents=(0.3, 1.6, 1.6))
    wall.apply_translation((0.75, 0.3, 0.0))
    return trimesh.util.concatenate([ball, wall])


@pytest.fixture(scope="module")
def occluded_points():
    mesh = _occluding_mesh()
    scene, g = bases.shading_points(mesh, 24, 24)
    return mesh, scene, g


def _square_light(h: int, res: int) -> tuple[np.ndarray, torch.Tensor]:
    from relight.wavelets import sphere_map

    image = _synthetic_map(h)
    return image, sphere_map.to_square(torch.from_numpy(image), res, 4).reshape(-1, 3)


def test_quadrature_reference_agrees_with_monte_carlo_on_an_occluded_mesh(occluded_points):
    """∫ L V S on the square (V by rays, S the exact slice) vs the MIS Monte Carlo renderer."""
    from relight.wavelets import sphere_map

    _, scene, g = occluded_points
    res = 128
    dirs = sphere_map.pixel_directions(res).reshape(-1, 3)
    V, S = bases.transfer(g, scene.caster, dirs, (0.3,))
    assert 0.05 < float(V.float().mean()) < 0.5  # occlusion happens: the wall hides part of the sky
    image, L = _square_light(32, res)
    omega = 4 * math.pi / res**2
    parts = {k: ((V * s).double() @ L) * omega for k, s in S.items()}
    for material in ("diffuse", "glossy0.3"):
        reference = bases._material_value(parts, material)
        check = bases._mc_check(scene, g, material, image, 1024, reference)
        # agreement to the MC noise (a missing cosine, π or shadow would be off by ≫ 10 %)
        assert check["quadrature_vs_mc"] < 3.0 * check["mc_noise"] + 0.005, check
        assert check["mc_noise"] < 0.04
        unshadowed = bases._material_value({k: (s.double() @ L) * omega for k, s in S.items()}, material)
        assert bases.rel_rmse(unshadowed, reference) > 0.05  # the shadows matter here


def test_ng_triple_product_matches_the_direct_quadrature_at_full_budget(occluded_points):
    """Haar triple products of separately projected V and S: exactly the pixel sum of the three box
    images, and converging to the direct quadrature ∫ L V S as the resolution grows."""
    from relight.wavelets import binding_tensor, forward, shade, sphere_map

    _, scene, g = occluded_points
    fine = 128
    dirs = sphere_map.pixel_directions(fine).reshape(-1, 3)
    V, S = bases.transfer(g, scene.caster, dirs, (0.3,))
    image, L = _square_light(32, fine)
    direct = ((V * S["ggx0.3"]).double() @ L) * (4 * math.pi / fine**2)
    gaps = []
    for r in (8, 16, 32):
        Vr = bases._block_mean(V.double(), r).reshape(len(V), -1)
        Sr = bases._block_mean(S["ggx0.3"].double(), r).reshape(len(V), -1)
        Lr = bases._block_mean(L.T, r).reshape(3, -1)  # the light's box image at r, [3, r²]
        ng = shade(binding_tensor("haar", r), forward(Vr.reshape(-1, r, r), "haar"), forward(Lr.reshape(3, r, r), "haar").T,
                   forward(Sr.reshape(-1, r, r), "haar"))
        pixels = (Vr * Sr) @ Lr.T * (4 * math.pi / r**2)
        assert torch.allclose(ng, pixels, rtol=1e-10, atol=1e-12 * float(pixels.abs().max()))
        gaps.append(bases.rel_rmse(ng, direct))
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 0.1, gaps


def test_unoccluded_convex_render_is_the_per_direction_irradiance():
    """Points of a sphere seen along their normals, nothing occluding, diffuse albedo π: the rendered
    value is the irradiance E(n), and its per-point error is `fit.errors`' per-direction one."""
    from relight.lighting import envmap, fit
    from relight.render import scene as sc
    from relight.sphere import quadrature, sh
    from relight.wavelets import sphere_map

    normals, _ = quadrature.fibonacci(64)
    n = normals.numpy()
    g = sc.GBuffer(hit=np.ones(64, bool), position=n, ng=n, ns=n, view=n, albedo=np.ones((64, 3)),
                   specular=np.zeros(64), alpha=np.full(64, 0.3))
    res = 128
    dirs = sphere_map.pixel_directions(res).reshape(-1, 3)
    V, S = bases.transfer(g, None, dirs, ())
    assert bool(V[(n @ dirs.numpy().T) > 0].all())
    image, L = _square_light(64, res)
    omega = 4 * math.pi / res**2
    reference = math.pi * (S["d"].double() @ L) * omega
    # the same irradiance by the lighting bench's quadrature on the metric grid
    grid = fit.metric_grid(torch.from_numpy(image), 128)
    w = envmap.solid_angles(*grid.shape[:2]).reshape(-1, 1)
    gdirs = envmap.directions(*grid.shape[:2]).reshape(-1, 3)
    irradiance = (normals @ gdirs.T).clamp_min(0.0) @ (grid.reshape(-1, 3) * w)
    assert torch.allclose(reference, irradiance, rtol=5e-3)
    # an SH-16 approximation: per-point rendered errors = per-direction irradiance errors
    coeffs = sh.evaluate(gdirs, 4).T @ (grid.reshape(-1, 3) * w)
    approx_grid = (sh.evaluate(gdirs, 4) @ coeffs).reshape(grid.shape)
    rendered = math.pi * (S["d"].double() @ (sh.evaluate(dirs, 4) @ coeffs)) * omega
    per_point = ((rendered - reference).norm(dim=-1) / reference.norm(dim=-1)).mean()
    measured = fit.errors(grid, approx_grid, n_directions=64)["irradiance_rel_err"]
    assert measured > 1e-3  # the approximation is not exact, so the comparison means something
    assert float(per_point) == pytest.approx(measured, rel=0.05)
