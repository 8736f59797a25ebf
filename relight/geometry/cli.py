"""Turn a capture folder into a scene: COLMAP cameras, mesh, UV atlas, G-buffers.

Stages (each reports on stderr): capture checks → structure from motion with pycolmap (SIFT
with the masks, exhaustive or sequential matching, incremental mapping with bundle
adjustment; skipped when the capture has sparse/) → mesh (the capture's mesh.{ply,obj} or
--mesh, registered to the sparse points when SfM ran here; else the CPU path: a visual hull of
the masks, see relight.geometry.meshing) → cleaning and decimation → xatlas UV atlas →
G-buffers by Embree ray casting. A scene reconstructed here is put in a frame with +Y up (the
cameras' mean up) and the mesh in the unit ball.

The scene is built in a temporary folder beside SCENE and renamed at the end, so a failed run
leaves nothing behind. Layout: see relight.geometry.scene.

Example: relight reconstruct ../shared/data/capture/dtu_scan37 --out scenes/dtu37 --json
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from relight.cli import add_json_flag

    parser.add_argument("capture", help="capture folder: images/, optional masks/, sparse/, mesh.{ply,obj}")
    parser.add_argument("--out", required=True, help="scene folder to create")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")
    parser.add_argument("--mesh", help="use this mesh (registered to the cameras) instead of building one")
    g = parser.add_argument_group("structure from motion")
    g.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                   help="exhaustive for small photo sets, sequential for video frames (default %(default)s)")
    g.add_argument("--max-image-size", type=int, default=1200,
                   help="downscale images to this many pixels on the longer side for features only; "
                        "cameras stay at full resolution (default %(default)s)")
    g.add_argument("--max-features", type=int, default=4096, help="SIFT features per image (default %(default)s)")
    g.add_argument("--min-registered", type=float, default=0.5,
                   help="fail unless this fraction of the images registers (default %(default)s)")
    g.add_argument("--principal-point", choices=("auto", "refine", "fixed"), default="auto",
                   help="bundle adjustment of the principal point: auto = refine with ≥ 20 images (default)")
    g = parser.add_argument_group("mesh")
    g.add_argument("--resolution", type=int, default=256,
                   help="visual hull: voxels along the object's longest side (default %(default)s)")
    g.add_argument("--tolerance", type=int, default=0,
                   help="visual hull: a point survives being outside this many masks (default %(default)s)")
    g.add_argument("--min-views", type=float, default=0.25,
                   help="visual hull: fraction of the views that must see a point (default %(default)s)")
    g.add_argument("--faces", type=int, default=100_000, help="decimate to at most this many faces (default %(default)s)")
    g.add_argument("--texture", type=int, default=1024, help="UV atlas resolution, square (default %(default)s)")
    g.add_argument("--gbuffer-scale", type=float, default=0.5,
                   help="G-buffer resolution relative to the images (default %(default)s); 0 skips them")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (default %(default)s)")
    add_json_flag(parser)


class _Stages:
    """Stage timing and progress lines on stderr."""

    def __init__(self):
        self.start = time.perf_counter()
        self.times: dict[str, float] = {}
        self._stage, self._t0 = None, None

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


def _check(args) -> None:
    from relight.errors import UserError

    for name, ok in (("--max-image-size", args.max_image_size >= 64), ("--max-features", args.max_features >= 64),
                     ("--min-registered", 0 < args.min_registered <= 1), ("--resolution", 16 <= args.resolution <= 1024),
                     ("--tolerance", args.tolerance >= 0), ("--min-views", 0 < args.min_views <= 1),
                     ("--faces", args.faces >= 100), ("--texture", 16 <= args.texture <= 16384),
                     ("--gbuffer-scale", 0 <= args.gbuffer_scale <= 1), ("--threads", args.threads >= 1)):
        if not ok:
            raise UserError(f"{name}: value {getattr(args, name[2:].replace('-', '_'))} out of range")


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


def _register_mesh(mesh, points: np.ndarray, stages: _Stages):
    """Similarity taking the sparse points onto the given mesh: the points' oriented box onto
    the mesh's in each of the 24 box rotations, each refined by ICP with scale against dense
    surface samples; the best fit wins. Returns the 4×4 matrix points → mesh; UserError when the
    points do not fit. (Samples rather than exact closest points: trimesh needs rtree for those.)"""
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
    return matrix


def run(args: argparse.Namespace) -> dict:
    from relight.files import atomic_write_text
    from relight.errors import UserError
    from relight.geometry import capture as capture_mod

    _check(args)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise UserError(f"{out}: already exists (use --force to replace it)")
    stages = _Stages()

    stages.begin("capture", f"checking {args.capture}")
    cap = capture_mod.open_capture(args.capture)
    stages.end(f"{len(cap.names)} images {cap.width}x{cap.height}, masks {'yes' if cap.mask_dir else 'no'}, "
               f"sparse {'given' if cap.sparse_dir else 'to compute'}, mesh {'given' if (args.mesh or cap.mesh_path) else 'to build'}")
    mesh_path = Path(args.mesh) if args.mesh else cap.mesh_path
    if mesh_path is None and cap.mask_dir is None:
        raise UserError(f"{cap.root}: no mesh.{{ply,obj}} and no masks/: the CPU meshing path needs object masks (or give --mesh)")

    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        result = _build(args, cap, mesh_path, work, stages)
        result["time_s"] = round(stages.total, 3)
        result["stage_times"] = stages.times
        info = {**result, "capture": str(cap.root),
                "options": {k: v for k, v in vars(args).items() if k not in ("json", "capture", "out", "force")}}
        atomic_write_text(work / "scene.json", json.dumps(info, indent=2) + "\n")
        shutil.rmtree(work / "sfm", ignore_errors=True)
        if out.exists():
            shutil.rmtree(out)
        work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result["out"] = str(out)
    log.info("scene -> %s in %.1f s", out, stages.total)
    return result


def _build(args, cap, mesh_path: Path | None, work: Path, stages: _Stages) -> dict:
    """The stages after the capture check, writing into `work`; returns the summary."""
    import pycolmap

    from relight.errors import UserError
    from relight.geometry import atlas, gbuffer, meshing, sfm
    from relight.geometry import capture as capture_mod
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh, unit_ball

    masks = None
    if cap.sparse_dir is not None:
        stages.begin("sfm", f"using the capture's model {cap.sparse_dir}")
        model = pycolmap.Reconstruction(str(cap.sparse_dir))
        stages.end(f"{model.num_reg_images()} registered, {model.num_points3D()} points")
    else:
        masks = capture_mod.read_masks(cap)
        stages.begin("sfm", f"pycolmap on {len(cap.names)} images ({args.matcher} matching, "
                            f"features at ≤ {args.max_image_size} px{', masked' if masks else ''})")
        model = sfm.reconstruct(
            cap.image_dir, cap.names, work / "sfm", masks=masks, matcher=args.matcher,
            max_image_size=args.max_image_size, max_features=args.max_features, threads=args.threads,
            refine_principal_point={"auto": None, "refine": True, "fixed": False}[args.principal_point],
            progress=lambda stage, seconds: stages.note(f"{stage} {seconds:.1f} s"),
        )
        stages.end(f"{model.num_reg_images()} of {len(cap.names)} registered, {model.num_points3D()} points, "
                   f"reprojection error {model.compute_mean_reprojection_error():.2f} px")
    registered = model.num_reg_images()
    needed = math.ceil(args.min_registered * len(cap.names))
    if registered < max(needed, 2):
        raise UserError(f"{cap.image_dir}: only {registered} of {len(cap.names)} images registered "
                        f"(need ≥ {max(needed, 2)}, --min-registered {args.min_registered}); more overlap or texture needed")
    model.write_text(str(_mkdir(work / "sparse")))
    cameras = read_colmap(work / "sparse")
    points = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)

    stages.begin("mesh", f"loading {mesh_path}" if mesh_path else
                 f"visual hull of {len(cameras)} masks at {args.resolution} voxels")
    if mesh_path is not None:
        mesh = load_mesh(mesh_path)
        if cap.sparse_dir is None:  # SfM's frame is arbitrary: move the model onto the mesh
            matrix = _register_mesh(mesh, points, stages)
            scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
            transform = (scale, matrix[:3, :3] / scale, matrix[:3, 3])
        else:
            transform = None
        stages.end(f"{len(mesh.faces)} faces")
    else:
        if masks is None:
            masks = capture_mod.read_masks(cap, [cam.name for cam in cameras])
        lo, hi = meshing.bounds_from_points(points, margin=0.25) if len(points) >= 10 else meshing.bounds_from_cameras(cameras)
        mesh = meshing.visual_hull(
            cameras, [masks[cam.name] for cam in cameras], lo, hi, resolution=args.resolution,
            tolerance=args.tolerance, min_views=max(args.tolerance + 1, math.ceil(args.min_views * len(cameras))),
            threads=args.threads, progress=stages.note,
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

    stages.begin("clean", f"components, degenerate faces, decimation to ≤ {args.faces} faces")
    before = len(mesh.faces)
    mesh = meshing.clean(mesh, min_component=0.05 if mesh_path is None else 0.0, face_count=args.faces)
    stages.end(f"{before} → {len(mesh.faces)} faces, watertight {mesh.is_watertight}")

    stages.begin("atlas", f"xatlas at {args.texture}²")
    atlas_mesh, atlas_stats = atlas.parametrize(mesh, resolution=args.texture)
    atlas_mesh.to_trimesh().export(work / "mesh.ply")
    stages.end(f"{atlas_stats['charts']} charts, {atlas_stats['texels']} texels used "
               f"({100 * atlas_stats['utilization']:.1f} %)")

    views = 0
    if args.gbuffer_scale > 0:
        from relight.geometry.rays import RayCaster

        stages.begin("gbuffers", f"{len(cameras)} views at {args.gbuffer_scale} × {cap.width}x{cap.height}")
        caster = RayCaster(atlas_mesh.vertices, atlas_mesh.faces)
        for i, cam in enumerate(cameras):
            g = gbuffer.cast(atlas_mesh, [cam.scaled(args.gbuffer_scale)], caster)[0]
            gbuffer.save(g, work / "gbuffers" / f"{Path(cam.name).stem}.npz")
            views += 1
            if (i + 1) % 10 == 0 or i + 1 == len(cameras):
                stages.note(f"{i + 1}/{len(cameras)} views")
        stages.end()

    result = {
        "images": len(cap.names), "registered": registered, "points": len(points),
        "faces": len(atlas_mesh.faces), "vertices": len(atlas_mesh.vertices),
        "texels": atlas_stats["texels"], "texel_utilization": atlas_stats["utilization"],
        "texture_resolution": args.texture, "charts": atlas_stats["charts"],
        "watertight": bool(mesh.is_watertight), "gbuffer_views": views,
        "gbuffer_scale": args.gbuffer_scale,
        "sfm": "given" if cap.sparse_dir else "pycolmap",
        "mesh": "given" if mesh_path else "visual_hull",
        "reprojection_error_px": float(model.compute_mean_reprojection_error()),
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


def summarize(result: dict) -> str:
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in result["stage_times"].items())
    return (f"{result['registered']}/{result['images']} images registered, {result['points']} points, "
            f"{result['faces']} faces, {result['texels']} texels "
            f"({100 * result['texel_utilization']:.1f} % of {result['texture_resolution']}²) -> {result['out']} "
            f"in {result['time_s']:.1f} s ({stages})")
