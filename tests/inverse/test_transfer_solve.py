"""The packed transfer against the renderer, and the inverse problem's solvers against
independent references (scipy's NNLS, known answers)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch

from relight.inverse import solve
from relight.inverse import transfer as transfer_module
from relight.inverse.transfer import TransferMatrix, pack
from relight.render import shading


def _surface(P: int, seed: int = 0, alpha: float = 0.3):
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(P, 3, generator=g), dim=-1)
    v = torch.nn.functional.normalize(n + 0.8 * torch.randn(P, 3, generator=g), dim=-1)
    albedo = torch.rand(P, 3, generator=g)
    spec = torch.rand(P, 1, generator=g)
    return shading.Surface(n, v, albedo, spec, torch.full((P,), alpha))


def _lobes(J: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    xi = torch.nn.functional.normalize(torch.randn(J, 3, generator=g), dim=-1)
    lam = torch.exp(torch.empty(J).uniform_(0.0, 7.0, generator=g))  # 1 … 1100, sun-like included
    mu = torch.rand(J, 3, generator=g)
    return xi, lam, mu


def test_pack_equals_shading_relight(storage):
    s = _surface(300)
    xi, lam, mu = _lobes(40)
    reference = shading.relight(shading.precompute(s, xi, lam), mu)
    t = pack([s], xi, lam, [0.3])
    ours = t.radiance(mu, s.albedo, s.specular)
    assert torch.allclose(ours, reference, rtol=1e-5, atol=1e-6 * float(reference.abs().max()))


def test_pack_stacks_surfaces_and_append_adds_columns(storage):
    a, b = _surface(50, 2), _surface(70, 3)
    xi, lam, mu = _lobes(20)
    whole = pack([a, b], xi, lam, [0.3])
    parts = [pack([s], xi, lam, [0.3]).radiance(mu, s.albedo, s.specular) for s in (a, b)]
    albedo, spec = torch.cat([a.albedo, b.albedo]), torch.cat([a.specular, b.specular])
    assert torch.allclose(whole.radiance(mu, albedo, spec), torch.cat(parts), rtol=1e-6, atol=1e-7)
    left = pack([a, b], xi[:12], lam[:12], [0.3])
    assert left.append(pack([a, b], xi[12:], lam[12:], [0.3])) is left  # in place
    assert left.lobes == 20 and left.report["lobes"] == 20
    assert torch.allclose(left.radiance(mu, albedo, spec), whole.radiance(mu, albedo, spec), rtol=1e-6, atol=1e-7)


@pytest.fixture(params=["csr", "dense"])
def storage(request, monkeypatch):
    """Both storages of a TransferMatrix: CSR for any density, or dense for any."""
    monkeypatch.setattr(transfer_module, "DENSE_FRACTION", 1.0 if request.param == "csr" else 0.0)
    return request.param


def test_product_gradient_and_rows_match_dense(storage):
    g = torch.Generator().manual_seed(0)
    dense = torch.rand(60, 15, generator=g) * (torch.rand(60, 15, generator=g) < 0.3)
    rows, cols = torch.nonzero(dense, as_tuple=True)
    m = TransferMatrix.from_triplets(rows, cols, dense[rows, cols], (60, 15))
    assert (m.dense is not None) == (storage == "dense")
    x = torch.rand(15, 3, generator=g, requires_grad=True)
    weight = torch.rand(60, 3, generator=g)
    (m.mm(x) * weight).sum().backward()
    assert torch.allclose(x.grad, dense.T @ weight, rtol=1e-5)
    assert torch.allclose(m.rows(torch.tensor([3, 7, 59])), dense[[3, 7, 59]])
    assert m.nnz == int((dense != 0).sum())
    restored = TransferMatrix.from_tensors(m.tensors("x"), "x", (60, 15))
    assert torch.equal(restored.to_dense(), m.to_dense())


def test_matrix_sums_repeats_flushes_subnormals_and_stacks(storage):
    g = torch.Generator().manual_seed(1)
    rows = torch.randint(0, 40, (500,), generator=g)
    cols = torch.randint(0, 17, (500,), generator=g)
    values = torch.rand(500, generator=g)
    values[:20] = 1e-40  # subnormal in float32: left out
    dense = torch.zeros(40, 17, dtype=torch.float64).index_put_((rows[20:], cols[20:]), values[20:].double(), accumulate=True)
    m = TransferMatrix.from_triplets(rows, cols, values, (40, 17))
    assert torch.allclose(m.to_dense().double(), dense, rtol=1e-6)
    if storage == "csr":
        assert torch.allclose(m.transpose.to_dense().double(), dense.T, rtol=1e-6)
    assert m.nnz == int((dense != 0).sum())
    stacked = TransferMatrix.vstack([m.parts(), m.parts()], 17)
    assert torch.allclose(stacked.to_dense().double(), torch.cat([dense, dense]), rtol=1e-6)
    wide = TransferMatrix.from_dense(torch.cat([dense, dense], 1).float())
    assert torch.allclose(wide.to_dense().double(), torch.cat([dense, dense], 1), rtol=1e-6)


def test_box_qp_matches_scipy_nnls_and_respects_bounds():
    g = torch.Generator().manual_seed(4)
    T, K = 200, 5
    A = torch.randn(T, 9, K, generator=g, dtype=torch.float64)
    G = A.transpose(1, 2) @ A + 1e-6 * torch.eye(K, dtype=torch.float64)
    b = torch.randn(T, K, generator=g, dtype=torch.float64) * 3
    x = solve.box_qp(G, b, torch.full((K,), 1e30, dtype=torch.float64))
    for i in range(0, T, 10):
        L = np.linalg.cholesky(G[i].numpy())
        reference = scipy.optimize.nnls(L.T, np.linalg.solve(L, b[i].numpy()))[0]
        assert np.allclose(x[i].numpy(), reference, atol=1e-8)
    capped = solve.box_qp(G, b, torch.full((K,), 0.1, dtype=torch.float64))
    assert float(capped.max()) <= 0.1 and float(capped.min()) >= 0.0


def test_spd_solve_stiff_scales():
    g = torch.Generator().manual_seed(5)
    A = torch.randn(50, 6, 6, generator=g, dtype=torch.float64)
    G = A @ A.transpose(1, 2) + torch.eye(6, dtype=torch.float64)
    for scale in (1e-30, 1.0, 1e30):
        b = torch.randn(50, 6, generator=g, dtype=torch.float64)
        x = solve.spd_solve(G * scale, b * scale)
        assert torch.allclose(x, torch.linalg.solve(G, b), rtol=1e-8, atol=1e-10)


def _linear_problem(seed: int = 0, texels: int = 40, per_texel: int = 12, lobes: int = 10, M: int = 2):
    """Random transfer, known materials and light: pixels of each texel see it from random
    responses, so the per-texel problems are well posed."""
    g = torch.Generator().manual_seed(seed)
    P = texels * per_texel
    texel = torch.arange(texels).repeat_interleave(per_texel)
    D = torch.rand(P, lobes, generator=g)
    S = [torch.rand(P, lobes, generator=g) ** 4 for _ in range(M)]
    from relight.inverse.transfer import PackedTransfer

    def sparse(x):
        rows, cols = torch.nonzero(x > 0, as_tuple=True)
        return TransferMatrix.from_triplets(rows, cols, x[rows, cols], tuple(x.shape))

    transfer = PackedTransfer(sparse(D), [sparse(s) for s in S])
    mu = torch.rand(lobes, 3, generator=g) + 0.2
    albedo = torch.rand(texels, 3, generator=g) * 0.9
    weights = torch.rand(texels, M, generator=g)
    rgb = transfer.radiance(mu, albedo[texel], weights[texel]).detach()
    return transfer, texel, mu, albedo, weights, rgb


def test_material_step_recovers_known_materials():
    transfer, texel, mu, albedo, weights, rgb = _linear_problem()
    T, M = albedo.shape[0], weights.shape[1]
    position = np.random.default_rng(0).normal(size=(T, 3))
    groups = solve.texel_groups(position, 0.5, 2)
    x, gbar = solve.material_step(transfer, mu, rgb, solve.pixel_weights(rgb), texel, T, groups,
                                  torch.zeros(3 + M), torch.tensor([1.0] * 3 + [10.0] * M))
    assert torch.allclose(x[:, :3], albedo, atol=1e-4)
    assert torch.allclose(x[:, 3:], weights, atol=1e-4)
    assert torch.isfinite(gbar).all()


@pytest.mark.parametrize("row_chunk", [8192, 7])
def test_light_step_recovers_known_light(row_chunk, monkeypatch):
    """The light from exact data, its normal equations in one chunk of rows and in chunks of 7."""
    monkeypatch.setattr(solve, "ROW_CHUNK", row_chunk)
    transfer, texel, mu, albedo, weights, rgb = _linear_problem(seed=1)
    g = torch.Generator().manual_seed(0)
    estimate, level = solve.light_step(transfer, rgb, solve.pixel_weights(rgb), texel, albedo, weights,
                                       torch.zeros_like(mu), 0.0, 0.0, 10**6, g, None, 3000)
    assert level > 0
    assert torch.allclose(estimate, mu, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize("rho", [0.0, 1e6])
def test_material_step_stiff_priors_finite(rho):
    transfer, texel, mu, albedo, weights, rgb = _linear_problem(seed=2)
    T, M = albedo.shape[0], weights.shape[1]
    groups = solve.texel_groups(np.random.default_rng(1).normal(size=(T, 3)), 0.5, 3)
    x, _ = solve.material_step(transfer, mu, rgb, solve.pixel_weights(rgb), texel, T, groups,
                               torch.full((3 + M,), rho), torch.tensor([1.0] * 3 + [4.0] * M))
    assert torch.isfinite(x).all() and float(x.min()) >= 0
    if rho > 0:  # an overwhelming prior: weights take the object's value, albedo its finest group's
        assert float(x[:, 3:].std(0).max()) < 1e-3
        assert torch.allclose(x[:, :3], solve.group_means(x[:, :3], groups[-1]), atol=1e-3)


def test_black_images_give_zero_not_nan():
    transfer, texel, mu, albedo, weights, rgb = _linear_problem(seed=3)
    zero = torch.zeros_like(rgb)
    w = solve.pixel_weights(zero)
    assert torch.isfinite(w).all()
    T, M = albedo.shape[0], weights.shape[1]
    x, _ = solve.material_step(transfer, mu, zero, w, texel, T, [torch.zeros(T, dtype=torch.long)],
                               torch.full((3 + M,), 0.01), torch.tensor([1.0] * 3 + [4.0] * M))
    assert torch.isfinite(x).all() and float(x.abs().max()) < 1e-6


@pytest.mark.parametrize("chunk,row_chunk", [(2048, 8192), (5, 7)])
def test_reduced_light_step_is_the_joint_gauss_newton_step(chunk, row_chunk, monkeypatch):
    """With the materials free (inside their bounds) and the step inside μ ≥ 0, the reduced
    step equals the μ part of the joint Gauss–Newton step on (albedo, weights, μ), solved
    densely in float64 with the same ridges (the Schur complement in one chunk of texels and
    the Jacobians in one chunk of rows, and in chunks of 5 texels and 7 rows)."""
    monkeypatch.setattr(solve, "SCHUR_CHUNK", chunk)
    monkeypatch.setattr(solve, "ROW_CHUNK", row_chunk)
    transfer, texel, mu, albedo, weights, rgb = _linear_problem(seed=3, texels=12, per_texel=8, lobes=6)
    g = torch.Generator().manual_seed(4)
    T, M, J = albedo.shape[0], weights.shape[1], mu.shape[0]
    mu_c = mu * (1 + 0.1 * torch.rand(J, 3, generator=g))
    a_c = albedo * (1 + 0.1 * torch.rand(T, 3, generator=g))
    w_c = weights * (1 + 0.1 * torch.rand(T, M, generator=g))
    weight = solve.pixel_weights(rgb)
    ridge, mat_ridge = 1e-3, torch.full((3 + M,), 1e-4)
    upper = torch.tensor([10.0] * (3 + M))
    mu0 = torch.full_like(mu, 0.5)
    new = solve.light_reduced_step(transfer, rgb, weight, texel, T, a_c, w_c, mu_c, mu0, ridge, 0.0, mat_ridge,
                                   upper, 10**6, torch.Generator().manual_seed(0), 0.0, 1.0)

    def f(a, w, m):
        return transfer.radiance(m, a[texel], w[texel])

    args = (a_c.double(), w_c.double(), mu_c.double())
    jac = torch.autograd.functional.jacobian(lambda a, w, m: f(a.float(), w.float(), m.float()).double(), args)
    P = rgb.shape[0]
    Jm = torch.cat([j.reshape(P * 3, -1) for j in jac], 1)  # [P·3, T·3 + T·M + J·3]
    om = (weight.double() / P).repeat_interleave(3)
    r = (rgb.double() - f(a_c, w_c, mu_c).double()).reshape(-1)
    Hs = Jm.T @ (om[:, None] * Jm)
    grad = Jm.T @ (om * r)
    nx = T * 3 + T * M
    diag = torch.cat([mat_ridge[:3].double().repeat(T), mat_ridge[3:].double().repeat(T), torch.full((J * 3,), ridge)])
    grad[nx:] += ridge * (mu0.double() - mu_c.double()).reshape(-1)
    step = torch.linalg.solve(Hs + torch.diag(diag), grad)
    expected = mu_c.double() + step[nx:].reshape(J, 3)
    assert (expected > 0).all()
    assert torch.allclose(new.double(), expected, rtol=1e-3, atol=1e-4), (new - expected).abs().max()
