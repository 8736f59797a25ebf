"""Wavelet baselines: 2-D Haar and high-order (Daubechies-4/6, Coiflet) bases, binding tensors.

- `bases`: non-standard orthonormal bases on an r × r square from PyWavelets filters, periodic
  boundaries, the index order, the fast transform.
- `binding`: the binding-coefficient tensor `C_ijk = ∫ ψ_i ψ_j ψ_k` by the thesis's
  algorithms (naive, hierarchical, symmetry, wavelet sliding, vanishing moments), sparse.
- `triple`: triple-product integrals, product matrices and Ng 2004 shading.
- `sphere_map`: the equal-area square parameterisation of the sphere, lat-long maps to
  wavelet coefficients and back.

PyWavelets (`pip install PyWavelets`) supplies the filters.
"""

from relight.wavelets.bases import FAMILIES, basis_images, forward, inverse, num_coeffs
from relight.wavelets.binding import ALGORITHMS, BindingTensor, binding_tensor
from relight.wavelets.sphere_map import direction_to_square, project, square_to_direction, unproject
from relight.wavelets.triple import product_matrix, shade, triple_product

__all__ = [
    "FAMILIES",
    "ALGORITHMS",
    "BindingTensor",
    "basis_images",
    "binding_tensor",
    "direction_to_square",
    "forward",
    "inverse",
    "num_coeffs",
    "product_matrix",
    "project",
    "shade",
    "square_to_direction",
    "triple_product",
    "unproject",
]
