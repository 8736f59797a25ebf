// relight viewer: the exported relighter (relighter.onnx) run by onnxruntime-web's WebAssembly
// backend. Inputs: env [He, We, 3] float32 linear lat-long (a bundled map of maps/maps.json)
// and rotation [3, 3] (row-major; the graph lights with L'(w) = L(R^T w)); output rgba
// [V, H, W, 4] linear, alpha = coverage. Drag rotates the light: R = Ry(yaw) * Rx(pitch).
// Tone mapping as relight.export.envio.tonemap: rgb * exposure + background * (1 - alpha),
// clipped to [0, 1], sRGB-encoded, rounded to 8 bits.
"use strict";

(() => {
  const BACKGROUND = 0.02;          // linear grey behind the object
  const DEG_PER_PIXEL = 0.5;        // drag sensitivity
  const STATS_FRAMES = 30;          // frame-time median window
  const LUMA = [0.2126, 0.7152, 0.0722];
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);

  const state = {
    meta: null, maps: [], session: null, map: 0, view: 0, yaw: 0, pitch: 0,
    stops: null, exposure: 1, autoExposure: [], output: null, rotation: null,
    runTimes: [], frameTimes: [], frames: 0, threads: 1, error: null,
  };

  // 8-bit sRGB thresholds: level k is the largest k with linear >= THRESHOLDS[k - 1]
  const THRESHOLDS = new Float64Array(255);
  for (let k = 0; k < 255; k++) {
    const s = (k + 0.5) / 255;
    THRESHOLDS[k] = s <= 0.04045 ? s / 12.92 : Math.pow((s + 0.055) / 1.055, 2.4);
  }
  function encode(x) {  // linear in [0, 1] -> round(255 * srgb(x)), by binary search
    let lo = 0, hi = 255;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (x >= THRESHOLDS[mid]) lo = mid + 1; else hi = mid;
    }
    return lo;
  }

  function rotationMatrix(yawDeg, pitchDeg) {  // Ry(yaw) * Rx(pitch), row-major float32
    const a = yawDeg * Math.PI / 180, b = pitchDeg * Math.PI / 180;
    const ca = Math.cos(a), sa = Math.sin(a), cb = Math.cos(b), sb = Math.sin(b);
    return new Float32Array([ca, sa * sb, sa * cb, 0, cb, -sb, -sa, ca * sb, ca * cb]);
  }

  function median(values) {
    if (!values.length) return NaN;
    const s = Float64Array.from(values).sort();
    const m = s.length >> 1;
    return s.length % 2 ? s[m] : 0.5 * (s[m - 1] + s[m]);
  }

  function viewSlice() {
    const [, h, w] = state.meta.outputs[0].shape;
    const n = h * w * 4;
    return state.output.subarray(state.view * n, (state.view + 1) * n);
  }

  function autoExposure(rgba) {  // the 99th luminance percentile of the covered pixels -> 0.9
    const lum = [];
    for (let i = 0; i < rgba.length; i += 4) {
      if (rgba[i + 3] > 0) lum.push(LUMA[0] * rgba[i] + LUMA[1] * rgba[i + 1] + LUMA[2] * rgba[i + 2]);
    }
    if (!lum.length) return 1;
    const s = Float64Array.from(lum).sort();
    const pos = 0.99 * (s.length - 1), lo = Math.floor(pos), f = pos - lo;
    const p99 = s[lo] + f * ((s[Math.min(lo + 1, s.length - 1)]) - s[lo]);
    return p99 > 0 ? 0.9 / p99 : 1;
  }

  function draw() {
    const [, h, w] = state.meta.outputs[0].shape;
    const canvas = $("image");
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w; canvas.height = h;
      const scale = Math.max(1, Math.floor(Math.min(720 / w, 720 / h)));
      canvas.style.width = `${w * scale}px`; canvas.style.height = `${h * scale}px`;
    }
    const ctx = canvas.getContext("2d", { willReadFrequently: true });
    const image = ctx.createImageData(w, h);
    const px = image.data, rgba = viewSlice(), e = state.exposure, bg = BACKGROUND;
    for (let i = 0; i < rgba.length; i += 4) {
      const back = bg * (1 - rgba[i + 3]);
      for (let c = 0; c < 3; c++) {
        const v = rgba[i + c] * e + back;
        px[i + c] = encode(v > 1 ? 1 : v < 0 ? 0 : v);
      }
      px[i + 3] = 255;
    }
    ctx.putImageData(image, 0, 0);
  }

  function drawEnvmap() {
    const { data, shape } = state.maps[state.map];
    const [he, we] = shape;
    const canvas = $("envmap");
    canvas.width = we; canvas.height = he;
    const ctx = canvas.getContext("2d");
    const image = ctx.createImageData(we, he);
    let mean = 0;
    for (let i = 0; i < he * we; i++) mean += LUMA[0] * data[3 * i] + LUMA[1] * data[3 * i + 1] + LUMA[2] * data[3 * i + 2];
    const e = 0.4 * he * we / Math.max(mean, 1e-30);
    for (let i = 0; i < he * we; i++) {
      for (let c = 0; c < 3; c++) image.data[4 * i + c] = encode(Math.min(1, Math.max(0, data[3 * i + c] * e)));
      image.data[4 * i + 3] = 255;
    }
    ctx.putImageData(image, 0, 0);
  }

  function showStats() {
    const run = median(state.runTimes), frame = median(state.frameTimes);
    const shape = state.meta.outputs[0].shape;
    $("stats").textContent =
      `${shape[2]}×${shape[1]} px, view ${state.view + 1}/${shape[0]}\n` +
      `session.run  ${run.toFixed(1)} ms\n` +
      `frame        ${frame.toFixed(1)} ms (${(1000 / frame).toFixed(1)} frames/s)\n` +
      `median of the last ${Math.min(state.frameTimes.length, STATS_FRAMES)}; ${state.threads} thread${state.threads > 1 ? "s" : ""}\n` +
      `light yaw ${state.yaw.toFixed(0)}°, pitch ${state.pitch.toFixed(0)}°`;
  }

  // One frame: run the graph for the current map and rotation, tone-map, draw.
  async function renderFrame() {
    const t0 = performance.now();
    const { data, shape } = state.maps[state.map];
    state.rotation = rotationMatrix(state.yaw, state.pitch);
    const feeds = {
      env: new ort.Tensor("float32", data, [shape[0], shape[1], 3]),
      rotation: new ort.Tensor("float32", state.rotation, [3, 3]),
    };
    const result = await state.session.run(feeds);
    const t1 = performance.now();
    state.output = result.rgba.data;
    if (state.autoExposure[state.map] === undefined) state.autoExposure[state.map] = autoExposure(viewSlice());
    state.exposure = state.stops === null ? state.autoExposure[state.map] : Math.pow(2, state.stops);
    $("exposure-value").textContent = state.stops === null ? `auto (×${state.exposure.toPrecision(3)})` : `${state.stops} stops`;
    draw();
    const t2 = performance.now();
    for (const [list, value] of [[state.runTimes, t1 - t0], [state.frameTimes, t2 - t0]]) {
      list.push(value);
      if (list.length > STATS_FRAMES) list.shift();
    }
    state.frames++;
    showStats();
    return { runMs: t1 - t0, frameMs: t2 - t0 };
  }

  let dirty = false, busy = false;
  async function requestFrame() {
    dirty = true;
    if (busy) return;
    busy = true;
    try {
      while (dirty) { dirty = false; await renderFrame(); }
    } catch (error) {
      fail(error);
    } finally {
      busy = false;
    }
  }

  function fail(error) {
    state.error = String(error && error.message || error);
    $("status").textContent = `error: ${state.error}`;
    $("status").className = "error";
  }

  function bindControls() {
    const canvas = $("image");
    let last = null;
    canvas.addEventListener("pointerdown", (ev) => {
      last = [ev.clientX, ev.clientY];
      canvas.setPointerCapture(ev.pointerId);
      canvas.classList.add("dragging");
    });
    canvas.addEventListener("pointermove", (ev) => {
      if (!last) return;
      state.yaw = ((state.yaw + (ev.clientX - last[0]) * DEG_PER_PIXEL) % 360 + 540) % 360 - 180;
      state.pitch = Math.max(-90, Math.min(90, state.pitch + (ev.clientY - last[1]) * DEG_PER_PIXEL));
      last = [ev.clientX, ev.clientY];
      requestFrame();
    });
    const stop = () => { last = null; canvas.classList.remove("dragging"); };
    canvas.addEventListener("pointerup", stop);
    canvas.addEventListener("pointercancel", stop);
    $("map").addEventListener("change", (ev) => { state.map = +ev.target.value; drawEnvmap(); requestFrame(); });
    $("view").addEventListener("change", (ev) => { state.view = +ev.target.value; requestFrame(); });
    $("exposure").addEventListener("input", (ev) => { state.stops = +ev.target.value; requestFrame(); });
    $("reset").addEventListener("click", () => { state.yaw = 0; state.pitch = 0; requestFrame(); });
  }

  async function fetchOk(url) {
    const response = await fetch(url);
    if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
    return response;
  }

  async function start() {
    state.meta = await (await fetchOk("relighter.json")).json();
    const manifest = await (await fetchOk("maps/maps.json")).json();
    const [he, we] = state.meta.env_size;
    for (const entry of manifest.maps) {
      const data = new Float32Array(await (await fetchOk(entry.file)).arrayBuffer());
      if (data.length !== he * we * 3) throw new Error(`${entry.file}: ${data.length} floats, expected ${he}×${we}×3`);
      state.maps.push({ name: entry.name, data, shape: [he, we] });
    }
    if (!state.maps.length) throw new Error("maps/maps.json lists no maps");
    for (const [k, m] of state.maps.entries()) $("map").add(new Option(m.name, k));
    for (const [k, c] of state.meta.cameras.entries()) $("view").add(new Option(c.name, k));
    const isolated = self.crossOriginIsolated === true;
    state.threads = +(params.get("threads") || (isolated ? Math.min(4, navigator.hardwareConcurrency || 1) : 1));
    ort.env.wasm.numThreads = state.threads;
    ort.env.wasm.wasmPaths = new URL("ort/", location.href).href;
    $("status").textContent = "loading the model…";
    state.session = await ort.InferenceSession.create("relighter.onnx", {
      executionProviders: ["wasm"], graphOptimizationLevel: "all",
    });
    bindControls();
    drawEnvmap();
    await renderFrame();
    $("status").textContent = `${state.meta.model}: ${state.meta.basis.lobes} lobes, env ${he}×${we}` +
      (state.meta.compression && state.meta.compression.rank ?
        (state.meta.compression.clusters ? `, ${state.meta.compression.clusters} clusters of rank ` : ", rank ") +
        state.meta.compression.rank : "");
  }

  function b64(typed) {  // bytes of a typed array as base64
    const bytes = new Uint8Array(typed.buffer, typed.byteOffset, typed.byteLength);
    let text = "";
    for (let i = 0; i < bytes.length; i += 0x8000) text += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
    return btoa(text);
  }

  const ready = start().catch((error) => { fail(error); throw error; });

  // For tests and benchmarks: render a pose, read back what was computed and drawn.
  window.relightViewer = {
    ready,
    state,
    async render({ yaw = 0, pitch = 0, map = 0, view = 0, stops = null } = {}) {
      await ready;
      Object.assign(state, { yaw, pitch, map, view, stops });
      $("map").value = String(map); $("view").value = String(view);
      drawEnvmap();
      const times = await renderFrame();
      const canvas = $("image");
      const pixels = canvas.getContext("2d", { willReadFrequently: true }).getImageData(0, 0, canvas.width, canvas.height).data;
      return {
        ...times, rotation: Array.from(state.rotation), exposure: state.exposure, background: BACKGROUND,
        width: canvas.width, height: canvas.height, linear: b64(viewSlice()), pixels: b64(pixels),
      };
    },
    async benchmark({ frames = 50, warmup = 5, map = 0 } = {}) {  // the light turning 2° a frame
      await ready;
      state.map = map;
      const run = [], frame = [];
      for (let k = 0; k < warmup + frames; k++) {
        state.yaw = (k * 2) % 360 - 180;
        const t = await renderFrame();
        if (k >= warmup) { run.push(t.runMs); frame.push(t.frameMs); }
      }
      return { frames, warmup, threads: state.threads, runMs: median(run), frameMs: median(frame),
               userAgent: navigator.userAgent, crossOriginIsolated: self.crossOriginIsolated === true };
    },
  };
})();
