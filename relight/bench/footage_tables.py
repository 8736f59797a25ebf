"""Tables both footage benches write (`bench.footage`, `bench.footage_mitsuba`)."""

from __future__ import annotations


def registration_lines(reg: dict, frames: int, time_s: float) -> list[str]:
    """The registration section's heading and table of a results file: `reg` with
    `registered`, `rotation_error_deg` / `centre_error` ({median, max} or None when nothing
    registered) and `inliers_median`."""
    lines = ["## Registration (pycolmap, render-and-compare, poses smoothed)", "",
             "| registered | rotation error median / max (°) | centre error median / max | inliers (median) | time (s) |",
             "|---|---|---|---|---|"]
    if reg["rotation_error_deg"]:
        lines.append(f"| {reg['registered']}/{frames} | {reg['rotation_error_deg']['median']:.3f} / "
                     f"{reg['rotation_error_deg']['max']:.3f} | {reg['centre_error']['median']:.4f} / "
                     f"{reg['centre_error']['max']:.4f} | {reg['inliers_median']:.0f} | {time_s:.1f} |")
    else:
        lines.append(f"| 0/{frames} | - | - | - | {time_s:.1f} |")
    return lines
