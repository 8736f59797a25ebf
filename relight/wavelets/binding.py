"""Binding coefficients `C_ijk = ∫ ψ_i ψ_j ψ_k` of 2-D wavelet bases, by the thesis's algorithms.

Conventions: `relight.wavelets.bases` (unit square, pixel-domain functions, index order,
periodic boundaries). A tensor binds three bases (`families`, e.g. Haar × D4 × D4); `N = r²`,
the full tensor has N³ entries. Non-zero counts are of ordered triples (i, j, k) ∈ N³ — the
convention of the thesis's tables (2-D Haar: 1288 at 8 × 8, 7432 = 0.0443 % at 16 × 16,
38920 at 32 × 32, 192520 at 64 × 64).

Algorithms (`binding_tensor(..., algorithm=, symmetry=, vanishing=)`):
- `naive`: every triple as a pixel sum (1/r²) Σ_p ψ_i ψ_j ψ_k; O(N³ r²). The oracle.
- `hierarchical`: skips triples whose supports do not overlap. Every 2-D function is a
  product a(x) b(y) of 1-D functions of one level, so a pixel sum factors into
  `C = 2^{l_i+l_j+l_k} / r² · X · Y` with 1-D sums `X = Σ_x ã_i ã_j ã_k` (scaled 1-D functions,
  see `bases`); a 2-D block (three level/type groups, all translations) is the Kronecker
  product of a 1-D x-block and a 1-D y-block, and 1-D blocks are shared between 2-D blocks.
  A 1-D block is summed over the support of its finest function, against only the
  translations of the other two whose supports meet it.
- `sliding`: with periodic boundaries a simultaneous shift of the three functions by a
  multiple of the coarsest one's translation step leaves the integral unchanged, so each 1-D
  block is computed with the coarsest function at translation 0 only ("log N branches instead
  of N") and the rest is copied by index shifts.
- `symmetry=True` (homogeneous products): when the three families agree C is symmetric in
  (i, j, k) and only i ≤ j ≤ k is computed and stored; when only the last two agree
  (Haar × D4 × D4), only j ≤ k. `nonzeros` still counts ordered triples.
- `vanishing=True`: 1-D blocks known to vanish are skipped: by the vanishing moments (a unique
  finest function that is a wavelet, against two functions constant on each of its supports —
  for Haar every coarser function: Ng's tripling theorem) and by orthonormality (a constant
  factor leaves `⟨a, b⟩`, which the multiresolution nesting fixes as δ or 0 within a family).

Zeros: a computed 1-D sum is zero when `|X| ≤ ZERO_TOL · Σ_x |ã_i ã_j ã_k|` (see `ZERO_TOL`).
Haar sums are exact integers, so Haar tensors are exact dyadic numbers in float64.

Operation counts are multiply-adds: `naive` r² per computed triple; the others the 1-D
window products (terms × candidate pairs) plus one multiply per 2-D entry assembled.
"""

from __future__ import annotations

import functools
import itertools
import time
from dataclasses import dataclass, field

import numpy as np

from relight.wavelets.bases import TYPES, basis_images, family, functions_1d, levels

__all__ = [
    "ALGORITHMS",
    "ZERO_TOL",
    "BindingTensor",
    "binding_tensor",
    "permutations",
    "fresh_permutations",
]

ALGORITHMS = ("naive", "hierarchical", "sliding")

# Relative size below which a computed sum is rounding noise of an integral that vanishes.
# Measured on every 1-D triple of the four families at 16 and 64: vanishing sums come out
# < 1e-15 of their absolute sum Σ|ã ã ã|, genuine ones ≥ 1e-6 (so a 2-D product of two
# genuine factors is ≥ 1e-12 of its absolute sum, and one with a vanishing factor < 1e-15).
ZERO_TOL = 1e-14


@dataclass
class BindingTensor:
    """A sparse binding-coefficient tensor and how it was computed.

    `indices` `[nnz, 3]` int32 and `values` `[nnz]` float64 hold the stored entries: all of
    them (`symmetry == "none"`), those with i ≤ j ≤ k (`"ijk"`) or those with j ≤ k (`"jk"`);
    empty when the tensor was only counted. `nonzeros` counts ordered non-zero triples.
    """

    families: tuple[str, str, str]
    res: int
    algorithm: str
    symmetry: str
    vanishing: bool
    indices: np.ndarray
    values: np.ndarray
    nonzeros: int
    ops: int
    seconds: float
    stats: dict = field(default_factory=dict)

    @property
    def num_coeffs(self) -> int:
        return self.res * self.res

    @property
    def total(self) -> int:
        """N³, the number of entries of the full tensor."""
        return self.num_coeffs**3

    @property
    def sparseness(self) -> float:
        """Fraction of non-zero entries, nonzeros / N³ (the thesis's "sparseness")."""
        return self.nonzeros / self.total

    def expand(self) -> tuple[np.ndarray, np.ndarray]:
        """All ordered non-zero entries: indices `[nonzeros, 3]` int64 and values `[nonzeros]`."""
        idx = self.indices.astype(np.int64)
        fresh = fresh_permutations(idx, self.symmetry)
        perms = permutations(self.symmetry)
        return (
            np.concatenate([idx[f][:, p] for p, f in zip(perms, fresh)]),
            np.concatenate([self.values[f] for f in fresh]),
        )

    def dense(self) -> np.ndarray:
        """The full `[N, N, N]` float64 tensor (small resolutions only)."""
        n = self.num_coeffs
        out = np.zeros((n, n, n))
        idx, val = self.expand()
        out[idx[:, 0], idx[:, 1], idx[:, 2]] = val
        return out


def _families(families: str | tuple[str, ...]) -> tuple[str, str, str]:
    fams = (families,) * 3 if isinstance(families, str) else tuple(families)
    if len(fams) != 3:
        raise ValueError(f"families must be one name or three, got {families!r}")
    for name in fams:
        family(name)
    return fams  # type: ignore[return-value]


def _symmetry(fams: tuple[str, str, str], symmetry: bool) -> str:
    if not symmetry:
        return "none"
    if fams[0] == fams[1] == fams[2]:
        return "ijk"
    return "jk" if fams[1] == fams[2] else "none"


def binding_tensor(
    families: str | tuple[str, str, str],
    res: int,
    algorithm: str = "sliding",
    symmetry: bool = True,
    vanishing: bool = True,
    materialize: bool = True,
) -> BindingTensor:
    """The binding tensor of three bases (one name = homogeneous) on an `res × res` square.

    `algorithm` is one of `ALGORITHMS` (module notes); `vanishing` has no effect on `naive`.
    With `materialize=False` the entries are counted and dropped (for tensors too large to
    keep). Runs on the CPU in float64.
    """
    fams = _families(families)
    levels(res)
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    sym = _symmetry(fams, symmetry)
    t0 = time.perf_counter()
    if algorithm == "naive":
        idx, val, nonzeros, ops, stats = _naive(fams, res, sym, materialize)
    else:
        idx, val, nonzeros, ops, stats = _separable(
            fams, res, sym, algorithm == "sliding", vanishing, materialize
        )
    seconds = time.perf_counter() - t0
    return BindingTensor(
        fams, res, algorithm, sym, vanishing and algorithm != "naive", idx, val, nonzeros, ops,
        seconds, stats,
    )


def permutations(symmetry: str) -> list[tuple[int, int, int]]:
    """The index permutations a stored entry stands for under `symmetry`."""
    if symmetry == "ijk":
        return list(itertools.permutations(range(3)))
    return [(0, 1, 2), (0, 2, 1)] if symmetry == "jk" else [(0, 1, 2)]


def fresh_permutations(idx: np.ndarray, symmetry: str) -> np.ndarray:
    """`[P, nnz]` bool: permutation p of entry n is a triple no earlier permutation gave.

    Entries with equal indices repeat triples (i, i, k) under some permutations; their
    column sums are the numbers of distinct ordered triples they stand for (1, 3 or 6).
    """
    perms = permutations(symmetry)
    fresh = np.ones((len(perms), len(idx)), dtype=bool)
    for n, p in enumerate(perms):
        for q in perms[:n]:
            fresh[n] &= (idx[:, p] != idx[:, q]).any(axis=1)
    return fresh


def _keep(idx: list, val: list, materialize: bool) -> tuple[np.ndarray, np.ndarray]:
    if not materialize or not idx:
        return np.zeros((0, 3), dtype=np.int32), np.zeros(0)
    return np.concatenate(idx), np.concatenate(val)


def _naive(fams, res, sym, materialize):
    """Dense pixel sums of every (stored) triple, row by row in i."""
    n = res * res
    b = [basis_images(f, res).reshape(n, -1) for f in fams]
    idx, val = [], []
    nonzeros = ops = 0
    for i in range(n):
        j0 = i if sym == "ijk" else 0  # j, k ≥ i
        prod = b[0][i] * b[1][j0:]
        bk = b[2][j0:]
        c = prod @ bk.T / (res * res)
        bound = np.abs(prod) @ np.abs(bk).T / (res * res)
        ops += c.size * res * res
        keep = np.abs(c) > ZERO_TOL * bound
        if sym != "none":
            keep &= np.arange(n - j0)[None, :] >= np.arange(n - j0)[:, None]
        jj, kk = np.nonzero(keep)
        e = np.stack([np.full_like(jj, i), jj + j0, kk + j0], axis=1).astype(np.int32)
        nonzeros += int(fresh_permutations(e, sym).sum())
        if materialize:
            idx.append(e)
            val.append(c[jj, kk])
    idx, val = _keep(idx, val, materialize)
    return idx, val, nonzeros, ops, {}


# --- separable algorithms -------------------------------------------------------------------

Group1D = tuple[str, int, int]  # (family, kind, level); kind 0 = φ, 1 = ψ


def _support(v: np.ndarray) -> np.ndarray:
    return v != 0


@functools.lru_cache(maxsize=None)
def _constant_on(g: Group1D, finest: Group1D, res: int) -> bool:
    """Whether every translate of `g` is constant on every support of `finest`'s translates."""
    v = functions_1d(g[0], res)[g[1:]]
    s = _support(functions_1d(finest[0], res)[finest[1:]])
    scale = np.abs(v).max()
    for window in s:
        w = v[:, window]
        if (w.max(axis=1) - w.min(axis=1)).max() > 1e-12 * scale:
            return False
    return True


def _known_block(groups: tuple[Group1D, ...], res: int):
    """A 1-D block that vanishes or is fixed by orthonormality, or None when it must be summed.

    Returns (translations [m, 3], sums [m]) for a known block.
    """
    empty = (np.zeros((0, 3), dtype=np.int64), np.zeros(0))
    lv = [g[2] for g in groups]
    finest = max(range(3), key=lambda a: lv[a])
    f = groups[finest]
    if lv.count(lv[finest]) == 1 and f[1] == 1 and family(f[0]).vanishing_moments >= 1:
        if all(_constant_on(groups[a], f, res) for a in range(3) if a != finest):
            return empty
    for c in range(3):
        if groups[c][1:] != (0, 0):  # the level-0 φ, ã ≡ 1
            continue
        a, b = (groups[x] for x in range(3) if x != c)
        if a[0] != b[0]:
            continue
        if a[1:] == b[1:]:  # ⟨ã_t, ã_u⟩ = (r / 2^l) δ_tu
            t = np.arange(2 ** a[2])
            trip = np.zeros((len(t), 3), dtype=np.int64)
            others = [x for x in range(3) if x != c]
            trip[:, others[0]] = trip[:, others[1]] = t
            return trip, np.full(len(t), res / 2.0 ** a[2])
        (ka, la), (kb, lb) = a[1:], b[1:]
        # ψ_l ⟂ V_m for m ≤ l, and wavelets of different levels are orthogonal
        if (ka == 1 and kb == 1) or (ka == 1 and lb <= la) or (kb == 1 and la <= lb):
            return empty
    return None


def _sum_block(groups: tuple[Group1D, ...], res: int, sliding: bool):
    """Sum a 1-D block over the finest support, only where the three supports meet.

    Returns (translations [m, 3], sums [m], multiply-adds).
    """
    v = [functions_1d(g[0], res)[g[1:]] for g in groups]
    s = [_support(x) for x in v]
    lv = [g[2] for g in groups]
    finest = max(range(3), key=lambda a: (lv[a], -s[a][0].sum()))
    a, b = (x for x in range(3) if x != finest)
    anchor = min(range(3), key=lambda x: lv[x])
    if not sliding:
        t_range = range(len(v[finest]))
    elif lv[anchor] == lv[finest]:
        anchor, t_range = finest, [0]
    else:
        t_range = np.flatnonzero((s[finest] & s[anchor][0]).any(axis=1))
    trips, sums, ops = [], [], 0
    for tf in t_range:
        w = np.flatnonzero(s[finest][tf])
        ca = np.flatnonzero(s[a][:, w].any(axis=1))
        cb = np.flatnonzero(s[b][:, w].any(axis=1))
        if sliding and anchor == a:
            ca = ca[ca == 0]
        if sliding and anchor == b:
            cb = cb[cb == 0]
        if len(ca) == 0 or len(cb) == 0:
            continue
        prod = v[a][ca][:, w] * v[finest][tf, w]
        vb = v[b][cb][:, w]
        x = prod @ vb.T
        bound = np.abs(prod) @ np.abs(vb).T
        ops += x.size * len(w)
        ia, ib = np.nonzero(np.abs(x) > ZERO_TOL * bound)
        t = np.empty((len(ia), 3), dtype=np.int64)
        t[:, finest], t[:, a], t[:, b] = tf, ca[ia], cb[ib]
        trips.append(t)
        sums.append(x[ia, ib])
    if not trips:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0), ops
    t, x = np.concatenate(trips), np.concatenate(sums)
    if sliding and lv[anchor] > 0:
        # copy to every shift by m steps of the anchor: translation index += m 2^{l − l_anchor}
        m = np.arange(2 ** lv[anchor])
        step = np.array([2 ** (l - lv[anchor]) for l in lv])
        size = np.array([2**l for l in lv])
        t = ((t[None] + m[:, None, None] * step) % size).reshape(-1, 3)
        x = np.tile(x, len(m))
    return t, x, ops


def _groups_2d(res: int) -> list[tuple[int, int, int, int]]:
    """The 2-D groups as (level, x kind, y kind, first index), in index order."""
    out = [(0, 0, 0, 0)]
    for lev in range(levels(res)):
        out += [(lev, kx, ky, 4**lev * (1 + t)) for t, (kx, ky) in enumerate(TYPES)]
    return out


def _separable(fams, res, sym, sliding, vanishing, materialize):
    groups = _groups_2d(res)
    blocks: dict = {}
    ops_1d = ops_2d = 0
    counts = {"blocks_1d_summed": 0, "blocks_1d_known": 0}

    def block(key):
        nonlocal ops_1d
        if key not in blocks:
            known = _known_block(key, res) if vanishing else None
            if known is None:
                t, x, ops = _sum_block(key, res, sliding)
                ops_1d += ops
                counts["blocks_1d_summed"] += 1
            else:
                t, x = known
                counts["blocks_1d_known"] += 1
            blocks[key] = (t, x)
        return blocks[key]

    if sym == "ijk":
        triples = itertools.combinations_with_replacement(range(len(groups)), 3)
    elif sym == "jk":
        triples = (
            (g, *pair)
            for g in range(len(groups))
            for pair in itertools.combinations_with_replacement(range(len(groups)), 2)
        )
    else:
        triples = itertools.product(range(len(groups)), repeat=3)
    idx, val = [], []
    nonzeros = 0
    for gi in triples:
        g = [groups[x] for x in gi]
        tx, xv = block(tuple((f, gg[1], gg[0]) for f, gg in zip(fams, g)))
        if len(xv) == 0:
            continue
        ty, yv = block(tuple((f, gg[2], gg[0]) for f, gg in zip(fams, g)))
        if len(yv) == 0:
            continue
        e = np.empty((len(yv), len(xv), 3), dtype=np.int64)
        for c, (lev, _, _, base) in enumerate(g):
            e[..., c] = base + (ty[:, c] << lev)[:, None] + tx[:, c][None, :]
        scale = 2.0 ** sum(gg[0] for gg in g) / (res * res)
        value = np.multiply.outer(yv, xv * scale)
        ops_2d += value.size
        e = e.reshape(-1, 3)
        value = value.reshape(-1)
        # within equal groups keep the canonical order only
        keep = np.ones(len(e), dtype=bool)
        if sym == "ijk":
            keep = (e[:, 0] <= e[:, 1]) & (e[:, 1] <= e[:, 2])
        elif sym == "jk":
            keep = e[:, 1] <= e[:, 2]
        e, value = e[keep].astype(np.int32), value[keep]
        nonzeros += int(fresh_permutations(e, sym).sum())
        if materialize:
            idx.append(e)
            val.append(value)
    idx, val = _keep(idx, val, materialize)
    stats = {"ops_1d": ops_1d, "ops_2d": ops_2d, **counts}
    return idx, val, nonzeros, ops_1d + ops_2d, stats
