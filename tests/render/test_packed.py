"""Plan / evaluate split and the packed transfer: against the blocks' own loop, reuse of a
plan under new materials, gradients, subnormal flushing, devices."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from relight.lighting import fit
from relight.render import packed, shading
from relight.sphere.directions import normalize

F64 = torch.float64


def _surface(P=300, seed=0, dtype=F64, alpha=None):
    g = torch.Generator().manual_seed(seed)
    n = normalize(torch.randn(P, 3, dtype=F64, generator=g))
    wo = normalize(n + 1.2 * normalize(torch.randn(P, 3, dtype=F64, generator=g)))
    albedo = 0.5 * torch.rand(P, 3, dtype=F64, generator=g)
    specular = torch.rand(P, 1, dtype=F64, generator=g)
    a = 0.05 + 0.5 * torch.rand(P, dtype=F64, generator=g) if alpha is None else torch.full((P,), alpha, dtype=F64)
    return shading.Surface(*(t.to(dtype) for t in (n, wo, albedo, specular, a)))


def _basis():
    """Two fitted HEALPix levels and a sun."""
    xi = torch.cat([fit.level_lobes(level)[0] for level in range(2)] + [normalize(torch.tensor([[0.3, 0.9, 0.1]], dtype=F64))])
    lam = torch.cat([fit.level_lobes(level)[1] for level in range(2)] + [torch.tensor([3e3], dtype=F64)])
    mu = torch.rand(len(lam), 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    return xi, lam, mu


def _loop(transfer, mu, albedo, specular):
    """The relight the packed form replaces: one product per block, float64."""
    P = len(transfer.surface)
    out = []
    for blocks in (transfer.diffuse, transfer.specular):
        acc = torch.zeros(P, mu.shape[-1], dtype=F64)
        for b in blocks:
            acc = acc.index_add(0, b.points, b.values.double() @ mu.double()[b.lobes])
        out.append(acc)
    return albedo.double() * out[0] + specular.double() * out[1]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("preset", ["draft", "high"])
def test_packed_relight_equals_the_block_loop(dtype, preset):
    surface, (xi, lam, mu) = _surface(dtype=dtype), _basis()
    V = torch.rand(len(surface), len(lam), generator=torch.Generator().manual_seed(2)).to(dtype)
    transfer = shading.precompute(surface, xi, lam, V, preset)
    got = shading.relight(transfer, mu)
    ref = _loop(transfer, mu, surface.albedo, surface.specular)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got.double(), ref, rtol=tol, atol=tol * float(ref.abs().max()))
    # per-point materials at relight replace the surface's
    albedo, spec = torch.rand(len(surface), 3, dtype=dtype), torch.rand(len(surface), dtype=dtype)
    got = shading.relight(transfer, mu, albedo=albedo, specular=spec)
    ref = _loop(transfer, mu, albedo, spec[:, None])
    torch.testing.assert_close(got.double(), ref, rtol=tol, atol=tol * float(ref.abs().max()))
    # the packed terms hold each point once and every stored value of the blocks
    for term, blocks in zip(transfer.packed, (transfer.diffuse, transfer.specular), strict=True):
        D = torch.zeros(len(surface), len(lam), dtype=dtype)
        for b in blocks:
            D[b.points[:, None], b.lobes[None]] += b.values
        torch.testing.assert_close(term.dense(), D, rtol=0, atol=float(torch.finfo(dtype).tiny))


def test_plan_serves_new_materials():
    xi, lam, mu = _basis()
    surface = _surface(alpha=0.3)
    p = shading.plan(surface, xi, lam)
    # the same materials: evaluate on the plan is precompute
    a, b = shading.evaluate(p, surface, xi, lam), shading.precompute(surface, xi, lam)
    torch.testing.assert_close(shading.relight(a, mu), shading.relight(b, mu), rtol=0, atol=0)
    # a nearby α on the old plan against a fresh precompute at that α
    moved = dataclasses.replace(surface, alpha=torch.full_like(surface.alpha, 0.33))
    reused = shading.relight(shading.evaluate(p, moved, xi, lam), mu)
    fresh = shading.relight(shading.precompute(moved, xi, lam), mu)
    assert float((reused - fresh).norm() / fresh.norm()) < 0.01
    # and it differs from the old α's render: the values followed α
    assert float((reused - shading.relight(a, mu)).norm() / fresh.norm()) > 0.01


def test_evaluate_checks_its_plan():
    xi, lam, _ = _basis()
    surface = _surface()
    p = shading.plan(surface, xi, lam)
    with pytest.raises(ValueError):
        shading.evaluate(p, _surface(P=10), xi, lam)
    with pytest.raises(ValueError):
        shading.evaluate(p, surface, xi, lam, torch.ones(len(surface), len(lam), dtype=F64))


def test_gradients_through_evaluate_and_packed_relight():
    xi, lam, mu = _basis()
    surface = _surface(P=12)
    p = shading.plan(surface, xi, lam, quality="draft")

    def f(alpha, mu, albedo):
        s = dataclasses.replace(surface, alpha=alpha)
        return shading.relight(shading.evaluate(p, s, xi, lam), mu, albedo=albedo)

    args = (surface.alpha.clone().requires_grad_(), mu.clone().requires_grad_(), surface.albedo.clone().requires_grad_())
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_subnormals_are_flushed_and_empty_columns_dropped():
    tiny = torch.finfo(torch.float32).tiny
    values = torch.tensor([[1.0, tiny / 4, 0.0], [2.0, tiny / 8, 0.0]])
    block = shading.Block(torch.tensor([1, 0]), torch.tensor([0, 2, 4]), values)
    term = packed.pack_blocks([block], 3, 5)
    assert term.buckets[0].values.shape == (1, 1, 2)  # one column left, two points
    out = term.apply(torch.arange(5.0)[:, None] + 1)
    torch.testing.assert_close(out, torch.tensor([[2.0], [1.0], [0.0]]))  # point 2 is in no block


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    xi, lam, mu = _basis()
    surface = _surface(dtype=torch.float32)
    cpu = shading.relight(shading.precompute(surface, xi, lam), mu)
    moved = shading.Surface(*(getattr(surface, f.name).cuda() for f in dataclasses.fields(surface)))
    gpu = shading.relight(shading.precompute(moved, xi, lam), mu)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-5 * float(cpu.abs().max()))
