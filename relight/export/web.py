"""`relight export --web`: a static viewer of the exported relighter, written into the export
folder beside `relighter.onnx` and `relighter.json`.

    DIR/index.html, DIR/viewer.js           the page (this package's `web/` folder)
    DIR/ort/                                onnxruntime-web's WebAssembly build, copied from
                                            the npm install of the project's `web/` folder
    DIR/maps/maps.json, DIR/maps/*.f32      the bundled lighting: lat-long maps at the graph's
                                            He × We, raw little-endian float32 [He, We, 3]

onnxruntime-web is never fetched at run time: `make web` (`npm ci` in the repository's
`web/` folder, version pinned by its package-lock.json) installs it once, and the exporter
copies `ort.wasm.min.js`, `ort-wasm-simd-threaded.{mjs,wasm}` and the licence from
`web/node_modules/onnxruntime-web/dist` (or from the folder `$RELIGHT_ORT_WEB` names). The
viewer runs the WebAssembly execution provider (the WebGPU one lacks operators this graph
family has used, such as ScatterElements, and is not in the copied build), one thread unless
the page is cross-origin isolated or `?threads=N` says otherwise.

The page (`web/viewer.js`): drag on the image to rotate the light (the graph's `rotation`
input, R = R_y(yaw) · R_x(pitch), row-major), choose a bundled map and the view, set the
exposure (auto: the first frame's 99th luminance percentile over the covered pixels maps to
0.9, as `relight play`), and read the measured frame time (median of the last frames:
`session.run` alone and with tone mapping and drawing). Tone mapping is `envio.tonemap`'s
(linear × exposure over a grey background by alpha, clipped, sRGB, 8 bits). The page exposes
`window.relightViewer` (render a given pose, read back the linear output and the canvas,
time a run of frames) for tests and benchmarks.

Serve DIR over HTTP (the page fetches the model and WebAssembly), e.g.
`python3 -m http.server -d DIR -b 127.0.0.1 8000`, then open http://127.0.0.1:8000/.

No torch here (numpy only).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from relight.errors import UserError

ORT_FILES = ("ort.wasm.min.js", "ort-wasm-simd-threaded.mjs", "ort-wasm-simd-threaded.wasm")
ASSETS = ("index.html", "viewer.js")
ORT_ENV = "RELIGHT_ORT_WEB"


def ort_dist() -> Path:
    """The onnxruntime-web `dist` folder to copy from: `$RELIGHT_ORT_WEB`, else the repository's
    `web/node_modules/onnxruntime-web/dist`. UserError when it lacks the WebAssembly build."""
    given = os.environ.get(ORT_ENV)
    folder = Path(given) if given else Path(__file__).resolve().parents[2] / "web/node_modules/onnxruntime-web/dist"
    missing = [name for name in ORT_FILES if not (folder / name).is_file()]
    if missing:
        where = f"${ORT_ENV}={given}" if given else str(folder)
        raise UserError(f"--web: onnxruntime-web not installed ({where} lacks {', '.join(missing)}); "
                        f"run `make web` (npm ci in the repository's web/ folder) or set {ORT_ENV} to its dist folder")
    return folder


def ort_version(dist: Path) -> str | None:
    meta = dist.parent / "package.json"
    try:
        return json.loads(meta.read_text()).get("version")
    except (OSError, ValueError):
        return None


def procedural_maps(he: int, we: int) -> list[tuple[str, np.ndarray]]:
    """Bundled lights made here, `[he, we, 3]` float32 linear, drawn at 4× and box-filtered
    (`envio.resize`): "sunny sky" (the renderer's demo sky is the exporter's probe; this one
    is a warm sun 30° up over a blue gradient and a dim ground), "sunset" (a low orange sun,
    purple sky) and "studio" (two soft boxes, a dim grey room)."""
    from relight.export import envio

    s = 4
    d = envio.directions(he * s, we * s)
    up = d[..., 1:2]

    def sun(elevation_deg: float, azimuth_deg: float, width_deg: float) -> np.ndarray:
        el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
        axis = np.array([np.cos(el) * np.sin(az), np.sin(el), -np.cos(el) * np.cos(az)])
        cos = d @ axis
        return np.exp((cos - 1.0) / (1.0 - np.cos(np.radians(width_deg))))[..., None]

    sky = np.where(up > 0, np.array([0.35, 0.55, 1.0]) * (0.4 + 0.6 * (1 - up)), np.array([0.12, 0.1, 0.08]))
    sunny = sky + 3000.0 * sun(30.0, 40.0, 1.0) * np.array([1.0, 0.92, 0.8])
    dusk = np.where(up > 0, np.array([0.5, 0.25, 0.45]) * (0.2 + 0.8 * (1 - up) ** 3), np.array([0.03, 0.02, 0.02]))
    sunset = dusk + 800.0 * sun(4.0, -60.0, 1.5) * np.array([1.0, 0.45, 0.15])
    room = np.full(d.shape, 0.05)
    box_a = 40.0 * sun(35.0, -45.0, 12.0) ** 4 * np.array([1.0, 0.97, 0.92])
    box_b = 15.0 * sun(10.0, 120.0, 18.0) ** 4 * np.array([0.85, 0.9, 1.0])
    studio = room + box_a + box_b
    return [(name, envio.resize(image.astype(np.float32), he, we))
            for name, image in (("sunny sky", sunny), ("sunset", sunset), ("studio", studio))]


def _copy(src: Path, dst: Path) -> None:
    from relight.files import atomic_output

    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)


def write_viewer(out: str | Path, maps: list[tuple[str, np.ndarray]], dist: Path | None = None) -> dict:
    """Write the viewer into `out` (which holds relighter.onnx / relighter.json): the page, the
    onnxruntime-web files and `maps` (name, `[He, We, 3]` linear float32 at the graph's size).
    Returns {"files", "maps", "onnxruntime_web"} (paths relative to `out`)."""
    from relight.files import atomic_output, atomic_write_text

    dist = dist or ort_dist()
    out = Path(out)
    here = Path(__file__).resolve().parent / "web"
    files = []
    for name in ASSETS:
        _copy(here / name, out / name)
        files.append(name)
    for name in ORT_FILES:
        _copy(dist / name, out / "ort" / name)
        files.append(f"ort/{name}")
    licence = dist.parent / "LICENSE"
    if licence.is_file():
        _copy(licence, out / "ort" / "LICENSE")
        files.append("ort/LICENSE")
    entries, used = [], set()
    for k, (name, image) in enumerate(maps):
        image = np.ascontiguousarray(image, "<f4")
        if image.ndim != 3 or image.shape[2] != 3 or not np.isfinite(image).all():
            raise UserError(f"--web: map {name!r} is not a finite [He, We, 3] image")
        stem = "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_") or "map"
        stem = f"{k:02d}_{stem}"
        while stem in used:
            stem += "_"
        used.add(stem)
        with atomic_output(out / "maps" / f"{stem}.f32") as tmp:
            image.tofile(tmp)
        entries.append({"name": name, "file": f"maps/{stem}.f32", "shape": list(image.shape),
                        "dtype": "float32 little-endian, row-major [He, We, 3]",
                        "max": float(image.max()), "mean": float(image.mean())})
        files.append(f"maps/{stem}.f32")
    atomic_write_text(out / "maps" / "maps.json", json.dumps({"maps": entries}, indent=2) + "\n")
    files.append("maps/maps.json")
    return {"files": files, "maps": [e["name"] for e in entries], "onnxruntime_web": ort_version(dist),
            "execution_provider": "wasm"}


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ("--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync")


class _Server:
    """A static HTTP server of one folder on 127.0.0.1 (an ephemeral port), in a thread."""

    def __init__(self, folder: str | Path):
        import functools
        import http.server
        import threading

        class Handler(http.server.SimpleHTTPRequestHandler):
            extensions_map = {".mjs": "text/javascript", ".js": "text/javascript", ".wasm": "application/wasm",
                              ".json": "application/json", ".html": "text/html"}

            def log_message(self, *args):  # quiet
                pass

        handler = functools.partial(Handler, directory=str(folder))
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


def serve(folder: str | Path) -> _Server:
    """`with serve(DIR) as server:` … `server.url` (http://127.0.0.1:PORT/)."""
    return _Server(folder)


class HeadlessViewer:
    """The viewer of an export folder in headless Chromium (Debian's /usr/bin/chromium, driven by
    Playwright; a fresh profile; served on 127.0.0.1 only). `render(**pose)` and
    `benchmark(**options)` call the page's `window.relightViewer`; `requests` lists every URL
    the page asked for. For tests and `relight bench export --web`."""

    def __init__(self, folder: str | Path, executable: str = CHROMIUM, timeout_s: float = 120.0, query: str = ""):
        self.folder, self.executable, self.timeout_ms, self.query = Path(folder), executable, 1e3 * timeout_s, query
        self.requests, self.console = [], []

    def __enter__(self):
        import tempfile

        from playwright.sync_api import sync_playwright

        if not Path(self.executable).is_file():
            raise UserError(f"{self.executable}: no Chromium (apt-get install -y chromium)")
        self._server = serve(self.folder).__enter__()
        self._profile = tempfile.TemporaryDirectory(prefix="relight-chromium-")
        self._pw = sync_playwright().start()
        self.context = self._pw.chromium.launch_persistent_context(
            self._profile.name, executable_path=self.executable, headless=True, args=list(CHROMIUM_FLAGS),
            viewport={"width": 1200, "height": 800})
        self.page = self.context.new_page()
        self.page.set_default_timeout(self.timeout_ms)
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
        self.page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))
        self.page.goto(self._server.url + "index.html" + self.query)
        try:
            self.page.evaluate("() => window.relightViewer.ready.then(() => true)")
        except Exception as error:
            raise RuntimeError(f"viewer failed to start: {error}; console: {self.console}") from None
        return self

    @property
    def url(self) -> str:
        return self._server.url

    def render(self, **pose) -> dict:
        """The page's `render(pose)` with `linear` [H, W, 4] float32 and `pixels` [H, W, 4] uint8 decoded."""
        import base64

        got = self.page.evaluate("(pose) => window.relightViewer.render(pose)", pose)
        h, w = got["height"], got["width"]
        got["linear"] = np.frombuffer(base64.b64decode(got["linear"]), "<f4").reshape(h, w, 4)
        got["pixels"] = np.frombuffer(base64.b64decode(got["pixels"]), np.uint8).reshape(h, w, 4)
        got["rotation"] = np.asarray(got["rotation"], np.float32).reshape(3, 3)
        return got

    def benchmark(self, **options) -> dict:
        return self.page.evaluate("(o) => window.relightViewer.benchmark(o)", options)

    def __exit__(self, *exc):
        try:
            self.context.close()
        finally:
            self._pw.stop()
            self._server.__exit__(*exc)
            self._profile.cleanup()
