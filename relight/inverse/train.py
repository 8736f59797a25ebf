"""`relight train`'s pipeline: a capture (and its scene) → a run directory with the recovered
SRBF light and per-texel materials (`rundir`).

Stages, each reported on stderr and in `report.md`:
1. Scene: a `relight reconstruct` scene folder (`--scene`), or the capture's own `mesh.ply`
   (UVs in the atlas convention, as the scene folder keeps them) / `mesh.obj` (OBJ's v-up UVs,
   flipped; a mesh without UVs gets an xatlas atlas) with its `sparse/` model, or else the
   reconstruction run into `RUN/scene`. The views named by `data.hold_out` / `data.hold_out_every`
   are set aside (`split_views`: run.json "held_out", their cameras in RUN/held_out/sparse).
2. Observations: every training pixel that the mesh covers, the (eroded) mask keeps and is not
   saturated (LDR: any channel ≥ `SATURATED` of full scale; counted and left out), with its
   texel, shading normal and view direction (`relight.geometry.gbuffer`).
3. Visibility per texel × lobe (`relight.visibility`), once, looked up by every pixel; left
   out when the mesh cannot occlude itself (`Occluder.is_unoccluded`, said in the report).
4. Packed transfer (`transfer.pack`): the diffuse and one specular matrix per basis α, cached
   in `RUN/cache/` so a resumed run does not recompute it.
5. Rounds of the alternation (`solve.light_step` / `solve.material_step`), each from round 1
   on followed by a reduced Gauss–Newton step of the light (`solve.light_reduced_step`,
   `light.solver`), then the joint refinement (Adam on μ in log space, projected Adam on the
   materials) of the same objective (`solve.objective`). With `data.exposure` on, each round
   ends with the per-view gains in closed form (`exposure.view_gains`; the light absorbs
   their common factor) and every solver sees the observations I/g with weights ω g²
   (`exposure.effective`); the refinement holds the gains fixed. With `data.robust` on
   (the default), each round from round 1 on starts by reweighting the pixels by the Cauchy
   factor of their residuals (`Trainer.reweight`: iteratively reweighted least squares), so
   every later step and the refinement minimise the reweighted data term.
6. Outputs: unobserved texels filled from the nearest observed one in 3-D, `rundir.write_run`,
   `metrics.jsonl`, `report.md` with plots.

Checkpoints (`checkpoints/step_XXXXXX.safetensors`, atomic, the newest two kept) hold the
state after a step; `--resume` restarts from the newest, truncates `metrics.jsonl` to it and
continues with the same numbers an uninterrupted run would compute (deterministic for a fixed
seed on one thread).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from relight.errors import UserError
from relight.files import atomic_output, atomic_write_text
from relight.inverse import solve
from relight.inverse.rundir import Materials, write_run
from relight.inverse.transfer import PackedTransfer, TransferMatrix, pack
from relight.lighting.fit import LUMINANCE

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".exr", ".hdr", ".png", ".jpg", ".jpeg")
SATURATED = 0.99


# --- config ---------------------------------------------------------------------------------------


@dataclass
class DataConfig:
    image_scale: float = 1.0  # images (and cameras) resized by this factor before training
    texture_resolution: int = 256  # atlas for meshes that have none (a given atlas keeps its own)
    erode: int = 1  # mask erosion in pixels (silhouette pixels mix object and background)
    max_views: int = 0  # 0: all views
    # per-view unknowns for the camera's auto-exposure / white balance (relight.inverse.exposure):
    # "gain": one positive scale per view, "rgb": one per view and channel; the prediction of
    # view v is g_v ⊙ render(light, materials), the views' geometric mean is the reference 1
    exposure: Literal["off", "gain", "rgb"] = "off"
    # robust data term (Trainer.reweight): Cauchy weights 1 / (1 + (r / (c σ))²) on each pixel's
    # relative residual r, from round 1 on, c = this value, σ = 1.4826 × the median |r|; 0: off
    robust: float = 2.385
    # views left out of training for held-out evaluation (`split_views`): image stems, and every
    # k-th view of the cameras sorted by image name (0: none); the run records them (run.json
    # "held_out", RUN/held_out/sparse at the training scale)
    hold_out: tuple[str, ...] = ()
    hold_out_every: int = 0
    # ε of the data weights ω = 1/(lum + ε)², as a fraction of the mean luminance
    # (solve.pixel_weights): small = residuals relative to each pixel, large = plain least squares
    weight_eps: float = 0.05


@dataclass
class LightConfig:
    levels: int = 4  # HEALPix levels 0..levels-1 of the SRBF basis (4: 1020 lobes)
    init: Literal["prior", "constant"] = "prior"  # level 0 from the intrinsic light prior's mean, or constant
    ridge: float = 0.0  # ρ_L towards the initial light, relative to the data (solve module notes)
    chroma: float = 0.0  # ρ_c: lobes' colours towards grey (white-balance prior)
    coarse_to_fine: bool = True  # alternation round i recovers levels 0..i only
    rows: int = 65536  # pixels subsampled for each light step's normal equations
    nnls_iterations: int = 300
    fixed: str | None = None  # a light.json or HDR map to keep fixed (known light; the oracle)
    peaks: int = 1  # compact sources to look for (sharp lobes added where the light concentrates)
    solver: Literal["reduced", "alternate"] = "reduced"  # + a reduced Gauss–Newton step per round, or the plain alternation
    basis: Literal["srbf", "haar"] = "srbf"  # haar: piecewise constant on a haar_size² lat-long grid (relight.inverse.haar)
    haar_size: int = 32  # cells per side of the Haar basis (32: 1024 coefficients)
    haar_quadrature: int = 2  # quadrature directions per cell side


@dataclass
class MaterialConfig:
    alphas: tuple[float, ...] = (0.08, 0.2, 0.5)  # GGX α of the basis specular lobes
    albedo_max: float = 1.0
    weight_max: float = 4.0
    prior_albedo: float = 0.01  # ρ_a: pull towards the coarser group (solve module notes)
    prior_weights: float = 0.01  # ρ_w
    levels: int = 4  # coarse-to-fine groups: 3-D cells of 2^4 … 2^1 texel spacings


@dataclass
class RefineConfig:
    steps: int = 0  # joint Adam steps after the alternation (0: off; it overfits, experiments/results/inverse.md)
    lr: float = 0.01  # for albedo and weights (absolute) and log μ (relative)


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    light: LightConfig = field(default_factory=LightConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    iterations: int = 6  # alternation rounds (light step + material step)
    visibility: Literal["auto", "off", "rays", "cones", "shared"] = "auto"
    quality: Literal["draft", "default", "high"] = "default"
    checkpoint_every: int = 25
    seed: int = 0
    threads: int = 1

    def check(self) -> None:
        def need(ok: bool, key: str, what: str):
            if not ok:
                raise UserError(f"{key}: {what}")

        need(0.05 <= self.data.image_scale <= 4, "data.image_scale", "must lie in [0.05, 4]")
        need(8 <= self.data.texture_resolution <= 8192, "data.texture_resolution", "must lie in [8, 8192]")
        need(self.data.erode >= 0 and self.data.max_views >= 0, "data.erode/max_views", "must be ≥ 0")
        need(math.isfinite(self.data.robust) and self.data.robust >= 0, "data.robust", "must be ≥ 0 (0: off)")
        need(self.data.hold_out_every == 0 or self.data.hold_out_every >= 2, "data.hold_out_every",
             f"must be 0 (none) or ≥ 2 (every k-th view), got {self.data.hold_out_every}")
        need(all(stem and Path(stem).stem == stem for stem in self.data.hold_out), "data.hold_out",
             f"expected image stems (names without folder or suffix), got {list(self.data.hold_out)}")
        need(0 < self.data.weight_eps <= 1e6, "data.weight_eps", f"must lie in (0, 1e6], got {self.data.weight_eps}")
        need(len(set(self.data.hold_out)) == len(self.data.hold_out), "data.hold_out",
             f"names a view twice: {list(self.data.hold_out)}")
        need(1 <= self.light.levels <= 6, "light.levels", "must lie in 1..6")
        need(self.light.haar_size in (2, 4, 8, 16, 32, 64), "light.haar_size", "must be a power of two in 2..64")
        need(1 <= self.light.haar_quadrature <= 8, "light.haar_quadrature", "must lie in 1..8")
        need(self.light.basis == "srbf" or not self.light.fixed, "light.basis", "a fixed light needs the srbf basis")
        for key in ("ridge", "chroma"):
            value = getattr(self.light, key)
            need(0 <= value < math.inf, f"light.{key}", "must be finite and ≥ 0")
        need(self.light.rows >= 16 and self.light.nnls_iterations >= 1, "light.rows/nnls_iterations", "too small")
        need(len(self.material.alphas) >= 1 and all(1e-3 <= a <= 1 for a in self.material.alphas),
             "material.alphas", "needs ≥ 1 value in [1e-3, 1]")
        for key in ("albedo_max", "weight_max"):
            value = getattr(self.material, key)
            need(0 < value < math.inf, f"material.{key}", "must be positive and finite")
        for key in ("prior_albedo", "prior_weights"):
            value = getattr(self.material, key)
            need(0 <= value < math.inf, f"material.{key}", "must be finite and ≥ 0")
        need(1 <= self.material.levels <= 10, "material.levels", "must lie in 1..10")
        need(len(self.material.alphas) <= 5, "material.alphas", "at most 5 basis lobes")
        need(self.refine.steps >= 0, "refine.steps", "must be ≥ 0")
        need(0 < self.refine.lr <= 100 and math.isfinite(self.refine.lr), "refine.lr", "must lie in (0, 100]")
        need(self.iterations >= 1 and self.checkpoint_every >= 1 and self.threads >= 1,
             "iterations/checkpoint_every/threads", "must be ≥ 1")


# --- capture and scene ----------------------------------------------------------------------------


@dataclass
class View:
    camera: object  # relight.geometry.cameras.Camera at the training resolution
    image: np.ndarray  # [H, W, 3] linear float32
    mask: np.ndarray  # [H, W] bool (object, eroded)
    saturated: np.ndarray  # [H, W] bool


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Linear RGB [H, W, 3] and the saturated-pixel mask (LDR only)."""
    import cv2

    from relight.lighting import envmap

    image = envmap.read_image(path)
    saturated = np.zeros(image.shape[:2], bool)
    if path.suffix.lower() in (".png", ".jpg", ".jpeg"):
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        full = 65535 if raw.dtype == np.uint16 else 255
        saturated = (raw.reshape(*raw.shape[:2], -1)[..., :3].max(-1) >= SATURATED * full)
    return image, saturated


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise UserError(f"{path}: cannot read mask image")
    data = data.reshape(*data.shape[:2], -1).max(-1)
    if data.shape != shape:
        raise UserError(f"{path}: mask is {data.shape[1]}×{data.shape[0]}, its image {shape[1]}×{shape[0]}")
    return data > 0


def split_views(cameras: list, config: DataConfig) -> tuple[list, list]:
    """(training cameras, held-out cameras) of `cameras` by `config.hold_out` (image stems) and
    `config.hold_out_every` (k: the views 0, k, 2k, … of the cameras sorted by image name);
    both keep the given order. Raises `UserError` naming the key for a stem with no camera or
    when no view is left to train on."""
    stems = [Path(c.name).stem for c in cameras]
    missing = [s for s in config.hold_out if s not in stems]
    if missing:
        shown = ", ".join(sorted(stems)[:3]) + (", …" if len(stems) > 3 else "")
        raise UserError(f"data.hold_out: no camera for image {missing[0]!r} (cameras: {shown})")
    held = set(config.hold_out)
    if config.hold_out_every:
        held |= set(sorted(stems)[:: config.hold_out_every])
    train = [c for c, s in zip(cameras, stems) if s not in held]
    if not train:
        raise UserError(f"data.hold_out/hold_out_every: all {len(cameras)} views are held out, none is left to train on")
    return train, [c for c, s in zip(cameras, stems) if s in held]


def load_views(capture: Path, cameras: list, config: DataConfig) -> list[View]:
    """The capture's images (and masks) for the first `max_views` of `cameras` (full-size
    cameras of the images), resized by `image_scale`, masks eroded by `erode`: images linear
    RGB [H, W, 3] float32 (LDR sRGB-decoded), masks and saturated pixels [H, W] bool."""
    import cv2

    folder = capture / "images"
    if not folder.is_dir():
        raise UserError(f"{capture}: no images/ folder")
    files = {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
    views = []
    for camera in cameras[: config.max_views or None]:
        stem = Path(camera.name).stem
        if stem not in files:
            raise UserError(f"{folder}: no image for camera {camera.name!r}")
        image, saturated = _read_image(files[stem])
        h, w = image.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise UserError(f"{files[stem]}: image is {w}×{h}, its camera {camera.width}×{camera.height}")
        mask_path = capture / "masks" / f"{stem}.png"
        mask = _read_mask(mask_path, (h, w)) if mask_path.is_file() else np.ones((h, w), bool)
        cam = camera
        if config.image_scale != 1.0:
            cam = camera.scaled(config.image_scale)
            size = (cam.width, cam.height)
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            saturated = cv2.resize(saturated.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0
            mask = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.999
        if config.erode:
            k = 2 * config.erode + 1
            mask = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        views.append(View(cam, image.astype(np.float32), mask, saturated))
    if not views:
        raise UserError(f"{capture}: no training views")
    return views


def load_scene(capture: Path, scene_dir: Path | None, run: Path, config: DataConfig):
    """(AtlasMesh, cameras, how): the geometry `train` works on (module notes, stage 1)."""
    from relight.geometry import atlas
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.geometry.scene import Scene

    if scene_dir is not None:
        scene = Scene.load(scene_dir)
        return scene.mesh, scene.cameras, f"scene folder {scene_dir}"
    meshes = [capture / n for n in ("mesh.ply", "mesh.obj") if (capture / n).is_file()]
    if meshes and (capture / "sparse").is_dir():
        mesh = load_mesh(meshes[0])
        cameras = read_colmap(capture / "sparse")
        uv = getattr(mesh.visual, "uv", None)
        if uv is not None and len(uv) == len(mesh.vertices):
            uv = np.asarray(uv, np.float64)
            if meshes[0].suffix == ".obj":
                uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # OBJ's v points up
            resolution = config.texture_resolution
            am = atlas.AtlasMesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                                 np.asarray(mesh.vertex_normals, np.float64), uv, resolution,
                                 np.arange(len(mesh.vertices)))
            return am, cameras, f"{meshes[0].name} with its UVs and sparse/"
        am, _ = atlas.parametrize(mesh, config.texture_resolution)
        return am, cameras, f"{meshes[0].name} (xatlas atlas made here) and sparse/"
    # the reconstruction stages (the library behind `relight reconstruct`)
    from relight.geometry.reconstruct import ReconstructOptions, reconstruct

    out = run / "scene"
    if not (out / "scene.json").is_file():
        log.info("train: no mesh + sparse/ in the capture: running relight reconstruct into %s", out)
        reconstruct(capture, out, ReconstructOptions(texture=config.texture_resolution, gbuffer_scale=0.0), force=True)
    scene = Scene.load(out)
    return scene.mesh, scene.cameras, "relight reconstruct (run by train)"


# --- observations ---------------------------------------------------------------------------------


@dataclass
class Observations:
    """The training pixels, all views stacked: `rgb [P, 3]`, `texel [P]` (index into the
    texel samples), `view [P]`, `pixel [P]` (row-major index in its view), shading `normal`
    and `direction` to the eye `[P, 3]`; per view the pixel count `counts` and `saturated`."""

    rgb: Tensor
    texel: Tensor
    view: Tensor
    pixel: Tensor
    normal: Tensor
    direction: Tensor
    counts: list[int]
    saturated: list[int]


def observe(mesh, views: list[View], texel_index: np.ndarray) -> Observations:
    from relight.geometry import gbuffer
    from relight.geometry.rays import RayCaster

    caster = RayCaster(mesh.vertices, mesh.faces)
    parts = {k: [] for k in ("rgb", "texel", "view", "pixel", "normal", "direction")}
    counts, saturated = [], []
    for v, view in enumerate(views):
        g = gbuffer.cast(mesh, [view.camera], caster)[0]
        keep = g.hit & view.mask & np.isfinite(view.image).all(-1)
        saturated.append(int((keep & view.saturated).sum()))
        keep &= ~view.saturated
        tex = np.where(keep, texel_index[np.clip(g.texel, 0, None)], -1)
        keep &= tex >= 0
        flat = np.flatnonzero(keep.reshape(-1))
        position = g.position.reshape(-1, 3)[flat].astype(np.float64)
        direction = view.camera.center[None] - position
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        parts["rgb"].append(view.image.reshape(-1, 3)[flat])
        parts["texel"].append(tex.reshape(-1)[flat])
        parts["view"].append(np.full(len(flat), v))
        parts["pixel"].append(flat)
        parts["normal"].append(g.normal.reshape(-1, 3)[flat])
        parts["direction"].append(direction)
        counts.append(len(flat))
    cat = {k: np.concatenate(p) for k, p in parts.items()}
    if not len(cat["rgb"]):
        raise UserError("no training pixel: the mesh covers no masked, unsaturated pixel of any view")
    return Observations(
        rgb=torch.from_numpy(cat["rgb"].astype(np.float32)), texel=torch.from_numpy(cat["texel"]).long(),
        view=torch.from_numpy(cat["view"]).long(), pixel=torch.from_numpy(cat["pixel"]).long(),
        normal=torch.from_numpy(cat["normal"].astype(np.float32)),
        direction=torch.from_numpy(cat["direction"].astype(np.float32)), counts=counts, saturated=saturated)


# --- lighting basis and initial light -------------------------------------------------------------


def light_basis(levels: int) -> tuple[Tensor, Tensor]:
    from relight.lighting import fit

    parts = [fit.level_lobes(level) for level in range(levels)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


PEAK_LEVEL = 5  # candidates for compact sources: HEALPix level-5 centres (1.8° apart)
PEAK_ROUND = 2  # the round after which they are looked for (levels 0–1 solved)


PEAK_CANDIDATES = 48  # at most this many candidates per peak
LM_TRIES = 4  # reduced light steps tried per round, the damping ×4 after each rejected one


def peak_candidates(xi: Tensor, lam: Tensor, mu: Tensor, count: int) -> tuple[Tensor, Tensor]:
    """Sharp lobes where the light concentrates: for each of the `count` lobes of highest
    radiance (luminance of μ: the sharpest lobes that carry a source win over broad ones that
    carry more energy), the level-`PEAK_LEVEL` grid lobes within its 1/e half-width, at most
    `PEAK_CANDIDATES` nearest to its axis; their sharpness is that level's (`fit.level_lobes`)."""
    from relight.lighting import fit

    radiance = mu.double() @ torch.tensor(LUMINANCE, dtype=torch.float64)
    axes, sharp = fit.level_lobes(PEAK_LEVEL)
    picked = torch.zeros(len(axes), dtype=torch.bool)
    for j in torch.argsort(radiance, descending=True)[:count].tolist():
        if float(radiance[j]) <= 0:
            break
        width = math.sqrt(2.0 / float(lam[j]))  # 1/e half-width of the lobe (radians)
        cos = axes @ xi[j].double()
        near = torch.nonzero(cos >= math.cos(width)).flatten()
        picked[near[torch.argsort(cos[near], descending=True)[:PEAK_CANDIDATES]]] = True
    return axes[picked], sharp[picked]


def initial_light(xi: Tensor, lam: Tensor, levels: int, init: str, brightness: float) -> Tensor:
    """μ₀ [J, 3]: level 0 only, shaped by the intrinsic light prior's mean (or constant), at
    the level that gives the mean image brightness on an albedo of 0.5 (E = π L̄ for a constant
    radiance L̄, so the image is ≈ 0.5 L̄)."""
    from relight.sphere import sg

    mu = torch.zeros(len(lam), 3, dtype=torch.float64)
    shape = torch.ones(12, 3, dtype=torch.float64)
    if init == "prior":
        from relight.intrinsic.priors import LIGHT_PRIOR

        prior = json.loads(LIGHT_PRIOR.read_text())
        shape = torch.tensor(prior["mean"], dtype=torch.float64).reshape(12, 3).exp()
    # mean radiance of the 12 lobes over the sphere = Σ ∫G_k μ_k / 4π
    mean = float((sg.integral(lam[:12, None], shape)).sum()) / (3 * 4 * math.pi)
    mu[:12] = shape * (2.0 * brightness / max(mean, 1e-30))
    return mu.float()


# --- visibility -----------------------------------------------------------------------------------


def _occluder(mesh, samples, mode: str, test: bool):
    """(the mesh's `visibility.Occluder`, "") when visibility is needed, else (None, why):
    `mode` "off", or `test` and the texel samples' hemispheres found unoccluded."""
    from relight import visibility

    if mode == "off":
        return None, "visibility: off (config)"
    occluder = visibility.Occluder.from_mesh(mesh.to_trimesh())
    if test:
        report = occluder.is_unoccluded(torch.from_numpy(samples.position).float(), torch.from_numpy(samples.normal).float())
        if report:
            return None, f"visibility: left out — {report.message}"
    return occluder, ""


def haar_visibility(samples, config: TrainConfig, occluder) -> tuple[Tensor, str]:
    """V [T, J, Q] (uint8) of the Haar cells' quadrature directions at the texel samples, cast
    against `occluder` (`_occluder`'s, not None)."""
    from relight.inverse import haar

    n, q = config.light.haar_size, config.light.haar_quadrature
    V = haar.texel_cell_visibility(occluder.caster, samples, n, q)
    return V, f"visibility: shadow rays per texel ({len(samples.texel)} texels × {n * n} cells × {q * q} directions)"


def scene_visibility(mesh, samples, xi: Tensor, lam: Tensor, mode: str, cache: Path,
                     occluder=None) -> tuple[Tensor | None, str]:
    """V [T, J] at the texel samples (None: unoccluded) and what was done, for the report.
    `occluder`: the mesh's, already found needed (`_occluder`), which skips the test."""
    from relight import visibility

    if occluder is None:
        occluder, note = _occluder(mesh, samples, mode, test=mode == "auto")
        if occluder is None:
            return None, note
    method = "shared" if mode == "auto" else mode
    ids, V = visibility.texel_visibility(mesh, xi, lam, method=method, cache=cache, occluder=occluder)
    rows = np.full(mesh.resolution ** 2, -1, np.int64)
    rows[np.asarray(ids)] = np.arange(len(ids))
    order = torch.from_numpy(rows[samples.texel])
    if bool((order < 0).any()):
        raise ValueError("texel_visibility did not cover every texel sample")
    return V[order], f"visibility: {method} per texel ({len(samples.texel)} texels × {len(lam)} lobes)"


# --- checkpoints and caches -----------------------------------------------------------------------


def _save_tensors(path: Path, tensors: dict[str, Tensor], meta: dict) -> None:
    from safetensors.torch import save_file

    with atomic_output(path) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp, metadata={"meta": json.dumps(meta)})


def _load_tensors(path: Path) -> tuple[dict[str, Tensor], dict]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads(f.metadata()["meta"])
            return {k: f.get_tensor(k) for k in f.keys()}, meta
    except Exception as error:  # a truncated or foreign file: say which
        raise UserError(f"{path}: cannot read checkpoint ({type(error).__name__}: {error})") from None


def _save_transfer(path: Path, transfer: PackedTransfer, key: str) -> None:
    tensors = {}
    for name, m in [("diffuse", transfer.diffuse)] + [(f"specular{k}", s) for k, s in enumerate(transfer.specular)]:
        tensors.update(m.tensors(name))
    _save_tensors(path, tensors, {"key": key, "specular": len(transfer.specular), "report": transfer.report,
                                  "shape": list(transfer.diffuse.shape)})


def _load_transfer(path: Path, key: str) -> PackedTransfer | None:
    if not path.is_file():
        return None
    try:
        tensors, meta = _load_tensors(path)
    except UserError:
        return None
    if meta.get("key") != key:
        return None
    P, J = meta["shape"]

    def matrix(name):
        return TransferMatrix.from_tensors(tensors, name, (P, J))

    return PackedTransfer(matrix("diffuse"), [matrix(f"specular{k}") for k in range(meta["specular"])], meta["report"])


def _checkpoints(run: Path) -> list[Path]:
    return sorted((run / "checkpoints").glob("step_*.safetensors"))


# --- the training loop ----------------------------------------------------------------------------


@dataclass
class State:
    step: int
    mu: Tensor  # [J, 3]
    albedo: Tensor  # [T, 3]
    weights: Tensor  # [T, M]
    gbar: Tensor | None = None  # [K] the data scale of the material prior (solve.data_scale)
    peaks: tuple[Tensor, Tensor] | None = None  # peak lobes added to the basis (axes, sharpness)
    adam: dict[str, Tensor] = field(default_factory=dict)
    elapsed: float = 0.0
    damping: float = 1e-3  # the reduced light step's Levenberg–Marquardt damping (Trainer.reduced_step)
    gain: Tensor | None = None  # [V, 3] per-view exposure gains (data.exposure; None: off)
    outside: Tensor | None = None  # [V, 3] bool: left out at the gains' clamp (exposure.view_gains)
    gain_damping: float = 1e-3  # the reduced gain step's Levenberg–Marquardt damping (Trainer.update_gains)
    robust: Tensor | None = None  # [P] the robust data weights' factor (data.robust; None: all 1)


def _psnr(pred: Tensor, rgb: Tensor) -> float:
    """Training-view PSNR: sRGB of both scaled by the targets' 99th-percentile luminance and
    clipped to [0, 1], over the training pixels."""
    from relight.lighting.envmap import linear_to_srgb

    white = float(torch.quantile((rgb @ torch.tensor(LUMINANCE))[:: max(1, len(rgb) // 100000)], 0.99).clamp_min(1e-12))
    a = linear_to_srgb(np.clip(pred.detach().numpy() / white, 0, 1))
    b = linear_to_srgb(np.clip(rgb.numpy() / white, 0, 1))
    mse = float(np.mean((a - b) ** 2))
    return 10 * math.log10(1.0 / max(mse, 1e-20))


class Trainer:
    """Holds the prepared problem (observations, transfer, graph) and runs the solvers."""

    def __init__(self, config: TrainConfig, run: Path, obs: Observations, transfer: PackedTransfer,
                 groups: list[Tensor], mu0: Tensor, texels: int, xi: Tensor, lam: Tensor, columns):
        self.config, self.run, self.obs, self.transfer = config, run, obs, transfer
        self.groups, self.mu0, self.texels = groups, mu0, texels
        self.xi, self.lam, self.columns = xi, lam, columns
        m = config.material
        self.rho = torch.tensor([m.prior_albedo] * 3 + [m.prior_weights] * len(m.alphas))
        self.upper = torch.tensor([m.albedo_max] * 3 + [m.weight_max] * len(m.alphas))
        self.base_weight = solve.pixel_weights(obs.rgb, config.data.weight_eps)
        self.weight = self.base_weight  # × the robust factor of the state (set_robust)
        # what the solvers fit: the observations and weights, divided by / times the squared
        # exposure gains when data.exposure is on (set_gains)
        self.exposure = config.data.exposure
        self.rgb, self.w = obs.rgb, self.weight
        self.views = len(obs.counts)
        self.phases_s: dict[str, float] = {}  # seconds per solver phase in this process (summary's phases_s)
        self.ridge_level = 1.0
        self.metrics_path = run / "metrics.jsonl"
        self.light_fixed = bool(config.light.fixed)
        self._responses: tuple = (None, -1, None)  # (μ, its version, (D μ, S_m μ)): `responses`

    def responses(self, mu: Tensor) -> tuple[Tensor, Tensor]:
        """`transfer.responses(mu)` without autograd, kept for the last μ asked for (a pass
        over the transfer each: a round's materials step, its log and the reduced step's
        trials ask for the same μ two or three times). The key is the tensor and its version
        counter, so an in-place change of μ, or `extend`, asks the transfer again."""
        held, version, value = self._responses
        if held is not mu or version != mu._version:
            with torch.no_grad():
                value = self.transfer.responses(mu)
            self._responses = (mu, mu._version, value)
        return value

    def prediction(self, s: State) -> Tensor:
        """The model's radiance at every training pixel for the light and materials of `s`
        [P, 3] (before any exposure gain), without autograd."""
        d, sp = self.responses(s.mu)
        with torch.no_grad():
            return self.transfer.combine(d, sp, s.albedo[self.obs.texel], s.weights[self.obs.texel])

    def terms(self, s: State, psnr: bool = True) -> dict[str, float]:
        """Each term of the objective at `s` (and the training PSNR unless `psnr` is False)."""
        c = self.config
        pred = self.prediction(s)
        with torch.no_grad():
            t = solve.objective(pred, s.mu, s.albedo, s.weights, self.rgb, self.w, self.groups[-1],
                                self.rho * s.gbar, self.mu0, c.light.ridge, c.light.chroma, self.ridge_level)
        out = {k: float(v) for k, v in t.items()}
        if psnr:
            if s.gain is not None:
                pred = pred * s.gain[self.obs.view]  # the images as the cameras exposed them
            out["train_psnr"] = _psnr(pred, self.obs.rgb)
        return out

    def reweight(self, s: State) -> None:
        """The robust factor of `s` from its residuals (iteratively reweighted least squares,
        data.robust = c): r_p = √ω_p ‖pred_p − I_p‖ (ω: `solve.pixel_weights`, so r is relative
        to the pixel's brightness), σ = 1.4826 × median r, factor 1 / (1 + (r / cσ)²). A pixel
        the model cannot explain — one whose footprint mixes two albedos or two surfaces (the
        model shades its centre), a highlight or shadow edge a little off — then pulls
        with a bounded force instead of its squared residual. The factor is kept in the state
        (and its checkpoints, so `--resume` continues with the same weights)."""
        pred = self.prediction(s)
        with torch.no_grad():
            if s.gain is not None:
                pred = pred * s.gain[self.obs.view]
            r = (self.base_weight.double() * (pred - self.obs.rgb).double().square().sum(-1)).sqrt()
            sigma = 1.4826 * float(r.median())
            if not math.isfinite(sigma) or sigma <= 0.0:
                s.robust = None
            else:
                s.robust = (1.0 / (1.0 + (r / (self.config.data.robust * sigma)).square())).float()
        self.set_robust(s)

    def set_robust(self, s: State) -> None:
        """The solvers' weights for the robust factor of `s` (and its exposure gains)."""
        self.weight = self.base_weight if s.robust is None else self.base_weight * s.robust
        self.set_gains(s)

    def set_gains(self, s: State) -> None:
        """The solvers' observations and weights for the gains of `s` (`exposure.effective`)."""
        from relight.inverse import exposure

        if s.gain is None:
            self.rgb, self.w = self.obs.rgb, self.weight
            return
        self.rgb, self.w = exposure.effective(self.obs.rgb, self.weight, self.obs.view, s.gain, s.outside,
                                              self.exposure)

    def update_gains(self, s: State) -> None:
        """The per-view gains given the light and materials of `s` (`relight.inverse.exposure`):
        in closed form, then a reduced Gauss–Newton step with the materials eliminated per
        texel (kept when the materials solved again for it lower the objective; the damping
        ×4 after each rejected try, ÷3 after an accepted one, as `reduced_step`), normalised to
        a geometric mean of 1 with the light absorbing the common factor (a fixed light cannot:
        the materials are solved again for the normalised gains instead)."""
        from relight.inverse import exposure

        def rescale(factor: Tensor) -> None:
            self.set_gains(s)
            if self.light_fixed:
                self.materials(s)
            else:
                s.mu = s.mu * factor[None, :].to(s.mu.dtype)

        d, sp = self.responses(s.mu)
        pred = s.albedo[self.obs.texel] * d + sum((s.weights[self.obs.texel, m : m + 1] * sp[m]
                                                   for m in range(sp.shape[0])), torch.zeros_like(d))
        s.gain, factor, s.outside = exposure.view_gains(pred, self.obs.rgb, self.weight, self.obs.view,
                                                        self.views, self.exposure)
        rescale(factor)
        if s.gbar is not None:
            d, sp = self.responses(s.mu)

            def propose(damping: float) -> State:
                trial = replace(s, gain=exposure.gains_reduced_step(
                    d, sp, s.albedo, s.weights, self.obs.rgb, self.weight, self.obs.view, self.obs.texel, s.gain,
                    s.outside, self.exposure, self.rho * s.gbar, self.upper, damping))
                self.set_gains(trial)
                return trial

            self.damped_step(s, "gain", "gain_damping", propose)
            valid = torch.tensor(self.obs.counts)[:, None].expand(self.views, 3) > 0
            gain, factor, s.outside = exposure.normalise(s.gain.double().log(), valid, members=valid & ~s.outside,
                                                         held=s.outside)
            s.gain, factor = gain.float(), factor.float()
            rescale(factor)

    def log(self, s: State, stage: str, start: float) -> dict:
        record = {"step": s.step, "time_s": round(s.elapsed + time.perf_counter() - start, 4), "stage": stage,
                  **self.terms(s)}
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record, allow_nan=False) + "\n")
        return record

    def checkpoint(self, s: State, stage: str, start: float) -> None:
        folder = self.run / "checkpoints"
        elapsed = s.elapsed + time.perf_counter() - start
        tensors = {"mu": s.mu, "albedo": s.albedo, "weights": s.weights, "gbar": s.gbar,
                   **{f"adam.{k}": v for k, v in s.adam.items()}}
        if s.gain is not None:
            tensors["exposure.gain"], tensors["exposure.outside"] = s.gain, s.outside.to(torch.uint8)
        if s.peaks is not None:
            tensors["peaks.xi"], tensors["peaks.lam"] = s.peaks
        if s.robust is not None:
            tensors["robust"] = s.robust
        _save_tensors(folder / f"step_{s.step:06d}.safetensors", tensors,
                      {"step": s.step, "stage": stage, "elapsed": elapsed, "ridge_level": self.ridge_level,
                       "damping": s.damping, **({"gain_damping": s.gain_damping} if s.gain is not None else {})})
        for old in _checkpoints(self.run)[:-2]:
            old.unlink(missing_ok=True)

    def active(self, it: int) -> Tensor | None:
        """Lobes the light step may use in round `it`: levels 0..it when coarse to fine (peak
        lobes, appended after the grid, once they exist); all cells of the Haar basis."""
        if not self.config.light.coarse_to_fine or self.config.light.basis == "haar":
            return None
        sizes = [12 * 4**level for level in range(self.config.light.levels)]
        grid = sum(sizes)
        index = torch.arange(self.transfer.lobes)
        return (index < sum(sizes[: it + 1])) | (index >= grid)

    def add_peaks(self, s: State) -> None:
        """Append peak candidate lobes (`peak_candidates`) to the basis and the transfer."""
        xi_p, lam_p = peak_candidates(self.xi, self.lam, s.mu, self.config.light.peaks)
        self.extend(xi_p, lam_p)
        s.mu = torch.cat([s.mu, torch.zeros(len(lam_p), 3)])
        s.peaks = (xi_p, lam_p)

    def extend(self, xi_p: Tensor, lam_p: Tensor) -> None:
        if not len(lam_p):
            return
        extra = self.columns(xi_p.float(), lam_p.float())
        self.transfer.append(extra)  # in place: one matrix's copy at a time
        self._responses = (None, -1, None)
        self.xi, self.lam = torch.cat([self.xi, xi_p.to(self.xi.dtype)]), torch.cat([self.lam, lam_p.to(self.lam.dtype)])
        self.mu0 = torch.cat([self.mu0, torch.zeros(len(lam_p), 3)])

    def materials(self, s: State) -> None:
        x, s.gbar = solve.material_step(self.transfer, s.mu, self.rgb, self.w, self.obs.texel,
                                        self.texels, self.groups, self.rho, self.upper, self.responses(s.mu))
        s.albedo, s.weights = x[:, :3].contiguous(), x[:, 3:].contiguous()

    def reduced_step(self, s: State, it: int, generator: torch.Generator) -> None:
        """The light by a reduced Gauss–Newton step (`solve.light_reduced_step`), then the
        materials; Levenberg–Marquardt: a step that does not lower the objective is retried
        with 4× the damping (at most `LM_TRIES` times, else the state is kept), an accepted
        one divides it by 3."""
        c = self.config

        def propose(damping: float) -> State:
            return replace(s, mu=solve.light_reduced_step(
                self.transfer, self.rgb, self.w, self.obs.texel, self.texels, s.albedo, s.weights, s.mu,
                self.mu0, c.light.ridge, c.light.chroma, self.rho * s.gbar, self.upper, c.light.rows, generator,
                damping, self.ridge_level, self.active(it)))

        self.damped_step(s, "mu", "damping", propose)

    def damped_step(self, s: State, unknown: str, damping: str, propose) -> None:
        """Levenberg–Marquardt around a reduced step: `propose(damping)` gives a trial state with
        a new `unknown` (the light `mu` or the exposure `gain`), whose materials are solved
        again; the first trial that lowers the objective is taken (with the materials) and the
        damping field `damping` of `s` divided by 3, each rejected one multiplies it by 4, at
        most `LM_TRIES` tries (else `s` is kept)."""
        before = self.terms(s, psnr=False)["loss"]
        for _ in range(LM_TRIES):
            trial = propose(getattr(s, damping))
            self.materials(trial)
            after = self.terms(trial, psnr=False)["loss"]
            log.debug("%s step: damping %.3g loss %.6g -> %.6g", unknown, getattr(s, damping), before, after)
            if after < before:
                for name in (unknown, "albedo", "weights", "gbar"):
                    setattr(s, name, getattr(trial, name))
                setattr(s, damping, max(getattr(s, damping) / 3.0, 1e-6))
                return
            setattr(s, damping, getattr(s, damping) * 4.0)

    @contextmanager
    def phase(self, name: str):
        """Adds the seconds of the block it wraps to `phases_s[name]`."""
        t0 = time.perf_counter()
        yield
        self.phases_s[name] = self.phases_s.get(name, 0.0) + time.perf_counter() - t0

    def alternate(self, s: State, start: float, progress) -> State:
        c = self.config
        for it in range(s.step, c.iterations):
            if (it == PEAK_ROUND and c.light.peaks and not self.light_fixed and s.peaks is None
                    and c.light.basis == "srbf"):
                self.add_peaks(s)
            generator = torch.Generator().manual_seed(c.seed * 100003 + it)
            if c.data.robust > 0 and it > 0:
                self.reweight(s)
            if self.light_fixed:
                with self.phase("materials step"):
                    self.materials(s)
            else:
                with self.phase("light step"):
                    mu, level = solve.light_step(
                        self.transfer, self.rgb, self.w, self.obs.texel, s.albedo, s.weights, self.mu0,
                        c.light.ridge, c.light.chroma, c.light.rows, generator, s.mu, c.light.nnls_iterations,
                        self.active(it))
                s.mu = mu
                if it == 0 or c.light.solver == "alternate":
                    self.ridge_level = level  # the reduced steps keep round 0's, so their objective stays fixed
                with self.phase("materials step"):
                    self.materials(s)
                if c.light.solver == "reduced" and it > 0:
                    with self.phase("reduced step (with its material solves)"):
                        self.reduced_step(s, it, generator)
            if self.exposure != "off":
                with self.phase("exposure step"):
                    self.update_gains(s)
            s.step = it + 1
            record = self.log(s, "alternation", start)
            progress(s.step, record)
            if s.step % c.checkpoint_every == 0 or s.step == c.iterations:
                self.checkpoint(s, "alternation", start)
        return s

    def refine(self, s: State, start: float, progress) -> State:
        """Joint Adam on log μ (relative steps) and projected Adam on albedo and weights (the
        exposure gains, if any, held at the alternation's)."""
        c = self.config
        total = c.iterations + c.refine.steps
        # the log-space parametrisation is fixed when refinement starts (and kept for --resume)
        if "scale" not in s.adam:
            s.adam["scale"] = s.mu.mean().clamp_min(1e-30).reshape(1).double()
        scale = float(s.adam["scale"])
        floor = 1e-6 * scale
        params = {"log_mu": (s.mu.clamp_min(floor) / scale).log(), "albedo": s.albedo.clone(), "weights": s.weights.clone()}
        if "log_mu.m" not in s.adam:
            for k, v in params.items():
                s.adam[f"{k}.m"], s.adam[f"{k}.v"] = torch.zeros_like(v), torch.zeros_like(v)
        b1, b2, eps = 0.9, 0.999, 1e-12
        upper = {"albedo": c.material.albedo_max, "weights": c.material.weight_max}
        for step in range(s.step, total):
            leaves = {k: v.detach().requires_grad_(True) for k, v in params.items()}
            mu = scale * leaves["log_mu"].exp()
            texel = self.obs.texel
            pred = self.transfer.radiance(mu, leaves["albedo"][texel], leaves["weights"][texel])
            terms = solve.objective(pred, mu, leaves["albedo"], leaves["weights"], self.rgb, self.w,
                                    self.groups[-1], self.rho * s.gbar, self.mu0, c.light.ridge, c.light.chroma,
                                    self.ridge_level)
            terms["loss"].backward()
            n = step - c.iterations + 1
            for k, leaf in leaves.items():
                g = torch.nan_to_num(leaf.grad, nan=0.0, posinf=0.0, neginf=0.0)
                # Adam is invariant to the loss's scale; normalise by the gradient's RMS as well
                m = s.adam[f"{k}.m"].mul_(b1).add_(g, alpha=1 - b1)
                v = s.adam[f"{k}.v"].mul_(b2).addcmul_(g, g, value=1 - b2)
                update = (m / (1 - b1**n)) / ((v / (1 - b2**n)).sqrt() + eps * float(v.sqrt().mean()) + 1e-30)
                value = leaf.detach() - c.refine.lr * update
                if k == "log_mu":
                    value = leaf.detach() if self.light_fixed else value.clamp(math.log(1e-6), math.log(1e6))
                else:
                    value = value.clamp(0.0, upper[k])
                params[k] = value
            s.mu = (scale * params["log_mu"].exp()).detach()
            s.mu = torch.where(s.mu <= floor * 1.0001, torch.zeros_like(s.mu), s.mu)
            s.albedo, s.weights = params["albedo"], params["weights"]
            s.step = step + 1
            if s.step % 5 == 0 or s.step == total:
                record = self.log(s, "refine", start)
                progress(s.step, record)
            if s.step % c.checkpoint_every == 0 or s.step == total:
                self.checkpoint(s, "refine", start)
        return s


def _peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB; Linux reports KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _fill_unobserved(albedo: Tensor, weights: Tensor, observed: np.ndarray, position: np.ndarray) -> tuple[Tensor, Tensor]:
    from scipy.spatial import cKDTree

    if observed.all() or not observed.any():
        return albedo, weights
    tree = cKDTree(position[observed])
    _, nearest = tree.query(position[~observed])
    src = torch.from_numpy(np.flatnonzero(observed)[nearest]).long()
    dst = torch.from_numpy(np.flatnonzero(~observed)).long()
    albedo, weights = albedo.clone(), weights.clone()
    albedo[dst], weights[dst] = albedo[src], weights[src]
    return albedo, weights


def train(capture: str | Path, out: str | Path, config: TrainConfig, scene: str | Path | None = None,
          resume: bool = False, force: bool = False) -> dict:
    """Run the pipeline (module notes); returns the summary that `--json` prints."""
    from relight import config as cfg
    from relight.geometry import atlas
    from relight.lighting import fit

    config.check()
    torch.set_num_threads(config.threads)
    capture, run = Path(capture), Path(out)
    if not capture.is_dir():
        raise UserError(f"{capture}: no such capture folder")
    if run.exists() and not run.is_dir():
        raise UserError(f"{run}: exists and is not a folder")
    checkpoints = _checkpoints(run) if run.is_dir() else []
    if run.is_dir() and any(run.iterdir()) and not (resume or force):
        raise UserError(f"{run}: exists (use --resume to continue it or --force to start again)")
    if force and not resume:
        import shutil

        # cache/ stays: its files are keyed by what they were made for
        for name in ("checkpoints", "metrics.jsonl", "report.md", "run.json", "held_out"):
            path = run / name
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        checkpoints = []
    run.mkdir(parents=True, exist_ok=True)
    if resume and checkpoints:
        saved = cfg.load(TrainConfig, run / "config.yaml")
        if cfg.to_dict(saved) != cfg.to_dict(config):
            log.info("train: --resume uses the run's saved config.yaml")
        config = saved
    cfg.save(config, run / "config.yaml")
    wall = time.perf_counter()
    stages: dict[str, float] = {}
    notes: list[str] = []

    def stage(name: str, t0: float) -> None:
        stages[name] = round(time.perf_counter() - t0, 3)
        print(f"train: {name} {stages[name]:.1f} s", file=sys.stderr)

    t0 = time.perf_counter()
    mesh, cameras, how = load_scene(capture, Path(scene) if scene else None, run, config.data)
    cameras, held_out = split_views(cameras, config.data)
    views = load_views(capture, cameras, config.data)
    if held_out:
        from relight.geometry.cameras import write_colmap

        scale = config.data.image_scale
        write_colmap([c.scaled(scale) if scale != 1.0 else c for c in held_out], run / "held_out" / "sparse")
        notes.append(f"held out: {len(held_out)} views ({', '.join(Path(c.name).stem for c in held_out)}), "
                     f"cameras in held_out/sparse")
    samples = atlas.texel_samples(mesh)
    if not len(samples.texel):
        raise UserError(f"{capture}: the mesh's atlas covers no texel")
    r = mesh.resolution
    texel_index = np.full(r * r, -1, np.int64)
    texel_index[samples.texel] = np.arange(len(samples.texel))
    obs = observe(mesh, views, texel_index)
    notes.append(f"scene: {how}; {len(views)} views, {len(obs.rgb)} training pixels, {len(samples.texel)} texels")
    if sum(obs.saturated):
        notes.append(f"saturated: {sum(obs.saturated)} pixels left out of the loss")
    stage("observations", t0)
    t0 = time.perf_counter()
    haar_basis = config.light.basis == "haar"
    # whether the mesh occludes itself is known before the visibility table is allocated, so
    # the memory check below counts the table only where it will exist
    occluder, vis_note = _occluder(mesh, samples, config.visibility, test=haar_basis or config.visibility == "auto")
    # stop with the knob to turn before the big allocations rather than be killed by the kernel
    from relight import memory

    lobes = (config.light.haar_size ** 2 if haar_basis
             else memory.healpix_lobes(config.light.levels) + PEAK_CANDIDATES * config.light.peaks)
    memory.check_fits(memory.train_estimate(
        texels=len(samples.texel), lobes=lobes, views=len(views), pixels_per_view=len(obs.rgb) // max(len(views), 1),
        alphas=len(config.material.alphas), light_rows=config.light.rows,
        row_chunk=solve.ROW_CHUNK, schur_chunk=solve.SCHUR_CHUNK,
        appends=bool(config.light.peaks) and not haar_basis and not config.light.fixed,
        visibility=occluder is not None))

    fixed = None
    if config.light.fixed:
        from relight.render.lights import load_light

        fixed = load_light(config.light.fixed)[0]
        xi, lam = fixed.axes, fixed.sharpness
        notes.append(f"light: fixed to {config.light.fixed} ({len(lam)} lobes), not recovered")
    elif haar_basis:
        from relight.inverse import haar

        n = config.light.haar_size
        xi, lam = haar.cell_centres(n), torch.full((n * n,), float("nan"), dtype=torch.float64)
        notes.append(f"light: Haar basis, piecewise constant on a {n}×{n} lat-long grid ({n * n} coefficients)")
    else:
        xi, lam = light_basis(config.light.levels)
    if occluder is None:
        V = None
    elif haar_basis:
        V, vis_note = haar_visibility(samples, config, occluder)
    else:
        V, vis_note = scene_visibility(mesh, samples, xi, lam, config.visibility, run / "cache", occluder)
    notes.append(vis_note)
    stage("visibility", t0)

    t0 = time.perf_counter()
    key = json.dumps({"views": [v.camera.name for v in views], "pixels": len(obs.rgb), "lobes": len(lam),
                      "basis": [config.light.basis, config.light.haar_size, config.light.haar_quadrature]
                      if config.light.basis == "haar" else "srbf",
                      "alphas": list(config.material.alphas), "quality": config.quality, "visibility": vis_note,
                      "scale": config.data.image_scale, "erode": config.data.erode})
    cache = run / "cache" / "transfer.safetensors"
    transfer = _load_transfer(cache, key)
    from relight.render.shading import Surface

    surfaces, slices = [], []
    offsets = np.cumsum([0] + obs.counts)
    for v in range(len(views)):
        sl = slice(int(offsets[v]), int(offsets[v + 1]))
        n, d = obs.normal[sl], obs.direction[sl]
        surfaces.append(Surface(n, d, torch.ones_like(n), torch.ones_like(n[:, :1]), torch.ones_like(n[:, 0])))
        slices.append(sl)

    def columns(xi_c: Tensor, lam_c: Tensor, progress=None) -> PackedTransfer:
        """The packed transfer of every training pixel for the lobes (xi_c, lam_c)."""
        V_c = V
        if V is not None and len(lam_c) != V.shape[1]:
            V_c, _ = scene_visibility(mesh, samples, xi_c, lam_c, config.visibility, run / "cache", occluder)
        vis = [None if V_c is None else V_c[obs.texel[sl]] for sl in slices]
        return pack(surfaces, xi_c.float(), lam_c.float(), list(config.material.alphas), vis, config.quality,
                    progress=progress)

    if transfer is None and config.light.basis == "haar":
        from relight.inverse import haar

        vis = [None if V is None else V[obs.texel[sl]] for sl in slices]
        transfer = haar.pack(surfaces, vis, list(config.material.alphas), config.light.haar_size,
                             config.light.haar_quadrature)
        _save_transfer(cache, transfer, key)
    elif transfer is None:
        transfer = columns(xi, lam, lambda i: print(f"train: transfer view {i + 1}/{len(views)}", file=sys.stderr))
        _save_transfer(cache, transfer, key)
    else:
        notes.append("transfer: loaded from cache/")
    stage("transfer", t0)

    texel_size = math.sqrt(float(mesh.to_trimesh().area) / max(len(samples.texel), 1))
    groups = solve.texel_groups(samples.position, texel_size, config.material.levels)
    brightness = float(obs.rgb.mean())
    if fixed is not None:
        mu0 = fixed.amplitudes.float()
    elif config.light.basis == "haar":
        mu0 = torch.full((len(lam), 3), 2.0 * brightness)  # constant radiance L̄: the image ≈ 0.5 L̄
    else:
        mu0 = initial_light(xi, lam, config.light.levels, config.light.init, brightness)
    T, M = len(samples.texel), len(config.material.alphas)
    trainer = Trainer(config, run, obs, transfer, groups, mu0, T, xi, lam, columns)
    state = State(0, mu0.clone(), torch.full((T, 3), 0.5), torch.full((T, M), 0.05), torch.ones(3 + M))
    if resume and checkpoints:
        tensors, meta = _load_tensors(checkpoints[-1])
        state = State(meta["step"], tensors["mu"], tensors["albedo"], tensors["weights"], tensors["gbar"], None,
                      {k[5:]: v for k, v in tensors.items() if k.startswith("adam.")}, meta["elapsed"])
        if "peaks.xi" in tensors:
            state.peaks = (tensors["peaks.xi"], tensors["peaks.lam"])
            trainer.extend(*state.peaks)
        if "robust" in tensors and config.data.robust > 0:
            if tensors["robust"].shape != (len(obs.rgb),):
                raise UserError(f"{checkpoints[-1]}: checkpoint's robust weights do not match this capture")
            state.robust = tensors["robust"]
            trainer.set_robust(state)
        if config.data.exposure != "off" and "exposure.gain" in tensors:
            state.gain, state.outside = tensors["exposure.gain"], tensors["exposure.outside"].bool()
            if state.gain.shape != (len(views), 3):
                raise UserError(f"{checkpoints[-1]}: checkpoint's exposure gains do not match this capture")
            trainer.set_gains(state)
        elif config.data.exposure != "off":
            notes.append("exposure: the checkpoint holds no gains; they start at 1")
        if state.albedo.shape != (T, 3) or state.mu.shape != trainer.mu0.shape:
            raise UserError(f"{checkpoints[-1]}: checkpoint does not match this capture and config")
        lines = trainer.metrics_path.read_text().splitlines() if trainer.metrics_path.is_file() else []
        kept = [ln for ln in lines if ln.strip() and json.loads(ln)["step"] <= state.step]
        atomic_write_text(trainer.metrics_path, "".join(ln + "\n" for ln in kept))
        notes.append(f"resumed from step {state.step}")
        trainer.ridge_level = float(meta.get("ridge_level", 1.0))
        state.damping = float(meta.get("damping", state.damping))
        state.gain_damping = float(meta.get("gain_damping", state.gain_damping))
    else:
        trainer.metrics_path.unlink(missing_ok=True)
    total = config.iterations + config.refine.steps
    t0 = time.perf_counter()

    def progress(step: int, record: dict) -> None:
        print(f"train: step {step}/{total} [{record['stage']}] loss {record['loss']:.5g} "
              f"psnr {record['train_psnr']:.2f} dB  {record['time_s']:.1f} s", file=sys.stderr)

    if state.step < config.iterations:
        state = trainer.alternate(state, t0, progress)
    stage("alternation", t0)
    t0 = time.perf_counter()
    if config.refine.steps and state.step < total:
        state = trainer.refine(state, t0, progress)
    stage("refine", t0)

    observed = np.zeros(T, bool)
    observed[obs.texel.unique().numpy()] = True
    albedo, weights = _fill_unobserved(state.albedo, state.weights, observed, samples.position)
    flat_albedo = np.zeros((r * r, 3), np.float32)
    flat_weights = np.zeros((r * r, M), np.float32)
    flat_obs = np.zeros(r * r, bool)
    flat_albedo[samples.texel] = albedo.numpy()
    flat_weights[samples.texel] = weights.numpy()
    flat_obs[samples.texel] = observed
    materials = Materials(flat_albedo.reshape(r, r, 3), flat_weights.reshape(r, r, M),
                          np.asarray(config.material.alphas, np.float32), flat_obs.reshape(r, r))
    mu = state.mu.double()
    xi, lam, transfer = trainer.xi, trainer.lam, trainer.transfer
    keep = (mu > 0).any(1)
    if config.light.basis == "haar":
        from relight.inverse import haar

        # light.json holds SG lobes: the recovered cells fitted by fit-light (for relight/export)
        n = config.light.haar_size
        cells = haar.light_map(state.mu.double(), n, 128, 256)
        light = fit.fit(cells, levels=4, peaks="off")
        light.meta.update({"source": "relight train (Haar basis, fitted by fit-light)", "basis_cells": n * n,
                           "nonzero_cells": int(keep.sum())})
        notes.append("light.json: the recovered Haar cells fitted by fit-light (4 levels, no peaks)")
    else:
        light = fit.Light(xi[keep].double(), lam[keep].double(), mu[keep], {"source": "relight train", "levels": config.light.levels,
                                                          "basis_lobes": len(lam), "nonzero_lobes": int(keep.sum())})
    final = trainer.terms(state)
    summary = {
        "run": str(run), "steps": state.step, "loss": final["loss"], "train_psnr": final["train_psnr"],
        "terms": {k: v for k, v in final.items() if k not in ("loss", "train_psnr")},
        "time_s": round(state.elapsed + sum(v for k, v in stages.items() if k in ("alternation", "refine")), 3),
        "wall_s": round(time.perf_counter() - wall, 3), "peak_rss_gib": round(_peak_rss_gib(), 2),
        "stages_s": stages, "phases_s": {k: round(v, 3) for k, v in trainer.phases_s.items()}, "views": len(views),
        "held_out": [c.name for c in held_out],
        "pixels": len(obs.rgb), "texels": T, "observed_texels": int(observed.sum()), "lobes": len(lam),
        "light_lobes_nonzero": int(keep.sum()), "transfer": transfer.report, "notes": notes,
    }
    if config.data.exposure != "off":
        from relight.inverse import exposure

        gain = state.gain if state.gain is not None else torch.ones(len(views), 3)
        outside = state.outside if state.outside is not None else torch.zeros(len(views), 3, dtype=torch.bool)
        summary["exposure"] = exposure.describe(gain, outside, [v.camera.name for v in views], obs.counts,
                                                config.data.exposure)
        if summary["exposure"]["left_out"]:
            notes.append(f"exposure: left out at the gain clamp (1/{exposure.GAIN_LIMIT:g}..{exposure.GAIN_LIMIT:g}): "
                         + ", ".join(summary["exposure"]["left_out"]))
    write_run(run, mesh, [v.camera for v in views], light, materials, kind="trained",
              info={**{k: summary[k] for k in ("steps", "loss", "train_psnr", "time_s", "notes")},
                    "held_out": summary["held_out"],
                    **({"exposure": summary["exposure"]} if "exposure" in summary else {}),
                    "visibility": "off" if V is None else ("shared" if config.visibility == "auto" else config.visibility)})
    from relight.inverse import report

    report.write(run, summary, views, obs, transfer, state, config)
    return summary
