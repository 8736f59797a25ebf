"""Learn the illumination prior of `relight intrinsic` from HDR environment maps.

The decomposition's light is the 12 lobes of HEALPix level 0 (`relight.lighting.fit`, fixed
axes and sharpness), with RGB amplitudes `μ = exp(θ)`, in the camera frame of
`relight.intrinsic.model` (x right, y up, z towards the viewer: the world frame of a level
camera looking along −Z). Each map is turned about the vertical axis to `--azimuths` equally
spaced headings (a level camera may face any way), mirrored left-right (the same scene seen in a
mirror), downsampled and fitted with `fit.fit(levels=1, peaks="off")`. The prior is a Gaussian
over the scale-free log-amplitudes `v = θ − mean(θ)` (36 values; amplitudes floored at
`FLOOR` × their mean so a black lobe has a finite log), with its covariance shrunk towards
its mean variance (`--shrink`) because 40 × azimuths samples do not pin down 36 × 36 entries.

Usage: .venv/bin/python tools/learn_light_prior.py [--maps ../shared/data/hdri] \
           [--out relight/intrinsic/light_prior.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
FLOOR = 1e-3


def _turn(azimuth: float) -> torch.Tensor:
    c, s = math.cos(azimuth), math.sin(azimuth)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(ROOT))
    from relight.files import atomic_write_text, shared_data
    from relight.lighting import envmap, fit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default=str(shared_data("hdri")))
    parser.add_argument("--out", default=str(ROOT / "relight" / "intrinsic" / "light_prior.json"))
    parser.add_argument("--azimuths", type=int, default=8)
    parser.add_argument("--shrink", type=float, default=0.1)
    args = parser.parse_args(argv)

    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    samples, names = [], []
    for path in envmap.list_maps(args.maps):
        image = torch.from_numpy(envmap.read(path))
        image = envmap.downsample(image, max(1, image.shape[0] // 128))
        for k in range(args.azimuths):
            for flip in (torch.eye(3, dtype=torch.float64), mirror):
                turned = envmap.rotate(image, _turn(2.0 * math.pi * k / args.azimuths) @ flip)
                light = fit.fit(turned, levels=1, peaks="off")
                mu = light.amplitudes.clamp_min(FLOOR * float(light.amplitudes.mean()))
                theta = mu.log()
                samples.append((theta - theta.mean()).reshape(-1))
        names.append(path.name)
        print(f"{path.name}: {2 * args.azimuths} samples", file=sys.stderr)
    x = torch.stack(samples)
    mean = x.mean(0)
    cov = torch.cov(x.T)
    cov = (1.0 - args.shrink) * cov + args.shrink * cov.diagonal().mean() * torch.eye(cov.shape[0], dtype=cov.dtype)
    axes, sharpness = fit.level_lobes(0)
    data = {
        "description": "Gaussian prior over the centred log-amplitudes (12 HEALPix level-0 lobes × RGB, "
        "row-major [K, 3]) of the intrinsic decomposition's light; tools/learn_light_prior.py",
        "axes": axes.tolist(),
        "sharpness": sharpness.tolist(),
        "mean": mean.tolist(),
        "covariance": cov.tolist(),
        "samples": len(samples),
        "maps": names,
        "azimuths": args.azimuths,
        "mirrored": True,
        "shrink": args.shrink,
        "floor": FLOOR,
    }
    atomic_write_text(args.out, json.dumps(data, indent=1) + "\n")
    print(f"{len(samples)} samples from {len(names)} maps -> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
