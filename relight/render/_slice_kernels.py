"""Fused loops for the exact route of `relight.render.shading`: the cosine-weighted GGX slice
(`microfacet.ggx_cosine_slice`, Fresnel 1) summed over a light lobe's ring nodes, per (point,
lobe) pair, compiled with numba.

The same arithmetic as the eager form (`shading._exact_specular`, `_exact_specular_paired`)
without its [p, j·q] temporaries, which made the exact route most of a pack's time (a
240 × 135 pebble view at 1021 lobes, 3 α: 7.3 s of 12.3). Values only, CPU only, no autograd:
`shading` takes these where nothing needs a gradient and keeps the eager form otherwise.
The caller passes float64 arrays (`shading._run_fused`) and rounds the result to its dtype,
so it is at least as accurate as the eager float32 form.

Inputs: `local [p, 3, 3]` each point's frame as rows (tangent, bitangent, normal), `o [p, 3]`
the view in that frame, `alpha [p]`, ring `nodes [j, q, 3]` (unit, world) and `weights [j, q]`
(`shading._ring_nodes`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_TINY = 1e-18  # the eager form's floor on D's denominator (only masked entries reach it)


@numba.njit(cache=True, nogil=True, inline="always")
def _ring_sum(local, i, o0, o1, o2, a2, nodes, weights, j):
    acc = 0.0
    for k in range(nodes.shape[1]):
        wx, wy, wz = nodes[j, k, 0], nodes[j, k, 1], nodes[j, k, 2]
        z = local[i, 2, 0] * wx + local[i, 2, 1] * wy + local[i, 2, 2] * wz
        if z <= 0.0:
            continue
        x = local[i, 0, 0] * wx + local[i, 0, 1] * wy + local[i, 0, 2] * wz
        y = local[i, 1, 0] * wx + local[i, 1, 1] * wy + local[i, 1, 2] * wz
        sx, sy, sz = x + o0, y + o1, z + o2
        t2 = sx * sx + sy * sy
        den = a2 * sz * sz + t2
        if den < _TINY:
            den = _TINY
        ratio = (t2 + sz * sz) / den
        d = a2 * ratio * ratio / math.pi
        g1 = 2.0 * z / (z + math.sqrt(z * z + a2 * (x * x + y * y)))
        acc += weights[j, k] * d * g1
    return acc


@numba.njit(cache=True, nogil=True, inline="always")
def _view(o, alpha, i):
    """Point i's view (o0, o1, o2), α², and G1(ωo) / (4 n·ωo) (0 below the horizon)."""
    a2 = float(alpha[i]) * float(alpha[i])
    o0, o1, o2 = o[i, 0], o[i, 1], o[i, 2]
    scale = 0.0
    if o2 > 0.0:
        scale = 2.0 * o2 / (o2 + math.sqrt(o2 * o2 + a2 * (o0 * o0 + o1 * o1))) / (4.0 * o2)
    return o0, o1, o2, a2, scale


@numba.njit(cache=True, nogil=True)
def _grid(local, o, alpha, nodes, weights, out):
    for i in range(local.shape[0]):
        o0, o1, o2, a2, scale = _view(o, alpha, i)
        for j in range(nodes.shape[0]):
            out[i, j] = 0.0 if scale == 0.0 else scale * _ring_sum(local, i, o0, o1, o2, a2, nodes, weights, j)


@numba.njit(cache=True, nogil=True)
def _paired(local, o, alpha, nodes, weights, out):
    for m in range(local.shape[0]):
        o0, o1, o2, a2, scale = _view(o, alpha, m)
        out[m] = 0.0 if scale == 0.0 else scale * _ring_sum(local, m, o0, o1, o2, a2, nodes, weights, m)


def slice_grid(local: np.ndarray, o: np.ndarray, alpha: np.ndarray, nodes: np.ndarray,
               weights: np.ndarray) -> np.ndarray:
    """[p, j]: ∫ G_j f (n·ω)⁺ dω of every point with every lobe's ring rule (module notes)."""
    out = np.empty((local.shape[0], nodes.shape[0]), dtype=local.dtype)
    _grid(local, o, alpha, nodes, weights, out)
    return out


def slice_paired(local: np.ndarray, o: np.ndarray, alpha: np.ndarray, nodes: np.ndarray,
                 weights: np.ndarray) -> np.ndarray:
    """[m]: pair m's point (row m of `local`, `o`, `alpha`) with its own lobe's rule
    (`nodes [m, q, 3]`, `weights [m, q]`)."""
    out = np.empty(local.shape[0], dtype=local.dtype)
    _paired(local, o, alpha, nodes, weights, out)
    return out
