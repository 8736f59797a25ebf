"""`relight footage`'s job: register, relight every frame, write the result; resumable.

Stages (each frame's result is kept in a work folder beside the output, `.<OUT name>.work/`):
1. Poses: from `--cameras` (a COLMAP model whose image stems are the frame names), or
   registered with pycolmap (`register`): the references once (`references.npz`), then one
   line per frame in `poses.jsonl` (flushed per frame; a line cut short by a kill is dropped),
   then a second pass over the frames missed, from their neighbours' poses (`register.retry`;
   the file rewritten, those lines marked `retried`), then a third over the frames whose poses
   disagree with their neighbours' (`register.recheck`: render-and-compare from the
   neighbours' poses, kept only if confirmed and in agreement; those lines marked
   `rechecked`), smoothed over time when all are in. A resumed job redoes no pass a line
   is marked with.
2. Relight: every frame without `frames/NNNNN.npz` is relit (`shade`), in this process, in
   `workers` local processes, or as Ray tasks over chunks of frames (`ray`: "auto" starts a
   local cluster, anything else is an address to join). The workers are started before the
   poses (their imports run beside registration); the fast renderer's tables are built once,
   here (`prepare`), and the context holding them is handed over once per worker: through a
   queue each local worker takes its copy from at its first frame, as one object in Ray's
   store. With workers, the compiled loops are loaded (or compiled into numba's cache)
   here first (`warm`), so that workers never compile them side by side. Frames travel as
   their 8-bit codes (LDR) and are decoded by the worker. Workers return results and this
   process writes each atomically, so the work folder never holds half a frame; a frame that
   has no pose is passed through unchanged (and reported). Frames are read a few ahead in a
   thread. The fast renderer shades each frame in as many threads as the process has cores
   to itself (the cores ÷ `workers`; its loop releases the GIL), which leaves the output
   bit for bit the same.
3. Output: the per-frame results in order → H.264 MP4 (the input's frame rate, its audio
   copied) or PNG (LDR input) / EXR (EXR input) frames, under a temporary name, then renamed.
   The work folder is removed afterwards (`keep_work` keeps it).

The work folder belongs to one job (`job.json`: the run, the input, the light, the options);
started with anything else, it is cleared first. Every frame is computed independently of
how many workers there are and of what was done before an interruption, so a resumed or
parallel run writes the same output as an uninterrupted single-process one.

Flicker (reported, over pairs of consecutive relit frames, inside both frames' coverage, in
the output's encoding: sRGB values in [0, 1] for LDR, linear for EXR): `flicker_input` =
mean |I_t − I_{t−1}|, `flicker_output` = mean |O_t − O_{t−1}|, and `flicker_relight` =
mean |(O_t − I_t) − (O_{t−1} − I_{t−1})|, the frame-to-frame change of what relighting did.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from relight.errors import UserError
from relight.footage import frames as fio
from relight.footage.register import Pose
from relight.footage.shade import Options

log = logging.getLogger(__name__)

MODES = ("ratio", "replace")
RENDERERS = ("fast", "per-pixel")
BACKGROUNDS = ("keep", "env")
FIT_LEVELS = 4  # an HDR --light is fitted with fit-light's defaults
CHUNK = 4  # frames per Ray task


@dataclass
class Job:
    run: str
    input: str
    light: str
    out: str
    cameras: str | None = None
    options: Options = field(default_factory=Options)
    workers: int = 1
    ray: str | None = None
    smooth_sigma: float = 1.0
    min_inliers: int = 15
    reference_size: int = 640
    refine_rounds: int = 1
    keep_work: bool = False
    progress: bool = True
    light_video: bool = False  # `light` is a sequence (folder of maps or a video): one light per frame


class _Progress:
    def __init__(self, stage: str, total: int, enabled: bool):
        self.stage, self.total, self.enabled = stage, total, enabled
        self.start, self.done = time.perf_counter(), 0

    def step(self, n: int = 1) -> None:
        self.done += n
        if self.enabled:
            rate = self.done / max(time.perf_counter() - self.start, 1e-9)
            filled = int(30 * self.done / max(self.total, 1))
            sys.stderr.write(f"\rfootage {self.stage} [{'#' * filled}{'.' * (30 - filled)}] "
                             f"{self.done}/{self.total} {rate:.2f} frames/s")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _file_id(path: Path) -> dict:
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def _job_key(job: Job, run_root: Path, source: fio.Source) -> dict:
    inputs = source.files if source.files else [source.path]
    digest = hashlib.sha256(json.dumps([_file_id(p) for p in inputs]).encode()).hexdigest()
    return {
        "run": _file_id(run_root / "materials" / "materials.safetensors"),
        "input": digest, "light": _light_id(job),
        "cameras": None if job.cameras is None else str(Path(job.cameras).resolve()),
        "options": asdict(job.options), "smooth_sigma": job.smooth_sigma, "min_inliers": job.min_inliers,
        "reference_size": job.reference_size, "refine_rounds": job.refine_rounds,
    }


def _light_id(job: Job) -> dict | str:
    path = Path(job.light)
    if job.light_video and path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file())
        return hashlib.sha256(json.dumps([_file_id(p) for p in files]).encode()).hexdigest()
    return _file_id(path)


def load_light_video(path: str, work: Path) -> tuple[list, list[np.ndarray]]:
    """(lights, their lat-long maps [He, We, 3]) of a light video: fit-light's warm-started
    sequence fit (`relight.lighting.video`, resumable in the work folder); each map is the
    fitted light rendered (what the background shows with `--background env`)."""
    from relight.inverse.rundir import ENV_SIZE
    from relight.lighting import fit, video

    out = work / "lights.jsonl"
    video.fit_sequence(path, out, levels=FIT_LEVELS)
    lights = [fit.from_dict(json.loads(line), str(out)) for line in out.read_text().splitlines() if line.strip()]
    if not lights:
        raise UserError(f"{path}: the light video has no frames")
    return lights, [fit.render(light, *ENV_SIZE).numpy().astype(np.float32) for light in lights]


def load_light(path: str):
    """(light, lat-long map [He, We, 3]): a light.json (its map rendered) or an HDR map (fitted)."""
    import torch

    from relight.lighting import envmap, fit
    from relight.inverse.rundir import ENV_SIZE

    if Path(path).suffix.lower() == ".json":
        light = fit.load(path)
        return light, fit.render(light, *ENV_SIZE).numpy().astype(np.float32)
    image = envmap.read(path)
    return fit.fit(torch.from_numpy(image), levels=FIT_LEVELS), image


def check(job: Job) -> None:
    o = job.options
    if o.mode not in MODES:
        raise UserError(f"--mode: expected one of {', '.join(MODES)}, got {o.mode!r}")
    if o.renderer not in RENDERERS:
        raise UserError(f"--renderer: expected one of {', '.join(RENDERERS)}, got {o.renderer!r}")
    if o.background not in BACKGROUNDS:
        raise UserError(f"--background: expected one of {', '.join(BACKGROUNDS)}, got {o.background!r}")
    if job.workers < 1:
        raise UserError(f"--workers: must be ≥ 1, got {job.workers}")
    if not (o.floor > 0 and math.isfinite(o.floor)):
        raise UserError(f"--floor: must be a positive number, got {o.floor}")
    if not (o.max_ratio > 1 and math.isfinite(o.max_ratio)):
        raise UserError(f"--max-ratio: must be a number > 1, got {o.max_ratio}")
    if o.edge is not None and not (o.edge > 0 and math.isfinite(o.edge)):
        raise UserError(f"--edge: must be a positive number of pixels, got {o.edge}")
    if not (job.smooth_sigma >= 0 and math.isfinite(job.smooth_sigma)):
        raise UserError(f"--smooth: must be ≥ 0 frames, got {job.smooth_sigma}")
    if job.min_inliers < 1:
        raise UserError(f"--min-inliers: must be ≥ 1, got {job.min_inliers}")
    out = Path(job.out)
    if out.suffix.lower() in fio.VIDEO_SUFFIXES and out.suffix.lower() != ".mp4":
        raise UserError(f"{out}: expected an .mp4 file or a folder for frames")
    if out.suffix.lower() != ".mp4" and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out}: exists and is not an empty folder (remove it first)")
    if job.light_video:
        from relight.lighting import video

        if not (Path(job.light).is_dir() or Path(job.light).is_file()) or not video.is_sequence(job.light):
            raise UserError(f"{job.light}: not a light video (a folder of HDR maps or a video file)")
    elif not Path(job.light).is_file():
        raise UserError(f"{job.light}: no such light file")


# --- poses ------------------------------------------------------------------------------------


def _intrinsics(run, size: tuple[int, int]) -> np.ndarray:
    """The training camera's K scaled to the frame size (same aspect needed)."""
    camera = run.scene.cameras[0]
    h, w = size
    if abs(w / h - camera.width / camera.height) > 0.01 * camera.width / camera.height:
        raise UserError(f"frames are {w}×{h}, the run's cameras {camera.width}×{camera.height}: a different aspect "
                        "ratio needs the frames' intrinsics (give --cameras)")
    return np.diag([w / camera.width, h / camera.height, 1.0]) @ camera.K


def poses_from_model(path: str, source: fio.Source) -> tuple[list[Pose], list[np.ndarray]]:
    from relight.geometry.cameras import read_colmap

    by_stem = {Path(c.name).stem: c for c in read_colmap(path)}
    poses, Ks = [], []
    h, w = source.size
    for name in source.names:
        c = by_stem.get(name)
        if c is None:
            poses.append(Pose(None, None, 0, 0, f"no image {name} in {path}"))
            Ks.append(None)
            continue
        poses.append(Pose(c.R, c.t, 0, 0))
        Ks.append(np.diag([w / c.width, h / c.height, 1.0]) @ c.K)
    if not any(p.ok for p in poses):
        raise UserError(f"{path}: no image of the model is named like a frame ({source.names[0]}, …)")
    return poses, Ks


def _read_lines(path: Path) -> list[dict]:
    lines = []
    if not path.exists():
        return lines
    for text in path.read_text().splitlines():
        try:
            line = json.loads(text)
            Pose.from_dict(line)
        except (ValueError, KeyError, TypeError):
            break  # cut short by an interruption
        if line.get("frame") != len(lines):
            break
        lines.append(line)
    return lines


def register_all(run, source: fio.Source, work: Path, job: Job) -> list[Pose]:
    """Raw (unsmoothed) poses of every frame, resumed from `work/poses.jsonl`: the first
    pass frame by frame (`register.register_frame`, tracking from the previous frame), then
    the second over the frames it missed (`register.retry`, from their neighbours on both
    sides), whose lines are rewritten marked `retried`, then the third over the frames whose
    poses are outliers (`register.recheck`, the same rule as `register.smooth`'s), whose lines
    are rewritten marked `rechecked` (registered with a pose that agrees with the neighbours',
    or not registered). A frame marked is not tried again by that pass (nor, once rechecked,
    by the second) when the job resumes."""
    from relight.files import atomic_savez, atomic_write_text
    from relight.footage import register

    refs_path = work / "references.npz"
    if refs_path.is_file():
        with np.load(refs_path) as data:
            refs = register.References(**{k: data[k] for k in ("centres", "descriptors", "points", "owner")})
    else:
        bar = _Progress("references", min(len(run.scene.cameras), register.MAX_REFERENCES), job.progress)
        size = min(job.reference_size, max(source.size))
        refs = register.build_references(run, size, progress=lambda i, n: bar.step())
        bar.close()
        atomic_savez(refs_path, **refs.to_arrays())
    K = _intrinsics(run, source.size)
    path = work / "poses.jsonl"
    lines = _read_lines(path)
    atomic_write_text(path, "".join(json.dumps(line) + "\n" for line in lines))
    poses = [Pose.from_dict(line) for line in lines]
    retried = {line["frame"] for line in lines if line.get("retried")}
    rechecked = {line["frame"] for line in lines if line.get("rechecked")}
    if (len(poses) == len(source.names) and all(p.ok or k in retried | rechecked for k, p in enumerate(poses))
            and set(register.outliers(poses)) <= rechecked):
        return poses
    from relight.geometry.rays import RayCaster
    from relight.inverse.relighting import render_run

    caster = RayCaster(run.scene.mesh.vertices, run.scene.mesh.faces)

    def render(camera):
        return render_run(run, [camera], [run.light], quality="draft")[0].images[0]

    if len(poses) < len(source.names):
        bar = _Progress("registration", len(source.names), job.progress)
        bar.step(len(poses))
        with open(path, "a") as f:
            for k, image in source.frames():
                if k < len(poses):
                    continue
                pose = register.register_frame(image, K, refs, poses[-1] if poses else None,
                                               min_inliers=job.min_inliers, render=render, caster=caster,
                                               rounds=job.refine_rounds)
                poses.append(pose)
                f.write(json.dumps({"frame": k, **pose.to_dict()}) + "\n")
                f.flush()
                bar.step()
        bar.close()

    def image_of(ks):
        return dict(source.frames(only=ks))

    def write():
        atomic_write_text(path, "".join(json.dumps({"frame": k, **p.to_dict(), **({"retried": True} if k in retried else {}),
                                                    **({"rechecked": True} if k in rechecked else {})})
                                        + "\n" for k, p in enumerate(poses)))

    def adopt(tried: dict, marked: set, message: str) -> None:
        """A pass's poses into `poses`, their frames marked, the file rewritten, `message`
        logged with the frames registered and tried."""
        if tried:
            for k, pose in tried.items():
                poses[k] = pose
            marked.update(tried)
            write()
            log.info(message, sum(p.ok for p in tried.values()), len(tried))

    # a frame the third pass rejected is not registered, and not the second pass's to try again
    adopt(register.retry(poses, image_of, K, render, caster, job.min_inliers, rounds=job.refine_rounds,
                         skip=retried | rechecked), retried, "footage: the second pass registered %d of %d frames")
    adopt(register.recheck(poses, image_of, K, render, caster, job.min_inliers, rounds=job.refine_rounds,
                           skip=rechecked), rechecked, "footage: the third pass re-registered %d of %d outliers")
    return poses


# --- relighting ---------------------------------------------------------------------------------


@dataclass
class Context:
    """What every worker needs: the run, the new lights and their maps (one, or one per frame
    of a light video: frame k takes light k mod their count), the options, LDR or not; `key`
    names the job (the fast renderer's tables are cached per process under it, unless
    `prepare` built them into `renderers`)."""

    run: object
    lights: list
    envs: list[np.ndarray]
    options: Options
    ldr: bool
    key: str = ""
    renderers: dict | None = None  # light index → fast.FrameRenderer, built once (`prepare`)
    threads: int = 1  # threads the fast renderer shades a frame in (`FrameRenderer.render`)


# the fast renderer of the light last used in this process: (job key, light index) → renderer;
# frames come in order, so a light video rebuilds it once per light frame
_RENDERER: dict = {}


def uses_fast(ctx: Context) -> bool:
    """Whether frames are rendered by `footage.fast` (asked for, and `fast.supported`: every
    run, per-texel visibility included)."""
    from relight.footage import fast

    return ctx.options.renderer == "fast" and fast.supported(ctx.run)


def render_frame(ctx: Context, k: int, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(old, new) linear renders `[H, W, 3]` of frame k's camera under the recovered and frame
    k's new light, and the coverage `[H, W]` bool."""
    index = k % len(ctx.lights)
    light = ctx.lights[index]
    if uses_fast(ctx):
        from relight.footage import fast

        renderer = (ctx.renderers or {}).get(index)
        if renderer is None:
            # the job's key, not the objects: a worker may unpickle a new context
            key = (ctx.key or id(ctx.run), index)
            if key not in _RENDERER:
                _RENDERER.clear()
                _RENDERER[key] = fast.FrameRenderer(ctx.run, [ctx.run.light, light], ctx.options.quality)
            renderer = _RENDERER[key]
        (old, new), alpha = renderer.render(camera, ctx.threads)
        return old, new, alpha > 0
    from relight.inverse.relighting import render_run

    rendered = render_run(ctx.run, [camera], [ctx.run.light, light], quality=ctx.options.quality)[0]
    old, new = rendered.images
    return old, new, rendered.alpha > 0


def prepare(ctx: Context) -> Context:
    """`ctx` with the fast renderer's tables built (`renderers`) when one light serves every
    frame, so that they are built once and travel with the context (a light video's are
    built per light frame where it is relit)."""
    if uses_fast(ctx) and len(ctx.lights) == 1 and not ctx.renderers:
        from relight.footage import fast

        ctx.renderers = {0: fast.FrameRenderer(ctx.run, [ctx.run.light, ctx.lights[0]], ctx.options.quality)}
    return ctx


def warm(ctx: Context, camera) -> None:
    """Load every compiled loop a frame uses into this process (compiling it into numba's
    cache if it is not there) by relighting a 1/16-size blank frame from `camera`."""
    small = camera.scaled(0.25)
    relight_frame(ctx, 0, np.zeros((small.height, small.width, 3), np.uint8 if ctx.ldr else np.float32), small)


def relight_frame(ctx: Context, k: int, image: np.ndarray, camera) -> dict:
    """One frame's stored result: `out` (uint8 sRGB for LDR, float32 linear otherwise),
    `coverage` uint8 [H, W], `exposure`. `image`: the frame as `Source.frames` gives it
    (linear float32, or its sRGB codes)."""
    import torch

    from relight.footage import shade

    torch.set_num_threads(1)
    image = fio.decoded(image)
    old, new, coverage = render_frame(ctx, k, camera)
    env = ctx.envs[k % len(ctx.envs)]
    env_view = shade.background_env(env, camera) if ctx.options.background == "env" else None
    r = shade.combine(image, old, new, coverage, ctx.ldr, ctx.options, env_view)
    out = fio.srgb_encode(r.image) if ctx.ldr else r.image
    return {"frame": k, "out": out, "coverage": r.coverage.astype(np.uint8), "exposure": np.float64(r.k)}


def _passthrough(image: np.ndarray, ldr: bool, k: int) -> dict:
    image = fio.decoded(image)
    return {"frame": k, "out": fio.srgb_encode(image) if ldr else image.astype(np.float32),
            "coverage": np.zeros(image.shape[:2], np.uint8), "exposure": np.float64("nan")}


# a worker process's contexts by job key (one: a worker serves one job)
_WORKER: dict = {}


def _ready(queue=None) -> None:
    """A worker's start: the modules a frame needs imported, one torch thread; `queue`: where
    a local worker takes its context from (`_Local.start`)."""
    import torch

    import relight.footage.fast  # noqa: F401
    import relight.footage.shade  # noqa: F401
    import relight.geometry.gbuffer  # noqa: F401
    import relight.inverse.rundir  # noqa: F401

    torch.set_num_threads(1)
    _WORKER["queue"] = queue


def _started() -> None:
    """A task that makes the pool start a process."""


def _context(key: str, load) -> Context:
    """The job's context in this worker, `load()`ed at its first frame."""
    if key not in _WORKER:
        _WORKER[key] = load()
    return _WORKER[key]


def _work(args) -> dict:
    key, *item = args
    return relight_frame(_context(key, lambda: _WORKER["queue"].get()), *item)


def _chunk_task(key: str, box: list, items: list) -> list[dict]:
    def load():
        import copy

        import ray

        # a copy: Ray's arrays are read-only views of its store, and the compiled loops (warmed
        # in the parent) take writable ones; a read-only array would compile them anew
        return copy.deepcopy(ray.get(box[0]))

    ctx = _context(key, load)
    return [relight_frame(ctx, *item) for item in items]


class _Local:
    """Frames relit here, or in `workers` spawned processes (bounded in flight), started at
    once; `start` hands them the context."""

    def __init__(self, workers: int):
        self.ctx, self.pool, self.queue, self.workers = None, None, None, workers
        if workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            spawn = multiprocessing.get_context("spawn")
            self.queue = spawn.Queue()
            self.pool = ProcessPoolExecutor(workers, mp_context=spawn, initializer=_ready, initargs=(self.queue,))
            for _ in range(workers):  # the pool starts a process per task it cannot place
                self.pool.submit(_started)
        self.limit = 2 * workers

    def start(self, ctx: Context, total: int) -> None:
        self.ctx = ctx
        if self.pool is not None:
            for _ in range(self.workers):  # one copy per worker process, taken at its first frame
                self.queue.put(ctx)

    def map(self, items):
        if self.pool is None:
            for item in items:
                yield relight_frame(self.ctx, *item)
            return
        from concurrent.futures import FIRST_COMPLETED, wait

        pending = set()
        for item in items:
            pending.add(self.pool.submit(_work, (self.ctx.key, *item)))
            if len(pending) >= self.limit:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        for f in pending:
            yield f.result()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.queue.cancel_join_thread()  # copies no worker took (fewer frames than workers)
            self.queue.close()


class _Ray:
    """Frames relit as Ray tasks over chunks of `CHUNK` frames; the workers started at once,
    the context put once (`start`), fetched by a worker at its first chunk."""

    def __init__(self, address: str, workers: int):
        try:
            import ray
        except ImportError:
            raise UserError("--ray needs Ray: pip install 'relight[ray]'") from None
        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            try:
                if address == "auto":
                    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
                else:
                    ray.init(address=address, log_to_driver=False)
            except Exception as error:  # Ray raises ConnectionError, RuntimeError, ValueError…
                raise UserError(f"--ray {address}: cannot start or join a Ray cluster ({error})") from None
        self.workers = workers
        self.task = ray.remote(num_cpus=1)(_chunk_task)
        self.warming = [ray.remote(num_cpus=1)(_ready).remote() for _ in range(workers)]
        self.limit = 2 * workers

    def start(self, ctx: Context, total: int) -> None:
        self.key = ctx.key
        self.box = [self.ray.put(ctx)]  # in a list: Ray passes the reference, not the object
        # chunks of up to CHUNK frames, but at least two per worker so that none idles
        self.chunk = max(1, min(CHUNK, math.ceil(total / (2 * self.workers))))

    def map(self, items):
        ray = self.ray
        pending = []
        chunk = []

        def drain(wait_all: bool):
            nonlocal pending
            while pending and (wait_all or len(pending) >= self.limit):
                done, pending = ray.wait(pending, num_returns=1)
                yield from ray.get(done[0])

        for item in items:
            chunk.append(item)
            if len(chunk) == self.chunk:
                pending.append(self.task.remote(self.key, self.box, chunk))
                chunk = []
                yield from drain(False)
        if chunk:
            pending.append(self.task.remote(self.key, self.box, chunk))
        yield from drain(True)

    def close(self):
        if self.started:
            self.ray.shutdown()


# --- the job ------------------------------------------------------------------------------------


def _ahead(iterator, depth: int = 2):
    """The items of `iterator`, produced `depth` ahead in a thread (the frames' decoding beside
    the relighting, which releases the GIL in its compiled loops); its exceptions are raised
    here, and closing this generator stops the thread."""
    import queue
    import threading

    items: queue.Queue = queue.Queue(depth)
    stop = threading.Event()
    end = object()

    def offer(entry) -> bool:
        while not stop.is_set():
            try:
                items.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for item in iterator:
                if not offer((item, None)):
                    return
            offer((end, None))
        except BaseException as error:  # handed to the consumer, raised there
            offer((end, error))

    thread = threading.Thread(target=produce, name="footage-decode", daemon=True)
    thread.start()
    try:
        while True:
            item, error = items.get()
            if error is not None:
                raise error
            if item is end:
                return
            yield item
    finally:
        stop.set()
        thread.join()


def _store(path: Path, result: dict) -> None:
    from relight.files import atomic_savez

    atomic_savez(path, out=result["out"], coverage=result["coverage"], exposure=np.asarray(result["exposure"]),
                 passed=np.asarray(bool(result.get("passed", False))))


def usable_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _encoded(image: np.ndarray, ldr: bool) -> np.ndarray:
    return image.astype(np.float32) / 255.0 if ldr else image.astype(np.float32)


def footage(job: Job) -> dict:
    """Run the job (module notes); returns the summary `--json` prints."""
    import torch

    from relight.geometry.cameras import Camera
    from relight.inverse.rundir import Run
    from relight.footage import register

    check(job)
    torch.set_num_threads(1)
    wall = time.perf_counter()
    run = Run.load(job.run)
    source = fio.open_source(job.input)
    out = Path(job.out)
    work = out.with_name(f".{out.name}.work")
    key = _job_key(job, run.root, source)
    # the inputs read whole are checked before the work folder is made: a bad one leaves nothing
    # (a light video is fitted frame by frame into the work folder, resumably, below)
    t0 = time.perf_counter()
    single = None if job.light_video else load_light(job.light)
    model_poses = poses_from_model(job.cameras, source) if job.cameras is not None else None
    if work.is_dir():
        held = json.loads((work / "job.json").read_text()) if (work / "job.json").is_file() else None
        if held != key:
            log.info("footage: %s holds another job's frames; starting again", work)
            shutil.rmtree(work)
    (work / "frames").mkdir(parents=True, exist_ok=True)
    from relight.files import atomic_write_text

    atomic_write_text(work / "job.json", json.dumps(key, indent=1))
    if job.light_video:
        lights, envs = load_light_video(job.light, work)
    else:
        lights, envs = [single[0]], [single[1]]
    times = {"light_s": time.perf_counter() - t0}
    # finished frames only: NNNNN.npz (a kill may leave an atomic write's hidden temporary)
    done = {int(p.stem) for p in (work / "frames").glob("*.npz") if p.stem.isdigit()}
    todo = [k for k in range(len(source.names)) if k not in done]
    # the workers start now: their start and imports run beside the registration
    t0 = time.perf_counter()
    workers = job.workers if todo else 1
    engine = _Ray(job.ray, workers) if job.ray and todo else _Local(workers)
    times["engine_start_s"] = time.perf_counter() - t0
    bar = None
    try:
        t0 = time.perf_counter()
        if model_poses is not None:
            poses, Ks = model_poses
            raw = poses
            how = "cameras"
        else:
            raw = register_all(run, source, work, job)
            poses = register.smooth(raw, job.smooth_sigma)
            Ks = [_intrinsics(run, source.size)] * len(poses)
            how = "pycolmap"
        times["poses_s"] = time.perf_counter() - t0
        h, w = source.size
        cameras = [Camera(name, w, h, K, p.R, p.t) if p.ok else None for name, p, K in zip(source.names, poses, Ks)]

        t0 = time.perf_counter()
        ctx = Context(run, lights, envs, job.options, source.ldr,
                      hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest(),
                      threads=max(1, usable_cores() // workers))
        bar = _Progress("relight", len(source.names), job.progress)
        bar.step(len(done))
        relit_now = 0
        posed = [k for k in todo if cameras[k] is not None]
        if posed:
            prepare(ctx)
            times["tables_s"] = time.perf_counter() - t0
            if job.workers > 1:
                warm(ctx, cameras[posed[0]])
            engine.start(ctx, len(todo))

        def items():
            for k, image in _ahead(source.frames(codes=True)):
                if k in done:
                    continue
                if cameras[k] is None:
                    _store(work / "frames" / f"{k:05d}.npz", {**_passthrough(image, source.ldr, k), "passed": True})
                    bar.step()
                    continue
                yield k, image, cameras[k]

        for result in engine.map(items()):
            _store(work / "frames" / f"{result['frame']:05d}.npz", result)
            relit_now += 1
            if relit_now == 1:  # the tables' build and the context's hand-over are before it
                times["relight_first_s"] = time.perf_counter() - t0
            bar.step()
    finally:
        engine.close()
        if bar is not None:
            bar.close()
    times["relight_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    summary = _write_output(source, work, out)
    times["output_s"] = time.perf_counter() - t0
    passed = [{"frame": k, "name": source.names[k], "reason": poses[k].reason} for k in range(len(poses)) if not poses[k].ok]
    if not job.keep_work:
        shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - wall
    result = {
        "out": str(out),
        "frames": len(source.names),
        "frames_relit": len(source.names) - len(passed),
        "frames_passed_through": len(passed),
        "passed_through": passed,
        "relit_this_run": relit_now,
        "resumed_frames": len(done),
        "poses": how,
        "registered": sum(p.ok for p in raw),
        "size": [h, w],
        "fps_input": float(source.fps),
        "ldr": source.ldr,
        "mode": job.options.mode,
        "lights": len(lights),
        "background": job.options.background,
        "renderer": "fast" if uses_fast(ctx) else "per-pixel",
        "workers": job.workers,
        "ray": job.ray,
        "time_s": total,
        **{k: round(v, 3) for k, v in times.items()},
        "frames_per_s": len(source.names) / total if total > 0 else None,
        "relight_frames_per_s": relit_now / times["relight_s"] if relit_now and times["relight_s"] > 0 else None,
        **summary,
    }
    if how == "pycolmap":
        result["inliers_median"] = float(np.median([p.inliers for p in raw if p.ok])) if any(p.ok for p in raw) else 0.0
        result["poses_detail"] = [{"frame": k, "R": p.R.tolist(), "t": p.t.tolist()} if p.ok else {"frame": k}
                                  for k, p in enumerate(poses)]
    return result


def flicker_terms(previous: tuple, current: tuple) -> tuple[float, float, float] | None:
    """(input, output, relight) flicker of one pair of frames, each (I, O, coverage) with I, O
    [H, W, 3] in the output's encoding (module notes); None when the coverages do not meet."""
    (I0, O0, m0), (I1, O1, m1) = previous, current
    m = m0 & m1
    if not m.any():
        return None
    return (float(np.abs(I1 - I0)[m].mean()), float(np.abs(O1 - O0)[m].mean()),
            float(np.abs((O1 - I1) - (O0 - I0))[m].mean()))


def _write_output(source: fio.Source, work: Path, out: Path) -> dict:
    """The final output from the per-frame results, and the flicker figures (module notes)."""
    video = out.suffix.lower() == ".mp4"
    writer = None
    tmp_dir = None
    if video:
        writer = fio.VideoWriter(out, source.fps, source.size, source.path if source.audio else None)
    else:
        tmp_dir = out.with_name(f".{out.name}.partial")
        shutil.rmtree(tmp_dir, ignore_errors=True)
        tmp_dir.mkdir(parents=True)
    sums = {"flicker_input": [], "flicker_output": [], "flicker_relight": []}
    exposures = []
    previous = None
    try:
        for k, image in source.frames():
            with np.load(work / "frames" / f"{k:05d}.npz") as data:
                result, coverage, exposure = data["out"], data["coverage"].astype(bool), float(data["exposure"])
            if math.isfinite(exposure):
                exposures.append(exposure)
            I = _encoded(fio.srgb_encode(image), True) if source.ldr else image
            O = _encoded(result, source.ldr)
            terms = flicker_terms(previous, (I, O, coverage)) if previous is not None else None
            if terms is not None:
                for name, value in zip(sums, terms):
                    sums[name].append(value)
            previous = (I, O, coverage)
            if video:
                writer.write(result if source.ldr else fio.srgb_encode(result))
            else:
                fio.write_frame(tmp_dir / f"{source.names[k]}{'.png' if source.ldr else '.exr'}", result)
        if video:
            writer.close()
            writer = None
        else:
            if out.exists():
                out.rmdir()  # checked empty before the job started
            os.replace(tmp_dir, out)
            tmp_dir = None
    finally:
        if writer is not None:
            writer.abort()
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)
    flicker = {k: float(np.mean(v)) if v else None for k, v in sums.items()}
    return {**flicker, "flicker_pairs": len(sums["flicker_input"]),
            "exposure_median": float(np.median(exposures)) if exposures else None,
            "format": "mp4 (H.264, sRGB)" if video else ("png frames (sRGB)" if source.ldr else "exr frames (linear)")}
