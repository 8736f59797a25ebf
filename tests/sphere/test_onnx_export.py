"""The stable SG formulas survive ONNX export: onnxruntime agrees with torch on the stiff grid.

DESIGN.md: the exporter lowers expm1/log1p/erfc to forms that lose up to 100 % in float32;
`relight.sphere.sg` avoids them, and this test checks the exported graph itself.
"""

from __future__ import annotations

import onnxruntime as ort
import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
import torch

from relight.bench.sphere import stiff_grid
from relight.sphere import sg



class _Kernels(torch.nn.Module):
    def forward(self, x1, l1, m1, x2, l2, m2, x3, l3, m3, n):
        ones = torch.ones_like(l1)
        return (
            sg.log_triple_product(x1, l1, m1, x2, l2, m2, x3, l3, m3),
            sg.log_inner_product(x1, l1, m1, x2, l2, m2),
            sg.log_integral(l1, m1),
            sg.clamped_cosine_integral(x1, l1, ones, n),
            sg.hemisphere_integral(x1, l1, ones, n),
        )


def test_exported_graph_matches_torch_on_stiff_grid(tmp_path):
    xis, lams, _ = stiff_grid(torch.float32)
    g = torch.Generator().manual_seed(0)
    log_mus = [torch.empty(len(lams[0])).uniform_(-1e3, 1e3, generator=g) for _ in range(3)]
    normals = torch.nn.functional.normalize(torch.randn(len(lams[0]), 3, generator=g), dim=-1)
    args = (*[t for tr in zip(xis, lams, log_mus) for t in tr], normals)
    path = tmp_path / "sg.onnx"
    torch.onnx.export(_Kernels(), args, str(path), dynamo=True, opset_version=18)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {i.name: a.numpy() for i, a in zip(session.get_inputs(), args)}
    exported = [torch.from_numpy(o) for o in session.run(None, feeds)]
    expected = _Kernels()(*args)
    scale = sum(m.abs() for m in log_mus)
    for k, (got, want) in enumerate(zip(exported, expected)):
        assert torch.isfinite(got).all(), k
        if k < 3:  # log results: the tolerance of the foundation issue, scaled by the magnitude
            tol = torch.clamp(2e-6 * (want.abs() + scale), min=1e-5)
        else:  # hemispherical values (≤ 2π/λ): absolute against the lobe integral, and relative
            total = sg.integral(lams[0], 1.0)
            tol = 1e-6 * total + 1e-5 * want.abs()
        assert ((got - want).abs() <= tol).all(), (k, (got - want).abs().max())
