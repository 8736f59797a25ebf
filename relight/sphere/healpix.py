"""HEALPix pixel centres: the fixed grid of SRBF centres for multi-scale lighting.

HEALPix (Górski et al. 2005) splits the sphere into `12·nside²` pixels of equal solid angle
`4π / (12·nside²)`, centred on iso-latitude rings, so level `ℓ` (`nside = 2^ℓ`) gives a
near-uniform set of lobe axes whose spacing sets the lobe sharpness. Pixels are numbered exactly
as healpy numbers them: RING (ring by ring from the north pole, eastwards within a ring) or
NESTED (a quad-tree in each of the 12 base faces: the children of pixel p are 4p .. 4p+3).
`nside` must be a power of two (NESTED needs it; levels are powers of two anyway).

Axes. HEALPix's pole is its z axis; the world is +Y up (DESIGN.md). A healpy vector h maps to
`world = R·h` with `R = HEALPIX_TO_WORLD = directions.frame(+Y)`, a proper rotation (det +1):

    world x = healpy x,    world y = healpy z,    world z = −healpy y.

So healpy's north pole (θ = 0) is +Y, its φ = 0 meridian is +X and φ = π/2 is −Z: healpy's φ is
the azimuth of `frame(+Y)`, the frame `quadrature.product_rule` uses around its default pole and
`sh.py` uses for the real spherical harmonics. On the lat-long map of DESIGN.md,
`v = θ/π` and `u = (1/4 − φ/2π) mod 1` (u turns the other way round +Y from φ).

Numerics. Index arithmetic is vectorised int64 (no per-pixel Python). The 4·nside − 1 rings
are tabulated once (first pixel, length 4·n_r, z, sin θ); a RING pixel is placed by its ring
and index in it, a NESTED pixel through (face, x, y) by bit de-interleaving, as in healpix_cxx;
both end as an azimuth index t with φ = t·π/(4 n_r). In the polar caps `τ = 1 − |z| =
n_r²·4/Npix` is formed directly and `sin θ = sqrt(τ(2 − τ))` from it, so centres near the poles
keep full relative precision (`sqrt(1 − z²)` would lose ~1e-13 at nside 1024). Centres are
computed in float64 (within ~1e-15 of healpy.pix2vec) and cast to the requested dtype.
"""

from __future__ import annotations

import math
import operator
from typing import Callable, NamedTuple

import torch
from jaxtyping import Float, Int
from torch import Tensor

from relight.sphere.directions import frame

__all__ = [
    "HEALPIX_TO_WORLD",
    "MAX_NSIDE",
    "npix",
    "nside_for_level",
    "pixel_solid_angle",
    "angular_spacing",
    "centers",
    "neighbours",
    "nest2ring",
    "ring2nest",
]

HEALPIX_TO_WORLD: Float[Tensor, "3 3"] = frame(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))

# NESTED indices hold face·nside² + 2·order interleaved bits in an int64.
MAX_NSIDE = 2**29

# healpix_cxx tables: ring of each base face's southern corner (in units of nside) and its
# azimuth (in units of π/4 per n_r).
_JRLL = (2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4)
_JPLL = (1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7)

# Neighbour offsets in face (x, y), in healpy's output order SW, W, NW, N, NE, E, SE, S.
_NB_DX = (-1, -1, 0, 1, 1, 1, 0, -1)
_NB_DY = (0, 1, 1, 1, 0, -1, -1, -1)
# For a step leaving the face towards direction d = 4 + Δface_x + 3·Δface_y (4: same face):
# the face reached (−1: none, at the corners where only three faces meet) and, per row of
# faces (north, equator, south), the flips of x (bit 0), of y (bit 1) and the x↔y swap (bit 2)
# that re-express (x, y) in the new face.
_NB_FACE = (
    (8, 9, 10, 11, -1, -1, -1, -1, 10, 11, 8, 9),  # S
    (5, 6, 7, 4, 8, 9, 10, 11, 9, 10, 11, 8),  # SE
    (-1, -1, -1, -1, 5, 6, 7, 4, -1, -1, -1, -1),  # E
    (4, 5, 6, 7, 11, 8, 9, 10, 11, 8, 9, 10),  # SW
    (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11),  # the face itself
    (1, 2, 3, 0, 0, 1, 2, 3, 5, 6, 7, 4),  # NE
    (-1, -1, -1, -1, 7, 4, 5, 6, -1, -1, -1, -1),  # W
    (3, 0, 1, 2, 3, 0, 1, 2, 4, 5, 6, 7),  # NW
    (2, 3, 0, 1, -1, -1, -1, -1, 0, 1, 2, 3),  # N
)
_NB_SWAP = (
    (0, 0, 3),  # S
    (0, 0, 6),  # SE
    (0, 0, 0),  # E
    (0, 0, 5),  # SW
    (0, 0, 0),  # the face itself
    (5, 0, 0),  # NE
    (0, 0, 0),  # W
    (6, 0, 0),  # NW
    (3, 0, 0),  # N
)


def _as_int(value, name: str, valid: Callable[[int], bool], expected: str) -> int:
    try:
        number = None if isinstance(value, bool) else operator.index(value)
    except TypeError:
        number = None
    if number is None or not valid(number):
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return number


def _check_nside(nside: int) -> int:
    return _as_int(
        nside,
        "nside",
        lambda n: 1 <= n <= MAX_NSIDE and n & (n - 1) == 0,
        f"a power of two in [1, {MAX_NSIDE}]",
    )


def npix(nside: int) -> int:
    """Number of pixels, 12·nside²."""
    return 12 * _check_nside(nside) ** 2


def nside_for_level(level: int) -> int:
    """nside = 2^level of multi-scale lighting level `level` ≥ 0 (level 0: the 12 base pixels)."""
    return 2 ** _as_int(level, "level", lambda n: 0 <= n <= 29, "an integer in [0, 29]")


def pixel_solid_angle(nside: int) -> float:
    """Solid angle of every pixel, 4π / (12·nside²) steradians."""
    return 4.0 * math.pi / npix(nside)


def angular_spacing(nside: int) -> float:
    """Mean pixel spacing in radians, sqrt(pixel solid angle) (≈ 58.6°/nside)."""
    return math.sqrt(pixel_solid_angle(nside))


def _table(values, device) -> Tensor:
    return torch.tensor(values, dtype=torch.int64, device=device)


class _Rings(NamedTuple):
    """Per-ring data; row r − 1 describes ring r = 1 .. 4·nside − 1 (counted from the north)."""

    n_r: Tensor  # int64: the ring holds 4·n_r pixels
    start: Tensor  # int64: RING index of its first pixel
    shift: Tensor  # int64: 1 where its first pixel sits at φ = 0, 0 where at φ = π/(4 n_r)
    z: Tensor  # float64: cos θ
    sin_theta: Tensor  # float64


def _rings(nside: int, device) -> _Rings:
    ring = torch.arange(1, 4 * nside, dtype=torch.int64, device=device)
    n_r = torch.minimum(torch.minimum(ring, 4 * nside - ring), torch.full_like(ring, nside))
    start = torch.cumsum(4 * n_r, 0) - 4 * n_r
    equatorial = (ring >= nside) & (ring <= 3 * nside)
    shift = torch.where(equatorial, (ring - nside) & 1, torch.zeros_like(ring))
    # healpix_cxx's factors, so z is bit-identical to healpy's.
    fact2 = 4.0 / (12 * nside * nside)
    tau = (n_r * n_r).to(torch.float64) * fact2  # 1 − |z| in the caps
    z_eq = (2 * nside - ring).to(torch.float64) * (2 * nside * fact2)
    z = torch.where(equatorial, z_eq, torch.where(ring < nside, 1.0 - tau, tau - 1.0))
    sin_theta = torch.where(
        equatorial, torch.sqrt((1.0 - z_eq) * (1.0 + z_eq)), torch.sqrt(tau * (2.0 - tau))
    )
    return _Rings(n_r, start, shift, z, sin_theta)


def _compress_bits(v: Tensor) -> Tensor:
    """The even bits of v packed together (de-interleaves one coordinate of a Morton code)."""
    v = v & 0x5555555555555555
    v = (v | (v >> 1)) & 0x3333333333333333
    v = (v | (v >> 2)) & 0x0F0F0F0F0F0F0F0F
    v = (v | (v >> 4)) & 0x00FF00FF00FF00FF
    v = (v | (v >> 8)) & 0x0000FFFF0000FFFF
    return (v | (v >> 16)) & 0x00000000FFFFFFFF


def _spread_bits(v: Tensor) -> Tensor:
    """Inverse of `_compress_bits`: bit k of v goes to bit 2k."""
    v = v & 0x00000000FFFFFFFF
    v = (v | (v << 16)) & 0x0000FFFF0000FFFF
    v = (v | (v << 8)) & 0x00FF00FF00FF00FF
    v = (v | (v << 4)) & 0x0F0F0F0F0F0F0F0F
    v = (v | (v << 2)) & 0x3333333333333333
    return (v | (v << 1)) & 0x5555555555555555


def _nest2xyf(nside: int, pix: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    order = nside.bit_length() - 1
    in_face = pix & (nside * nside - 1)
    return _compress_bits(in_face), _compress_bits(in_face >> 1), pix >> (2 * order)


def _xyf2nest(nside: int, x: Tensor, y: Tensor, face: Tensor) -> Tensor:
    order = nside.bit_length() - 1
    return (face << (2 * order)) + _spread_bits(x) + (_spread_bits(y) << 1)


def _ring_of_xyf(
    nside: int, x: Tensor, y: Tensor, face: Tensor, rings: _Rings
) -> tuple[Tensor, Tensor]:
    """(ring row r − 1, azimuth index t with φ = t·π/(4 n_r)) of face pixels (x, y, face)."""
    row = _table(_JRLL, x.device)[face] * nside - x - y - 2
    n_r = rings.n_r[row]
    t = _table(_JPLL, x.device)[face] * n_r + x - y
    return row, torch.where(t < 0, t + 8 * n_r, t)


def _xyf2ring(nside: int, x: Tensor, y: Tensor, face: Tensor, rings: _Rings) -> Tensor:
    row, t = _ring_of_xyf(nside, x, y, face, rings)
    return rings.start[row] + (t - 1 + rings.shift[row]) // 2


def _ring2xyf(nside: int, pix: Tensor, rings: _Rings) -> tuple[Tensor, Tensor, Tensor]:
    row = torch.searchsorted(rings.start, pix, right=True) - 1
    index = pix - rings.start[row]
    ring, n_r = row + 1, rings.n_r[row]
    # An equatorial pixel lies between two face edge lines (healpix_cxx's ifm, ifp): equal
    # line indices mean an equatorial face, otherwise the northern or southern one.
    ire = ring - nside + 1
    line_m = (index - ire // 2 + nside) // nside
    line_p = (index - (2 * nside + 2 - ire) // 2 + nside) // nside
    eq_face = torch.where(
        line_p == line_m, (line_p & 3) + 4, torch.where(line_p < line_m, line_p, line_m + 8)
    )
    quarter = index // n_r  # a polar ring crosses the 4 faces of its cap, one per quarter
    face = torch.where(ring < nside, quarter, torch.where(ring > 3 * nside, quarter + 8, eq_face))
    face_row = ring - _table(_JRLL, pix.device)[face] * nside + 1
    col = 2 * index + 1 - rings.shift[row] - _table(_JPLL, pix.device)[face] * n_r
    col = torch.where(col >= 2 * nside, col - 8 * nside, col)
    return (col - face_row) // 2, (-col - face_row) // 2, face


def _check_pixels(nside: int, ipix: Tensor) -> Tensor:
    _check_nside(nside)
    if ipix.dtype.is_floating_point or ipix.dtype.is_complex or ipix.dtype == torch.bool:
        raise ValueError(f"pixel indices must be integers, got dtype {ipix.dtype}")
    ipix = ipix.to(torch.int64)
    total = 12 * nside * nside
    if ipix.numel() and bool(((ipix < 0) | (ipix >= total)).any()):
        raise ValueError(f"pixel indices must lie in [0, {total}) for nside {nside}")
    return ipix


def nest2ring(nside: int, ipix: Int[Tensor, "*B"]) -> Int[Tensor, "*B"]:
    """RING index (int64) of NESTED pixels `ipix` (any integer dtype and device), as healpy."""
    ipix = _check_pixels(nside, ipix)
    return _xyf2ring(nside, *_nest2xyf(nside, ipix), _rings(nside, ipix.device))


def ring2nest(nside: int, ipix: Int[Tensor, "*B"]) -> Int[Tensor, "*B"]:
    """NESTED index (int64) of RING pixels `ipix` (any integer dtype and device), as healpy."""
    ipix = _check_pixels(nside, ipix)
    return _xyf2nest(nside, *_ring2xyf(nside, ipix, _rings(nside, ipix.device)))


def centers(
    nside: int,
    nest: bool = False,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Float[Tensor, "N 3"]:
    """Unit pixel-centre directions `[12·nside², 3]` in world axes, in healpy's pixel order.

    Row p is `HEALPIX_TO_WORLD @ healpy.pix2vec(nside, p, nest)`: RING order by default,
    NESTED with `nest=True`. Computed in float64 on `device`, returned as `dtype`.
    """
    _check_nside(nside)
    rings = _rings(nside, device)
    if nest:
        # Every base face holds the same (x, y) pattern: de-interleave it once, then go face
        # by face (which also keeps the temporaries small).
        per_face = torch.arange(nside * nside, dtype=torch.int64, device=device)
        x, y, _ = _nest2xyf(nside, per_face)
        faces = torch.arange(12, dtype=torch.int64, device=device)
        world = torch.cat([_directions(rings, *_ring_of_xyf(nside, x, y, f, rings)) for f in faces])
    else:
        row = torch.arange(4 * nside - 1, device=device).repeat_interleave(4 * rings.n_r)
        index = torch.arange(row.numel(), dtype=torch.int64, device=device) - rings.start[row]
        world = _directions(rings, row, 2 * index + 1 - rings.shift[row])
    return world.to(dtype)


def _directions(rings: _Rings, row: Tensor, t: Tensor) -> Tensor:
    """World unit vectors (float64) of pixels on ring rows `row` at azimuth φ = t·π/(4 n_r)."""
    phi = t.to(torch.float64) * (math.pi / 4.0 / rings.n_r.to(torch.float64))[row]
    sin_theta = rings.sin_theta[row]
    # HEALPIX_TO_WORLD @ (sin θ cos φ, sin θ sin φ, cos θ), written out: R is a signed permutation.
    return torch.stack(
        [sin_theta * torch.cos(phi), rings.z[row], -sin_theta * torch.sin(phi)], dim=-1
    )


def neighbours(
    nside: int, nest: bool = False, device: torch.device | str | None = None
) -> Int[Tensor, "N 8"]:
    """The 8 neighbours of every pixel, `[12·nside², 8]` int64, as healpy.get_all_neighbours.

    Row p lists pixel p's neighbours in healpy's order SW, W, NW, N, NE, E, SE, S (healpy
    returns the transpose, `[8, N]`), numbered in the same scheme as p. −1 marks the missing
    neighbour of the 24 pixels that touch the 8 vertices where only three base faces meet
    (z = ±2/3).
    """
    _check_nside(nside)
    rings = _rings(nside, device)
    pix = torch.arange(12 * nside * nside, dtype=torch.int64, device=device)
    x0, y0, face0 = _nest2xyf(nside, pix)
    face_table = _table(_NB_FACE, pix.device)
    swap_table = _table(_NB_SWAP, pix.device)
    columns = []
    for dx, dy in zip(_NB_DX, _NB_DY):
        x, y = x0 + dx, y0 + dy
        # Which face the step lands on: 4 (this one) ± 1 across x, ± 3 across y.
        step = 4 + (x >= nside).to(torch.int64) - (x < 0).to(torch.int64)
        step = step + 3 * ((y >= nside).to(torch.int64) - (y < 0).to(torch.int64))
        x, y = x % nside, y % nside
        face = face_table[step, face0]
        bits = swap_table[step, face0 >> 2]
        x = torch.where(bits & 1 != 0, nside - 1 - x, x)
        y = torch.where(bits & 2 != 0, nside - 1 - y, y)
        x, y = torch.where(bits & 4 != 0, y, x), torch.where(bits & 4 != 0, x, y)
        face_ok = face.clamp_min(0)
        index = (
            _xyf2nest(nside, x, y, face_ok) if nest else _xyf2ring(nside, x, y, face_ok, rings)
        )
        columns.append(torch.where(face >= 0, index, torch.full_like(index, -1)))
    result = torch.stack(columns, dim=-1)
    if nest:
        return result
    # Rows were built in NESTED order; move each to its RING position.
    ring_rows = torch.empty_like(result)
    ring_rows[_xyf2ring(nside, x0, y0, face0, rings)] = result
    return ring_rows
