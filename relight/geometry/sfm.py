"""Structure from motion with pycolmap: SIFT features (masked), matching, incremental mapping.

CPU only here (pycolmap's SIFT and matcher run on the GPU when pycolmap has CUDA; the options
below work either way). Images larger than `max_image_size` are downscaled for feature
extraction only: COLMAP rescales the keypoints, so cameras stay at full resolution.
The cameras are PINHOLE (no distortion), one shared camera per capture unless asked otherwise:
the rest of the system (`cameras.read_colmap`, the ray caster) assumes undistorted pinholes.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from relight.errors import UserError

log = logging.getLogger(__name__)


def write_colmap_masks(masks: dict[str, np.ndarray], folder: Path) -> Path:
    """COLMAP's mask files: `<folder>/<image name>.png`, 0 where features must be ignored."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for name, mask in masks.items():
        cv2.imwrite(str(folder / f"{name}.png"), np.where(mask, 255, 0).astype(np.uint8))
    return folder


def structure_from_motion(
    image_dir: Path,
    names: list[str],
    work_dir: Path,
    masks: dict[str, np.ndarray] | None = None,
    matcher: str = "exhaustive",
    max_image_size: int = 1600,
    max_features: int = 8192,
    single_camera: bool = True,
    refine_principal_point: bool | None = None,
    threads: int = 2,
    progress=None,
):
    """Run SfM on `image_dir/<names>`; returns the largest `pycolmap.Reconstruction`.

    masks: {image name: bool [H, W]} (True = object) or None. matcher: "exhaustive" (small
    sets) or "sequential" (video frames: neighbours in name order, quadratic overlap).
    `work_dir` receives the database and the mapper's models. `progress(stage, seconds)` is
    called after each of "features", "matching", "mapping" and every 10 registered images. refine_principal_point: None =
    only with ≥ 20 images — a principal point off the image centre (DTU's is 23 px off) costs
    ~0.5° of rotation when held fixed, but few views do not constrain it (measured on 8 DTU
    views: 40 px wrong). Raises `UserError` when no model can be built.
    """
    import time

    import pycolmap

    pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines would drown the stage progress
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    database.unlink(missing_ok=True)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    if masks is not None:
        reader.mask_path = str(write_colmap_masks(masks, work_dir / "masks"))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.num_threads = threads
    extraction.sift.max_num_features = max_features
    start = time.perf_counter()
    pycolmap.extract_features(
        database, image_dir, image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.auto,
    )
    if progress:
        progress("features", time.perf_counter() - start)

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    start = time.perf_counter()
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching)
    elif matcher == "sequential":
        pycolmap.match_sequential(database, matching_options=matching)
    else:
        raise ValueError(f"matcher: expected exhaustive or sequential, got {matcher!r}")
    if progress:
        progress("matching", time.perf_counter() - start)

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = 0  # reproducible runs
    options.ba_refine_principal_point = len(names) >= 20 if refine_principal_point is None else refine_principal_point
    start = time.perf_counter()
    registered = 0

    def next_image():  # the mapper's only progress hook: one call per registered image
        nonlocal registered
        registered += 1
        if progress and registered % 10 == 0:
            progress(f"mapping: {registered} images registered", time.perf_counter() - start)

    models = pycolmap.incremental_mapping(database, image_dir, work_dir / "models", options,
                                          next_image_callback=next_image)
    if progress:
        progress("mapping", time.perf_counter() - start)
    if not models:
        raise UserError(f"{image_dir}: structure from motion registered no images (too little overlap or texture?)")
    return max(models.values(), key=lambda r: r.num_reg_images())
