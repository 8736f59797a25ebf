"""Lights for the renderer from files: a light.json as `relight fit-light` writes it, or an HDR
map fitted on load (`FIT_LEVELS` HEALPix levels and peaks)."""

from __future__ import annotations

from pathlib import Path

FIT_LEVELS = 4


def load_light(path: str | Path):
    """(light, map or None): a light.json as is, an `.hdr`/`.exr` map fitted (the map kept too,
    float32 `[H, W, 3]`, for the Monte Carlo renderer)."""
    import torch

    from relight.lighting import envmap, fit

    if Path(path).suffix.lower() == ".json":
        return fit.load(path), None
    image = envmap.read(path)
    return fit.fit(torch.from_numpy(image), levels=FIT_LEVELS), image
