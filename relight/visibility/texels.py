"""`texel_visibility`: lobe visibility at the texel centres of an atlas, once per scene, cached.

Every view, the inverse problem, relighting and export read the same per-texel table: a pixel
gathers the row of the texel its surface point falls in (`relight.geometry.atlas`'s convention,
texel id = row·R + col). The samples are `atlas.texel_samples(mesh)` (one surface point and
smooth normal per covered texel); visibility is `lobe_visibility` at them (method "shared" by
default), subsampled where smooth and refined where neighbours disagree
(`relight.visibility.adaptive`; `step=1` computes every texel).

Cache. With `cache` set, the table is stored as an `.npz` (texel ids int64 [N], visibility
float16 [N, K] — values in [0, 1] are stored to within 2.5e-4 — and the key) and a later call
with the same inputs loads it. The key is a SHA-256 of the mesh (vertices, faces, normals, uv,
resolution), the lobes (axes, sharpness as float32) and every method parameter; a file whose
key differs is recomputed and replaced. `cache` is a folder (the file is
`texel-visibility-<key[:16]>.npz` in it) or a path ending in `.npz`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from relight.visibility import adaptive
from relight.visibility.lobes import lobe_visibility
from relight.visibility.occluder import Occluder
from relight.visibility.shared import DEFAULT_SHARP_RAYS

log = logging.getLogger(__name__)

CACHE_VERSION = 1
# Texels are computed once per scene and subsampled, so they can afford a finer ray grid than a
# view (`relight bench visibility` reports both).
TEXEL_RAY_NSIDE = 16


def cache_key(mesh, xi: Tensor, lam: Tensor, params: dict) -> str:
    """SHA-256 (hex) of the mesh, the lobes and the method parameters (module notes)."""
    h = hashlib.sha256(f"texel-visibility v{CACHE_VERSION}".encode())
    for array in (mesh.vertices, mesh.faces, mesh.normals, mesh.uv):
        a = np.ascontiguousarray(np.asarray(array))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(str(int(mesh.resolution)).encode())
    for t in (xi, lam):
        a = np.ascontiguousarray(torch.as_tensor(t).detach().cpu().to(torch.float32).numpy())
        h.update(f"{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def _cache_file(cache: Path, key: str) -> Path:
    cache = Path(cache)
    return cache if cache.suffix == ".npz" else cache / f"texel-visibility-{key[:16]}.npz"


def _load(path: Path, key: str, n_lobes: int):
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or data["visibility"].shape[1:] != (n_lobes,):
                return None
            return torch.from_numpy(data["texels"].astype(np.int64)), torch.from_numpy(data["visibility"].astype(np.float32))
    except (OSError, KeyError, ValueError) as error:
        log.warning("%s: unreadable visibility cache (%s), recomputing", path, error)
        return None


def texel_visibility(
    mesh,
    xi: Float[Tensor, "K 3"],
    lam: Float[Tensor, "K"],
    *,
    method: str = "shared",
    ray_nside: int = TEXEL_RAY_NSIDE,
    sharp_rays: int = DEFAULT_SHARP_RAYS,
    rays: int = 64,
    step: float = adaptive.DEFAULT_STEP,
    tolerance: float = adaptive.DEFAULT_TOLERANCE,
    seed: int = 0,
    cache: Path | str | None = None,
    occluder: Occluder | None = None,
) -> tuple[Int[Tensor, "N"], Float[Tensor, "N K"]]:
    """Visibility of lobes (xi [K, 3], lam [K] > 0) at the texel centres of `mesh` (`AtlasMesh`).

    Returns texel ids int64 [N] (row·R + col, ascending, the covered texels of
    `atlas.texel_samples`) and V float32 [N, K] in [0, 1] on the CPU, V as `lobe_visibility`
    defines it (the lobe's visible fraction above the texel's horizon; culled pairs 1). The
    mesh itself is the occluder unless `occluder` is given. `method`, `ray_nside`,
    `sharp_rays`, `rays`: as `lobe_visibility`; `step`, `tolerance`: the subsampling
    (`relight.visibility.adaptive`; `step=1`: every texel exact). Accuracy: that of the method
    at the texels computed, plus the interpolation error elsewhere; `relight bench visibility`
    measures both against a 4096-ray reference. Memory: the table itself, 4·N·K bytes (4 GB for
    1M texels × 1020 lobes), plus bounded working chunks.
    """
    from relight.geometry.atlas import texel_samples

    if not all(hasattr(mesh, name) for name in ("vertices", "faces", "normals", "uv", "resolution")):
        raise ValueError(f"mesh must be an atlas.AtlasMesh (vertices, faces, normals, uv, resolution), got {type(mesh).__name__}")
    xi = torch.as_tensor(xi).detach().cpu()
    lam = torch.as_tensor(lam).detach().cpu()
    if xi.dim() != 2 or xi.shape[-1] != 3 or lam.shape != xi.shape[:1]:
        raise ValueError(f"expected xi [K, 3] and lam [K], got {tuple(xi.shape)}, {tuple(lam.shape)}")
    if not (isinstance(step, (int, float)) and np.isfinite(step) and step > 0):
        raise ValueError(f"step must be a positive number, got {step!r}")
    if not (isinstance(tolerance, (int, float)) and np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a number ≥ 0, got {tolerance!r}")
    params = {"method": method, "ray_nside": ray_nside, "sharp_rays": sharp_rays, "rays": rays,
              "step": float(step), "tolerance": float(tolerance), "seed": seed}  # fmt: skip
    key = cache_key(mesh, xi, lam, params) if cache is not None else None
    if cache is not None:
        loaded = _load(_cache_file(Path(cache), key), key, len(xi))
        if loaded is not None:
            log.info("texel visibility: loaded %s", _cache_file(Path(cache), key))
            return loaded
    start = time.perf_counter()
    samples = texel_samples(mesh)
    if occluder is None:
        occluder = Occluder.from_mesh(mesh.to_trimesh())
    points = torch.from_numpy(samples.position).float()
    normals = torch.from_numpy(samples.normal).float()

    def compute(index):
        index = torch.as_tensor(index, dtype=torch.int64)
        return lobe_visibility(occluder, points[index], normals[index], xi, lam, method,
                               ray_nside=ray_nside, sharp_rays=sharp_rays, rays=rays, seed=seed)  # fmt: skip

    visibility, stats = adaptive.adaptive_visibility(compute, points, normals, len(xi), step, tolerance, seed)
    texels = torch.from_numpy(samples.texel)
    order = torch.argsort(texels)
    texels, visibility = texels[order], visibility[order]
    log.info("texel visibility: %d texels × %d lobes in %.1f s (%.0f %% computed: %d coarse, %d refined)",
             len(texels), len(xi), time.perf_counter() - start, 100 * stats.computed_fraction,
             stats.coarse, stats.refined)  # fmt: skip
    if cache is not None:
        from relight.files import atomic_savez

        atomic_savez(_cache_file(Path(cache), key), texels=texels.numpy(),
                     visibility=visibility.numpy().astype(np.float16), key=np.array(key))  # fmt: skip
    return texels, visibility
