"""The trained relighter in apps: `relight export` writes an ONNX graph that maps a lat-long
environment map and a rotation to the relit views of a run; `relight play` runs it with
onnxruntime alone (no torch) and writes video or frames.

Modules:
- `transfer` (torch): the lobe basis, the map → lobe projection operator, the per-view packed
  transfer with the run's materials baked in, and the torch relight the graph is checked against.
- `graph` (numpy + onnx, no torch): the ONNX graph built node by node from those arrays.
- `onnx_export` (torch): the export pipeline, compression (`--rank`, `--fp16`) and its
  measured errors, `relighter.json`.
- `envio` (no torch): HDR map reading (OpenEXR / OpenCV), resizing to the graph's size,
  tone mapping.
- `player` (no torch): onnxruntime sessions, frames, H.264 through PyAV.
- `cli` (`relight export`) and `play_cli` (`relight play`, torch-free).

This package's `__init__` imports nothing, so `relight play` never pulls in torch.
"""
