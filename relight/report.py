"""What every results file shares: the machine description and its one-line header, atomic
result files (`experiments/results/<name>.{md,json}`), log-log panel plots.

Used by `relight bench`, the demo, the run reports and experiments/; it sits at the bottom of
the layers (DESIGN.md) so that none of them imports the benchmarks to write a report.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
from pathlib import Path

from relight.files import atomic_write_text


def machine() -> dict:
    """CPU model, core count, GPU (if any) and library versions, for every results file."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "gpu": gpu,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
    }


def machine_line(info: dict | None = None, load: tuple[float, ...] | list[float] | None = None,
                 load_start: tuple[float, ...] | list[float] | None = None, threads: int | None = None) -> str:
    """The machine header of a results file (no final full stop): "Machine: CPU, N cores, torch
    threads T, GPU G, torch V; load average …" — `info` from `machine()` (taken now when None), the 1-minute load average
    at the end (`load`, now when None) and, when given, at the start; `threads` overrides the
    torch thread count recorded in `info`."""
    info = info or machine()
    load = os.getloadavg() if load is None else load
    threads = info["torch_threads"] if threads is None else threads
    where = f"{load_start[0]:.1f} at the start, {load[0]:.1f} at the end" if load_start is not None else f"{load[0]:.1f}"
    return (f"Machine: {info['cpu']}, {info['cores']} cores, torch threads {threads}, GPU {info['gpu'] or 'none'}, "
            f"torch {info['torch']}; load average {where}")


def write_results(out_dir: str | os.PathLike, name: str, data: dict, markdown: str) -> list[str]:
    """Write `<out_dir>/<name>.json` and `<name>.md`; returns the paths written."""
    out_dir = Path(out_dir)
    json_path, md_path = out_dir / f"{name}.json", out_dir / f"{name}.md"
    atomic_write_text(json_path, json.dumps(data, indent=2, allow_nan=False) + "\n")
    atomic_write_text(md_path, markdown)
    return [str(json_path), str(md_path)]


def plot_panels(
    path: Path, panels: list[tuple], legend: str = "first", labels: bool = True, columns: int = 2,
    corner: str = "lower left",
) -> None:
    """Log-log line plots drawn with OpenCV, `columns` panels per row.

    `panels`: (x label, y label, {series name: [(x, y, point label)]}[, title]); points with x
    or y ≤ 0 are skipped. The legend is drawn in the first panel (`legend="first"`) or in each
    (`"all"`), in its `corner` ("lower left" or "upper left"); `labels=False` leaves the point
    labels out (the legend then says what is what).
    matplotlib is not a dependency, hence OpenCV.
    """
    import cv2
    import numpy as np

    pw, ph, margin = 620, 460, 70
    cols = min(columns, len(panels))
    rows_n = math.ceil(len(panels) / cols)
    canvas = np.full((ph * rows_n, pw * cols, 3), 255, np.uint8)
    colours = [(200, 0, 0), (0, 150, 0), (0, 0, 220), (150, 0, 150), (0, 130, 200), (90, 90, 90), (0, 200, 200)]
    black = (0, 0, 0)
    names = list(dict.fromkeys(name for panel in panels for name in panel[2]))  # one colour per series name
    for p, panel in enumerate(panels):
        xlabel, ylabel, series = panel[:3]
        title = panel[3] if len(panel) > 3 else ""
        ox, oy = (p % cols) * pw, (p // cols) * ph
        points = [(x, y) for pts in series.values() for x, y, _ in pts if x > 0 and y > 0]
        if not points:
            continue
        xs, ys = np.log10([q[0] for q in points]), np.log10([q[1] for q in points])
        x0, x1 = math.floor(xs.min()), math.ceil(xs.max())
        y0, y1 = math.floor(ys.min()), math.ceil(ys.max())
        x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)

        def to_px(x, y, ox=ox, oy=oy, x0=x0, x1=x1, y0=y0, y1=y1):
            px = ox + margin + (math.log10(x) - x0) / (x1 - x0) * (pw - 2 * margin)
            py = oy + ph - margin - (math.log10(y) - y0) / (y1 - y0) * (ph - 2 * margin)
            return int(px), int(py)

        cv2.rectangle(canvas, (ox + margin, oy + margin), (ox + pw - margin, oy + ph - margin), black, 1)
        for k in range(x0, x1 + 1):
            cv2.putText(canvas, f"1e{k}", (to_px(10.0**k, 10.0**y0)[0] - 12, oy + ph - margin + 20), 0, 0.45, black)
        for k in range(y0, y1 + 1):
            cv2.putText(canvas, f"1e{k}", (ox + 15, to_px(10.0**x0, 10.0**k)[1] + 5), 0, 0.45, black)
        cv2.putText(canvas, xlabel, (ox + margin, oy + ph - 20), 0, 0.5, black)
        cv2.putText(canvas, ylabel, (ox + margin, oy + margin - 15), 0, 0.55, black)
        if title:
            cv2.putText(canvas, title, (ox + margin, oy + margin - 38), 0, 0.6, black, 2)
        for k, (name, pts) in enumerate(series.items()):
            colour = colours[names.index(name) % len(colours)]
            pixels = [(to_px(x, y), label) for x, y, label in pts if x > 0 and y > 0]
            for (a, _), (b, _) in itertools.pairwise(pixels):
                cv2.line(canvas, a, b, colour, 2)
            for q, label in pixels:
                cv2.circle(canvas, q, 4, colour, -1)
                if labels:
                    cv2.putText(canvas, label, (q[0] + 5, q[1] - 5), 0, 0.35, colour)
            if p == 0 or legend == "all":  # lower left by default, where falling error curves leave room
                if corner == "upper left":
                    legend_y = oy + margin + 20 + 18 * k
                else:
                    legend_y = oy + ph - margin - 12 - 18 * (len(series) - 1 - k)
                cv2.putText(canvas, name, (ox + margin + 10, legend_y), 0, 0.45, colour, 1)
    cv2.imwrite(str(path), canvas)
