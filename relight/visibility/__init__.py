"""Visibility of lighting lobes: voxel cone tracing, SRBF → cone mapping, adaptive subsampling,
an Embree ray-traced reference, culling, and the check that a scene needs none of it.

`lobe_visibility(occluder, points, normals, xi, lam, method="cones"|"rays")` is the entry point
(`relight.visibility.lobes` defines what it returns); `Occluder.from_mesh(mesh, resolution)`
holds the mesh, its voxel pyramid and its ray caster, built on first use. Embree and trimesh are
imported only when an occluder first needs them.
"""

from relight.visibility.lobes import lobe_visibility
from relight.visibility.occluder import Occluder, UnoccludedReport

__all__ = ["Occluder", "UnoccludedReport", "lobe_visibility"]
