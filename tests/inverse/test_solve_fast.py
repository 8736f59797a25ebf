"""The solvers' fast paths against their straightforward forms: the compiled per-texel box QP
(`solve.box_qp`) against the batched enumeration (`solve.box_qp_reference`), and the reduced
light step's Schur complement (pixel-row products) against the dense joint Gauss–Newton step,
on random small problems including stiff ones."""

from __future__ import annotations

import pytest
import torch

from relight.inverse import solve
from relight.inverse.transfer import PackedTransfer, TransferMatrix

pytest.importorskip("numba")


def _value(G, b, x):
    return 0.5 * (x * (G @ x[..., None])[..., 0]).sum(-1) - (b * x).sum(-1)


def _stiff_grams(K: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-texel Grams of the kinds the materials step meets: well posed, seen once (rank 1 or
    3 + a relative ridge of 1e-9), nearly singular, unobserved (ridge only), zero albedo
    response (an all-zero row and column but the ridge), HDR scales 1e±30."""
    g = torch.Generator().manual_seed(seed)
    T = 300
    kinds = []
    A = torch.randn(T, 12, K, generator=g, dtype=torch.float64)
    kinds.append((A.transpose(1, 2) @ A, torch.randn(T, K, generator=g, dtype=torch.float64) * 3))
    for rank in (1, min(3, K)):
        A = torch.rand(T, rank, K, generator=g, dtype=torch.float64)
        G = A.transpose(1, 2) @ A
        G = G + 1e-9 * G.diagonal(dim1=1, dim2=2).amax(-1)[:, None, None] * torch.eye(K, dtype=torch.float64)
        kinds.append((G, (A.transpose(1, 2) @ torch.rand(T, rank, 1, generator=g, dtype=torch.float64))[..., 0]))
    A = torch.randn(T, K, K, generator=g, dtype=torch.float64)
    A[:, :, -1] = A[:, :, 0] * (1 + 1e-7)  # two nearly equal columns
    kinds.append((A.transpose(1, 2) @ A + 1e-12 * torch.eye(K, dtype=torch.float64),
                  torch.randn(T, K, generator=g, dtype=torch.float64)))
    kinds.append((torch.diag_embed(torch.rand(T, K, generator=g, dtype=torch.float64) * 1e-3),
                  torch.randn(T, K, generator=g, dtype=torch.float64) * 1e-3))
    A = torch.randn(T, 12, K, generator=g, dtype=torch.float64)
    A[:, :, 0] = 0.0
    G = A.transpose(1, 2) @ A + torch.diag_embed(torch.full((T, K), 1e-9, dtype=torch.float64))
    kinds.append((G, torch.randn(T, K, generator=g, dtype=torch.float64)))
    for scale in (1e30, 1e-30):
        A = torch.randn(T, 12, K, generator=g, dtype=torch.float64)
        kinds.append(((A.transpose(1, 2) @ A) * scale ** 2, torch.randn(T, K, generator=g, dtype=torch.float64) * scale))
    return torch.cat([G for G, _ in kinds]), torch.cat([b for _, b in kinds])


@pytest.mark.parametrize("K", [1, 3, 6, 8])
def test_box_qp_compiled_equals_reference(K):
    G, b = _stiff_grams(K, seed=K)
    for upper in (torch.full((K,), 1e30, dtype=torch.float64), torch.tensor([0.95, 4.0] * 4, dtype=torch.float64)[:K]):
        fast = solve.box_qp(G, b, upper)
        slow = solve.box_qp_reference(G, b, upper)
        assert torch.isfinite(fast).all()
        assert float(fast.min()) >= 0.0 and bool((fast <= upper).all())
        # the same point where it is well defined; the same value everywhere (nearly singular
        # systems' minimisers are not well defined, their values are)
        scale = G.diagonal(dim1=1, dim2=2).amax(-1) * (slow.abs().amax(-1) + 1e-300) ** 2 + (b * slow).abs().sum(-1)
        assert bool(((_value(G, b, fast) - _value(G, b, slow)).abs() <= 1e-8 * scale + 1e-300).all())
        well = slice(0, 300)
        assert torch.allclose(fast[well], slow[well], rtol=1e-9, atol=1e-12)
        assert float((fast == slow).double().mean()) > 0.9  # mostly bit for bit


def test_box_qp_nonfinite_inputs_give_zero_in_both():
    G, b = _stiff_grams(6, seed=0)
    G, b = G[:4].clone(), b[:4].clone()
    G[0, 2, 3] = float("nan")
    G[1, 1, 1] = float("inf")
    b[2, 5] = float("nan")
    b[3, 0] = float("-inf")
    upper = torch.full((6,), 2.0, dtype=torch.float64)
    assert torch.equal(solve.box_qp(G, b, upper), torch.zeros(4, 6, dtype=torch.float64))
    assert torch.equal(solve.box_qp_reference(G, b, upper), torch.zeros(4, 6, dtype=torch.float64))


def test_box_qp_keeps_float32_and_matches_reference():
    G, b = _stiff_grams(6, seed=3)
    upper = torch.full((6,), 5.0)
    fast = solve.box_qp(G.float(), b.float(), upper)
    assert fast.dtype == torch.float32
    assert torch.equal(fast[:300], solve.box_qp_reference(G.float(), b.float(), upper)[:300]) or torch.allclose(
        fast[:300], solve.box_qp_reference(G.float(), b.float(), upper)[:300], rtol=1e-6)


def _problem(seed: int, counts: list[int], lobes: int, M: int):
    g = torch.Generator().manual_seed(seed)
    texel = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    P = len(texel)

    def sparse(x):
        rows, cols = torch.nonzero(x > 0, as_tuple=True)
        return TransferMatrix.from_triplets(rows, cols, x[rows, cols], tuple(x.shape))

    D = torch.rand(P, lobes, generator=g)
    S = [torch.rand(P, lobes, generator=g) ** 4 for _ in range(M)]
    transfer = PackedTransfer(sparse(D), [sparse(s) for s in S])
    mu = torch.rand(lobes, 3, generator=g) + 0.5
    albedo = torch.rand(len(counts), 3, generator=g) * 0.8 + 0.1
    weights = torch.rand(len(counts), M, generator=g) * 0.5 + 0.1
    rgb = transfer.radiance(mu, albedo[texel], weights[texel]).detach()
    rgb = rgb * (1 + 0.05 * torch.randn(P, 3, generator=g))
    return transfer, texel, mu, albedo, weights, rgb, g


@pytest.mark.parametrize("per_channel", [False, True])
@pytest.mark.parametrize("chunk,row_chunk", [(2048, 8192), (3, 5)])
def test_reduced_step_schur_equals_dense_with_held_materials(per_channel, chunk, row_chunk, monkeypatch):
    """Texels seen by one pixel and by many, materials at their bounds (zero albedo, a weight at
    its cap: held, as the step's contract says), per-pixel or per-channel weights, noisy data:
    the step equals the μ part of the dense joint Gauss–Newton step over the free materials and
    μ (inside μ ≥ 0), in one chunk and in chunks of 3 texels / 5 rows."""
    monkeypatch.setattr(solve, "SCHUR_CHUNK", chunk)
    monkeypatch.setattr(solve, "ROW_CHUNK", row_chunk)
    counts = [1, 1, 2, 7, 1, 12, 3, 1, 5, 9]
    M, J = 2, 5
    transfer, texel, mu, albedo, weights, rgb, g = _problem(11, counts, J, M)
    T, P = len(counts), len(texel)
    upper = torch.tensor([0.95] * 3 + [0.8] * M)
    albedo[3, 1] = 0.0  # at the lower bound
    albedo[5] = 0.0  # a black texel
    weights[6, 0] = 0.8  # at the cap
    mu_c = mu * (1 + 0.05 * torch.rand(J, 3, generator=g))
    weight = solve.pixel_weights(rgb)
    if per_channel:
        weight = weight[:, None] * (0.5 + torch.rand(P, 3, generator=g))
    ridge, mat_ridge = 1e-3, torch.full((3 + M,), 1e-3)
    mu0 = torch.full_like(mu, 0.5)
    new = solve.light_reduced_step(transfer, rgb, weight, texel, T, albedo, weights, mu_c, mu0, ridge, 0.0, mat_ridge,
                                   upper, 10**6, torch.Generator().manual_seed(0), 0.0, 1.0)

    def f(a, w, m):
        return transfer.radiance(m.float(), a.float()[texel], w.float()[texel]).double()

    args = (albedo.double(), weights.double(), mu_c.double())
    jac = torch.autograd.functional.jacobian(f, args)
    Jm = torch.cat([j.reshape(P * 3, -1) for j in jac], 1)  # [P·3, T·3 + T·M + J·3]
    x = torch.cat([albedo.reshape(-1), weights.reshape(-1)]).double()
    hi = torch.cat([upper[:3].repeat(T), upper[3:].repeat(T)]).double()
    free = torch.cat([(x > 1e-6 * hi) & (x < hi * (1 - 1e-6)), torch.ones(J * 3, dtype=torch.bool)])
    Jm = Jm[:, free]
    om = (weight.double() / P).repeat_interleave(3) if weight.ndim == 1 else (weight.double() / P).reshape(-1)
    r = (rgb.double() - f(*args)).reshape(-1)
    H = Jm.T @ (om[:, None] * Jm)
    grad = Jm.T @ (om * r)
    diag = torch.cat([mat_ridge[:3].double().repeat(T), mat_ridge[3:].double().repeat(T)])[free[: T * (3 + M)]]
    diag = torch.cat([diag, torch.full((J * 3,), ridge, dtype=torch.float64)])
    grad[-J * 3 :] += ridge * (mu0.double() - mu_c.double()).reshape(-1)
    step = torch.linalg.solve(H + torch.diag(diag), grad)
    expected = mu_c.double() + step[-J * 3 :].reshape(J, 3)
    assert (expected > 0).all()
    assert torch.isfinite(new).all()
    assert torch.allclose(new.double(), expected, rtol=1e-4, atol=1e-5), (new - expected).abs().max()
