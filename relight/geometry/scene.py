"""The scene folder that `relight reconstruct` writes and the renderer/optimiser read:

    SCENE/sparse/           COLMAP text model (PINHOLE cameras at full resolution, points)
    SCENE/mesh.ply          triangle mesh with smooth vertex normals and the UV atlas (s, t)
    SCENE/gbuffers/*.npz    per registered view, at `gbuffer_scale` × the image size
    SCENE/scene.json        texture resolution, frame transform, statistics, options
    SCENE/masks/*.png       the object masks made by `reconstruct --masks auto` (when it made them)

A run that fails after structure from motion leaves SCENE/sparse/ (and masks/ when made) with
a scene.json whose `incomplete` says what failed; `Scene.load` refuses such a folder.

`Scene.gbuffers(cameras)` gives G-buffers for any cameras: stored ones when a camera matches
the one a file was cast for, else ray cast now (novel views).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.errors import UserError
from relight.files import read_json
from relight.geometry import gbuffer
from relight.geometry.atlas import AtlasMesh
from relight.geometry.cameras import Camera, read_colmap


@dataclass
class Scene:
    root: Path
    mesh: AtlasMesh
    cameras: list[Camera]
    info: dict

    @classmethod
    def load(cls, root: str | Path) -> Scene:
        from relight.geometry.mesh import load_mesh

        root = Path(root)
        info = read_json(root / "scene.json", "(not a scene folder?)")
        if info.get("incomplete"):
            raise UserError(f"{root}: an incomplete scene (cameras only; {info['incomplete']}); "
                            "rerun relight reconstruct once the problem is fixed")
        mesh = load_mesh(root / "mesh.ply")
        if getattr(mesh.visual, "uv", None) is None:
            raise UserError(f"{root / 'mesh.ply'}: the scene mesh has no UV atlas")
        return cls(root, AtlasMesh.from_trimesh(mesh, int(info["texture_resolution"])),
                   read_colmap(root / "sparse"), info)

    def gbuffer_path(self, camera: Camera) -> Path:
        return self.root / "gbuffers" / f"{Path(camera.name).stem}.npz"

    def gbuffers(self, cameras: list[Camera] | None = None) -> list[gbuffer.GBuffer]:
        """G-buffers of `cameras` (default: the stored views at their stored resolution)."""
        if cameras is None:
            paths = sorted((self.root / "gbuffers").glob("*.npz"))
            return [gbuffer.load(self.mesh, path) for path in paths]
        out, missing = [None] * len(cameras), []
        for i, camera in enumerate(cameras):
            path = self.gbuffer_path(camera)
            stored = gbuffer.load(self.mesh, path) if path.is_file() else None
            if stored is not None and _same_camera(stored.camera, camera):
                out[i] = stored
            else:
                missing.append(i)
        for i, g in zip(missing, gbuffer.cast(self.mesh, [cameras[i] for i in missing]), strict=True):
            out[i] = g
        return out


def _same_camera(a: Camera, b: Camera) -> bool:
    return (a.width, a.height) == (b.width, b.height) and all(
        np.allclose(x, y, rtol=1e-9, atol=1e-12) for x, y in ((a.K, b.K), (a.R, b.R), (a.t, b.t))
    )
