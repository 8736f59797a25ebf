"""The run directory (DESIGN.md's contract): what `relight train` writes and `relight relight`,
`export` and `footage` read.

    RUN/config.yaml                 the resolved training config (absent for runs made from
                                    known materials)
    RUN/run.json                    kind ("trained" | "known"), texture resolution, the basis
                                    α, lobe counts, summary numbers; with train's
                                    `data.exposure` on, `exposure`: the per-view gains by
                                    view name (relight.inverse.exposure.describe);
                                    `held_out`: the image names train's `data.hold_out*`
                                    kept out of training (train only)
    RUN/scene/                      the scene it was trained on, a `relight.geometry.scene`
                                    folder: mesh.ply (UV atlas), sparse/ (training cameras),
                                    scene.json
    RUN/held_out/sparse/            the held-out views' cameras at the training scale (train
                                    with `data.hold_out*` only)
    RUN/light/light.json            the recovered light (fit-light's format)
    RUN/light/env.exr               the same light as a 256 × 512 lat-long map
    RUN/materials/materials.safetensors   the exact per-texel model (below)
    RUN/materials/{albedo,specular,roughness}.{exr,png}   the atlas images (roughness = √α)
    RUN/checkpoints/*.safetensors   training state, newest last (train only)
    RUN/metrics.jsonl               one JSON object per logged step (train only)
    RUN/mesh.glb                    glTF 2.0 PBR with KHR_materials_specular (relight.inverse.gltf)
    RUN/report.md                   (train only)

The material model per texel (row, col of the `AtlasMesh` atlas, v down from the top row):
`f = albedo/π + Σ_m w_m · GGX(α_m)` — an RGB diffuse albedo and non-negative weights `w [M]`
of M basis specular lobes with GGX α_m shared by all texels (the thesis's basis materials; a
single lobe per texel is M = 1). `specular` = Σ_m w_m and the effective
`alpha` = exp(Σ_m w_m log α_m / Σ_m w_m) are what glTF and the atlas images carry; relighting
uses the exact mixture. Texels that no training pixel saw are filled from their neighbours
and flagged in `observed`.

Every file is written atomically; `Run.load` checks what a reader needs and raises
`UserError` naming what is missing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float

from relight.errors import UserError
from relight.files import atomic_output, atomic_write_text, read_json

ENV_SIZE = (256, 512)
MATERIALS_FILE = "materials/materials.safetensors"


@dataclass
class Materials:
    """Per-texel materials of an `R × R` atlas (see the module notes).

    albedo [R, R, 3] linear in [0, 1]; weights [R, R, M] ≥ 0; alphas [M] GGX α in (0, 1];
    observed [R, R] bool. float32 numpy."""

    albedo: Float[np.ndarray, "R R 3"]
    weights: Float[np.ndarray, "R R M"]
    alphas: Float[np.ndarray, "M"]
    observed: Bool[np.ndarray, "R R"]

    @property
    def resolution(self) -> int:
        return self.albedo.shape[0]

    @property
    def specular(self) -> Float[np.ndarray, "R R"]:
        return self.weights.sum(-1)

    @property
    def alpha(self) -> Float[np.ndarray, "R R"]:
        """Effective GGX α per texel: the weight-averaged log α (the basis median where w = 0)."""
        w = self.weights.astype(np.float64)
        total = w.sum(-1)
        log_alpha = np.log(self.alphas.astype(np.float64))
        mean = (w * log_alpha).sum(-1) / np.maximum(total, 1e-30)
        return np.exp(np.where(total > 0, mean, np.median(log_alpha))).astype(np.float32)

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        """albedo [R², 3] and weights [R², M] indexed by texel id row·R + col."""
        r = self.resolution
        return self.albedo.reshape(r * r, 3), self.weights.reshape(r * r, -1)

    @classmethod
    def single(cls, albedo: np.ndarray, specular: np.ndarray | float, alpha: float) -> Materials:
        """One specular lobe of GGX `alpha`: albedo [R, R, 3], specular [R, R] or a number."""
        albedo = np.asarray(albedo, np.float32)
        r = albedo.shape[0]
        spec = np.broadcast_to(np.asarray(specular, np.float32), (r, r))[..., None].copy()
        return cls(albedo, spec, np.array([alpha], np.float32), np.ones((r, r), bool))

    def check(self, name: str = "materials") -> None:
        r = self.resolution
        if self.albedo.shape != (r, r, 3) or self.weights.shape[:2] != (r, r) or self.observed.shape != (r, r):
            raise UserError(f"{name}: inconsistent shapes albedo {self.albedo.shape}, weights "
                            f"{self.weights.shape}, observed {self.observed.shape}")
        if self.weights.shape[-1] != len(self.alphas) or len(self.alphas) == 0:
            raise UserError(f"{name}: {self.weights.shape[-1]} weights per texel for {len(self.alphas)} basis α")
        for key, value in (("albedo", self.albedo), ("weights", self.weights), ("alphas", self.alphas)):
            if not np.isfinite(value).all() or (value < 0).any():
                raise UserError(f"{name}: {key} must be finite and ≥ 0")
        from relight.brdf.microfacet import ALPHA_RANGE  # what the renderer takes (a run is rendered)

        low, high = ALPHA_RANGE
        if (self.alphas < low).any() or (self.alphas > high).any():
            raise UserError(f"{name}: basis α must lie in [{low:g}, {high:g}], got {self.alphas.tolist()}")


def save_materials(path: str | Path, materials: Materials) -> None:
    from safetensors.numpy import save_file

    materials.check()
    tensors = {"albedo": materials.albedo, "weights": materials.weights, "alphas": materials.alphas,
               "observed": materials.observed.astype(np.uint8)}
    tensors = {k: np.ascontiguousarray(v, dtype=np.uint8 if k == "observed" else np.float32) for k, v in tensors.items()}
    with atomic_output(path) as tmp:
        save_file(tensors, tmp)


def load_materials(path: str | Path) -> Materials:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such materials file")
    try:
        data = load_file(str(path))
        materials = Materials(data["albedo"], data["weights"], data["alphas"], data["observed"].astype(bool))
    except (SafetensorError, KeyError, OSError, ValueError) as error:
        raise UserError(f"{path}: not a materials file ({error})") from None
    materials.check(str(path))
    return materials


def write_material_images(folder: str | Path, materials: Materials) -> list[str]:
    """materials/{albedo,specular,roughness}.{exr,png}: albedo sRGB-encoded in the PNG, the
    others as linear values (roughness = √α, glTF's convention) in 16-bit PNGs."""
    import cv2

    from relight.lighting import envmap

    folder = Path(folder)
    images = {
        "albedo": materials.albedo,
        "specular": np.repeat(materials.specular[..., None], 3, -1),
        "roughness": np.repeat(np.sqrt(materials.alpha)[..., None], 3, -1),
    }
    written = []
    for name, image in images.items():
        envmap.write(folder / f"{name}.exr", image)
        if name == "albedo":
            envmap.write(folder / f"{name}.png", np.clip(image, 0.0, 1.0))
        else:
            data = np.round(np.clip(image[..., 0], 0.0, 1.0) * 65535).astype(np.uint16)
            with atomic_output(folder / f"{name}.png") as tmp:
                if not cv2.imwrite(tmp, data):
                    raise UserError(f"{folder / name}.png: could not write image")
        written += [str(folder / f"{name}.exr"), str(folder / f"{name}.png")]
    return written


@dataclass
class Run:
    """A loaded run directory: the scene (`relight.geometry.scene.Scene`), light, materials."""

    root: Path
    scene: object
    light: object
    materials: Materials
    info: dict = field(default_factory=dict)

    @classmethod
    def load(cls, root: str | Path) -> Run:
        from relight.geometry.scene import Scene
        from relight.lighting import fit

        root = Path(root)
        if not root.is_dir():
            raise UserError(f"{root}: no such run directory")
        for needed in ("run.json", "scene/scene.json", "scene/mesh.ply", "scene/sparse", "light/light.json",
                       MATERIALS_FILE):
            if not (root / needed).exists():
                raise UserError(f"{root}: not a run directory ({needed} is missing)")
        info = read_json(root / "run.json", "run.json")
        scene = Scene.load(root / "scene")
        materials = load_materials(root / MATERIALS_FILE)
        if materials.resolution != scene.mesh.resolution:
            raise UserError(f"{root / MATERIALS_FILE}: {materials.resolution}² texels, the scene's atlas is "
                            f"{scene.mesh.resolution}²")
        return cls(root, scene, fit.load(root / "light/light.json"), materials, dict(info))


def write_scene(folder: str | Path, mesh, cameras, extra: dict | None = None) -> None:
    """A `relight.geometry.scene` folder (mesh.ply with the atlas, sparse/, scene.json) for an
    `AtlasMesh` and cameras."""
    from relight.geometry.cameras import write_colmap

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_output(folder / "mesh.ply") as tmp:
        mesh.to_trimesh().export(tmp)
    write_colmap(cameras, folder / "sparse")
    info = {"texture_resolution": int(mesh.resolution), **(extra or {})}
    atomic_write_text(folder / "scene.json", json.dumps(info, indent=2) + "\n")


def write_run(root: str | Path, mesh, cameras, light, materials: Materials, kind: str = "known",
              info: dict | None = None) -> dict:
    """Write (or update) a run directory from an `AtlasMesh`, training cameras, a
    `relight.lighting.fit.Light` and `Materials` — what `train` ends with, and how tests and
    tools make runs from known materials. Returns run.json's content."""
    import torch

    from relight.inverse.gltf import write_glb
    from relight.lighting import envmap, fit

    root = Path(root)
    materials.check()
    if materials.resolution != mesh.resolution:
        raise ValueError(f"materials are {materials.resolution}², the atlas is {mesh.resolution}²")
    write_scene(root / "scene", mesh, cameras)
    fit.save(root / "light/light.json", light)
    envmap.write(root / "light/env.exr", fit.render(light, *ENV_SIZE).to(torch.float32))
    save_materials(root / MATERIALS_FILE, materials)
    write_material_images(root / "materials", materials)
    clamped = write_glb(root / "mesh.glb", mesh, materials)
    summary = {
        "kind": kind,
        "texture_resolution": int(mesh.resolution),
        "basis_alphas": [float(a) for a in materials.alphas],
        "light_lobes": len(light),
        "views": len(cameras),
        "observed_texels": int(materials.observed.sum()),
        "glb_clamped_texels": clamped,
        **(info or {}),
    }
    atomic_write_text(root / "run.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return summary


def quantize_alpha(alpha: np.ndarray, specular: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """Weights [R, R, M] that put each texel's `specular` on the basis α nearest (in log) to
    its `alpha` — for runs made from known materials with a per-texel α."""
    alphas = np.asarray(alphas, np.float64)
    nearest = np.abs(np.log(np.asarray(alpha, np.float64))[..., None] - np.log(alphas)).argmin(-1)
    weights = np.zeros((*nearest.shape, len(alphas)), np.float32)
    np.put_along_axis(weights, nearest[..., None], np.asarray(specular, np.float32)[..., None], -1)
    return weights

