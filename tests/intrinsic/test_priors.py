"""Priors: neighbour pairs, whitened metric, entropy, contour and the learned light prior."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from relight.intrinsic import priors

F64 = torch.float64


def test_neighbour_differences_match_a_loop():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(6, 7)))
    mask = torch.from_numpy(rng.uniform(size=(6, 7)) > 0.3)
    expected = []
    for di, dj in priors.OFFSETS:
        for i in range(6):
            for j in range(7):
                q = (i + di, j + dj)
                if 0 <= q[0] < 6 and 0 <= q[1] < 7 and mask[i, j] and mask[q]:
                    expected.append(float(x[q] - x[i, j]))
    got = priors.neighbour_differences(x, mask)
    assert sorted(got.tolist()) == pytest.approx(sorted(expected))


def test_whitened_metric():
    d = torch.tensor([0.3, -0.1, 0.4], dtype=F64)
    gray = d.mean()
    expected = 3 * gray**2 + 5.0 * ((d - gray) ** 2).sum()
    assert float((priors.whiten(d, 5.0) ** 2).sum()) == pytest.approx(float(expected))


def test_parsimony_prefers_few_reflectances_and_matches_pairwise():
    rng = np.random.default_rng(1)
    two = torch.from_numpy(np.repeat(rng.normal(size=(2, 3)), 100, axis=0))
    spread = torch.from_numpy(rng.normal(size=(200, 3)))
    assert float(priors.parsimony(two, 0.1, 4.0)) < float(priors.parsimony(spread, 0.1, 4.0))
    # Against the direct N × N × 3 form.
    y = priors.whiten(spread, 4.0)
    d2 = ((y[:, None] - y[None]) ** 2).sum(-1)
    direct = -torch.log(torch.exp(-d2 / (4 * 0.1**2)).mean())
    assert float(priors.parsimony(spread, 0.1, 4.0)) == pytest.approx(float(direct), rel=1e-10)
    # log(2): two equally frequent, far apart reflectances.
    far = torch.cat([torch.zeros(50, 3), torch.full((50, 3), 10.0)]).to(F64)
    assert float(priors.parsimony(far, 0.1, 4.0)) == pytest.approx(np.log(2.0), rel=1e-9)


def test_shape_priors():
    n = torch.nn.functional.normalize(torch.tensor([[0.6, 0.0, 0.8], [0.0, -1.0, 1e-9]], dtype=F64), dim=-1)
    outward = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=F64)
    assert float(priors.contour(n, outward)) == pytest.approx((1 - 0.6 + 1e-18) / 2, abs=1e-9)
    assert float(priors.flatness(torch.tensor([[0.0, 0.0, 1.0]]))) == 0.0
    assert torch.isfinite(priors.flatness(torch.tensor([[1.0, 0.0, 0.0]])))
    assert float(priors.contour(torch.zeros(0, 3), torch.zeros(0, 3))) == 0.0


def test_light_prior():
    prior = priors.LightPrior.load()
    data = json.loads(priors.LIGHT_PRIOR.read_text())
    assert prior.axes.shape == (12, 3) and prior.mean.shape == (36,)
    assert data["samples"] >= 100 and len(data["maps"]) >= 10
    theta = prior.mean.reshape(12, 3) + 3.7  # scale-free: a constant offset costs nothing
    assert float(prior(theta)) == pytest.approx(0.0, abs=1e-12)
    worse = theta.clone()
    worse[0] += 5.0
    assert float(prior(worse)) > 0.0
    # the learned covariance is positive definite
    assert float(torch.linalg.eigvalsh(torch.linalg.inv(prior.precision)).min()) > 0.0


def test_gradcheck_of_the_priors():
    rng = np.random.default_rng(2)
    log_r = torch.from_numpy(rng.normal(size=(5, 6, 3))).requires_grad_(True)
    mask = torch.from_numpy(rng.uniform(size=(5, 6)) > 0.2)
    assert torch.autograd.gradcheck(lambda x: priors.reflectance_smoothness(x, mask, 0.1, 4.0), (log_r,))
    samples = torch.from_numpy(rng.normal(size=(20, 3))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: priors.parsimony(x, 0.3, 4.0), (samples,))
    assert torch.autograd.gradcheck(lambda x: priors.absolute_reflectance(x, 0.5), (samples,))
    curv = torch.from_numpy(rng.normal(size=(5, 6))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: priors.curvature_smoothness(x, mask, 0.01), (curv,))
