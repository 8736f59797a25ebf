"""Shadows for the SG renderer: which visibility a mesh needs (`visibility_mode`), the lobe
visibility of a view's surface points (`lobe_visibility`, subsampled where smooth), and of a
scene's texels looked up by the G-buffer's texel ids (`texel_lookup`)."""

from __future__ import annotations

import logging

import numpy as np

from relight.errors import UserError

log = logging.getLogger(__name__)

# Subsampling of a view's surface points for "shared" (relight.visibility.adaptive).
VIEW_STEP = 2
VIEW_TOLERANCE = 0.1
_OCCLUDER: dict[int, tuple] = {}


def occluder(mesh):
    """The mesh's `relight.visibility.Occluder`, built once per mesh (every view reuses its
    Embree scene)."""
    from relight import visibility

    held = _OCCLUDER.get(id(mesh))
    if held is None or held[0] is not mesh:
        _OCCLUDER.clear()
        held = _OCCLUDER[id(mesh)] = (mesh, visibility.Occluder.from_mesh(mesh))
    return held[1]


def visibility_mode(mode: str, mesh) -> tuple[str, str | None]:
    """The visibility actually used and a note saying which and why (None when given explicitly).

    auto: off for a closed convex mesh, or when `Occluder.is_unoccluded` finds (almost) no
    hemisphere ray from the mesh's vertices blocked; otherwise "shared" (every lobe from one set
    of Embree rays per point: on this project's CPUs it met the error target at a fraction of
    the time of per-lobe rays and of cones, see experiments/results/visibility.md). Rays run on
    the CPU whatever the shading device; cones on a GPU were not measured against it.
    """
    if mode == "off":
        return "off", "visibility: off (--visibility off)"
    if mode == "auto" and mesh.is_watertight and mesh.is_convex:
        return "off", "visibility: convex closed mesh, nothing occludes"
    try:
        import torch

        import relight.visibility  # noqa: F401
    except ImportError:
        if mode == "auto":
            return "off", "visibility: relight.visibility not available, rendered unoccluded"
        raise UserError(f"--visibility {mode}: relight.visibility is not available in this installation") from None
    if mode != "auto":
        return mode, None
    report = occluder(mesh).is_unoccluded(
        torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32),
        torch.tensor(np.asarray(mesh.vertex_normals), dtype=torch.float32),
    )
    if report:
        return "off", f"visibility: auto, {report.message}"
    return "shared", (
        f"visibility: auto chose shared rays (one ray grid per point for all lobes, subsampled where "
        f"smooth; the fastest method at the error target on the CPU) because {report.message}"
    )


def lobe_visibility(mesh, points: np.ndarray, surface, xi, lam, method: str):
    """[P, J] visible fraction of each lobe at the surface points (`relight.visibility`), in
    the surface's dtype and device.

    "shared" computes it at a subset of the points and interpolates where neighbours agree
    (`relight.visibility.adaptive`, VIEW_STEP, VIEW_TOLERANCE); the other methods at every point.
    """
    import torch

    from relight import visibility
    from relight.visibility import adaptive

    caster = occluder(mesh)
    points = torch.as_tensor(points, dtype=torch.float32)
    normals = surface.normals.detach().cpu()
    if method == "shared":

        def compute(index):
            index = torch.as_tensor(index, dtype=torch.int64)
            return visibility.lobe_visibility(caster, points[index], normals[index], xi, lam, method="shared")

        v, stats = adaptive.adaptive_visibility(compute, points, normals, len(xi), VIEW_STEP, VIEW_TOLERANCE)
        log.info("visibility: shared rays at %d of %d points (%d coarse, %d refined), the rest interpolated",
                 stats.coarse + stats.refined, stats.samples, stats.coarse, stats.refined)  # fmt: skip
    else:
        v = visibility.lobe_visibility(caster, points, normals, xi, lam, method=method)
    return torch.as_tensor(v, dtype=surface.normals.dtype, device=surface.normals.device)


def texel_lookup(table, texels, fallback):
    """Rows of a per-texel visibility table for a view's pixels.

    table: (texel ids int64 [N] ascending, V [N, J]) from `relight.visibility.texel_visibility`;
    texels: int64 [P] the pixels' texel ids (G-buffer). Pixels whose texel is not in the table
    (texels no sample of the atlas covers) get `fallback(index) -> [len(index), J]`. Returns
    float32 [P, J] and how many pixels took the fallback.
    """
    import torch

    ids, V = table
    texels = torch.as_tensor(texels, dtype=torch.int64)
    row = torch.searchsorted(ids, texels).clamp(max=max(len(ids) - 1, 0))
    found = ids[row] == texels if len(ids) else torch.zeros_like(texels, dtype=torch.bool)
    out = V[row].clone() if len(ids) else torch.ones(len(texels), V.shape[1])
    missing = torch.nonzero(~found).flatten()
    if len(missing):
        out[missing] = torch.as_tensor(fallback(missing), dtype=out.dtype)
    return out, len(missing)
