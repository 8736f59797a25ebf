"""Capture folder or video → scene: COLMAP cameras, mesh, UV atlas, G-buffers (`reconstruct`).

Stages (each reports on the `relight.geometry.reconstruct` logger): frame selection (video
input, relight.geometry.video) → capture checks → structure from motion with pycolmap (SIFT
on the whole frames, or within the masks when the capture has them; exhaustive or sequential
matching, incremental mapping with bundle adjustment; skipped when the capture has sparse/) →
masks when the capture has none and a mesh must be built (relight.geometry.masks) → mesh (the
capture's mesh.{ply,obj} or `options.mesh`, registered to the sparse points when SfM ran here;
else a visual hull of the masks, see relight.geometry.meshing) → cleaning and decimation →
xatlas UV atlas → G-buffers by Embree ray casting. A scene reconstructed here is put in a frame
with +Y up (the cameras' mean up) and the mesh in the unit ball.

The scene is built in a temporary folder beside `out` and renamed at the end, so a run that
fails before structure from motion leaves nothing behind; one that fails later with a
`UserError` leaves the cameras (sparse/, masks/ when made) with the failed stage in
scene.json. Layout: see relight.geometry.scene. Problems with the capture or the options raise
`UserError` naming the folder or the option.

`ReconstructOptions` is the command's config (`relight.config`: YAML, `key=value` overrides);
the resolved one, with the capture it was run on, is written to `out/config.yaml` (in the
temporary folder, so it is published with the scene), and `relight reconstruct --config
SCENE/config.yaml --out OTHER` runs the same reconstruction again.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["ReconstructOptions", "Stages", "object_points", "reconstruct", "register_mesh"]


@dataclass
class ReconstructOptions:
    """The knobs of `reconstruct` (the `relight reconstruct` options of the same names; the
    config of the command)."""

    capture: Path | None = None  # the capture folder or video (the command's CAPTURE; `reconstruct` takes it apart)
    mesh: Path | None = None  # use this mesh (registered to the cameras) instead of building one
    masks: str = "auto"  # "auto" (masks/ when the capture has it, else made here), "given", "none", or a folder
    matcher: str = "auto"  # "exhaustive" (photo sets), "sequential" (video frames), auto: by the input
    frame_rate: float = 2.0  # video input: frames kept per second of video (before the blur/duplicate drops)
    max_frames: int = 150  # video input: at most this many frames
    max_image_size: int = 1200  # longer image side for SIFT features (cameras stay full size)
    max_features: int = 4096  # SIFT features per image
    min_registered: float = 0.5  # fail unless this fraction of the images registers
    principal_point: str = "auto"  # bundle adjustment: "auto" (refine with ≥ 20 images), "refine", "fixed"
    resolution: int = 256  # visual hull: voxels along the object's longest side
    tolerance: int = 0  # visual hull: a point survives being outside this many masks
    min_views: float = 0.25  # visual hull: fraction of the views that must see a point
    faces: int = 100_000  # decimate to at most this many faces
    texture: int = 1024  # UV atlas resolution (square)
    gbuffer_scale: float = 0.5  # G-buffer resolution relative to the images; 0 skips them
    threads: int = 2  # CPU threads for pycolmap and the visual hull

    def check(self) -> None:
        """UserError naming the first option out of range (as its command-line flag)."""
        from relight.errors import UserError

        if self.masks not in ("auto", "given", "none") and not Path(self.masks).is_dir():
            raise UserError(f"--masks: expected auto, given, none or a masks folder, got {self.masks!r} (no such folder)")
        if self.matcher not in ("auto", "exhaustive", "sequential"):
            raise UserError(f"--matcher: expected auto, exhaustive or sequential, got {self.matcher!r}")
        if self.principal_point not in ("auto", "refine", "fixed"):
            raise UserError(f"--principal-point: expected auto, refine or fixed, got {self.principal_point!r}")
        for name, ok in (("--max-image-size", self.max_image_size >= 64), ("--max-features", self.max_features >= 64),
                         ("--min-registered", 0 < self.min_registered <= 1), ("--resolution", 16 <= self.resolution <= 1024),
                         ("--tolerance", self.tolerance >= 0), ("--min-views", 0 < self.min_views <= 1),
                         ("--faces", self.faces >= 100), ("--frame-rate", self.frame_rate > 0),
                         ("--max-frames", self.max_frames >= 3), ("--texture", 16 <= self.texture <= 16384),
                         ("--gbuffer-scale", 0 <= self.gbuffer_scale <= 1), ("--threads", self.threads >= 1)):
            if not ok:
                raise UserError(f"{name}: value {getattr(self, name[2:].replace('-', '_'))} out of range")

    def to_dict(self) -> dict:
        """JSON-ready, without the capture (the `options` of scene.json, which names its capture)."""
        from relight import config

        data = config.to_dict(self)
        del data["capture"]
        return data


def reconstruct(capture: str | os.PathLike, out: str | os.PathLike, options: ReconstructOptions | None = None,
                force: bool = False) -> dict:
    """Build the scene folder `out` from the capture folder (or video file) `capture`
    (DESIGN.md's layout).

    Returns the summary also written to `out/scene.json`: image, registered-image, point,
    face, vertex and texel counts, atlas utilisation, whether SfM and the mesh were given or
    computed, the reprojection error (px), frames kept/dropped, masks given/made and their
    mean area, `time_s` and per-stage `stage_times`, `out`. A video's selected frames are
    written to `out/images/` (see relight.geometry.video); masks made here to `out/masks/`.
    `force` replaces an existing `out`; without it an existing `out` is a UserError. When a
    stage after structure from motion fails, `out` keeps the cameras (sparse/, masks/ if made)
    with `incomplete` in its scene.json, and the UserError names the stage."""
    from relight.errors import UserError
    from relight.files import atomic_write_text
    from relight.geometry import capture as capture_mod

    options = options or ReconstructOptions()
    options.check()
    out = Path(out)
    if out.exists() and not force:
        raise UserError(f"{out}: already exists (use --force to replace it)")
    stages = Stages()

    from relight.geometry import video

    from relight.files import make_dir

    make_dir(out.parent)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    for stale in out.parent.glob(f".{out.name}.tmp-*"):  # the work folder of a killed run
        shutil.rmtree(stale, ignore_errors=True)
    work = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    from relight import config

    # the resolved config goes out with the scene (complete or incomplete), for --config replays
    try:
        config.save(dataclasses.replace(options, capture=Path(capture)), work / "config.yaml")
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    frames = None
    if video.is_video(capture):
        if options.masks == "given":
            shutil.rmtree(work, ignore_errors=True)
            raise UserError(f"{capture}: --masks given, but a video has no masks (auto makes them; "
                            "--masks FOLDER reads corrected ones)")
        stages.begin("frames", f"selecting frames of {capture} (≈ {options.frame_rate:g} per second, sharpest per window)")
        try:
            frames = video.extract_frames(capture, work, rate=options.frame_rate, max_frames=options.max_frames,
                                          progress=stages.note)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
        stages.end(f"{len(frames.names)} of {frames.decoded} frames kept ({len(frames.blurred)} blurred, "
                   f"{len(frames.duplicates)} near-duplicates dropped) -> images/")
    stages.begin("capture", f"checking {capture}")
    try:
        cap = capture_mod.open_capture(work if frames else capture)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    stages.end(f"{len(cap.names)} images {cap.width}x{cap.height}, masks {'yes' if cap.mask_dir else 'no'}, "
               f"sparse {'given' if cap.sparse_dir else 'to compute'}, mesh {'given' if (options.mesh or cap.mesh_path) else 'to build'}")
    mesh_path = Path(options.mesh) if options.mesh else cap.mesh_path
    if options.masks == "given" and cap.mask_dir is None:
        shutil.rmtree(work, ignore_errors=True)
        raise UserError(f"{cap.root / 'masks'}: no such folder (--masks given needs the capture's masks)")
    if options.masks == "none" and cap.mask_dir is not None:
        cap = dataclasses.replace(cap, mask_dir=None)
    if options.masks not in ("auto", "given", "none"):  # a masks folder, e.g. the SCENE/masks/ of a run, corrected
        cap = dataclasses.replace(cap, mask_dir=Path(options.masks))
        missing = [name for name in cap.names if not cap.mask_path(name).is_file()]
        if missing:
            shutil.rmtree(work, ignore_errors=True)
            raise UserError(f"{cap.mask_dir}: masks missing for {len(missing)} of {len(cap.names)} images "
                            f"(first: {Path(missing[0]).stem}.png)")
        (work / "masks").mkdir()  # the scene keeps the masks it was built from (the folder may be in `out`)
        for name in cap.names:
            shutil.copyfile(cap.mask_path(name), work / "masks" / cap.mask_path(name).name)
        cap = dataclasses.replace(cap, mask_dir=work / "masks")
    matcher = options.matcher if options.matcher != "auto" else "sequential" if frames else "exhaustive"
    source = str(out) if frames else str(cap.root)  # a video's frames stay in the scene (images/)
    summary: dict = {"input": "video", **frames.stats()} if frames else {"input": "folder"}
    try:
        result = _build(options, cap, mesh_path, work, stages, summary, matcher)
        result["time_s"] = round(stages.total, 3)
        result["stage_times"] = stages.times
        info = {**result, "capture": source, "options": options.to_dict()}
        atomic_write_text(work / "scene.json", json.dumps(info, indent=2) + "\n")
        shutil.rmtree(work / "sfm", ignore_errors=True)
        if out.exists():
            shutil.rmtree(out)
        work.rename(out)
    except UserError as error:
        if not (work / "sparse" / "images.txt").is_file():  # failed before the cameras: leave nothing
            shutil.rmtree(work, ignore_errors=True)
            if frames:  # name the clip, not the temporary folder of its frames
                raise UserError(str(error).replace(str(work / "images"), f"{capture} (frames)")) from None
            raise
        # The cameras came out: keep them (and any masks made) as an incomplete scene.
        info = {**summary, "incomplete": f"{stages.current}: {error}", "stage_times": stages.times,
                "capture": source, "options": options.to_dict()}
        for part in ("sfm", "mesh.ply", "gbuffers"):
            path = work / part
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        atomic_write_text(work / "scene.json", json.dumps(info, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        work.rename(out)
        made = " and the masks made (masks/)" if (out / "masks").is_dir() else ""
        raise UserError(f"{stages.current} failed: {error}; the cameras ({summary.get('registered', '?')} "
                        f"registered images){made} are in {out}") from None
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result["out"] = str(out)
    log.info("scene -> %s in %.1f s", out, stages.total)
    return result


class Stages:
    """Stage timing and progress lines on this module's logger."""

    def __init__(self):
        self.start = time.perf_counter()
        self.times: dict[str, float] = {}
        self._stage, self._t0 = None, None

    @property
    def current(self) -> str | None:
        """The stage begun last."""
        return self._stage

    def begin(self, name: str, what: str) -> None:
        self._stage, self._t0 = name, time.perf_counter()
        log.info("[%s] %s", name, what)

    def note(self, text: str) -> None:
        log.info("[%s]   %s", self._stage, text)

    def end(self, summary: str = "") -> None:
        seconds = time.perf_counter() - self._t0
        self.times[self._stage] = round(self.times.get(self._stage, 0.0) + seconds, 3)
        log.info("[%s] done in %.1f s%s", self._stage, seconds, f": {summary}" if summary else "")

    @property
    def total(self) -> float:
        return time.perf_counter() - self.start


def _up_rotation(cameras) -> np.ndarray:
    """The smallest rotation taking the cameras' mean up direction (−y of the image) to +Y."""
    from scipy.spatial.transform import Rotation

    up = -np.mean([cam.R[1] for cam in cameras], axis=0)
    up /= np.linalg.norm(up)
    axis = np.cross(up, [0.0, 1.0, 0.0])
    angle = math.atan2(np.linalg.norm(axis), up[1])
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3) if up[1] > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


# A surface sample is covered when a registered point lies within this fraction of the mesh
# radius; a registration must cover at least MIN_COVERAGE of the surface (full orbits reach
# 0.85 on the tests' scenes, background clutter shrunk onto the object 0.24).
COVERAGE_DISTANCE = 0.1
MIN_COVERAGE = 0.3


def register_mesh(mesh, points: np.ndarray, stages: Stages):
    """Similarity taking the sparse points onto the given mesh: the points' oriented box onto
    the mesh's in each of the 24 box rotations, each refined by ICP with scale against dense
    surface samples; the best fit wins. Returns the 4×4 matrix points → mesh; UserError when the
    points do not fit, or fit but cover less than `MIN_COVERAGE` of the surface. (Samples rather than exact closest points: trimesh needs rtree for those.)"""
    import trimesh
    from scipy.spatial import cKDTree

    from relight.errors import UserError

    if len(points) < 20:
        raise UserError(f"mesh registration: only {len(points)} sparse points")
    surface = mesh.sample(50_000, seed=0)
    points_to_box, points_extent = trimesh.bounds.oriented_bounds(points)
    surface_to_box, surface_extent = trimesh.bounds.oriented_bounds(surface)
    scale = np.linalg.norm(surface_extent) / np.linalg.norm(points_extent)
    best = (np.inf, None)
    # The 24 rotations of the cube: box axes of a partial cloud may come in any order.
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            flip = np.eye(3)[list(perm)] * signs
            if np.linalg.det(flip) < 0:
                continue
            seed = np.eye(4)
            seed[:3, :3] = scale * flip
            initial = np.linalg.inv(surface_to_box) @ seed @ points_to_box
            matrix, _, cost = trimesh.registration.icp(points, surface[::10], initial=initial, max_iterations=15,
                                                       scale=True, reflection=False)
            best = min(best, (cost, matrix), key=lambda c: c[0])
    matrix, _, _ = trimesh.registration.icp(points, surface, initial=best[1], max_iterations=60,
                                            scale=True, reflection=False)
    distance, _ = cKDTree(surface).query(trimesh.transform_points(points, matrix))
    radius = np.linalg.norm(mesh.vertices - mesh.bounds.mean(0), axis=1).max()
    residual = float(np.median(distance) / radius)
    stages.note(f"median point-to-mesh distance {100 * residual:.2f} % of the mesh radius")
    if residual > 0.02:
        raise UserError(f"mesh registration: the sparse points do not fit the mesh (median distance "
                        f"{100 * residual:.1f} % of its radius); give sparse/ in the mesh's frame")
    # A small residual alone also passes a fit of the points onto part of the mesh (ICP with
    # scale can shrink background points onto the object): the registered points must also
    # cover the surface the cameras saw — a one-sided capture covers about half of it.
    gap, _ = cKDTree(trimesh.transform_points(points, matrix)).query(surface[::25])
    coverage = float(np.mean(gap < COVERAGE_DISTANCE * radius))
    stages.note(f"the registered points cover {100 * coverage:.0f} % of the mesh surface")
    if coverage < MIN_COVERAGE:
        raise UserError(f"mesh registration: the registered sparse points cover only {100 * coverage:.0f} % of the "
                        f"mesh's surface (a fit onto part of it); give masks/, or sparse/ in the mesh's frame")
    return matrix


def object_points(cameras, points: np.ndarray) -> np.ndarray:
    """The sparse points [N, 3] of the object the cameras orbit (relight.geometry.masks.find_object):
    SfM on whole frames has points on the background too. All points when none stand out."""
    from relight.errors import UserError
    from relight.geometry.masks import find_object

    try:
        return points[find_object(cameras, points).inside]
    except UserError:
        return points


def _build(options: ReconstructOptions, cap, mesh_path: Path | None, work: Path, stages: Stages,
           summary: dict, matcher: str) -> dict:
    """The stages after the capture check, writing into `work`; returns the summary. `summary`
    is filled as the stages go (what an incomplete scene.json records when a later stage fails)."""
    import pycolmap

    from relight.errors import UserError
    from relight.geometry import atlas, gbuffer, meshing, sfm
    from relight.geometry import capture as capture_mod
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh, unit_ball

    masks = None
    if cap.sparse_dir is not None:
        stages.begin("sfm", f"using the capture's model {cap.sparse_dir}")
        try:
            model = pycolmap.Reconstruction(str(cap.sparse_dir))
        except Exception as error:  # pycolmap raises ValueError/IndexError/RuntimeError alike
            raise UserError(f"{cap.sparse_dir}: cannot read COLMAP model ({error})") from None
        stages.end(f"{model.num_reg_images()} registered, {model.num_points3D()} points")
    else:
        masks = capture_mod.read_masks(cap)
        stages.begin("sfm", f"pycolmap on {len(cap.names)} images ({matcher} matching, "
                            f"features at ≤ {options.max_image_size} px{', masked' if masks else ', whole frames'})")
        model = sfm.structure_from_motion(
            cap.image_dir, cap.names, work / "sfm", masks=masks, matcher=matcher,
            max_image_size=options.max_image_size, max_features=options.max_features, threads=options.threads,
            refine_principal_point={"auto": None, "refine": True, "fixed": False}[options.principal_point],
            progress=lambda stage, seconds: stages.note(f"{stage} {seconds:.1f} s"),
        )
        stages.end(f"{model.num_reg_images()} of {len(cap.names)} registered, {model.num_points3D()} points, "
                   f"reprojection error {model.compute_mean_reprojection_error():.2f} px")
    registered = model.num_reg_images()
    needed = math.ceil(options.min_registered * len(cap.names))
    if registered < max(needed, 2):
        raise UserError(f"{cap.image_dir}: only {registered} of {len(cap.names)} images registered "
                        f"(need ≥ {max(needed, 2)}, --min-registered {options.min_registered}); more overlap or texture needed")
    model.write_text(str(_mkdir(work / "sparse")))
    cameras = read_colmap(work / "sparse")
    points = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)
    kept = {cam.name for cam in cameras}
    summary.update({"images": len(cap.names), "registered": registered, "points": len(points),
                    "frames_kept": len(kept), "frames_dropped": len(cap.names) - len(kept),
                    "dropped": [name for name in cap.names if name not in kept],
                    "sfm": "given" if cap.sparse_dir else "pycolmap",
                    "reprojection_error_px": float(model.compute_mean_reprojection_error())})
    summary.update({"masks": "given" if cap.mask_dir is not None else "none", "masks_made": 0})
    made = None

    if mesh_path is None and cap.mask_dir is None:
        if options.masks == "none":
            stages.begin("mesh", "no mesh to load and --masks none")
            raise UserError(f"{cap.root}: no mesh.{{ply,obj}} (or --mesh) and --masks none: the visual hull needs masks")
        from relight.geometry import masks as masks_mod

        stages.begin("masks", f"object masks for {len(cameras)} views (GrabCut seeded by the sparse points)")
        all_points, observations = masks_mod.observations_from_model(model)
        made = masks_mod.make_masks(
            cameras, all_points, observations, lambda name: masks_mod.read_image(cap.image_dir / name),
            masks_mod.MaskOptions(threads=options.threads), progress=stages.note)
        masks_mod.write_masks(made.masks, work / "masks")
        masks = made.masks
        summary.update({"masks": "auto", **made.stats})
        stages.end(f"{len(masks)} masks, mean area {100 * made.stats['mask_area_mean']:.1f} % of the frame -> masks/")

    stages.begin("mesh", f"loading {mesh_path}" if mesh_path else
                 f"visual hull of {len(cameras)} masks at {options.resolution} voxels")
    if mesh_path is not None:
        mesh = load_mesh(mesh_path)
        if cap.sparse_dir is None:  # SfM's frame is arbitrary: move the model onto the mesh
            matrix = register_mesh(mesh, object_points(cameras, points) if cap.mask_dir is None else points, stages)
            scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
            transform = (scale, matrix[:3, :3] / scale, matrix[:3, 3])
        else:
            transform = None
        stages.end(f"{len(mesh.faces)} faces")
    else:
        if masks is None or any(cam.name not in masks for cam in cameras):
            masks = capture_mod.read_masks(cap, [cam.name for cam in cameras])
        if made is not None:  # the object's box, not the background's
            lo, hi = made.object.centre - 1.5 * made.object.radius, made.object.centre + 1.5 * made.object.radius
        elif len(points) >= 10:
            lo, hi = meshing.bounds_from_points(points, margin=0.25)
        else:
            lo, hi = meshing.bounds_from_cameras(cameras)
        mesh = meshing.visual_hull(
            cameras, [masks[cam.name] for cam in cameras], lo, hi, resolution=options.resolution,
            tolerance=options.tolerance, min_views=max(options.tolerance + 1, math.ceil(options.min_views * len(cameras))),
            threads=options.threads, progress=stages.note,
        )
        stages.end(f"{len(mesh.faces)} faces")
        transform = None
        if cap.sparse_dir is None:  # our own frame: +Y up, the object in the unit ball
            R = _up_rotation(cameras)
            _, centre, scale = unit_ball(mesh.copy().apply_transform(_homogeneous(1.0, R, np.zeros(3))))
            transform = (scale, R, -scale * centre)
    if transform is not None:
        s, R, t = transform
        model.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
        if mesh_path is None:
            mesh.apply_transform(_homogeneous(s, R, t))
        model.write_text(str(work / "sparse"))
        cameras = read_colmap(work / "sparse")
        points = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)

    stages.begin("clean", f"components, degenerate faces, decimation to ≤ {options.faces} faces")
    before = len(mesh.faces)
    mesh = meshing.clean(mesh, min_component=0.05 if mesh_path is None else 0.0, face_count=options.faces)
    stages.end(f"{before} → {len(mesh.faces)} faces, watertight {mesh.is_watertight}")

    stages.begin("atlas", f"xatlas at {options.texture}²")
    atlas_mesh, atlas_stats = atlas.parametrize(mesh, resolution=options.texture)
    atlas_mesh.to_trimesh().export(work / "mesh.ply")
    stages.end(f"{atlas_stats['charts']} charts, {atlas_stats['texels']} texels used "
               f"({100 * atlas_stats['utilization']:.1f} %)")

    views = 0
    if options.gbuffer_scale > 0:
        from relight.geometry.rays import RayCaster

        stages.begin("gbuffers", f"{len(cameras)} views at {options.gbuffer_scale} × {cap.width}x{cap.height}")
        caster = RayCaster(atlas_mesh.vertices, atlas_mesh.faces)
        for i, cam in enumerate(cameras):
            g = gbuffer.cast(atlas_mesh, [cam.scaled(options.gbuffer_scale)], caster)[0]
            gbuffer.save(g, work / "gbuffers" / f"{Path(cam.name).stem}.npz")
            views += 1
            if (i + 1) % 10 == 0 or i + 1 == len(cameras):
                stages.note(f"{i + 1}/{len(cameras)} views")
        stages.end()

    result = {
        **summary, "points": len(points),
        "faces": len(atlas_mesh.faces), "vertices": len(atlas_mesh.vertices),
        "texels": atlas_stats["texels"], "texel_utilization": atlas_stats["utilization"],
        "texture_resolution": options.texture, "charts": atlas_stats["charts"],
        "watertight": bool(mesh.is_watertight), "gbuffer_views": views,
        "gbuffer_scale": options.gbuffer_scale,
        "mesh": "given" if mesh_path else "visual_hull",
    }
    return result


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _homogeneous(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = s * R
    matrix[:3, 3] = t
    return matrix
