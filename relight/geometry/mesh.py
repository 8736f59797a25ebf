"""Triangle meshes: loading through trimesh with the checks the rest of the system relies on."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relight.errors import UserError


def load_mesh(path: str | Path):
    """A triangle mesh from OBJ/PLY/GLB/OFF/STL as a `trimesh.Trimesh`.

    Scenes are merged into one mesh, polygons are triangulated (trimesh does it on load),
    unreferenced vertices are dropped. UVs, when the file has them, stay in `mesh.visual.uv`.
    Raises `UserError` for a missing, unreadable or empty file, non-finite vertices, or a
    mesh whose faces all have zero area."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such mesh file")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as error:  # trimesh raises many types for malformed files
        raise UserError(f"{path}: cannot read mesh ({type(error).__name__}: {error})") from None
    if isinstance(loaded, trimesh.Scene):
        geometry = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geometry:
            raise UserError(f"{path}: contains no triangle mesh")
        loaded = trimesh.util.concatenate(geometry)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise UserError(f"{path}: contains no triangles")
    if loaded.vertices.ndim != 2 or loaded.vertices.shape[1] != 3 or loaded.faces.shape[1:] != (3,):
        raise UserError(f"{path}: malformed mesh (vertices {loaded.vertices.shape}, faces {loaded.faces.shape})")
    if not np.isfinite(loaded.vertices).all():
        raise UserError(f"{path}: vertices contain NaN or Inf")
    loaded.remove_unreferenced_vertices()
    if not (loaded.area_faces > 0).any():
        raise UserError(f"{path}: every face is degenerate (zero area)")
    return loaded


def unit_ball(mesh):
    """A copy of `mesh` centred on its bounding-box centre and scaled into the unit ball.

    Returns (mesh, centre [3], scale) with `new = (old − centre) · scale`."""
    centre = mesh.bounds.mean(axis=0)
    radius = np.linalg.norm(mesh.vertices - centre, axis=1).max()
    scale = 1.0 / radius if radius > 0 else 1.0
    out = mesh.copy()
    out.apply_translation(-centre)
    out.apply_scale(scale)
    return out, centre, float(scale)
