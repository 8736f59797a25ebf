"""Binding tensors: every algorithm against the naive pixel sums, symmetry, exact Haar."""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest

from relight.wavelets import bases
from relight.wavelets.binding import binding_tensor


TRIPLES = ["haar", "db2", "db3", "coif1", ("haar", "db2", "db2"), ("db2", "haar", "coif1")]
VARIANTS = [
    (alg, sym, vm)
    for alg in ("naive", "hierarchical", "sliding")
    for sym in (False, True)
    for vm in (False, True)
    if not (alg == "naive" and vm)
]


def haar_count(res: int) -> int:
    """Ordered non-zero 2-D Haar triples by the tripling theorem (see the bench notes)."""
    k = res.bit_length() - 1
    squares = sum(4**l for l in range(k))
    nested = sum(l * 4**l for l in range(k))
    return 1 + 3 * (res * res - 1) + 27 * nested + 6 * squares


@pytest.mark.parametrize("fams", TRIPLES)
@pytest.mark.parametrize("res", [4, 8])
def test_algorithms_agree_with_naive(fams, res):
    ref = binding_tensor(fams, res, "naive", symmetry=False)
    dense = ref.dense()
    assert ref.nonzeros == np.count_nonzero(dense)
    for alg, sym, vm in VARIANTS:
        t = binding_tensor(fams, res, alg, symmetry=sym, vanishing=vm)
        got = t.dense()
        assert t.nonzeros == ref.nonzeros, (alg, sym, vm)
        np.testing.assert_array_equal(got != 0, dense != 0)
        np.testing.assert_allclose(got, dense, atol=1e-13, rtol=0)


@pytest.mark.parametrize("fams", ["db2", "coif1"])
def test_naive_is_the_pixel_sum(fams):
    res = 4
    b = bases.basis_images(fams, res).reshape(res * res, -1)
    want = np.einsum("ip,jp,kp->ijk", b, b, b) / res**2
    got = binding_tensor(fams, res, "naive", symmetry=False).dense()
    np.testing.assert_allclose(got, want, atol=1e-13, rtol=0)


@pytest.mark.parametrize("fams", ["db3", ("haar", "db2", "db2")])
def test_symmetric_in_its_indices(fams):
    c = binding_tensor(fams, 8, "hierarchical", symmetry=False, vanishing=False).dense()
    if isinstance(fams, str):
        for p in itertools.permutations(range(3)):
            np.testing.assert_allclose(c.transpose(p), c, atol=1e-13, rtol=0)
    else:
        np.testing.assert_allclose(c.transpose(0, 2, 1), c, atol=1e-13, rtol=0)
    stored = binding_tensor(fams, 8, "sliding")
    assert stored.symmetry == ("ijk" if isinstance(fams, str) else "jk")
    i, j, k = stored.indices.T
    assert (j <= k).all() and (stored.symmetry == "jk" or (i <= j).all())


@pytest.mark.parametrize("res", [8, 16, 32, 64])
def test_haar_counts_match_the_thesis(res):
    t = binding_tensor("haar", res)
    assert t.nonzeros == haar_count(res) == {8: 1288, 16: 7432, 32: 38920, 64: 192520}[res]


def test_haar_is_exact():
    """Exact rational pixel sums (integer images, Fractions) equal the float64 tensor."""
    res = 8
    images = bases.basis_images("haar", res).reshape(res * res, -1)
    ints = images.astype(np.int64)
    assert (ints == images).all()
    t = binding_tensor("haar", res)
    for (i, j, k), value in zip(t.indices, t.values):
        exact = Fraction(int((ints[i] * ints[j] * ints[k]).sum()), res * res)
        assert Fraction(value) == exact
    # and the sums the sparse tensor omits are exactly zero
    total = np.einsum("ip,jp,kp->ijk", ints, ints, ints)
    assert np.count_nonzero(total) == t.nonzeros


def test_counting_only_gives_the_same_count():
    kept = binding_tensor("db2", 16)
    counted = binding_tensor("db2", 16, materialize=False)
    assert counted.nonzeros == kept.nonzeros and counted.values.size == 0


@pytest.mark.slow
@pytest.mark.parametrize("fams", ["db2", ("haar", "coif1", "coif1")])
def test_algorithms_agree_with_naive_at_16(fams):
    ref = binding_tensor(fams, 16, "naive")
    for alg in ("hierarchical", "sliding"):
        t = binding_tensor(fams, 16, alg)
        assert t.nonzeros == ref.nonzeros
        np.testing.assert_allclose(t.dense(), ref.dense(), atol=1e-12, rtol=0)


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="algorithm"):
        binding_tensor("haar", 4, "fast")
    with pytest.raises(ValueError, match="three"):
        binding_tensor(("haar", "db2"), 4)
