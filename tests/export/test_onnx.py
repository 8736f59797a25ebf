"""The exported relighter against the torch relight of the same run (`shading.relight`, not the
matrices the graph holds): float32 parity ≤ 1e-4 relative RMSE on typical and stiff maps, for
the identity, a general rotation and rotations that move the poles; the rotation convention
against rotating the light's lobes; the projection operator; compression errors as reported."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import torch

from relight.export import graph, onnx_export, transfer

from .conftest import ENV, stiff_maps


def _session(path):
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _rotations():
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +Y to +Z: poles onto the equator
    near_pole = transfer.rotation_y(10.0) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(1e-3), -np.sin(1e-3)], [0.0, np.sin(1e-3), np.cos(1e-3)]])
    general = transfer.rotation_y(37.0) @ tilt @ transfer.rotation_y(-71.0)
    return {"identity": np.eye(3), "general": general, "tilt_90": tilt, "near_pole": near_pole}


def test_graph_is_valid_and_described(exported):
    out, info = exported
    onnx.checker.check_model(str(out / "relighter.onnx"))
    meta = json.loads((out / "relighter.json").read_text())
    assert meta["opset"] == graph.OPSET
    assert meta["inputs"][0]["name"] == "env" and meta["inputs"][0]["shape"] == [*ENV, 3]
    assert meta["outputs"][0]["shape"] == [2, 20, 20, 4]
    assert meta["basis"]["lobes"] == 60 and len(meta["cameras"]) == 2
    assert meta["parity_rel_rmse_max"] <= 1e-4
    model = onnx.load(str(out / "relighter.onnx"))
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"Exp", "Log", "Erf", "ScatterND", "ScatterElements"}, ops


def test_onnx_equals_torch_relight_on_stiff_maps_and_rotations(exported, views):
    out, _ = exported
    run, basis, vts = views
    session = _session(out / "relighter.onnx")
    P = transfer.projection_operator(basis, *ENV)
    for name, env in stiff_maps(*ENV).items():
        for rname, R in _rotations().items():
            got = session.run(None, {"env": env, "rotation": R.astype(np.float32)})[0]
            mu = P @ transfer.rotate_map(torch.from_numpy(env), torch.from_numpy(R)).reshape(-1, 3)
            want = transfer.images(vts, [transfer.relight_reference(v, mu) for v in vts])
            assert np.isfinite(got).all()
            assert np.array_equal(got[..., 3], want[..., 3])
            if name == "black":
                assert np.abs(got[..., :3]).max() == 0.0
                continue
            err = onnx_export.rel_rmse(got, want)
            assert err <= 1e-4, (name, rname, err)


def test_rotating_the_map_is_rotating_the_light(exported, views):
    """A smooth light in the basis (levels 0–1 lobes), rendered to a map: the graph with R
    against the renderer with the light's lobes rotated by R (a fresh precompute). They differ
    by the bilinear resampling of the map (the projection's own error is the identity's);
    the other convention (Rᵀ) is far off."""
    from relight.lighting import fit
    from relight.render import shading

    out, _ = exported
    run, basis, vts = views
    g = torch.Generator().manual_seed(1)
    coarse = slice(0, 12)
    mu = torch.zeros(len(basis), 3, dtype=torch.float64)
    mu[coarse] = torch.rand(12, 3, generator=g, dtype=torch.float64) + 0.2
    light = fit.Light(basis.axes[coarse], basis.sharpness[coarse], mu[coarse])
    env = fit.render(light, *ENV).float().numpy()
    session = _session(out / "relighter.onnx")

    def relit(lt):
        rgbs = []
        for v in vts:
            total = 0
            for m, tr in enumerate(v.transfers):
                surface = shading.Surface(tr.surface.normals, tr.surface.view,
                                          v.albedo if m == 0 else torch.zeros_like(v.albedo),
                                          v.weights[:, m : m + 1], tr.surface.alpha)
                total = total + shading.shade(surface, lt.axes, lt.sharpness, lt.amplitudes).double()
            rgbs.append(total)
        return transfer.images(vts, rgbs)

    def graph_at(R):
        return session.run(None, {"env": env, "rotation": R.astype(np.float32)})[0]

    baseline = onnx_export.rel_rmse(graph_at(np.eye(3)), relit(light))  # the projection's own error
    R = _rotations()["general"]
    got = graph_at(R)
    right = onnx_export.rel_rmse(got, relit(fit.rotate(light, torch.from_numpy(R))))
    wrong = onnx_export.rel_rmse(got, relit(fit.rotate(light, torch.from_numpy(R.T))))
    # bilinear resampling of a 16 × 32 map (11° pixels) costs ~h²/8σ² ≈ 3 % on these lobes
    # (σ ≈ 21°); at 64 × 128 it is 16 × less
    assert baseline < 0.01 and right < 0.04
    assert wrong > 4 * right


def test_projection_recovers_lights_of_the_basis_and_tracks_nnls():
    """P · map of a map rendered from non-negative basis lobes gives back that map (relative
    L2 on the grid) and its amplitudes; on a smooth sky it stays within 5 % of the NNLS fit
    in irradiance-like terms (the relit error the export reports is measured the same way)."""
    from relight.lighting import fit

    basis = transfer.lobe_basis(levels=2)
    he, we = 32, 64
    P = transfer.projection_operator(basis, he, we)
    B = transfer.cell_averages(basis, he, we)
    g = torch.Generator().manual_seed(0)
    mu = torch.rand(len(basis), 3, generator=g, dtype=torch.float64)
    env = B @ mu  # the cell averages of the light: what a map of it holds
    got = P @ env
    assert float((B @ got - env).norm() / env.norm()) < 1e-2
    assert float((got - mu).norm() / mu.norm()) < 0.1
    smooth = torch.from_numpy(stiff_maps(he, we)["smooth"]).double()
    nnls = fit.fit(smooth, levels=2, peaks="off", iterations=300)
    projected = fit.Light(basis.axes, basis.sharpness, P @ smooth.reshape(-1, 3))
    e_p = fit.errors(smooth, fit.render(projected, he, we))
    e_n = fit.errors(smooth, fit.render(nnls, he, we))
    assert e_p["irradiance_rel_err"] < 0.01 and e_p["rel_l2"] <= e_n["rel_l2"] + 0.01


def test_rank_and_fp16_errors_are_measured_and_hold(small_run, views, tmp_path):
    out = tmp_path / "r8"
    info = onnx_export.export(str(small_run), str(small_run / "scene/sparse"), str(out), ENV, rank=8, fp16=True,
                              nnls_check=False)
    comp = info["compression"]
    assert comp["rank"] == 8 and comp["fp16"] and len(comp["views"]) == 2
    assert 0 < comp["rank_rel_rmse_max"] < 1.0  # rank 8 of 60 lobes under a sun: large, but measured
    # the graph against the uncompressed torch relight: the compression error plus fp16's
    assert info["parity_rel_rmse_max"] <= comp["rank_rel_rmse_max"] + 5e-3
    model = onnx.load(str(out / "relighter.onnx"))
    assert any(i.data_type == onnx.TensorProto.FLOAT16 for i in model.graph.initializer)
    full = onnx_export.export(str(small_run), str(small_run / "scene/sparse"), str(tmp_path / "r60"), ENV,
                              rank=60, nnls_check=False)
    assert full["compression"]["rank_rel_rmse_max"] < 1e-6 and full["parity_rel_rmse_max"] <= 1e-4


def test_clustered_pca_graph_is_what_was_measured_and_beats_the_global_rank(small_run, views, tmp_path):
    """CPCA (Sloan et al. 2003): the graph (pixels stored cluster by cluster, one basis each)
    reproduces the compression error the exporter measured, clusters beat one global basis of
    the same rank, and full rank per cluster is exact."""
    import pytest

    from relight.errors import UserError

    sparse = str(small_run / "scene/sparse")
    cpca = onnx_export.export(str(small_run), sparse, str(tmp_path / "c"), ENV, rank=4, clusters=6, nnls_check=False)
    comp = cpca["compression"]
    assert comp["clusters"] == 6 and all(1 < v["clusters"] <= 6 for v in comp["views"])
    reported = comp["rank_rel_rmse_max"]
    assert 1e-3 < reported < 1.0
    # the graph per view on the exporter's probe cases against the uncompressed torch relight:
    # the worst view's error is the one reported
    run, basis, vts = views
    session = _session(tmp_path / "c/relighter.onnx")
    P = transfer.projection_operator(basis, *ENV)
    rotation = transfer.rotation_y(onnx_export.PROBE_ROTATION_DEG) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(0.3), -np.sin(0.3)], [0.0, np.sin(0.3), np.cos(0.3)]])
    worst = 0.0
    for _, env in onnx_export.probe_maps(None, *ENV):
        for R in (np.eye(3), rotation):
            got = session.run(None, {"env": env, "rotation": R.astype(np.float32)})[0]
            mu = P @ transfer.rotate_map(torch.from_numpy(env), torch.from_numpy(R)).reshape(-1, 3)
            want = transfer.images(vts, [transfer.relight_reference(v, mu) for v in vts])
            worst = max(worst, *(onnx_export.rel_rmse(got[k], want[k]) for k in range(len(vts))))
    assert abs(worst - reported) <= 1e-4 + 1e-3 * reported, (worst, reported)
    assert cpca["parity_rel_rmse_max"] <= reported + 1e-4
    ops = {n.op_type for n in onnx.load(str(tmp_path / "c/relighter.onnx")).graph.node}
    assert not ops & {"Exp", "Log", "Erf", "ScatterND", "ScatterElements"}, ops
    plain = onnx_export.export(str(small_run), sparse, str(tmp_path / "r"), ENV, rank=4, nnls_check=False)
    assert reported < 0.8 * plain["compression"]["rank_rel_rmse_max"]
    full = onnx_export.export(str(small_run), sparse, str(tmp_path / "f"), ENV, rank=60, clusters=3, nnls_check=False)
    assert full["compression"]["rank_rel_rmse_max"] < 1e-6 and full["parity_rel_rmse_max"] <= 1e-4
    with pytest.raises(UserError, match="--clusters"):
        onnx_export.export(str(small_run), sparse, str(tmp_path / "x"), ENV, clusters=4)
