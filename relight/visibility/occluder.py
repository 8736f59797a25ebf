"""The scene as an occluder: a mesh with its (lazily built) voxel pyramid and Embree ray caster."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.sphere.directions import frame, normalize
from relight.visibility.voxels import Pyramid, voxelize

log = logging.getLogger(__name__)

DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class UnoccludedReport:
    """Outcome of `Occluder.is_unoccluded`; true (as a bool) when visibility can be skipped."""

    unoccluded: bool
    occluded_fraction: float  # of the shadow rays cast, over all tested points
    points_tested: int
    rays: int
    tolerance: float

    def __bool__(self) -> bool:
        return self.unoccluded

    @property
    def message(self) -> str:
        verdict = "visibility skipped" if self.unoccluded else "visibility needed"
        return (
            f"{verdict}: {100 * self.occluded_fraction:.3g} % of {self.rays} hemisphere rays from "
            f"{self.points_tested} points occluded (tolerance {100 * self.tolerance:.3g} %)"
        )


class Occluder:
    """A triangle mesh (vertices [V, 3], faces [F, 3], world units) that casts shadows.

    `pyramid(device)` voxelises it on first use at `resolution³` (`relight.visibility.voxels`)
    and keeps one copy per device; `caster` builds the Embree scene on first use.
    """

    def __init__(self, mesh, resolution: int = DEFAULT_RESOLUTION):
        self.mesh = mesh
        self.resolution = resolution
        self._caster = None
        self._pyramids: dict[str, Pyramid] = {}

    @classmethod
    def from_mesh(cls, mesh, resolution: int = DEFAULT_RESOLUTION) -> "Occluder":
        """From a `trimesh.Trimesh` (e.g. `relight.geometry.mesh.load_mesh`)."""
        if resolution < 4 or resolution & (resolution - 1):
            raise ValueError(f"voxel resolution must be a power of two ≥ 4, got {resolution}")
        return cls(mesh, resolution)

    @property
    def caster(self):
        if self._caster is None:
            from relight.geometry.rays import RayCaster

            self._caster = RayCaster.from_mesh(self.mesh)
        return self._caster

    def pyramid(self, device: torch.device | str = "cpu") -> Pyramid:
        key = str(torch.device(device))
        if key not in self._pyramids:
            if self._pyramids:
                pyramid = next(iter(self._pyramids.values())).to(device)
            else:
                grid, solid = voxelize(self.mesh, self.caster, self.resolution)
                pyramid = Pyramid.build(grid, solid, device)
            self._pyramids[key] = pyramid
        return self._pyramids[key]

    def is_unoccluded(
        self,
        points: Float[Tensor, "P 3"],
        normals: Float[Tensor, "P 3"],
        directions: int = 64,
        max_points: int = 4096,
        tolerance: float = 1e-3,
        seed: int = 0,
    ) -> UnoccludedReport:
        """Whether lobe visibility is ≈ 1 at these points (convex object, open scene).

        Casts `directions` cosine-distributed shadow rays over the hemisphere of up to
        `max_points` of the points (a random subset beyond that) and reports the occluded
        fraction; `unoccluded` when it is at most `tolerance`. Cosine weighting counts each
        direction as a diffuse surface would see it.
        """
        generator = torch.Generator().manual_seed(seed)
        p = torch.as_tensor(points).detach().to("cpu", torch.float64).reshape(-1, 3)
        n = torch.as_tensor(normals).detach().to("cpu", torch.float64).reshape(-1, 3)
        if len(p) > max_points:
            pick = torch.randperm(len(p), generator=generator)[:max_points]
            p, n = p[pick], n[pick]
        n = normalize(torch.nan_to_num(n))
        pole = torch.where((n * n).sum(-1, keepdim=True) > 0, n, torch.tensor([0.0, 1.0, 0.0]).double())
        u = torch.rand(len(p), directions, 2, dtype=torch.float64, generator=generator)
        r, phi = torch.sqrt(u[..., 0]), 2.0 * math.pi * u[..., 1]
        local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt(1.0 - r * r)], -1)
        dirs = torch.einsum("pij,pdj->pdi", frame(pole), local).reshape(-1, 3).numpy()
        origins = np.repeat(p.numpy(), directions, axis=0)
        origins = self.caster.offset_origins(origins, np.repeat(pole.numpy(), directions, axis=0), dirs)
        blocked = self.caster.occluded(origins, dirs)
        fraction = float(blocked.mean()) if blocked.size else 0.0
        report = UnoccludedReport(fraction <= tolerance, fraction, len(p), int(blocked.size), tolerance)
        log.info("%s", report.message)
        return report
