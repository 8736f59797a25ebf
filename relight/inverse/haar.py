"""A Haar-wavelet lighting basis for `relight train` (`light.basis: haar`), the thesis's
wavelet baseline in the same optimiser.

The light is piecewise constant on an `n × n` grid of the lat-long square (DESIGN.md's
mapping; `light.haar_size` = n, a power of two): the span of the n² coarsest 2-D Haar
functions of that square (n = 32: 1024 coefficients). The optimiser works on the cells'
non-negative radiances, which span the same space as the Haar coefficients and make the
constraint "light ≥ 0" a bound (in wavelet coefficients it is not one).

Transfer of cell j at a shading point (normal n, view ωo), with the cell split into `sub²`
quadrature directions ω_q of solid angle ΔΩ_q (the exact lat-long sub-pixel areas):

    D[p, j]   = Σ_q ΔΩ_q V(ω_q) max(0, n·ω_q) / π
    S_m[p, j] = Σ_q ΔΩ_q V(ω_q) max(0, n·ω_q) GGX_{α_m}(ω_q, ωo)   (Fresnel 1, `brdf.DEFAULT_SPECULAR`)

V from one shadow ray per quadrature direction from each texel sample. The quadrature is
exact for the light's own cells; it resolves a GGX lobe only as well as its directions do
(cells of 5.6° × 11.25° at n = 32, so α ≲ 0.1 is undersampled — the basis's limit, not the
quadrature's).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.inverse.transfer import PackedTransfer, TransferMatrix

CHUNK = 256  # points per quadrature chunk


def cell_quadrature(n: int, sub: int) -> tuple[Float[Tensor, "J Q 3"], Float[Tensor, "J Q"]]:
    """Directions and solid angles of the `sub × sub` sub-pixels of each cell of an `n × n`
    lat-long grid (cells row-major from the top); Σ of the solid angles = 4π."""
    from relight.lighting import envmap

    h = w = n * sub
    d = envmap.directions(h, w).reshape(n, sub, n, sub, 3).permute(0, 2, 1, 3, 4).reshape(n * n, sub * sub, 3)
    # the grid is n × n: a lat-long map of h rows and w columns, w = h here (non-square cells)
    a = envmap.solid_angles(h, w).reshape(n, sub, n, sub).permute(0, 2, 1, 3).reshape(n * n, sub * sub)
    return d, a


def cell_centres(n: int) -> Float[Tensor, "J 3"]:
    """The cells' centre directions `[n², 3]` (for the report and the picture)."""
    from relight.lighting import envmap

    return envmap.directions(n, n).reshape(-1, 3)


def texel_cell_visibility(caster, samples, n: int, sub: int) -> Float[Tensor, "T J Q"]:
    """1 where the shadow ray from texel sample t towards quadrature direction q of cell j
    escapes the mesh (`caster`: its `relight.geometry.rays.RayCaster`), uint8 `[T, J, Q]`."""
    dirs, _ = cell_quadrature(n, sub)
    flat = dirs.reshape(-1, 3).numpy()
    K = len(flat)
    out = np.empty((len(samples.position), K), np.uint8)
    step = max(1, 2_000_000 // K)
    for start in range(0, len(samples.position), step):
        p = samples.position[start:start + step]
        nrm = samples.normal[start:start + step]
        origins = np.repeat(p, K, 0)
        d = np.tile(flat, (len(p), 1))
        origins = caster.offset_origins(origins, np.repeat(nrm, K, 0), d)
        out[start:start + step] = ~caster.occluded(origins, d).reshape(len(p), K)
    return torch.from_numpy(out.reshape(len(samples.position), n * n, sub * sub))


def pack(surfaces, visibility: list[Tensor | None], alphas: list[float], n: int, sub: int) -> PackedTransfer:
    """The packed transfer (`relight.inverse.transfer.PackedTransfer`) of the points of several
    renderer `Surface`s for the n² cells (module notes). visibility: per surface `[P_i, J, Q]`
    (uint8) or None (unoccluded)."""
    from relight.brdf.models import DEFAULT_SPECULAR

    dirs, omega = cell_quadrature(n, sub)
    J, Q = omega.shape
    dirs, omega = dirs.float(), omega.float()
    # checked once here; the chunks below evaluate without the per-call check (a host sync)
    params = [DEFAULT_SPECULAR.validate({"specular": torch.ones(1), "alpha": torch.tensor(float(a))}) for a in alphas]
    rows = [[] for _ in range(1 + len(alphas))]  # per term, chunks of rows of every surface in order
    for s, vis in zip(surfaces, visibility, strict=True):
        normals, views = s.normals.float(), s.view.float()
        for start in range(0, len(normals), CHUNK):
            nrm = normals[start:start + CHUNK]
            cos = torch.einsum("pc,jqc->pjq", nrm, dirs).clamp_min(0.0)
            front = ((nrm * views[start:start + CHUNK]).sum(-1) > 0).float()[:, None, None]
            weight = cos * omega * front
            if vis is not None:
                weight = weight * vis[start:start + CHUNK].float()
            rows[0].append((weight.sum(-1) / math.pi))
            wi = dirs[None].expand(len(nrm), J, Q, 3)
            wo = views[start:start + CHUNK][:, None, None].expand_as(wi)
            nn = nrm[:, None, None].expand_as(wi)
            for m, p in enumerate(params):
                f = DEFAULT_SPECULAR.evaluate(nn, wi, wo, p, validate=False)[..., 0]
                rows[1 + m].append((weight * f).sum(-1))
    dense = [torch.cat(r) if r else torch.zeros(0, J) for r in rows]
    packed = PackedTransfer(TransferMatrix.from_dense(dense[0]), [TransferMatrix.from_dense(d) for d in dense[1:]])
    packed.report = {"points": packed.points, "lobes": J, "alphas": [float(a) for a in alphas], "basis": f"haar {n}x{n}",
                     "quadrature": sub * sub, "bytes": packed.nbytes(), "diffuse_nnz": packed.diffuse.nnz,
                     "specular_nnz": sum(m.nnz for m in packed.specular)}
    return packed


def light_map(mu: Float[Tensor, "J 3"], n: int, height: int, width: int) -> Float[Tensor, "H W 3"]:
    """The piecewise-constant light of cell radiances `mu` as a `height × width` lat-long map
    (nearest cell per pixel; height and width multiples of n)."""
    cells = mu.reshape(n, n, 3)
    rows = torch.arange(height) * n // height
    cols = torch.arange(width) * n // width
    return cells[rows][:, cols]
