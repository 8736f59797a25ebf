"""Visibility of lighting lobes: voxel cone tracing, SRBF → cone mapping, adaptive subsampling,
an Embree ray-traced reference, culling, and the check that a scene needs none of it.

`lobe_visibility(occluder, points, normals, xi, lam, method="cones"|"rays"|"shared")` is the
entry point (`relight.visibility.lobes` defines what it returns; "shared" reads every lobe from
one set of rays per point, `relight.visibility.shared`); `texel_visibility(atlas_mesh, xi, lam,
cache=...)` computes it once per scene at the texel centres (`relight.visibility.texels`).
`Occluder.from_mesh(mesh, resolution)` holds the mesh, its voxel pyramid and its ray caster, built
on first use. Embree and trimesh are imported only when an occluder first needs them.
"""

from relight.visibility.lobes import lobe_visibility
from relight.visibility.occluder import Occluder, UnoccludedReport
from relight.visibility.texels import texel_visibility

__all__ = ["Occluder", "UnoccludedReport", "lobe_visibility", "texel_visibility"]
