"""Compiled per-pixel loops of `footage.fast`: a frame's shading from its primary hits in one
pass over the covered pixels, compiled with numba.

The same arithmetic as the eager form (`FrameRenderer.view` and `FrameRenderer.radiance`,
the test oracle) without its ~100 [P, …] temporaries, which made the frame memory-bound:
per pixel the interpolated normal, position and texel, the diffuse table (bilinear, as
`grid_sample` with `align_corners` and border padding), per basis α the slice's lobes (linear
in n·ωo) and the prefiltered light (trilinear in direction and level, log F), and the bright
lobes by the renderer's per-pair rule — the clamped-cosine integral for the diffuse term and
the exact slice on the lobe's ring rule (`render._slice_kernels`' loops) or the SG products
clipped at the horizon for the specular one. The sphere formulas (`sg.clamped_cosine_integral`,
`sg.hemisphere_integral`, `sg.log_product`) are written out here in scalar form, in float64
from float32 tables, so the loop is at least as accurate as the eager float32 form. Values
only, CPU only, one thread (the footage workers are one process per core).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from relight.render._slice_kernels import _ring_sum, _view

_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
_EXP_NEG_MAX = 80.0  # `numerics.EXP_NEG_MAX`
_SERIES_MAX_X = 0.1  # `numerics.SERIES_MAX_X`
_TINY64 = np.finfo(np.float64).tiny
# `sg._ERFCX`: erfcx(y) = e^{y²} erfc(y) for y ≥ 0 by a Chebyshev fit written with exp only
_ERFCX = np.array([-1.26551223, 1.00002368, 0.37409196, 0.09678418, -0.18628806,
                   0.27886807, -1.13520398, 1.48851587, -0.82215223, 0.17087277])
# `sg.clamped_cosine_integral`'s and `sg.hemisphere_integral`'s fitted rationals t(λ), s(λ)
_T_NUM = np.array([1.0, 2.754684878975884, 17.13209484305243])
_T_DEN = np.array([1.0, 4.198903940472726, 14.714954449817098, 77.39831044042295])
_S_NUM = np.array([1.0, 2 * 0.6517328826907056])
_S_DEN = np.array([1.0, 1.3418280033141288, 7.221668779895671])
# the clamped cosine's series in t below t = 0.5: (−1)^n / (n! (2n+1)(2n+2)), n < 9
_CC_SERIES = np.array([(-1.0) ** n / (math.factorial(n) * (2 * n + 1) * (2 * n + 2)) for n in range(9)])
_PHI1 = np.array([(-1.0) ** k / math.factorial(k + 1) for k in range(10)])
_PHI2 = np.array([(-1.0) ** k / math.factorial(k + 2) for k in range(10)])
_PSI2 = np.array([(-1.0) ** k * (k + 1) / math.factorial(k + 2) for k in range(10)])

_jit = numba.njit(cache=True, nogil=True, inline="always")


@_jit
def _exp_neg(x):
    return math.exp(-min(x, _EXP_NEG_MAX))


@_jit
def _series(x, coeffs):
    acc = coeffs[-1]
    for k in range(len(coeffs) - 2, -1, -1):
        acc = acc * x + coeffs[k]
    return acc


@_jit
def _one_minus_exp_neg_over_x(x):
    return _series(x, _PHI1) if x < _SERIES_MAX_X else (1.0 - _exp_neg(x)) / x


@_jit
def _horner(x, coeffs, reverse):
    n = len(coeffs)
    acc = coeffs[n - 1] if reverse else coeffs[0]
    for k in range(1, n):
        acc = acc * x + (coeffs[n - 1 - k] if reverse else coeffs[k])
    return acc


@_jit
def _rational_sqrt(lam, num, den):
    """`sg._rational_sqrt` with scale ½ (monic `num`, `den`, highest power first)."""
    if lam > 1.0:
        inv = 1.0 / lam
        ratio = _horner(inv, num, True) / _horner(inv, den, True) * inv ** (len(den) - len(num))
    else:
        ratio = _horner(lam, num, False) / _horner(lam, den, False)
    return lam * math.sqrt(0.5 * ratio)


@_jit
def _gaussian_tail(y):
    """`sg._gaussian_tail`: e^{−y²}/√π − y·erfc(y) for y ≥ 0 without cancellation."""
    if y >= 6.0:
        w = 0.5 / (y * y)
        q = 0.0
        for c in (-10395.0, 945.0, -105.0, 15.0, -3.0, 1.0):
            q = (q + c) * w
        q = _INV_SQRT_PI * q
    else:
        t = 1.0 / (1.0 + 0.5 * y)
        q = _INV_SQRT_PI - y * t * math.exp(_series(t, _ERFCX))
    return _exp_neg(y * y) * q


@_jit
def clamped_cosine(c, lam):
    """`sg.clamped_cosine_integral` of a unit-amplitude lobe of sharpness `lam` whose axis is
    at cosine `c` to the normal."""
    t = _rational_sqrt(lam, _T_NUM, _T_DEN)
    a = abs(c)
    if t < 0.5:
        rest = 0.5 * (1.0 - a)
        power_t, power_a = t, a * a
        for n in range(len(_CC_SERIES)):
            rest += _INV_SQRT_PI * _CC_SERIES[n] * power_t * (power_a - 1.0)
            power_t *= t * t
            power_a *= a * a
    else:
        rest = (_gaussian_tail(t * a) - _gaussian_tail(t)) / (2.0 * t)
    f = min(max(max(c, 0.0) + rest, 0.0), 1.0)
    if lam < _SERIES_MAX_X:
        upper = _series(lam, _PHI2)
        lower = _exp_neg(lam) * _series(lam, _PSI2)
    else:
        upper = (1.0 - _one_minus_exp_neg_over_x(lam)) / lam
        lower = _exp_neg(lam) * (_one_minus_exp_neg_over_x(lam) - _exp_neg(lam)) / lam
    return 2.0 * math.pi * (lower + f * (upper - lower))


@_jit
def hemisphere(c, lam):
    """`sg.hemisphere_integral` of a unit-amplitude lobe of sharpness `lam` whose axis is at
    cosine `c` to the normal."""
    s = _rational_sqrt(lam, _S_NUM, _S_DEN)
    f = c if s < 1e-12 else math.erf(s * c) / math.erf(s)
    f = min(max(0.5 + 0.5 * f, 0.0), 1.0)
    e = _exp_neg(lam)
    return 4.0 * math.pi * _one_minus_exp_neg_over_x(2.0 * lam) * (e + f * (1.0 - e)) / (1.0 + e)


@_jit
def _unit(x, y, z, eps):
    s = 1.0 / max(math.sqrt(x * x + y * y + z * z), eps)
    return x * s, y * s, z * s


@_jit
def atan2(y, x):
    """atan2 to within 4e-8 rad (a minimax polynomial in min/max on [0, 1], Abramowitz &
    Stegun 4.4.49; 2.5× faster than libm's here, where it sits in every table lookup)."""
    ax, ay = abs(x), abs(y)
    big = max(ax, ay)
    a = min(ax, ay) / big if big > 0.0 else 0.0
    s = a * a
    r = ((((((((-0.0040540580 * s + 0.0218612288) * s - 0.0559098861) * s + 0.0964200441) * s - 0.1390853351) * s
             + 0.1994653599) * s - 0.3332985605) * s + 0.9999993329) * a)
    if ay > ax:
        r = 0.5 * math.pi - r
    if math.copysign(1.0, x) < 0.0:  # −0 too, as libm (atan2(0, −0) = π)
        r = math.pi - r
    return -r if math.copysign(1.0, y) < 0.0 else r


@_jit
def _lat_long_uv(x, y, z):
    """(u, v) ∈ [0, 1)² of direction (x, y, z) on the `envmap` lat-long mapping."""
    c = min(max(y, -1.0), 1.0)
    v = atan2(math.sqrt(1.0 - c * c), c) / math.pi  # acos(c)
    u = (atan2(x, -z) / (2 * math.pi)) % 1.0
    return u, v


@_jit
def _lat_long(x, y, z, rows, cols2):
    """(column, row) pixel coordinates of direction (x, y, z) on a lat-long grid of `rows` ×
    2 `rows` cell centres with one column of wrap each side (`fast.lat_long_sample`)."""
    u, v = _lat_long_uv(x, y, z)
    return u * (cols2 - 2) + 0.5, v * rows - 0.5


@_jit
def _axis(coordinate, size):
    """grid_sample's border padding and linear weights on one axis: (i0, i1, fraction)."""
    x = min(max(coordinate, 0.0), size - 1.0)
    i0 = int(math.floor(x))
    return i0, min(i0 + 1, size - 1), x - i0


@_jit
def _bilinear_add(table, x, y, scale, out):
    """out[c] += scale · (table `[H, W2, C]` bilinear at pixel coordinates x, y)."""
    x0, x1, fx = _axis(x, table.shape[1])
    y0, y1, fy = _axis(y, table.shape[0])
    for c in range(table.shape[2]):
        top = table[y0, x0, c] + fx * (table[y0, x1, c] - table[y0, x0, c])
        bottom = table[y1, x0, c] + fx * (table[y1, x1, c] - table[y1, x0, c])
        out[c] += scale * (top + fy * (bottom - top))


@_jit
def _prefiltered_add(flat, meta, m, bx, by, bz, level, scale, out):
    """out[c] += scale · F: α m's prefiltered light (`flat` from `meta[m]` = offset, D, H,
    W2, C; log F on [D, H, W2, C]) trilinear at axis b and fractional level `level`, then exp."""
    offset, D, H, W2, C = meta[m, 0], meta[m, 1], meta[m, 2], meta[m, 3], meta[m, 4]
    x, y = _lat_long(bx, by, bz, H, W2)
    x0, x1, fx = _axis(x, W2)
    y0, y1, fy = _axis(y, H)
    z0, z1, fz = _axis(level, D)
    r00, r01 = offset + ((z0 * H + y0) * W2) * C, offset + ((z0 * H + y1) * W2) * C
    r10, r11 = offset + ((z1 * H + y0) * W2) * C, offset + ((z1 * H + y1) * W2) * C
    for c in range(C):
        a00 = flat[r00 + x0 * C + c] + fx * (flat[r00 + x1 * C + c] - flat[r00 + x0 * C + c])
        a01 = flat[r01 + x0 * C + c] + fx * (flat[r01 + x1 * C + c] - flat[r01 + x0 * C + c])
        a10 = flat[r10 + x0 * C + c] + fx * (flat[r10 + x1 * C + c] - flat[r10 + x0 * C + c])
        a11 = flat[r11 + x0 * C + c] + fx * (flat[r11 + x1 * C + c] - flat[r11 + x0 * C + c])
        a0 = a00 + fy * (a01 - a00)
        a1 = a10 + fy * (a11 - a10)
        out[c] += scale * math.exp(a0 + fz * (a1 - a0))


@_jit
def _local_frame(nx, ny, nz, local, o, wx, wy, wz):
    """Row 0 of `local` ← the frame of unit n as rows (tangent, bitangent, n) (Duff et al.,
    `directions.frame`), row 0 of `o` ← the view in it."""
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    local[0, 0, 0], local[0, 0, 1], local[0, 0, 2] = 1.0 + sign * nx * nx * a, sign * b, -sign * nx
    local[0, 1, 0], local[0, 1, 1], local[0, 1, 2] = b, sign + ny * ny * a, -ny
    local[0, 2, 0], local[0, 2, 1], local[0, 2, 2] = nx, ny, nz
    for r in range(3):
        o[0, r] = local[0, r, 0] * wx + local[0, r, 1] * wy + local[0, r, 2] * wz


@_jit
def _sg_specular(n, b, lam_k, mu_k, xi, lam_j):
    """Σ_k ∫_{n·ω>0} G(b_k, λ_k, μ_k) G(ξ, λ_j, 1) dω: the SG products of the slice's lobes with
    one light lobe (`sg.log_product`), each clipped at the horizon (`sg.hemisphere_integral`)."""
    total = 0.0
    sj = 1.0 / max(math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2), _TINY64)
    for k in range(len(lam_k)):
        bk = b[k]
        sb = 1.0 / max(math.sqrt(bk[0] ** 2 + bk[1] ** 2 + bk[2] ** 2), _TINY64)
        l1 = lam_k[k]
        vx = l1 * bk[0] * sb + lam_j * xi[0] * sj
        vy = l1 * bk[1] * sb + lam_j * xi[1] * sj
        vz = l1 * bk[2] * sb + lam_j * xi[2] * sj
        v2 = vx * vx + vy * vy + vz * vz
        lam = math.sqrt(v2) if v2 > _TINY64 else 0.0
        # ‖b̂ − ξ̂‖² from the raw difference (`numerics.normalized_dist2`)
        dist2 = 0.0
        for a in range(3):
            w = sb * (bk[a] - xi[a]) + (sb - sj) * xi[a]
            dist2 += w * w
        d = -l1 * lam_j * dist2 / max(lam + l1 + lam_j, _TINY64)
        px, py, pz = _unit(vx, vy, vz, 1e-30)
        c = min(max(px * n[0] + py * n[1] + pz * n[2], -1.0), 1.0)
        total += hemisphere(c, lam) * math.exp(d + math.log(max(mu_k[k], 1e-38)))
    return total


@_jit
def _texel_visibility(table, r, x, y, z, out):
    """out[l] ← texel row `r`'s specular visibility (`table [T, H, 2H, L]` uint8 /255, lat-long
    cell centres, no wrap columns) bilinear towards unit (x, y, z), as `fast.bilinear`; 1 where
    r < 0."""
    if r < 0:
        out[:] = 1.0
        return
    H = table.shape[1]
    W = table.shape[2]
    u, v = _lat_long_uv(x, y, z)
    yy = max(v * H - 0.5, 0.0)
    y0 = min(int(math.floor(yy)), H - 1)
    fy = min(max(yy - y0, 0.0), 1.0)
    y1 = min(y0 + 1, H - 1)
    xx = u * W - 0.5
    x0 = int(math.floor(xx))
    fx = xx - x0
    x0 = x0 % W
    x1 = (x0 + 1) % W
    for i in range(table.shape[3]):
        top = table[r, y0, x0, i] + fx * (np.float64(table[r, y0, x1, i]) - table[r, y0, x0, i])
        bottom = table[r, y1, x0, i] + fx * (np.float64(table[r, y1, x1, i]) - table[r, y1, x0, i])
        out[i] = (top + fy * (bottom - top)) / 255.0


@numba.njit(cache=True, nogil=True)
def shade(face, bary, pixel, corners, uv_corners, resolution, center, albedo, weights,
          irradiance, d_xi, d_lam, d_mu, shadow_d, shadow_b, shadow_row, shadow_s,
          alphas, slices, flat, meta,
          s_xi, s_lam, s_mu, coarse_nodes, coarse_weights, fine_nodes, fine_weights, exact_ratio, fine_ratio,
          images):
    """Radiance of the covered pixels (`face [P]`, Embree's `bary [P, 2]`, row-major `pixel
    [P]`) under every light, written into `images [L, H·W, 3]` (zeros elsewhere). Arguments
    as `FrameRenderer` holds them (`_compiled`)."""
    C = images.shape[0] * 3
    M = len(alphas)
    K = slices.shape[3]
    J = len(s_lam)
    E = np.empty(C)
    spec = np.empty(C)
    row = np.empty((6, K))
    b = np.empty((K, 3))
    n = np.empty(3)
    local = np.empty((1, 3, 3))
    o = np.empty((1, 3))
    alpha1 = np.empty(1)
    S = np.empty(J)
    shadowed = shadow_d.shape[0] > 0
    part = np.empty(C)
    seen = np.ones(C // 3)
    for i in range(len(face)):
        f = face[i]
        u, v = np.float64(bary[i, 0]), np.float64(bary[i, 1])
        cf = corners[f]
        px = cf[0] + u * cf[6] + v * cf[12]
        py = cf[1] + u * cf[7] + v * cf[13]
        pz = cf[2] + u * cf[8] + v * cf[14]
        nx, ny, nz = _unit(cf[3] + u * cf[9] + v * cf[15], cf[4] + u * cf[10] + v * cf[16],
                           cf[5] + u * cf[11] + v * cf[17], 1e-12)
        n[0], n[1], n[2] = nx, ny, nz
        tri = uv_corners[f]
        tu = (1.0 - u - v) * tri[0, 0] + u * tri[1, 0] + v * tri[2, 0]
        tv = (1.0 - u - v) * tri[0, 1] + u * tri[1, 1] + v * tri[2, 1]
        texel = (min(max(int(tv * resolution), 0), resolution - 1) * resolution
                 + min(max(int(tu * resolution), 0), resolution - 1))
        wx, wy, wz = _unit(center[0] - px, center[1] - py, center[2] - pz, 0.0)
        cos_o = nx * wx + ny * wy + nz * wz
        front = cos_o > 0.0
        # diffuse: the table, the bright lobes' clamped-cosine integrals
        E[:] = 0.0
        x, y = _lat_long(nx, ny, nz, irradiance.shape[0], irradiance.shape[1])
        _bilinear_add(irradiance, x, y, 1.0, E)
        if shadowed:
            for ch in range(C):
                E[ch] *= shadow_d[texel, ch]
        for j in range(len(d_lam)):
            c = min(max(d_xi[j, 0] * nx + d_xi[j, 1] * ny + d_xi[j, 2] * nz, -1.0), 1.0)
            value = clamped_cosine(c, d_lam[j])
            if shadowed:
                value *= shadow_b[texel, j]
            for ch in range(C):
                E[ch] += value * d_mu[j, ch]
        p = pixel[i]
        for ch in range(C):
            images[ch // 3, p, ch % 3] = E[ch] * albedo[texel, ch % 3] if front else 0.0
        if not front:
            continue
        # specular, per basis α
        sx, sy, sz = _unit(cos_o * nx - wx, cos_o * ny - wy, cos_o * nz - wz, 1e-12)
        xs = min(max(cos_o * slices.shape[1] - 0.5, 0.0), slices.shape[1] - 1.0)
        i0 = min(int(math.floor(xs)), slices.shape[1] - 2)
        t = xs - i0
        for m in range(M):
            w = weights[texel, m]
            if not w > 0.0:
                continue
            for r in range(6):
                for k in range(K):
                    lo = slices[m, i0, r, k]
                    row[r, k] = lo + t * (slices[m, i0 + 1, r, k] - lo)
            spec[:] = 0.0
            for k in range(K):
                b[k, 0] = row[0, k] * nx + row[1, k] * sx
                b[k, 1] = row[0, k] * ny + row[1, k] * sy
                b[k, 2] = row[0, k] * nz + row[1, k] * sz
                if shadowed:  # × the texel's visibility of the light around the lobe's axis
                    part[:] = 0.0
                    _prefiltered_add(flat, meta, m, b[k, 0], b[k, 1], b[k, 2], row[4, k], row[5, k], part)
                    _texel_visibility(shadow_s, shadow_row[texel], b[k, 0], b[k, 1], b[k, 2], seen)
                    for ch in range(C):
                        spec[ch] += part[ch] * seen[ch // 3]
                else:
                    _prefiltered_add(flat, meta, m, b[k, 0], b[k, 1], b[k, 2], row[4, k], row[5, k], spec)
            if J:
                alpha = alphas[m]
                core = 1.0 / (alpha * alpha)
                _local_frame(nx, ny, nz, local, o, wx, wy, wz)
                alpha1[0] = alpha
                o0, o1, o2, a2, scale = _view(o, alpha1, 0)
                mx, my, mz = 2.0 * cos_o * nx - wx, 2.0 * cos_o * ny - wy, 2.0 * cos_o * nz - wz
                for j in range(J):
                    # the renderer's per-pair rule (`shading._sharpness_ratio`)
                    theta = math.acos(min(max(mx * s_xi[j, 0] + my * s_xi[j, 1] + mz * s_xi[j, 2], -1.0), 1.0))
                    ratio = s_lam[j] * (1.0 + core * theta * theta / 4.0) / core
                    if s_lam[j] >= fine_ratio * core or (ratio >= exact_ratio and ratio >= fine_ratio):
                        S[j] = 0.0 if scale == 0.0 else scale * _ring_sum(local, 0, o0, o1, o2, a2, coarse_nodes,
                                                                          coarse_weights, j)
                    elif ratio >= exact_ratio:
                        S[j] = 0.0 if scale == 0.0 else scale * _ring_sum(local, 0, o0, o1, o2, a2, fine_nodes,
                                                                          fine_weights, j)
                    else:
                        S[j] = _sg_specular(n, b, row[2], row[3], s_xi[j], s_lam[j])
                for j in range(J):
                    if shadowed:
                        S[j] *= shadow_b[texel, j]
                    for ch in range(C):
                        spec[ch] += S[j] * s_mu[j, ch]
            for ch in range(C):
                images[ch // 3, p, ch % 3] += w * spec[ch]


# --- a frame's relighting (`shade.combine`) and its 8-bit encoding ------------------------------


@numba.njit(cache=True, nogil=True)
def exposure_sums(frame, old, where, saturated):
    """(Σ f·old, Σ old²) in float64 over the pixels of `where [H, W]` whose frame channels are
    all below `saturated` (`shade.exposure`)."""
    num = den = 0.0
    for y in range(where.shape[0]):
        for x in range(where.shape[1]):
            if not where[y, x]:
                continue
            if frame[y, x, 0] >= saturated or frame[y, x, 1] >= saturated or frame[y, x, 2] >= saturated:
                continue
            for c in range(3):
                f, r = np.float64(frame[y, x, c]), np.float64(old[y, x, c])
                num += f * r
                den += r * r
    return num, den


@numba.njit(cache=True, nogil=True)
def coverage_mean(image, coverage):
    """Per channel, the float64 mean of `image [H, W, 3]` over `coverage [H, W]` (zeros if empty)."""
    total = np.zeros(3)
    count = 0
    for y in range(coverage.shape[0]):
        for x in range(coverage.shape[1]):
            if coverage[y, x]:
                count += 1
                for c in range(3):
                    total[c] += image[y, x, c]
    return total / max(count, 1)


@numba.njit(cache=True, nogil=True)
def blend(frame, old, new, mask, coverage, eps, max_ratio, k, ratio, env, out):
    """`out [H, W, 3]` ← the relit frame (`shade.combine`, float32 arithmetic as its numpy
    form): relit = frame · clip((new + ε)/(old + ε), 0, max_ratio) (`ratio`) or k · new, blended
    by the soft `mask`; with `env [H, W, 3]` (else an empty array) the map at exposure k
    behind the object."""
    zero, one = np.float32(0.0), np.float32(1.0)
    k32, top = np.float32(k), np.float32(max_ratio)
    behind = env.shape[0] > 0
    for y in range(mask.shape[0]):
        for x in range(mask.shape[1]):
            m = mask[y, x]
            c = one if coverage[y, x] else zero
            for ch in range(3):
                f = frame[y, x, ch]
                if not coverage[y, x] and not behind:
                    out[y, x, ch] = f  # off the object the frame is untouched, bit for bit
                    continue
                if ratio:
                    e = eps[ch]
                    relit = f * min(max((new[y, x, ch] + e) / (old[y, x, ch] + e), zero), top)
                else:
                    relit = k32 * new[y, x, ch]
                if behind:
                    out[y, x, ch] = m * relit + (c - m) * f + (one - c) * (k32 * env[y, x, ch])
                else:
                    out[y, x, ch] = (one - m) * f + m * relit


@numba.njit(cache=True, nogil=True)
def encode8(bits, thresholds, start, out):
    """`out` uint8 ← the 8-bit code of each float32 value, given as its bit pattern `bits`
    (a flat int32 view): the number of `thresholds [255]` (the bit patterns of ascending
    positive floats, whose order is their values') at or below it, from the code
    `start[b >> 15]` at the start of its bucket of bit patterns, stepped over the thresholds
    inside the bucket (`frames.srgb_encode`). Zero, negatives and NaN give 0, from 1 up 255."""
    one = 0x3F800000  # 1.0f
    for i in range(len(bits)):
        b = bits[i]
        if b <= 0:  # +0, and every float with the sign bit set
            out[i] = 0
        elif b >= one:
            out[i] = 0 if b > 0x7F800000 else 255
        else:
            code = start[b >> 15]
            while code < 255 and b >= thresholds[code]:
                code += 1
            out[i] = code
