"""`lobe_visibility`: the visible fraction of lighting lobes seen from surface points.

Definition. For a point x with unit normal n and a lobe G(ω) = exp(λ(ω·ξ − 1)) (the amplitude
cancels),

    V(x; ξ, λ) = ∫_{n·ω>0} V(x, ω) G(ω) dω  /  ∫_{n·ω>0} G(ω) dω,

the fraction of the lobe's energy above the point's horizon that reaches it unblocked. No cosine
is included: the renderer multiplies V by the unoccluded lobe × BRDF × cosine integral, which is
exact when V(x, ω) is constant over the lobe. With a BRDF lobe (`brdf_xi`, `brdf_lam`), G is
replaced by the product lobe light × BRDF (an SG), so V is the visibility that integral needs.
Pairs that are not traced hold 1: lobes with < 0.1 % of their energy above the horizon and, with a
BRDF lobe, lobes that do not overlap it (`relight.visibility.culling`); their unoccluded integral
is negligible, so the value does not matter, and 1 agrees with an unoccluded scene. A zero (or
non-finite) normal means no horizon: the whole sphere counts, and origins move along the ray.

Methods. "cones": voxel cone tracing (`cones`). A lobe wider than two sub-cones is covered by
the point's shared sub-cones on HEALPix `nside` (`subsample`), the others are one cone each, aimed
at the centre of the lobe's part above the horizon. A cone whose axis is within its aperture of
the horizon is narrowed to `horizon` × its elevation, so it does not read the surface it starts
on. Cones start `offset` voxels along the normal (the voxelised surface is inflated by half a
voxel on average) and `start` voxels along the cone; offset 1.25 gave the smallest bias on the
bunny and the teapot (1.0: −0.01 and −0.03; 1.5: +0.01 on the bunny at 256³). "rays": Embree
shadow rays drawn from the lobe (`reference`), `rays` per pair. "shared": one jittered HEALPix
grid of rays per point (`ray_nside`, 6·ray_nside² rays above the horizon) serves every lobe through
the lobes' footprints on the grid's pyramid; lobes sharper than the grid get `sharp_rays` of
their own (0: read at the grid; `shared`). It runs on the CPU (Embree) and the result is moved to
the points' device. All chunk the work so memory stays bounded (about `max_cones` cones, or 4M
rays, at a time) whatever P × K.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere import sg
from relight.sphere.directions import normalize
from relight.visibility import culling, shared, subsample
from relight.visibility.cones import lobe_aperture, trace
from relight.visibility.occluder import Occluder
from relight.visibility.reference import ray_visibility

OFFSET_VOXELS = 1.25
START_VOXELS = 1.0
HORIZON = 0.3
MAX_CONES = 1 << 20
METHODS = ("cones", "rays", "shared")


def _unit_or_zero(v: Tensor) -> Tensor:
    v = torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)
    return normalize(v)


def lobe_visibility(
    occluder: Occluder,
    points: Float[Tensor, "P 3"],
    normals: Float[Tensor, "P 3"],
    xi: Float[Tensor, "K 3"],
    lam: Float[Tensor, "K"],
    method: str = "cones",
    *,
    brdf_xi: Float[Tensor, "P 3"] | None = None,
    brdf_lam: Float[Tensor, "P"] | float | None = None,
    nside: int = subsample.DEFAULT_NSIDE,
    horizon: float = HORIZON,
    offset: float = OFFSET_VOXELS,
    start: float = START_VOXELS,
    rays: int = 64,
    seed: int = 0,
    max_cones: int = MAX_CONES,
    ray_nside: int = shared.DEFAULT_RAY_NSIDE,
    sharp_rays: int = shared.DEFAULT_SHARP_RAYS,
) -> Float[Tensor, "P K"]:
    """Lobe-weighted visibility in [0, 1], float32 `[P, K]` on `points.device` (module notes).

    points, normals: surface points and normals (world, any float dtype; normals need not be
    unit); xi, lam: lighting lobe axes and sharpness (λ > 0). brdf_xi [P, 3] and brdf_lam
    ([P] or a number) optionally give each point's BRDF lobe. Cones run on the points' device
    (CPU or CUDA); rays run on the CPU (Embree) and the result is moved back. `rays`: rays per
    pair ("rays"); `ray_nside`, `sharp_rays`: the shared ray grid and the rays of each lobe
    sharper than it ("shared", `relight.visibility.shared`).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "shared" and (not isinstance(ray_nside, int) or ray_nside < 1 or ray_nside & (ray_nside - 1)):
        raise ValueError(f"ray_nside must be a power of two ≥ 1, got {ray_nside!r}")
    if method == "rays" and rays < 1 or sharp_rays < 0:
        raise ValueError(f"rays must be ≥ 1 and sharp_rays ≥ 0, got {rays}, {sharp_rays}")
    device = points.device
    points = points.detach().to(torch.float32).reshape(-1, 3)
    if not bool(torch.isfinite(points).all()):
        raise ValueError("points must be finite")
    if normals.shape != points.shape or xi.shape[-1] != 3 or lam.shape != xi.shape[:1]:
        raise ValueError(
            f"expected points/normals [P, 3], xi [K, 3], lam [K]; got {tuple(points.shape)}, "
            f"{tuple(normals.shape)}, {tuple(xi.shape)}, {tuple(lam.shape)}"
        )
    if (brdf_xi is None) != (brdf_lam is None):
        raise ValueError("give both brdf_xi and brdf_lam, or neither")
    normals = _unit_or_zero(normals.detach().to(device, torch.float32))
    xi = normalize(xi.detach().to(device, torch.float32))
    lam = lam.detach().to(device, torch.float32)
    if not bool(torch.isfinite(lam).all() & (lam > 0).all()) or not bool(torch.isfinite(xi).all()):
        raise ValueError("lobe sharpness must be finite and > 0, axes finite")
    if brdf_xi is not None:
        brdf_xi = normalize(brdf_xi.detach().to(device, torch.float32).reshape(-1, 3))
        brdf_lam = torch.as_tensor(brdf_lam, dtype=torch.float32, device=device).expand(len(points))
        if brdf_xi.shape != points.shape or not bool(torch.isfinite(brdf_lam).all() & (brdf_lam > 0).all()):
            raise ValueError("brdf_xi must be [P, 3] and brdf_lam finite and > 0")
    n_points, n_lobes = len(points), len(xi)
    out = torch.ones(n_points, n_lobes, dtype=torch.float32, device=device)
    if n_points == 0 or n_lobes == 0:
        return out
    if method == "shared":
        return _shared(occluder, points, normals, xi, lam, brdf_xi, brdf_lam, ray_nside, sharp_rays, seed).to(device)
    # Work per point (cones or rays) if every lobe were traced: bounds the chunk.
    per_point = n_lobes + 12 * nside * nside if method == "cones" else n_lobes * rays
    budget = max_cones if method == "cones" else 1 << 22
    chunk = max(1, budget // max(per_point, 1))
    generator = torch.Generator().manual_seed(seed)
    for begin in range(0, n_points, chunk):
        sl = slice(begin, min(begin + chunk, n_points))
        p, n = points[sl], normals[sl]
        axes, sharp = xi.expand(len(p), -1, -1), lam.expand(len(p), -1)
        keep = torch.ones(len(p), n_lobes, dtype=torch.bool, device=device)
        if brdf_xi is not None:
            one = torch.ones((), device=device)
            axes, sharp, mu = sg.product(axes, sharp, one, brdf_xi[sl, None], brdf_lam[sl, None], one)
            keep = mu >= culling.BRDF_CULL
        keep &= culling.hemisphere_mask(n, axes if brdf_xi is not None else xi, sharp if brdf_xi is not None else lam)
        pair_p, pair_k = torch.nonzero(keep, as_tuple=True)
        if len(pair_p) == 0:
            continue
        lobe_axes, lobe_lam = axes[pair_p, pair_k], sharp[pair_p, pair_k]
        if method == "cones":
            v = _cone_pairs(occluder, p, n, pair_p, lobe_axes, lobe_lam, nside, offset, start, horizon)
        else:
            v = ray_visibility(
                occluder.caster, p[pair_p].cpu(), n[pair_p].cpu(), lobe_axes.cpu(), lobe_lam.cpu(), rays, generator
            ).to(device, torch.float32)
        out[sl][pair_p, pair_k] = v
    return out


def _shared(occluder, points, normals, xi, lam, brdf_xi, brdf_lam, ray_nside, sharp_rays, seed) -> Tensor:
    """method="shared" on the CPU: the culling of the other methods, then `shared.shared_visibility`."""
    cpu = torch.device("cpu")
    points, normals, xi, lam = points.to(cpu), normals.to(cpu), xi.to(cpu), lam.to(cpu)
    if brdf_xi is not None:
        brdf_xi, brdf_lam = brdf_xi.to(cpu), brdf_lam.to(cpu)

    cull = shared.cull_cosines(lam) if brdf_xi is None else None

    def keep_fn(sl):
        n = normals[sl]
        if brdf_xi is None:
            return shared.hemisphere_keep(n, xi, cull), xi, lam
        one = torch.ones(())
        axes, sharp, mu = sg.product(xi[None], lam[None], one, brdf_xi[sl, None], brdf_lam[sl, None], one)
        return (mu >= culling.BRDF_CULL) & culling.hemisphere_mask(n, axes, sharp), axes, sharp

    generator = torch.Generator().manual_seed(seed)
    return shared.shared_visibility(
        occluder.caster, points, normals, xi, lam, keep_fn, brdf_xi, brdf_lam, ray_nside, sharp_rays, generator
    )


def _cone_pairs(occluder, p, n, pair_p, axes, lam, nside, offset, start, horizon) -> Tensor:
    """Cone-traced visibility of M (point, lobe) pairs (float32 [M], on p's device).

    Sharp lobes are one cone each; wide lobes share the point's sub-cones (`subsample`).
    """
    pyramid = occluder.pyramid(p.device)
    voxel = pyramid.grid.voxel_size
    sub_aperture = subsample.subcone_aperture(nside)
    own = lobe_aperture(lam)
    wide = own > subsample.WIDE_FACTOR * sub_aperture
    v = torch.ones(len(axes), device=p.device)

    def cones(points, normals, dirs, apertures):
        return trace(
            pyramid, points + (offset * voxel) * normals, dirs,
            _below_horizon_clip(apertures, normals, dirs, horizon), start=start * voxel,
        )  # fmt: skip

    sharp = torch.nonzero(~wide).squeeze(1)
    if len(sharp):
        q = pair_p[sharp]
        v[sharp] = cones(p[q], n[q], _above_horizon_axis(axes[sharp], lam[sharp], n[q]), own[sharp])
    wide = torch.nonzero(wide).squeeze(1)
    if len(wide):
        # Trace each point's sub-cones above its horizon once, for all its wide lobes.
        dirs = subsample.subcone_directions(nside, p.device)
        users = torch.unique(pair_p[wide])
        slot = torch.full((len(p),), -1, dtype=torch.int64, device=p.device)
        slot[users] = torch.arange(len(users), device=p.device)
        nu = n[users]
        above = (nu @ dirs.T > 0) | ((nu * nu).sum(-1) == 0)[:, None]  # [U, S]
        q, j = torch.nonzero(above, as_tuple=True)
        seen = torch.zeros(above.shape, device=p.device)
        aperture = torch.full((len(q),), sub_aperture, device=p.device)
        seen[q, j] = cones(p[users[q]], nu[q], dirs[j], aperture)
        w = subsample.lobe_weights(dirs, axes[wide], lam[wide]) * above[slot[pair_p[wide]]]
        total = w.sum(-1)
        visible = (w * seen[slot[pair_p[wide]]]).sum(-1)
        v[wide] = torch.where(total > 0, visible / total.clamp_min(1e-30), 1.0)
    return v.clamp(0.0, 1.0)


def _above_horizon_axis(axes: Tensor, lam: Tensor, normals: Tensor) -> Tensor:
    """The axis raised to the centre of the lobe's part above the horizon.

    Near the horizon the lobe is locally a planar Gaussian (σ = 1/√λ) cut by a line at distance
    β (the axis's elevation); the mean of the part above it lies at β + σ·φ(β/σ)/Φ(β/σ). A cone
    along the raw axis would look into the surface when β is small or negative.
    """
    sigma = torch.rsqrt(lam)
    cos = (axes * normals).sum(-1).clamp(-1.0, 1.0)
    z = torch.asin(cos) / sigma
    normal = torch.distributions.Normal(0.0, 1.0)
    mills = torch.exp(normal.log_prob(z) - torch.special.log_ndtr(z))
    elevation = (torch.asin(cos) + sigma * mills).clamp(max=torch.pi / 2)
    tangent = axes - cos[:, None] * normals
    tangent_norm = tangent.norm(dim=-1, keepdim=True)
    raised = torch.cos(elevation)[:, None] * tangent / tangent_norm.clamp_min(1e-12) + torch.sin(elevation)[:, None] * normals
    keep = (z > 3.0) | (tangent_norm[:, 0] < 1e-6) | ((normals * normals).sum(-1) == 0)
    return torch.where(keep[:, None], axes, raised)


def _below_horizon_clip(apertures, normals, dirs, horizon) -> Tensor:
    """Narrow a cone whose axis is within its aperture of the horizon to `horizon` × its
    elevation, so it does not read the surface it starts on (not below 0.02 rad)."""
    elevation = torch.asin((normals * dirs).sum(-1).clamp(-1.0, 1.0))
    degenerate = (normals * normals).sum(-1) == 0
    clipped = torch.minimum(apertures, (horizon * elevation).clamp_min(0.02))
    return torch.where(degenerate, apertures, clipped)
