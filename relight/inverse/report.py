"""`report.md` of a training run: what was done and left out, the loss and training PSNR
against time (`metrics.png`), input | reconstruction | 4 × |error| for a few training views
(`views.png`), the recovered light as a lat-long map and the albedo atlas (`light.png`,
`materials/albedo.png`); with `data.exposure` on, the recovered per-view gains (the
reconstruction shown is the gains × the render)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from relight.files import atomic_output, atomic_write_text


def tonemap(image: np.ndarray, white: float) -> np.ndarray:
    """8-bit sRGB of `image / white` clipped to [0, 1] ([H, W, 3] → uint8, RGB)."""
    from relight.lighting.envmap import linear_to_srgb

    return np.round(linear_to_srgb(np.clip(image / max(white, 1e-12), 0.0, 1.0)) * 255).astype(np.uint8)


def write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    with atomic_output(path) as tmp:
        cv2.imwrite(tmp, np.ascontiguousarray(rgb[..., ::-1]))


def white_point(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    values = image[mask] if mask is not None and mask.any() else image.reshape(-1, 3)
    from relight.colour import LUMINANCE

    lum = values @ np.array(LUMINANCE)
    return float(np.percentile(lum, 99.5)) if len(lum) else 1.0


def _exposure_lines(exposure: dict | None) -> list[str]:
    """The recovered per-view gains as a table (nothing when `data.exposure` is off)."""
    if not exposure:
        return []
    rgb = exposure["mode"] == "rgb"
    lines = ["", f"Exposure gains per view (`data.exposure: {exposure['mode']}`; reference: {exposure['reference']}; "
             f"clamped to 1/{exposure['limit']:g}..{exposure['limit']:g}, views at the clamp left out"
             + (f": {', '.join(exposure['left_out'])}" if exposure["left_out"] else "") + "):", "",
             "| view | " + ("gain R | gain G | gain B |" if rgb else "gain |"),
             "|---|" + ("---|---|---|" if rgb else "---|")]
    for name, g in exposure["gains"].items():
        if g is None:
            cells = ["no pixels"] * (3 if rgb else 1)
        else:
            cells = [f"{x:.4f}" for x in (g if rgb else [g])]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def write(run: Path, summary: dict, views, obs, transfer, state, config, max_views: int = 3) -> None:
    from relight.report import plot_panels
    from relight.lighting import envmap

    run = Path(run)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    series_loss: dict = {}
    series_psnr: dict = {}
    for r in records:
        series_loss.setdefault(r["stage"], []).append((max(r["time_s"], 1e-3), r["loss"], ""))
        series_psnr.setdefault(r["stage"], []).append((max(r["time_s"], 1e-3), r["train_psnr"], ""))
    if records:
        plot_panels(run / "metrics.png", [("time (s)", "loss E", series_loss),
                                          ("time (s)", "training PSNR (dB)", series_psnr)])
    with torch.no_grad():
        pred = transfer.radiance(state.mu, state.albedo[obs.texel], state.weights[obs.texel])
        if state.gain is not None:
            pred = pred * state.gain[obs.view]
        pred = pred.numpy()
    rows = []
    offsets = np.cumsum([0] + obs.counts)
    for v, view in enumerate(views[:max_views]):
        h, w = view.image.shape[:2]
        recon = np.zeros((h * w, 3), np.float32)
        sl = slice(int(offsets[v]), int(offsets[v + 1]))
        recon[obs.pixel[sl].numpy()] = pred[sl]
        recon = recon.reshape(h, w, 3)
        mask = np.zeros(h * w, bool)
        mask[obs.pixel[sl].numpy()] = True
        mask = mask.reshape(h, w)
        white = white_point(view.image, mask)
        target = np.where(mask[..., None], view.image, 0.0)
        error = 4.0 * np.abs(recon - target)
        rows.append(np.concatenate([tonemap(view.image, white), tonemap(recon, white), tonemap(error, white)], 1))
    if rows:
        width = max(r.shape[1] for r in rows)
        write_png(run / "views.png", np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]))
    env = envmap.read(run / "light" / "env.exr")
    write_png(run / "light.png", tonemap(env, white_point(env)))
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in summary["stages_s"].items())
    lines = [
        "# Training run", "",
        f"- {summary['views']} views, {summary['pixels']} training pixels, {summary['texels']} texels "
        f"({summary['observed_texels']} observed), {summary['lobes']} light lobes "
        f"({summary['light_lobes_nonzero']} non-zero), basis α {list(config.material.alphas)}",
        f"- final loss {summary['loss']:.5g}, training PSNR {summary['train_psnr']:.2f} dB after {summary['steps']} steps",
        f"- stages: {stages}; peak memory (RSS) {summary['peak_rss_gib']:.2f} GiB",
        f"- transfer: {summary['transfer'].get('diffuse_nnz', 0)} diffuse and {summary['transfer'].get('specular_nnz', 0)} "
        f"specular non-zeros, {summary['transfer'].get('bytes', 0) / 2**20:.1f} MiB, "
        f"precompute {summary['transfer'].get('precompute_s', 0):.1f} s",
        *[f"- {note}" for note in summary["notes"]],
        *_exposure_lines(summary.get("exposure")),
        "", "Loss and training PSNR against time (alternation, then joint refinement):", "",
        "![metrics](metrics.png)", "",
        "Training views: input | reconstruction | 4 × |error| (tone-mapped at the input's 99.5th percentile):", "",
        "![views](views.png)", "",
        "Recovered light (lat-long, DESIGN.md's mapping) and albedo atlas:", "",
        "![light](light.png) ![albedo](materials/albedo.png)", "",
    ]
    atomic_write_text(run / "report.md", "\n".join(lines))
