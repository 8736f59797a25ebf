"""What a job will need in memory, checked before it allocates.

A job that does not fit should stop at once with a `UserError` naming the knob to turn, rather
than run for minutes and be killed by the kernel. `train_estimate` sizes the inverse problem's
large tensors from its dimensions (texels × lobes × views × pixels × basis α); `check_fits`
compares an estimate with the memory available (`available_bytes`: MemAvailable, lowered by a
cgroup limit, overridden by $RELIGHT_MEMORY_LIMIT) and raises when the estimate exceeds
`fraction` of it.

The estimates are upper bounds of the dominant terms, not of every allocation: the packed
transfer is counted at full density (no culled lobe pairs), which the renderer's culling only
lowers. They are meant to catch the order-of-magnitude misfit (the thesis's 5 × 960 × 540
views with 1020 lobes), not to budget the last gigabyte.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from relight.errors import UserError

FLOAT32 = 4
CSR_ENTRY = 2 * (FLOAT32 + 4)  # value + int32 column index, kept with its transpose (inverse.transfer)
PRECOMPUTE_TEMPORARIES = 6  # dense [P, J] float32 arrays alive at once in shading.precompute


def healpix_lobes(levels: int) -> int:
    """Lobes of the SRBF basis on HEALPix levels 0..levels−1: Σ 12·4^l = 4·(4^levels − 1)."""
    return 4 * (4 ** levels - 1)


@dataclass
class Part:
    name: str
    bytes: int
    formula: str  # how it scales, in the job's dimensions
    knob: str  # what lowers it


@dataclass
class Estimate:
    """The dominant allocations of a job (`parts`) and their sum."""

    what: str
    parts: list[Part] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(p.bytes for p in self.parts)

    def largest(self) -> Part:
        return max(self.parts, key=lambda p: p.bytes)


def train_estimate(texels: int, lobes: int, views: int, pixels_per_view: int, alphas: int = 3,
                   coverage: float = 1.0, density: float = 1.0, light_rows: int = 65536,
                   row_chunk: int = 8192, schur_chunk: int = 2048, appends: bool = False,
                   visibility: bool = True) -> Estimate:
    """The large tensors of `relight train` (relight.inverse): the per-texel visibility table
    [texels, lobes] float32, the packed transfer of every observed pixel (a diffuse and one
    specular matrix per basis α, [pixels, lobes]: dense float32 above a quarter of non-zeros,
    else CSR with its transpose, `relight.inverse.transfer.TransferMatrix`), the precompute's
    dense working set for one view, the observations, and the light steps' working set
    (`relight.inverse.solve`, which builds the `light_rows` sampled rows in chunks of
    `row_chunk` rows and the reduced step's Schur complement per chunk of `schur_chunk`
    texels; pass its ROW_CHUNK and SCHUR_CHUNK): the [3J, 3J] float64 Grams (four alive), one
    chunk's float64 design rows (diffuse, one per α, and two working copies) and the Schur
    complement's per-row products of one texel chunk's rows (R per channel, Q [rows, 3J] and its
    parts) float64. `appends`: lobes are appended to the
    transfer during training (the peak lobes, `PackedTransfer.append`), which copies one of
    its 1 + α matrices at a time. `visibility`: the table is built (False where the mesh cannot
    occlude itself or visibility is off, so train leaves it out).

    `coverage`: fraction of each view's pixels on the object; `density`: fraction of
    (pixel, lobe) pairs the renderer keeps (1 = none culled, the bound)."""
    for name, value in (("texels", texels), ("lobes", lobes), ("views", views), ("pixels_per_view", pixels_per_view),
                        ("alphas", alphas), ("light_rows", light_rows)):
        if value < 0:
            raise ValueError(f"{name} must be ≥ 0, got {value}")
    observed = int(views * pixels_per_view * coverage)
    per_view = int(pixels_per_view * coverage)
    return Estimate("train", [
        Part("visibility", texels * lobes * FLOAT32 if visibility else 0, "texels × lobes × 4 B",
             "data.texture_resolution or light.levels"),
        Part("transfer", int(observed * lobes * (1 + alphas) * min(FLOAT32, CSR_ENTRY * density)),
             "views × pixels × lobes × (1 + α) × min(4 B, 16 B × density)",
             "light.levels, data.image_scale, data.max_views or material.alphas"),
        Part("append copy", int(observed * lobes * min(FLOAT32, CSR_ENTRY * density)) if appends else 0,
             "views × pixels × lobes × min(4 B, 16 B × density), with peak lobes", "light.peaks=0 or light.levels"),
        Part("precompute", per_view * lobes * FLOAT32 * PRECOMPUTE_TEMPORARIES, "pixels of a view × lobes × 24 B",
             "data.image_scale or light.levels"),
        Part("observations", observed * 3 * FLOAT32 * 4, "views × pixels × 48 B", "data.image_scale or data.max_views"),
        Part("light rows", _light_step_bytes(texels, lobes, observed, alphas, light_rows, row_chunk, schur_chunk),
             "4 × (3 lobes)² × 8 B + chunk rows × lobes × (3 + α) × 8 B + texel chunk rows × lobes × 8 × 8 B",
             "light.levels"),
    ])


def _light_step_bytes(texels: int, lobes: int, observed: int, alphas: int, light_rows: int,
                      row_chunk: int, schur_chunk: int) -> int:
    grams = 4 * (3 * lobes) ** 2 * 8
    per_texel = max(1, math.ceil(observed / max(texels, 1)))  # a texel chunk's rows: its pixels
    rows = min(light_rows, observed, max(row_chunk, schur_chunk * per_texel))
    design = rows * lobes * (1 + alphas + 2) * 8
    schur = min(light_rows, observed, schur_chunk * per_texel) * lobes * (3 + 3 + 2) * 8
    return grams + design + schur


def relight_estimate(texels: int, lobes: int, pixels: int, alphas: int) -> Estimate:
    """The large tensors of `relight relight` (`relight.inverse.relighting.relight_views`), which
    holds one view at a time: the run's visibility [texels, lobes] float32 (0 texels: none),
    the view's packed transfer of its `pixels` covered pixels at full density and the
    precompute's working set."""
    return Estimate("relight", [
        Part("visibility", texels * lobes * FLOAT32, "texels × lobes × 4 B", "the run's atlas or the light's lobes"),
        Part("transfer", pixels * lobes * (1 + alphas) * FLOAT32, "covered pixels of a view × lobes × (1 + α) × 4 B",
             "the cameras' size (a COLMAP model of smaller images)"),
        Part("precompute", pixels * lobes * FLOAT32 * PRECOMPUTE_TEMPORARIES, "covered pixels of a view × lobes × 24 B",
             "the cameras' size (a COLMAP model of smaller images)"),
    ])


def export_estimate(pixels: int, largest_view: int, lobes: int, alphas: int) -> Estimate:
    """The large tensors of `relight export` (`relight.export.transfer.view_transfer` of every
    camera, kept for the graph): D [N, J] and S [M, N, J] per view, the renderer's transfers of
    the reference relight and the packed [3, N, J] (`pixels`: covered pixels over all views),
    and the float64 packing and the precompute's working set of the largest view."""
    return Estimate("export", [
        Part("transfers", pixels * lobes * (5 + 2 * alphas) * FLOAT32,
             "covered pixels of all views × lobes × (5 + 2α) × 4 B", "--levels (or give fewer or smaller --cameras)"),
        Part("packing", largest_view * lobes * 8 * (4 + alphas), "covered pixels of a view × lobes × (4 + α) × 8 B",
             "--levels (or give smaller --cameras)"),
        Part("precompute", largest_view * lobes * FLOAT32 * PRECOMPUTE_TEMPORARIES,
             "covered pixels of a view × lobes × 24 B", "--levels (or give smaller --cameras)"),
    ])


def _cgroup_limit() -> int | None:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return int(text)
    return None


def parse_bytes(text: str, key: str = "RELIGHT_MEMORY_LIMIT") -> int:
    """'8G', '512M', '1.5T', '1000000' → bytes (binary units); `UserError` naming `key`."""
    units = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    unit = t[-1:] if t[-1:] in units else ""
    try:
        value = float(t[: len(t) - len(unit)])
    except ValueError:
        value = -1.0
    if not value > 0 or math.isinf(value):
        raise UserError(f"{key}: expected a positive size such as 8G or 512M, got {text!r}")
    return int(value * units[unit])


def available_bytes() -> int:
    """Memory this process can still use: $RELIGHT_MEMORY_LIMIT when set, else MemAvailable of
    /proc/meminfo (physical pages × page size where there is none), capped by a cgroup limit."""
    limit = os.environ.get("RELIGHT_MEMORY_LIMIT")
    if limit:
        return parse_bytes(limit)
    available = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                available = int(line.split()[1]) * 1024
                break
    except OSError:
        pass
    if available is None:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    cgroup = _cgroup_limit()
    return min(available, cgroup) if cgroup else available


def gib(n: float) -> str:
    return f"{n / (1 << 30):.1f} GiB"


def check_fits(estimate: Estimate, available: int | None = None, fraction: float = 0.8) -> None:
    """`UserError` when `estimate` needs more than `fraction` of `available` bytes (default:
    `available_bytes()`), naming the largest part, how it scales and the knob that lowers it."""
    available = available_bytes() if available is None else available
    if estimate.total <= fraction * available:
        return
    big = estimate.largest()
    raise UserError(
        f"{estimate.what}: needs about {gib(estimate.total)} of memory but {gib(available)} is available; "
        f"most of it is the {big.name} ({gib(big.bytes)}, {big.formula}): lower {big.knob}"
    )
