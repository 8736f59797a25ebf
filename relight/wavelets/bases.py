"""2-D non-standard orthonormal wavelet bases on an r × r square (r = 2^k), periodic boundaries.

Families. Any orthogonal PyWavelets filter bank; the ones the thesis compares are
`FAMILIES`: Haar (`'haar'`, 2 taps), Daubechies-4 (`'db2'`, 4 taps, 2 vanishing moments),
Daubechies-6 (`'db3'`, 6 taps, 3) and the Coiflet with 6 taps (`'coif1'`, 2 vanishing moments —
the thesis's "Coiflet-5" is read as this one: the shortest Coiflet, the only one of the
same length as Daubechies-6).

Boundary treatment: periodic (circular) wrapping at every level, down to a single scaling
coefficient (the full decomposition, `k` levels). The periodised filter bank is an exact
orthogonal matrix at every size n ≥ 2 (for n smaller than the filter the taps wrap more than
once, which still sums to an orthogonal matrix; at n = 2 it is the Haar matrix), so the
discrete transform is orthonormal and every level-l function is an exact circular shift, by
multiples of `r / 2^l` pixels, of its translation-0 prototype. The second fact is what the
wavelet-sliding algorithm exploits (`relight.wavelets.binding`).

Basis functions are the discrete (pixel-domain) functions, piecewise constant on the pixels of
the unit square [0, 1]² (pixel area 1/r²): ψ_i is the image whose transform is the i-th unit
coefficient, normalised so that ∫ ψ_i ψ_j = (1/r²) Σ_pixels ψ_i ψ_j = δ_ij. With this scale the
Haar scaling function is 1, a level-l Haar wavelet is ±2^l (Ng et al. 2004) and the binding
coefficients are `C_ijk = ∫ ψ_i ψ_j ψ_k = (1/r²) Σ_pixels ψ_i ψ_j ψ_k`. The coefficients of a
function f on the square are `f_i = ∫ f ψ_i`; images are arrays of pixel values (row y from the
top, column x from the left).

Index order (a contract for `binding` and `triple`): `i = 0` is the constant scaling function;
level l (0 = coarsest) occupies `[4^l, 4^{l+1})` as three blocks of 4^l, type t ∈ {0, 1, 2} =
(x: wavelet, y: scaling), (x: scaling, y: wavelet), (both wavelets), each in row-major order of
the translation: `i = 4^l (1 + t) + 2^l ty + tx`. Every 2-D function is a product
`ψ_i(x, y) = a(x) b(y)` of two 1-D functions of its level (the non-standard construction), which
`binding` uses to factor the pixel sums.

Numerics: the 1-D functions are built by the cascade with the filters scaled to sum to 2
(`ĥ = 2h / Σh`, Σh = √2 for an orthonormal filter), which gives `ã_l = 2^{(k−l)/2} a_l` — for
Haar exactly ±1 and 0 — so with `ψ = 2^l ã(x) b̃(y)` every Haar value and every Haar binding
coefficient is an exact dyadic number in float64. Other families carry the rounding of their
(float64) filters, ~1e-16 relative.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

__all__ = [
    "FAMILIES",
    "Family",
    "family",
    "num_coeffs",
    "levels",
    "index",
    "unindex",
    "functions_1d",
    "basis_images",
    "forward",
    "inverse",
]

FAMILIES = ("haar", "db2", "db3", "coif1")

# The three wavelet types of a level as (x kind, y kind); kind 0 = scaling φ, 1 = wavelet ψ.
TYPES = ((1, 0), (0, 1), (1, 1))


@dataclass(frozen=True)
class Family:
    """An orthogonal filter bank: lowpass `h` and highpass `g` (synthesis order), moments."""

    name: str
    h: tuple[float, ...]
    g: tuple[float, ...]
    vanishing_moments: int


@functools.lru_cache(maxsize=None)
def family(name: str) -> Family:
    """The PyWavelets filter bank `name` (orthogonal wavelets only, e.g. 'haar', 'db2')."""
    import pywt

    try:
        w = pywt.Wavelet(name)
    except ValueError as exc:
        raise ValueError(f"unknown wavelet {name!r} (a PyWavelets name, e.g. {FAMILIES})") from exc
    if not w.orthogonal:
        raise ValueError(f"wavelet {name!r} is not orthogonal")
    # A[m, 2m + t] = h[t] convolves with dec_lo and keeps the even samples.
    return Family(name, tuple(w.dec_lo[::-1]), tuple(w.dec_hi[::-1]), w.vanishing_moments_psi)


def levels(res: int) -> int:
    """k for r = 2^k ≥ 2; anything else is an error."""
    if isinstance(res, bool) or not isinstance(res, int) or res < 2 or res & (res - 1):
        raise ValueError(f"resolution must be a power of two ≥ 2, got {res!r}")
    return res.bit_length() - 1


def num_coeffs(res: int) -> int:
    """N = r² functions on an r × r square."""
    levels(res)
    return res * res


def index(level: int, kind: int, ty: int, tx: int) -> int:
    """Index of the type-`kind` wavelet of `level` at translation (ty, tx); see the module notes."""
    return 4**level * (1 + kind) + 2**level * ty + tx


def unindex(i: np.ndarray) -> tuple[np.ndarray, ...]:
    """(level, type, ty, tx) arrays of indices `i ≥ 1` (the inverse of `index`)."""
    i = np.asarray(i, dtype=np.int64)
    level = (np.floor(np.log2(i)).astype(np.int64)) // 2
    # log2 can round at exact powers of 4; fix the level with integer comparisons.
    level = level - (4**level > i) + (4 ** (level + 1) <= i)
    rest = i - 4**level
    kind, pos = rest // 4**level, rest % 4**level
    return level, kind, pos // 2**level, pos % 2**level


def _analysis(fam: Family, n: int, scale: float = 1.0) -> np.ndarray:
    """The periodised analysis matrix `[n, n]`: rows 0..n/2−1 lowpass, n/2.. highpass."""
    a = np.zeros((n, n))
    m = np.arange(n // 2)
    for t, (h, g) in enumerate(zip(fam.h, fam.g)):
        np.add.at(a, (m, (2 * m + t) % n), scale * h)
        np.add.at(a, (n // 2 + m, (2 * m + t) % n), scale * g)
    return a


@functools.lru_cache(maxsize=None)
def functions_1d(name: str, res: int) -> dict[tuple[int, int], np.ndarray]:
    """The scaled 1-D functions `ã = 2^{(k−l)/2} a` of every level as `{(kind, l): [2^l, r]}`.

    Row t is translation t (= the prototype rolled by t·r/2^l samples); kind 0 is φ, 1 is ψ.
    The arrays are float64 and read-only (cached).
    """
    k = levels(res)
    fam = family(name)
    scale = 2.0 / sum(fam.h)
    out = {}
    phi = np.eye(res)
    for lev in range(k - 1, -1, -1):
        a = _analysis(fam, 2 ** (lev + 1), scale) @ phi
        phi = a[: 2**lev]
        out[(0, lev)], out[(1, lev)] = phi, a[2**lev :]
    for v in out.values():
        v.flags.writeable = False
    return out


def basis_images(name: str, res: int) -> Float[np.ndarray, "N r r"]:
    """All N = r² functions ψ_i as float64 images `[N, r, r]` (unit-square scale, index order)."""
    k = levels(res)
    f = functions_1d(name, res)
    images = [np.outer(f[(0, 0)][0], f[(0, 0)][0])[None]]
    for lev in range(k):
        for kx, ky in TYPES:
            block = np.einsum("yv,xu->yxvu", f[(ky, lev)], f[(kx, lev)]) * 2.0**lev
            images.append(block.reshape(4**lev, res, res))
    return np.concatenate(images)


def _check_images(images: Tensor) -> int:
    if images.dim() < 2 or images.shape[-1] != images.shape[-2]:
        raise ValueError(f"images must be [..., r, r], got shape {tuple(images.shape)}")
    return levels(images.shape[-1])


def _matrix(name: str, n: int, like: Tensor) -> Tensor:
    return torch.as_tensor(_analysis(family(name), n), dtype=like.dtype, device=like.device)


def forward(images: Float[Tensor, "*B r r"], name: str) -> Float[Tensor, "*B N"]:
    """Coefficients `f_i = ∫ f ψ_i` of images of pixel values, in the index order.

    The fast non-standard transform (one row and one column step per level); exact inverse of
    `inverse`. Any float dtype and device; the result has the input's.
    """
    k = _check_images(images)
    r = images.shape[-1]
    s = images
    blocks = []
    for lev in range(k - 1, -1, -1):
        a = _matrix(name, 2 ** (lev + 1), s)
        s = a @ s @ a.T
        h = 2**lev
        for ys, xs in ((slice(0, h), slice(h, None)), (slice(h, None), slice(0, h)), (slice(h, None),) * 2):
            blocks.append(s[..., ys, xs].reshape(*s.shape[:-2], h * h))
        s = s[..., :h, :h]
    # blocks were collected finest first, three types per level
    ordered = [s.reshape(*s.shape[:-2], 1)]
    for lev in range(k):
        j = 3 * (k - 1 - lev)
        ordered += blocks[j : j + 3]
    # the pixel-orthonormal coefficients are r × the unit-square ones
    return torch.cat(ordered, dim=-1) / r


def inverse(coeffs: Float[Tensor, "*B N"], name: str) -> Float[Tensor, "*B r r"]:
    """Images of pixel values `f = Σ f_i ψ_i` from coefficients (index order)."""
    n = coeffs.shape[-1]
    r = int(round(n**0.5))
    if r * r != n:
        raise ValueError(f"coefficient count must be r² with r a power of two, got {n}")
    k = levels(r)
    batch = coeffs.shape[:-1]
    c = coeffs * r
    s = c[..., :1].reshape(*batch, 1, 1)
    for lev in range(k):
        h = 2**lev
        b = [c[..., 4**lev * (1 + t) : 4**lev * (2 + t)].reshape(*batch, h, h) for t in range(3)]
        s = torch.cat([torch.cat([s, b[0]], dim=-1), torch.cat([b[1], b[2]], dim=-1)], dim=-2)
        a = _matrix(name, 2 * h, s)
        s = a.T @ s @ a
    return s
