"""Where `bench inverse`'s gap to the oracle comes from, on one Mitsuba capture
(tools/make_capture.py): the oracle (true materials, the training map fitted), the oracle
with its materials averaged to the training atlas (the resolution's share), training with
the light known (fixed to the fitted training map: the materials step's share) and
training with the light unknown (ours), each with the train overrides given; scored as
`bench inverse` scores (relight.bench.inverse: 3 held-out views × the capture's test maps at
0.5 × the capture's size). Also the training-view PSNR (sRGB, masked) of every row's render
against the Mitsuba images, which for the oracle measures the renderer's mismatch on the
training data itself.

    .venv/bin/python experiments/inverse_gap.py CAPTURE --work DIR \\
        --row oracle --row oracle_half --row "known=data.robust=0" --row "ours robust 1=data.robust=1" ...

A row is NAME or NAME=OVERRIDE[,OVERRIDE...]; NAME starting with "oracle_half", "oracle",
"known" or anything else (trained with the light unknown). Appends the rows to
experiments/results/inverse_gap.json (keyed by capture and row) and rewrites inverse_gap.md
from it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def _half(m, factor: int):
    """Materials averaged over factor × factor texel blocks (observed texels only)."""
    from relight.inverse import rundir

    r = m.resolution // factor
    w = m.observed.reshape(r, factor, r, factor).astype(np.float32)
    n = np.maximum(w.sum((1, 3)), 1e-9)

    def avg(x):
        return ((x.reshape(r, factor, r, factor, -1) * w[..., None]).sum((1, 3)) / n[..., None]).astype(np.float32)

    return rundir.Materials(avg(m.albedo), avg(m.weights), m.alphas, w.sum((1, 3)) > 0)


def _train_psnr(run_dir: Path, capture: Path, scale: float, views: int) -> float:
    from relight.geometry.cameras import read_colmap
    from relight.inverse.relighting import render_run
    from relight.inverse.rundir import Run
    from relight.inverse.train import DataConfig, _psnr, load_views

    run = Run.load(run_dir)
    chosen = load_views(capture, read_colmap(capture / "sparse")[:views], DataConfig(image_scale=scale))
    rendered = render_run(run, [v.camera for v in chosen], [run.light])
    pred, target = [], []
    for v, r in zip(chosen, rendered, strict=True):
        m = v.mask & (r.alpha > 0.999)
        pred.append(r.images[0][m])
        target.append(v.image[m])
    return _psnr(torch.from_numpy(np.concatenate(pred)), torch.from_numpy(np.concatenate(target)))


def write_report(results: dict) -> None:
    """experiments/results/inverse_gap.md from the results' rows."""
    from relight.report import machine_line

    cpus = list(dict.fromkeys(r.get("cpu") or results["machine"]["cpu"] for r in results["rows"]))
    label = {c: chr(ord("A") + i) for i, c in enumerate(cpus)}
    lines = ["# Where bench inverse's gap to the oracle comes from (experiments/inverse_gap.py)", "",
             machine_line(results["machine"], [max(r["load"][0] for r in results["rows"])])
             + " (the latest row's machine; the highest load of the rows'; each row's machine and load, at its end, "
             "are in its column; the machines were shared). Machines: "
             + "; ".join(f"{label[c]} = {c}, {results['machine']['cores']} cores" for c in cpus)
             + ". The scores are deterministic; only the times depend on the machine and its load.", "",
             "Rows: oracle = true materials and the fitted training map; oracle_half = the same materials averaged "
             "to the training atlas (half the resolution); known = trained with the light fixed to the fitted "
             "training map; the rest trained with the light unknown. Trained rows train at 0.5 × the capture's size unless "
             "their overrides say otherwise (data.image_scale=1.0: train's default, what `bench inverse` trains at). Held-out scores as `bench inverse` (3 views × "
             "the capture's 2 test maps, 0.5 × size); training-view PSNR: sRGB, masked, 6 training views, the "
             "row's render against the Mitsuba images.", "",
             "| capture | mesh | training map (24 views) | test maps (3 views scored) | spp train / test | size |",
             "|---|---|---|---|---|---|",
             *[f"| {c} | {i.get('mesh')} | {i.get('train_map')} | {', '.join(i.get('test_maps') or [])} | "
               f"{i.get('spp')} / {i.get('test_spp')} | {i.get('size')} |"
               for c, i in {r["capture"]: r.get("capture_info", {}) for r in results["rows"]}.items()], "",
             "| capture | row | overrides | relit PSNR-H | masked PSNR-H | albedo PSNR | training-view PSNR | train (s) | machine, load |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results["rows"]:
        t = "-" if r["train_s"] is None else f"{r['train_s']:.0f}"
        lines.append(f"| {r['capture']} | {r['row']} | {' '.join(r['overrides']) or '-'} | {r['psnr_h']:.2f} | "
                     f"{r['psnr_h_masked']:.2f} | {r['albedo_psnr']:.2f} | {r['train_view_psnr']:.2f} | {t} | "
                     f"{label[r.get('cpu') or results['machine']['cpu']]}, {r['load'][0]:.1f} |")
    (RESULTS / "inverse_gap.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    sys.path.insert(0, str(ROOT))
    from relight import config as cfg
    from relight.bench.inverse import _score, _truth_views, base_overrides
    from relight.files import shared_data
    from relight.geometry import atlas
    from relight.geometry.cameras import read_colmap
    from relight.geometry.mesh import load_mesh
    from relight.inverse import rundir
    from relight.inverse.train import TrainConfig, train
    from relight.lighting import envmap, fit
    from relight.report import machine

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("capture", type=Path, nargs="?")
    parser.add_argument("--work", type=Path)
    parser.add_argument("--row", action="append", default=[])
    parser.add_argument("--report-only", action="store_true", help="rewrite inverse_gap.md from inverse_gap.json")
    parser.add_argument("--image-scale", type=float, default=0.5)
    parser.add_argument("--train-views", type=int, default=6, help="training views of the training-PSNR check")
    args = parser.parse_args()
    if args.report_only:
        write_report(json.loads((RESULTS / "inverse_gap.json").read_text()))
        return 0
    if args.capture is None or args.work is None or not args.row:
        parser.error("give CAPTURE, --work and at least one --row (or --report-only)")
    torch.set_num_threads(1)
    capture = args.capture
    info = json.loads((capture / "truth" / "truth.json").read_text())
    hdri = shared_data("hdri")
    maps = {m: fit.fit(torch.from_numpy(envmap.read(hdri / f"{m}.hdr")), levels=4) for m in info["test_maps"]}
    truth = _truth_views(capture, list(maps), args.image_scale, 3)
    materials = rundir.load_materials(capture / "truth" / "materials.safetensors")
    train_light = fit.fit(torch.from_numpy(envmap.read(hdri / f"{info['train_map']}.hdr")), levels=4)
    path = RESULTS / "inverse_gap.json"
    mine = []
    for spec in args.row:
        name, _, rest = spec.partition("=")
        overrides = [o for o in rest.split(",") if o]
        t0 = time.perf_counter()
        run_dir = args.work / name.replace(" ", "_")
        train_s = None
        if name.startswith("oracle"):
            m = _half(materials, 2) if name.startswith("oracle_half") else materials
            mesh = atlas.AtlasMesh.from_trimesh(load_mesh(capture / "mesh.ply"), m.resolution)
            rundir.write_run(run_dir, mesh, read_colmap(capture / "sparse"), train_light, m, kind="known",
                             info={"visibility": "shared"})
        else:
            base = base_overrides(info, materials.resolution, args.image_scale)
            if name.startswith("known"):
                base.append(f"light.fixed={hdri / (info['train_map'] + '.hdr')}")
            summary = train(capture, run_dir, cfg.load(TrainConfig, None, base + overrides), force=True)
            train_s = summary["time_s"]
        row = {"capture": capture.name, "row": name, "overrides": overrides, "train_s": train_s,
               **_score(run_dir, truth, maps),
               "train_view_psnr": _train_psnr(run_dir, capture, args.image_scale, args.train_views),
               "wall_s": time.perf_counter() - t0, "load": [round(x, 2) for x in os.getloadavg()],
               "cpu": machine()["cpu"]}
        row["capture_info"] = {k: info.get(k) for k in ("mesh", "train_map", "test_maps", "spp", "test_spp", "views", "size")}
        mine.append(row)
        print(json.dumps(row), flush=True)
    # read again just before writing: another capture's run may have written meanwhile
    results = json.loads(path.read_text()) if path.is_file() else {"rows": []}
    for r in results["rows"]:  # rows from before the machine was kept per row: the file's machine
        r.setdefault("cpu", results.get("machine", {}).get("cpu"))
    done = {(r["capture"], r["row"]) for r in mine}
    results["rows"] = [r for r in results["rows"] if (r["capture"], r["row"]) not in done] + mine
    results["machine"] = machine()
    path.write_text(json.dumps(results, indent=1) + "\n")
    write_report(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
