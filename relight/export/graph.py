"""The relighter's ONNX graph, built node by node from numpy arrays (no torch, no exporter).

    env [He, We, 3] float32, rotation [3, 3] float32  ──►  rgba [V, H, W, 4] float32

1. Rotation by resampling the map: each pixel centre ω of the He × We grid reads the input
   at Rᵀω, bilinearly with the pixel-centre convention, wrapping in u and held constant
   within half a row of the poles — exactly `relight.lighting.envmap.rotate` (L'(ω) = L(Rᵀω)).
   Directions → (u, v) use `atan2` written as 2·atan of the half-angle tangent on the branch
   without cancellation (ONNX has no Atan2; the exporter's lowering differs from torch at
   the poles), and v = atan2(√(x² + z²), y)/π rather than acos(y)/π, which loses 3e-4 rad
   near the poles in float32. Rotating the lobes instead would change the transfer, which is
   non-linear in the lobe axes; resampling keeps every later step one fixed matrix.
2. Lobe amplitudes μ = P · map (`transfer.projection_operator`), `[J, 3]`.
3. Per view: rgb = T_c μ_c with the packed transfer `[3, N_v, J]`, or, compressed to rank R,
   U_v (W_v · map) with `U_v [3, N_v, R]` and `W_v = V_vᵀ P` `[R, He·We]` folded at export,
   or, clustered (CPCA), per cluster k of pixels U_k (V_kᵀ μ) with `U_k [3, n_k, r]` and
   `V_k [J, r]` (the pixels of a view stored cluster by cluster; placement as below).
4. The covered pixels are placed by a Gather from [0; rgb] (index 0 = background), and the
   coverage alpha is a constant: Gather rather than ScatterND, which onnxruntime-web's WebGPU
   backend lacks.

Only Gather, MatMul, Transpose, Unsqueeze, Reshape, Concat, Slice, Cast, Where, Atan, Sqrt, Floor,
Clip, Min, Mul, Add, Sub, Div, Less, Greater, GreaterOrEqual, Neg: no exp/log/erf, so the
export-lowering issues of DESIGN.md's numerics notes do not arise. float16 weights (`fp16`)
are stored as float16 and cast to float32 in the graph; arithmetic is float32 throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

OPSET = 18
INPUT_ENV, INPUT_ROTATION, OUTPUT = "env", "rotation", "rgba"


@dataclass
class ViewWeights:
    """One view's arrays: `pixels [N]` (row-major into H × W), and either the packed transfer
    `transfer [3, N, J]`, the factors `left [3, N, R]`, `right [R, He·We]`, or clustered
    factors `clusters`: per cluster (`left [3, n_k, r]`, `basis_t [r, J]`) for consecutive
    runs of `pixels` (Σ n_k = N; needs the spec's projection)."""

    pixels: np.ndarray
    transfer: np.ndarray | None = None
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    clusters: list[tuple[np.ndarray, np.ndarray]] | None = None


@dataclass
class GraphSpec:
    he: int
    we: int
    height: int
    width: int
    projection: np.ndarray | None  # [J, He·We] (None when every view is factored)
    views: list[ViewWeights]
    fp16: bool = False
    doc: str = ""
    metadata: dict = field(default_factory=dict)


class _Builder:
    def __init__(self):
        import onnx

        self.onnx = onnx
        self.nodes, self.inits, self.count = [], [], 0

    def const(self, array: np.ndarray, name: str | None = None, fp16: bool = False) -> str:
        from onnx import numpy_helper

        name = name or self.fresh("c")
        array = np.require(array, requirements="C")  # (ascontiguousarray makes 0-d arrays 1-d)
        if fp16 and array.dtype == np.float32:
            self.inits.append(numpy_helper.from_array(array.astype(np.float16), name + "_fp16"))
            return self.op("Cast", name + "_fp16", to=self.onnx.TensorProto.FLOAT)
        self.inits.append(numpy_helper.from_array(array, name))
        return name

    def scalar(self, value: float) -> str:
        return self.const(np.array(value, np.float32))

    def fresh(self, prefix: str) -> str:
        self.count += 1
        return f"{prefix}{self.count}"

    def op(self, kind: str, *inputs: str, **attrs) -> str:
        out = self.fresh(kind.lower())
        self.nodes.append(self.onnx.helper.make_node(kind, list(inputs), [out], **attrs))
        return out

    def atan2(self, a: str, b: str) -> str:
        """atan2(a, b) in (−π, π]: 2·atan(a/(r + b)) for b > 0, 2·atan((r − b)/a) otherwise
        (both without cancellation); 0 where a = b = 0."""
        zero = self.scalar(0.0)
        r = self.op("Sqrt", self.op("Add", self.op("Mul", a, a), self.op("Mul", b, b)))
        t = self.op("Where", self.op("Greater", b, zero), self.op("Div", a, self.op("Add", r, b)),
                    self.op("Div", self.op("Sub", r, b), a))
        angle = self.op("Mul", self.scalar(2.0), self.op("Atan", t))
        return self.op("Where", self.op("Greater", r, zero), angle, zero)


def build(spec: GraphSpec):
    """The `onnx.ModelProto` of the module notes for `spec` (checked with `onnx.checker`)."""
    import onnx
    from onnx import TensorProto, helper

    from relight.export.envio import directions

    g = _Builder()
    he, we = spec.he, spec.we
    dirs = g.const(directions(he, we).reshape(-1, 3).astype(np.float32), "env_directions")
    src = g.op("MatMul", dirs, INPUT_ROTATION)  # rows ωᵀR = (Rᵀω)ᵀ

    def column(k: int) -> str:
        return g.op("Gather", src, g.const(np.array(k, np.int64)), axis=1)

    x, y, z = column(0), column(1), column(2)
    two_pi, pi = g.scalar(2.0 * math.pi), g.scalar(math.pi)
    u = g.op("Div", g.atan2(x, g.op("Neg", z)), two_pi)
    u = g.op("Sub", u, g.op("Floor", u))
    rho = g.op("Sqrt", g.op("Add", g.op("Mul", x, x), g.op("Mul", z, z)))
    v = g.op("Div", g.atan2(rho, y), pi)
    half = g.scalar(0.5)
    xp = g.op("Sub", g.op("Mul", u, g.scalar(float(we))), half)
    yp = g.op("Clip", g.op("Sub", g.op("Mul", v, g.scalar(float(he))), half), g.scalar(0.0), g.scalar(float(he - 1)))
    x0 = g.op("Floor", xp)
    fx = g.op("Sub", xp, x0)
    j0 = g.op("Where", g.op("Less", x0, g.scalar(0.0)), g.op("Add", x0, g.scalar(float(we))), x0)
    x1 = g.op("Add", j0, g.scalar(1.0))
    j1 = g.op("Where", g.op("GreaterOrEqual", x1, g.scalar(float(we))), g.op("Sub", x1, g.scalar(float(we))), x1)
    y0 = g.op("Min", g.op("Floor", yp), g.scalar(float(max(he - 2, 0))))
    fy = g.op("Sub", yp, y0)
    y1 = g.op("Min", g.op("Add", y0, g.scalar(1.0)), g.scalar(float(he - 1)))
    flat = g.op("Reshape", INPUT_ENV, g.const(np.array([he * we, 3], np.int64)))
    W = g.scalar(float(we))

    def at(i: str, j: str) -> str:
        index = g.op("Cast", g.op("Add", g.op("Mul", i, W), j), to=TensorProto.INT64)
        return g.op("Gather", flat, index, axis=0)

    axis1 = g.const(np.array([1], np.int64))
    fx1, fy1 = g.op("Unsqueeze", fx, axis1), g.op("Unsqueeze", fy, axis1)
    def lerp(a: str, b: str, f: str) -> str:
        return g.op("Add", a, g.op("Mul", f, g.op("Sub", b, a)))

    top = lerp(at(y0, j0), at(y0, j1), fx1)
    bottom = lerp(at(y1, j0), at(y1, j1), fx1)
    env_rot = lerp(top, bottom, fy1)  # [He·We, 3]

    axis2 = g.const(np.array([2], np.int64))
    mu_t = None
    if spec.projection is not None:
        mu = g.op("MatMul", g.const(spec.projection.astype(np.float32), "projection"), env_rot)  # [J, 3]
        mu_t = g.op("Unsqueeze", g.op("Transpose", mu, perm=[1, 0]), axis2)  # [3, J, 1]
    parts = []
    for k, view in enumerate(spec.views):
        if view.transfer is not None:
            t = g.const(view.transfer.astype(np.float32), f"transfer_{k}", spec.fp16)
            parts.append(g.op("MatMul", t, mu_t))  # [3, N, 1]
        elif view.clusters is not None:
            # one basis per cluster: y = V_kᵀ μ for all clusters in one MatMul, then per cluster
            # [3, n_k, r] @ [3, r, 1]
            ranks = [b.shape[0] for _, b in view.clusters]
            stacked = np.concatenate([b for _, b in view.clusters]).astype(np.float32)  # [Σr, J]
            y_all = g.op("Transpose", g.op("MatMul", g.const(stacked, f"cluster_bases_{k}"), mu), perm=[1, 0])
            start = 0
            for c, ((left, _), r) in enumerate(zip(view.clusters, ranks, strict=True)):
                y = g.op("Slice", y_all, g.const(np.array([start], np.int64)), g.const(np.array([start + r], np.int64)),
                         g.const(np.array([1], np.int64)))  # [3, r]
                start += r
                lc = g.const(left.astype(np.float32), f"left_{k}_{c}", spec.fp16)
                parts.append(g.op("MatMul", lc, g.op("Unsqueeze", y, axis2)))  # [3, n_k, 1]
        else:
            right = g.const(view.right.astype(np.float32), f"right_{k}")  # [R, He·We]
            y_t = g.op("Unsqueeze", g.op("Transpose", g.op("MatMul", right, env_rot), perm=[1, 0]), axis2)
            left = g.const(view.left.astype(np.float32), f"left_{k}", spec.fp16)
            parts.append(g.op("MatMul", left, y_t))
    rgb = parts[0] if len(parts) == 1 else g.op("Concat", *parts, axis=1)
    rgb = g.op("Transpose", g.op("Reshape", rgb, g.const(np.array([3, -1], np.int64))), perm=[1, 0])  # [N, 3]
    padded = g.op("Concat", g.const(np.zeros((1, 3), np.float32)), rgb, axis=0)
    index = np.zeros((len(spec.views), spec.height * spec.width), np.int32)
    alpha = np.zeros((len(spec.views), spec.height * spec.width, 1), np.float32)
    offset = 1
    for k, view in enumerate(spec.views):
        index[k, view.pixels] = np.arange(offset, offset + len(view.pixels), dtype=np.int32)
        alpha[k, view.pixels] = 1.0
        offset += len(view.pixels)
    placed = g.op("Gather", padded, g.const(index.reshape(-1), "pixel_index"), axis=0)
    rgba = g.op("Concat", placed, g.const(alpha.reshape(-1, 1), "coverage"), axis=1)
    shape = np.array([len(spec.views), spec.height, spec.width, 4], np.int64)
    g.nodes.append(helper.make_node("Reshape", [rgba, g.const(shape)], [OUTPUT]))
    graph = helper.make_graph(
        g.nodes, "relighter",
        [helper.make_tensor_value_info(INPUT_ENV, TensorProto.FLOAT, [he, we, 3]),
         helper.make_tensor_value_info(INPUT_ROTATION, TensorProto.FLOAT, [3, 3])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, [int(s) for s in shape])],
        g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="relight",
                              doc_string=spec.doc)
    model.ir_version = 9
    for key, value in spec.metadata.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=str(value)))
    return model


def save(model, path) -> dict:
    """Write `model` (one file below 2 GB, else weights in `<path>.data`), check it with
    `onnx.checker` (by path, so large models are checked too). Returns {"bytes", "external_data"}."""
    import os

    import onnx

    from relight.files import atomic_output

    size = model.ByteSize()
    external = size > 1_900_000_000
    with atomic_output(path) as tmp:
        if external:
            onnx.save_model(model, tmp, save_as_external_data=True, all_tensors_to_one_file=True,
                            location=os.path.basename(str(path)) + ".data")
        else:
            onnx.save_model(model, tmp)
    onnx.checker.check_model(str(path))
    total = os.path.getsize(path) + (os.path.getsize(str(path) + ".data") if external else 0)
    return {"bytes": total, "external_data": external}
