"""2-D non-standard bases: orthonormality, fast transform against the basis images, PyWavelets."""

from __future__ import annotations

import numpy as np
import pytest
import pywt
import torch

from relight.wavelets import bases


FAMILIES = bases.FAMILIES


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("res", [2, 4, 16])
def test_orthonormal_on_the_unit_square(name, res):
    b = bases.basis_images(name, res).reshape(res * res, -1)
    gram = b @ b.T / res**2  # ∫ ψ_i ψ_j, pixel area 1/r²
    np.testing.assert_allclose(gram, np.eye(res * res), atol=1e-13)


@pytest.mark.parametrize("name", FAMILIES)
def test_transform_matches_basis_images_and_inverts(name):
    res = 8
    images = torch.as_tensor(bases.basis_images(name, res))
    eye = torch.eye(res * res, dtype=torch.float64)
    torch.testing.assert_close(bases.forward(images, name), eye, atol=1e-13, rtol=0)
    x = torch.randn(2, 3, res, res, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(bases.inverse(bases.forward(x, name), name), x, atol=1e-13, rtol=0)
    # f_i = ∫ f ψ_i on the unit square
    want = torch.einsum("...yx,iyx->...i", x, images) / res**2
    torch.testing.assert_close(bases.forward(x, name), want, atol=1e-13, rtol=0)


@pytest.mark.parametrize("name", FAMILIES)
def test_one_level_is_pywavelets_periodization(name):
    x = np.random.default_rng(0).normal(size=16)
    taps = len(bases.family(name).h)
    approx, detail = pywt.dwt(x, name, mode="periodization")
    ours = bases._analysis(bases.family(name), 16) @ np.roll(x, taps // 2 - 1)
    np.testing.assert_allclose(ours, np.concatenate([approx, detail]), atol=1e-13)


@pytest.mark.parametrize("name", FAMILIES)
def test_translates_are_circular_shifts(name):
    res = 16
    for (kind, level), v in bases.functions_1d(name, res).items():
        for t in range(2**level):
            np.testing.assert_allclose(v[t], np.roll(v[0], t * res // 2**level), atol=1e-14)


def test_haar_values_are_exact_powers_of_two():
    images = bases.basis_images("haar", 16)
    for i in range(1, 256):
        level = int(np.log2(i)) // 2
        vals = np.unique(np.abs(images[i]))
        assert set(vals) - {0.0} == {2.0**level}  # level 0 covers the whole square
    assert (images[0] == 1).all()


def test_index_layout():
    assert bases.index(0, 0, 0, 0) == 1
    assert bases.index(1, 2, 1, 1) == 4 * 3 + 3
    level, kind, ty, tx = bases.unindex(np.arange(1, 4**4))
    np.testing.assert_array_equal(
        [bases.index(*map(int, q)) for q in zip(level, kind, ty, tx)], np.arange(1, 4**4)
    )


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="power of two"):
        bases.basis_images("haar", 12)
    with pytest.raises(ValueError, match="unknown wavelet"):
        bases.family("nope")
    with pytest.raises(ValueError, match="not orthogonal"):
        bases.family("bior2.2")
