"""Triple-product integrals and Ng-style shading with a sparse binding tensor.

For functions on the unit square given by coefficients in three bases (`bases` conventions,
the tensor's `families` in order), `∫ f g h = Σ_ijk C_ijk f_i g_j h_k`. On the sphere through
the equal-area square of `relight.wavelets.sphere_map`, `∫_{S²} f g h dω = 4π ∫_square f g h`,
which `shade` includes.

Stored entries of a symmetric tensor stand for all their distinct index permutations; the
sums below expand them on the fly (`triple_product`) or once into a product matrix
(`product_matrix`), never into the full N³ list. Computations run in the coefficients' dtype
and device (float64 for the accuracy the tests ask: ≤ 1e-10 relative).
"""

from __future__ import annotations

import math
import warnings

import torch
from jaxtyping import Float
from torch import Tensor

from relight.wavelets.binding import BindingTensor, fresh_permutations, permutations

__all__ = ["triple_product", "product_matrix", "shade"]


def _check(tensor: BindingTensor, *coeffs: Tensor) -> None:
    if not tensor.values.size and tensor.nonzeros:
        raise ValueError("the binding tensor was only counted (materialize=False)")
    for c in coeffs:
        if c.shape[0] != tensor.num_coeffs:
            raise ValueError(
                f"coefficients must be [N = {tensor.num_coeffs}, ...], got {tuple(c.shape)}"
            )


def _entries(tensor: BindingTensor, like: Tensor) -> tuple[Tensor, Tensor]:
    """Stored indices `[nnz, 3]` and values divided by the permutations that repeat them.

    Summing over all `permutations(tensor.symmetry)` counts a stored entry whose permutations
    coincide (equal indices) more than once; the weight undoes that.
    """
    distinct = fresh_permutations(tensor.indices, tensor.symmetry).sum(axis=0)
    weight = tensor.values * distinct / len(permutations(tensor.symmetry))
    idx = torch.as_tensor(tensor.indices, dtype=torch.long, device=like.device)
    return idx, torch.as_tensor(weight, dtype=like.dtype, device=like.device)


def triple_product(
    tensor: BindingTensor, f: Float[Tensor, "N *B"], g: Float[Tensor, "N *B"], h: Float[Tensor, "N *B"]
) -> Float[Tensor, "*B"]:
    """`∫ f g h` over the unit square from coefficients (trailing dims broadcast)."""
    _check(tensor, f, g, h)
    idx, val = _entries(tensor, f)
    shape = torch.broadcast_shapes(f.shape[1:], g.shape[1:], h.shape[1:])
    out = torch.zeros(shape, dtype=f.dtype, device=f.device)
    coeffs = (f, g, h)
    for p in permutations(tensor.symmetry):
        term = coeffs[0][idx[:, p[0]]] * coeffs[1][idx[:, p[1]]] * coeffs[2][idx[:, p[2]]]
        out = out + torch.tensordot(val, term, dims=1)
    return out


def product_matrix(tensor: BindingTensor, f: Float[Tensor, "N"]) -> Tensor:
    """The sparse `[N, N]` matrix `M_jk = Σ_i f_i C_ijk` (coalesced COO), so `∫ f g h = gᵀ M h`.

    `f` is in the first basis of the tensor. Ng et al. 2004 fix the lighting this way and
    shade every point with one sparse matrix–vector product.
    """
    _check(tensor, f)
    if f.dim() != 1:
        raise ValueError(f"f must be one coefficient vector [N], got {tuple(f.shape)}")
    idx, val = _entries(tensor, f)
    rows, cols, vals = [], [], []
    for p in permutations(tensor.symmetry):
        rows.append(idx[:, p[1]])
        cols.append(idx[:, p[2]])
        vals.append(val * f[idx[:, p[0]]])
    n = tensor.num_coeffs
    m = torch.sparse_coo_tensor(
        torch.stack([torch.cat(rows), torch.cat(cols)]), torch.cat(vals), (n, n),
        check_invariants=True,
    )
    return m.coalesce()


def shade(
    tensor: BindingTensor,
    visibility: Float[Tensor, "P N"],
    lighting: Float[Tensor, "N C"],
    brdf: Float[Tensor, "P N"],
) -> Float[Tensor, "P C"]:
    """Ng 2004 triple-product shading: `∫_{S²} V(ω) L(ω) ρ(ω) dω` for P points, C channels.

    `lighting` (first basis) is shared by all points; `visibility` (second basis) and `brdf`
    (third basis, cosine folded in) are per point. All three are coefficients on the
    equal-area square of `sphere_map` (so the result carries its 4π).
    """
    _check(tensor, visibility.T, lighting, brdf.T)
    out = []
    for c in range(lighting.shape[1]):
        # CSR: its sparse × dense product is ~13× faster than COO's on the CPU (64² Haar)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta", UserWarning)
            m = product_matrix(tensor, lighting[:, c]).to_sparse_csr()
        out.append(((m @ brdf.T) * visibility.T).sum(dim=0))
    return 4 * math.pi * torch.stack(out, dim=-1)
