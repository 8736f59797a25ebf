import math

import torch

from relight.sphere import healpix, quadrature
from relight.visibility import culling


def test_hemisphere_mask_against_quadrature():
    lam = torch.tensor([3.0, 40.0, 400.0], dtype=torch.float64)
    angles = torch.linspace(0.0, math.pi, 61, dtype=torch.float64)
    xi = torch.stack([torch.sin(angles), torch.cos(angles), torch.zeros_like(angles)], -1)
    n = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    for l in lam:
        mask = culling.hemisphere_mask(n, xi, l.expand(len(xi)))[0]
        exact = torch.tensor([
            quadrature.sg_hemisphere_reference(float(l), float(c), False) * float(l) / (2 * math.pi * -math.expm1(-2 * float(l)))
            for c in xi[:, 1]
        ])  # fmt: skip
        clear = (exact - culling.HEMISPHERE_CULL).abs() > 0.5 * culling.HEMISPHERE_CULL
        assert torch.equal(mask[clear], (exact >= culling.HEMISPHERE_CULL)[clear])
    assert culling.hemisphere_mask(torch.zeros(1, 3), xi.float(), torch.full((61,), 1e4)).all()


def test_overlap_angle_solves_the_threshold():
    for lam_a, lam_b in [(7.6, 2.0), (489.0, 16.0), (1e4, 512.0)]:
        angle = culling.overlap_angle(lam_a, lam_b)
        a = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        b = torch.tensor([math.cos(angle), math.sin(angle), 0.0], dtype=torch.float64)
        d = culling.overlap_exponent(a, torch.tensor(lam_a).double(), b, torch.tensor(lam_b).double())
        assert abs(float(d) - math.log(culling.BRDF_CULL)) < 1e-9 or angle == math.pi


def test_binning_table_by_brute_force():
    """Mean overlap counted pair by pair with overlap_exponent, against the table's thresholds."""
    from relight.lighting.fit import level_lobes

    (row,) = culling.binning_table([4.0])
    nside = row["bin_nside"]
    assert row["bins"] == 12 * nside**2 and healpix.angular_spacing(nside) <= 0.5 < healpix.angular_spacing(nside // 2)
    assert row["max_level"] == culling.max_level(4.0) == 2  # λ_2 = 122 ≤ 32·4 < λ_3 = 489
    bins = healpix.centers(nside)
    xi, lam = zip(*[level_lobes(ell) for ell in range(row["max_level"] + 1)])
    xi, lam = torch.cat(xi), torch.cat(lam)
    slack = 0.6 * healpix.angular_spacing(nside)
    d = culling.overlap_exponent(bins[:, None], torch.tensor(4.0).double(), xi[None], lam[None], slack)
    assert abs((d >= math.log(culling.BRDF_CULL)).sum().item() / len(bins) - row["mean_overlapping"]) < 0.5
    assert row["lighting_lobes"] == 252 and row["thesis"]["bins"] == 153
