"""Inverse rendering: recover an SRBF light and per-texel materials from a capture.

- `rundir`     the run directory contract (what `train` writes; `relight`, `export`, `footage` read)
- `synthetic`  procedural objects with known materials (tests, demo, benchmark captures)
"""
