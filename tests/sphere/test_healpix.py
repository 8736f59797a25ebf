"""HEALPix centres, neighbours and index conversions against healpy (the dev-only oracle)."""

from __future__ import annotations

import math
import re

import healpy as hp
import numpy as np
import pytest
import torch

from relight.sphere import healpix
from relight.sphere.directions import frame


# The documented axis mapping, written out independently of the module:
# world x = healpy x, world y = healpy z, world z = −healpy y.
MAPPING = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

NSIDES = [1, 2, 4, 8, 64]


def healpy_centers(nside: int, nest: bool) -> np.ndarray:
    pix = np.arange(hp.nside2npix(nside))
    return np.stack(hp.pix2vec(nside, pix, nest=nest), axis=-1) @ MAPPING.T


@pytest.mark.parametrize("nest", [False, True])
@pytest.mark.parametrize("nside", NSIDES)
def test_centers_match_healpy(nside, nest):
    c = healpix.centers(nside, nest=nest)
    assert c.shape == (12 * nside * nside, 3) and c.dtype == torch.float64
    np.testing.assert_allclose(c.numpy(), healpy_centers(nside, nest), rtol=0, atol=1e-12)
    np.testing.assert_allclose(torch.linalg.vector_norm(c, dim=-1).numpy(), 1.0, atol=1e-15)


def test_mapping_is_the_documented_proper_rotation():
    R = healpix.HEALPIX_TO_WORLD
    np.testing.assert_array_equal(R.numpy(), MAPPING)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-15)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), rtol=0, atol=0)
    # The same local frame as quadrature.product_rule's default pole and sh.py.
    assert torch.equal(R, frame(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)))
    # healpy's north pole is world +Y: the first ring (4 pixels) is the topmost.
    c = healpix.centers(4)
    assert torch.all(c[:4, 1] == c[:, 1].max()) and torch.all(c[-4:, 1] == c[:, 1].min())


def test_lat_long_azimuth_relation():
    # Documented: u = atan2(d.x, −d.z)/2π (DESIGN.md) equals (1/4 − φ/2π) mod 1 with healpy's φ.
    nside = 8
    d = healpix.centers(nside).numpy()
    _, phi = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)))
    u = np.mod(np.arctan2(d[:, 0], -d[:, 2]) / (2 * np.pi), 1.0)
    expected = np.mod(0.25 - phi / (2 * np.pi), 1.0)
    circular = np.abs(np.mod(u - expected + 0.5, 1.0) - 0.5)
    assert circular.max() < 1e-14


def test_dtype_and_orders_agree():
    nside = 16
    ring = healpix.centers(nside)
    nest = healpix.centers(nside, nest=True)
    pix = torch.arange(healpix.npix(nside))
    torch.testing.assert_close(nest[healpix.ring2nest(nside, pix)], ring, rtol=0, atol=1e-15)
    c32 = healpix.centers(nside, dtype=torch.float32)
    assert c32.dtype == torch.float32
    torch.testing.assert_close(c32, ring.float(), rtol=0, atol=0)


@pytest.mark.parametrize("nside", [1, 2, 16, 1024])
def test_counts_solid_angle_and_spacing(nside):
    n = healpix.npix(nside)
    assert n == hp.nside2npix(nside)
    assert healpix.pixel_solid_angle(nside) * n == pytest.approx(4 * math.pi, rel=1e-15)
    assert healpix.pixel_solid_angle(nside) == pytest.approx(hp.nside2pixarea(nside), rel=1e-15)
    assert healpix.angular_spacing(nside) == pytest.approx(hp.nside2resol(nside), rel=1e-15)


def test_levels():
    for level in range(12):
        assert healpix.nside_for_level(level) == hp.order2nside(level)
    for bad in [-1, 30, 1.0, True, "2"]:
        with pytest.raises(ValueError, match=re.escape(repr(bad))):
            healpix.nside_for_level(bad)


@pytest.mark.parametrize("nest", [False, True])
@pytest.mark.parametrize("nside", [1, 2, 4, 8, 32])
def test_neighbours_match_healpy(nside, nest):
    nb = healpix.neighbours(nside, nest=nest)
    assert nb.shape == (12 * nside * nside, 8) and nb.dtype == torch.int64
    ref = hp.get_all_neighbours(nside, np.arange(hp.nside2npix(nside)), nest=nest).T
    np.testing.assert_array_equal(nb.numpy(), ref)
    # As documented: one missing neighbour for each of the 24 pixels at the 8 three-face vertices.
    assert (nb == -1).sum().item() == 24


@pytest.mark.parametrize("nside", [1, 2, 4, 16, 64])
def test_index_conversions_match_healpy(nside):
    pix = np.arange(hp.nside2npix(nside))
    n2r = healpix.nest2ring(nside, torch.from_numpy(pix))
    r2n = healpix.ring2nest(nside, torch.from_numpy(pix))
    np.testing.assert_array_equal(n2r.numpy(), hp.nest2ring(nside, pix))
    np.testing.assert_array_equal(r2n.numpy(), hp.ring2nest(nside, pix))
    torch.testing.assert_close(healpix.ring2nest(nside, n2r), torch.from_numpy(pix))
    # Arbitrary index shapes are kept.
    some = torch.tensor([[0, pix[-1]], [pix[len(pix) // 2], 3 % len(pix)]])
    assert healpix.nest2ring(nside, some).shape == (2, 2)


@pytest.mark.parametrize("bad", [0, -2, 3, 6, 2**30, 2.0, True, "4", None])
def test_bad_nside_raises_naming_the_value(bad):
    calls = [
        lambda: healpix.centers(bad),
        lambda: healpix.neighbours(bad),
        lambda: healpix.npix(bad),
        lambda: healpix.pixel_solid_angle(bad),
        lambda: healpix.angular_spacing(bad),
        lambda: healpix.nest2ring(bad, torch.zeros(1, dtype=torch.int64)),
        lambda: healpix.ring2nest(bad, torch.zeros(1, dtype=torch.int64)),
    ]
    for call in calls:
        with pytest.raises(ValueError, match=re.escape(f"got {bad!r}")):
            call()


def test_bad_pixel_indices_raise():
    for convert in (healpix.nest2ring, healpix.ring2nest):
        with pytest.raises(ValueError, match=r"\[0, 48\)"):
            convert(2, torch.tensor([0, 48]))
        with pytest.raises(ValueError, match=r"\[0, 48\)"):
            convert(2, torch.tensor([-1]))
        with pytest.raises(ValueError, match="integers"):
            convert(2, torch.tensor([1.0]))
    assert healpix.nest2ring(2, torch.tensor([5], dtype=torch.int32)).dtype == torch.int64


def test_numpy_integer_nside_is_accepted():
    assert healpix.centers(np.int64(2)).shape == (48, 3)


@pytest.mark.slow
@pytest.mark.parametrize("nest", [False, True])
def test_centers_match_healpy_at_nside_1024(nest):
    c = healpix.centers(1024, nest=nest).numpy()
    np.testing.assert_allclose(c, healpy_centers(1024, nest), rtol=0, atol=1e-12)
