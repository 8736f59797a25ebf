"""The mask stage of `relight reconstruct` alone, on cached scenes: make the masks again from a
scene's cameras and sparse points with other `MaskOptions`, and score them against the truth.

`relight bench reconstruct` renders its synthetic clip (150–400 s on 2 cores) and runs structure
from motion every time, and SfM moves the numbers from run to run; to compare mask options the
rest must stay fixed. `prepare` makes a cache folder once:

- `--synthetic MAP`: the bench's synthetic clip (`bench.reconstruct.render_clip`: the Stanford
  bunny rendered by Mitsuba 3 under `../shared/data/hdri/MAP.hdr`), `relight reconstruct` on
  it (`CACHE/scene`), the true masks of the kept frames (`CACHE/truth.npz`);
- `--dtu`: DTU scan 37 downscaled as the bench's hidden run has it (`CACHE/capture`, without
  masks), `relight reconstruct --masks auto` on it, the given masks as the truth.

`masks` then runs `masks.make_masks` on `CACHE/scene`'s cameras, points and observations with
`key=value` overrides of `MaskOptions` (one variant per `--variant`, `;`-separated overrides),
and prints per variant the mask IoU (mean, min), the extra and missed pixels (fractions of the
true area) and the time. GrabCut is seeded per view (`MaskOptions.seed`), so a variant gives the
same masks whatever ran before it.

    python experiments/mask_stage.py prepare --cache CACHE --synthetic noon_grass_1k
    python experiments/mask_stage.py masks --cache CACHE --variant "" --variant "refine=false"
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def prepare(cache: Path, synthetic: str | None, dtu: bool, scale: float = 0.5, threads: int = 2) -> None:
    from relight.bench import reconstruct as bench
    from relight.cli import main as relight
    from relight.files import shared_data
    from relight.geometry.scene import Scene

    cache.mkdir(parents=True, exist_ok=True)
    if synthetic:
        renderer = {"name": "mitsuba", "spp": 16, "mesh": shared_data("mesh", "stanford-bunny.obj"),
                    "map": shared_data("hdri", f"{synthetic}.hdr")}
        start = time.perf_counter()
        clip = bench.render_clip(cache, 40, (480, 360), renderer)
        print(f"render {time.perf_counter() - start:.0f} s, load {os.getloadavg()[0]:.1f}", flush=True)
        args = [str(clip["clip"]), "--frame-rate", "10"]
    else:
        src = shared_data("capture", "dtu_scan37")
        names = bench._downscale(src, cache / "capture", scale, 49, with_masks=False)
        args = [str(cache / "capture"), "--masks", "auto"]
    start = time.perf_counter()
    if relight(["reconstruct", *args, "--out", str(cache / "scene"), "--force", "--threads", str(threads)]) != 0:
        sys.exit("reconstruct failed")
    print(f"reconstruct {time.perf_counter() - start:.0f} s, load {os.getloadavg()[0]:.1f}", flush=True)
    scene = Scene.load(cache / "scene")
    if synthetic:
        _, truth = bench.clip_truth(clip, scene.cameras)
        images = cache / "scene" / "images"
    else:
        size = (round(1600 * scale), round(1200 * scale))
        truth = bench.given_masks(src, names, size)
        images = cache / "capture" / "images"
    np.savez_compressed(cache / "truth.npz", **{Path(n).stem: m for n, m in truth.items()})
    (cache / "cache.json").write_text(json.dumps({"images": str(images), "synthetic": synthetic}) + "\n")


def load(cache: Path):
    """(cameras, points, observations, image loader, truth {stem: bool [H, W]}) of a cache."""
    import pycolmap

    from relight.geometry import masks
    from relight.geometry.cameras import read_colmap

    images = Path(json.loads((cache / "cache.json").read_text())["images"])
    cameras = read_colmap(cache / "scene" / "sparse")
    points, observations = masks.observations_from_model(pycolmap.Reconstruction(str(cache / "scene" / "sparse")))
    truth = dict(np.load(cache / "truth.npz"))
    return cameras, points, observations, lambda name: masks.read_image(images / name), truth


def score(made: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Mask IoU mean/min/worst and the extra/missed pixels as fractions of the true area."""
    iou, extra, missed, area = {}, 0, 0, 0
    for name, mask in made.items():
        ref = truth[Path(name).stem]
        iou[name] = float((mask & ref).sum() / (mask | ref).sum())
        extra, missed, area = extra + int((mask & ~ref).sum()), missed + int((~mask & ref).sum()), area + int(ref.sum())
    return {"iou_mean": float(np.mean(list(iou.values()))), "iou_min": float(min(iou.values())),
            "worst": min(iou, key=iou.get), "extra": extra / area, "missed": missed / area, "iou": iou}


def overrides(text: str) -> dict:
    from relight.geometry.masks import MaskOptions

    fields = {f.name: f for f in dataclasses.fields(MaskOptions)}
    out = {}
    for item in filter(None, (t.strip() for t in text.split(";"))):
        key, _, value = item.partition("=")
        if key not in fields:
            sys.exit(f"--variant: unknown MaskOptions key {key!r} (known: {', '.join(fields)})")
        default = getattr(MaskOptions(), key)
        if isinstance(default, bool) or default is None:  # a flag (None: decided by the scene)
            out[key] = None if value.lower() == "none" else value.lower() in ("1", "true", "yes")
        else:
            out[key] = type(default)(value)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare", help="render/reconstruct once into a cache folder")
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--synthetic", default=None, help="HDR map name of ../shared/data/hdri")
    p.add_argument("--dtu", action="store_true", help="DTU scan 37 at --scale, masks hidden")
    p.add_argument("--scale", type=float, default=0.5)
    m = sub.add_parser("masks", help="make and score the masks of a cache with MaskOptions variants")
    m.add_argument("--cache", type=Path, required=True)
    m.add_argument("--variant", action="append", default=None, help="key=value;key=value of MaskOptions")
    m.add_argument("--json", type=Path, default=None, help="write the scores here")
    args = parser.parse_args(argv)
    if args.command == "prepare":
        if bool(args.synthetic) == args.dtu:
            sys.exit("prepare: give --synthetic MAP or --dtu")
        prepare(args.cache, args.synthetic, args.dtu, args.scale)
        return
    from relight.geometry import masks

    cameras, points, observations, loader, truth = load(args.cache)
    results = {}
    for variant in args.variant or [""]:
        start = time.perf_counter()
        made = masks.make_masks(cameras, points, observations, loader, masks.MaskOptions(**overrides(variant)))
        s = score(made.masks, truth)
        s |= {"seconds": time.perf_counter() - start, "load": os.getloadavg()[0]}
        results[variant or "defaults"] = s
        print(f"{variant or 'defaults':40s} IoU {s['iou_mean']:.4f} (min {s['iou_min']:.4f} {s['worst']}) "
              f"extra {100 * s['extra']:.2f} % missed {100 * s['missed']:.2f} %  {s['seconds']:.0f} s "
              f"load {s['load']:.1f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
