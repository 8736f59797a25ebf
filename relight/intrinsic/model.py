"""The image model: a multi-scale height field, its normals, and SG shading.

Frame: the camera is orthographic and looks along −z; x right, y up, z towards the viewer
(so the world's +Y is up, DESIGN.md, and a light.json written in this frame is a world light
for a level camera looking along −Z). Images are `[H, W]` grids with rows going down: a pixel
(row i, column j) sits at x = j, y = −i, in pixel units of the working resolution.

Shape: a height `h(x, y)` towards the viewer, the sum of a pyramid of grids `P_ℓ` of size
`⌈H/2^ℓ⌉ × ⌈W/2^ℓ⌉` upsampled bilinearly to `H × W`. Each pyramid level is one block of
unknowns, so a gradient step moves coarse and fine structure alike (the conditioning SIRFS
gets from its multi-scale parameterisation), and a coarse-to-fine schedule can free the
levels one at a time. Normals `n ∝ (−∂h/∂x, −∂h/∂y, 1) = (−h_col, h_row, 1)` with central
differences (one-sided at the grid's edge).

Shading: `S_c(n) = Σ_k μ_kc ∫ G_k(ω) max(0, n·ω) dω` for SG lobes `(ξ_k, λ_k, μ_k)`, the
clamped-cosine integral of `relight.sphere.sg` (≤ 0.3 % off the exact integral).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from relight.sphere import sg
from relight.sphere.directions import normalize


def pyramid_shapes(h: int, w: int, levels: int) -> list[tuple[int, int]]:
    """Grid sizes of the pyramid levels 0 (full) .. levels−1 (coarsest), at least 1 × 1."""
    return [(max(1, -(-h // 2**ell)), max(1, -(-w // 2**ell))) for ell in range(levels)]


def height_from_pyramid(
    pyramid: list[Float[Tensor, "Hl Wl"]], size: tuple[int, int]
) -> Float[Tensor, "H W"]:
    """`h = Σ_ℓ upsample(P_ℓ)`, bilinear with aligned corners (the grids span the image)."""
    h = pyramid[0]
    for level in pyramid[1:]:
        if level.shape == size:
            h = h + level
        else:
            h = h + F.interpolate(level[None, None], size=size, mode="bilinear", align_corners=True)[0, 0]
    return h


def height_gradient(h: Float[Tensor, "H W"]) -> tuple[Float[Tensor, "H W"], Float[Tensor, "H W"]]:
    """(∂h/∂col, ∂h/∂row): central differences inside, one-sided at the edges (`torch.gradient`)."""
    if h.shape[0] < 2 or h.shape[1] < 2:
        raise ValueError(f"a height field needs at least 2 × 2 pixels, got {tuple(h.shape)}")
    d_row, d_col = torch.gradient(h)
    return d_col, d_row


def normals(h: Float[Tensor, "H W"]) -> Float[Tensor, "H W 3"]:
    """Unit normals `(−h_col, h_row, 1)/‖·‖` of a height field (module notes for the frame)."""
    d_col, d_row = height_gradient(h)
    return normalize(torch.stack([-d_col, d_row, torch.ones_like(h)], dim=-1))


def mean_curvature(n: Float[Tensor, "H W 3"]) -> Float[Tensor, "H W"]:
    """Mean curvature `H = ½ div(n_x, n_y)` in the image plane: 1/r on a sphere of radius r
    seen from outside (a bump towards the viewer), 0 on any plane.

    On a height field `n_x = −h_x/√(1 + |∇h|²)` and `n_y = −h_y/√(…)`, so this is
    `−½ div(∇h/√(1 + |∇h|²))`; rows go down, hence `∂/∂y = −∂/∂row`.
    """
    _, dnx_col = torch.gradient(n[..., 0])
    dny_row, _ = torch.gradient(n[..., 1])
    return 0.5 * (dnx_col - dny_row)


def shading_basis(
    n: Float[Tensor, "*P 3"], axes: Float[Tensor, "K 3"], sharpness: Float[Tensor, "K"]
) -> Float[Tensor, "*P K"]:
    """`B_k(n) = ∫ exp(λ_k(ω·ξ_k − 1)) max(0, n·ω) dω`: the shading of each unit lobe.

    Computed in the dtype of `n` (float32 in the optimiser), gradients finite for all normals.
    """
    one = torch.ones((), dtype=n.dtype, device=n.device)
    return sg.clamped_cosine_integral(axes.to(n), sharpness.to(n), one, n[..., None, :])


class ShadingTable:
    """`shading_basis` for fixed lobes, tabulated in `c = n·ξ_k` and interpolated linearly.

    For a fixed sharpness `B_k(n)` depends on `n` only through `c`, so a table of
    `sg.clamped_cosine_integral` over `nodes` cosines replaces its per-pixel erf/exp chain
    (measured 0.19 s → 1 ms for 6000 normals × 12 lobes on one loaded CPU core); tests bound
    the interpolation error (< 1e-6 of the largest value) against the direct form.
    """

    def __init__(self, axes: Float[Tensor, "K 3"], sharpness: Float[Tensor, "K"], nodes: int = 2049):
        self.axes = normalize(axes.to(torch.float64))
        c = torch.linspace(-1.0, 1.0, nodes, dtype=torch.float64)
        pole = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        normal = torch.stack([torch.sqrt((1.0 - c * c).clamp_min(0.0)), torch.zeros_like(c), c], -1)
        one = torch.ones((), dtype=torch.float64)
        # values[k, i] = B_k at cosine c_i: the lobe at the pole, the normal at angle acos(c_i).
        self.values = sg.clamped_cosine_integral(pole, sharpness.to(torch.float64)[:, None], one, normal)
        self.nodes = nodes

    def to(self, like: Tensor) -> ShadingTable:
        self.axes, self.values = self.axes.to(like), self.values.to(like)
        return self

    def __call__(self, n: Float[Tensor, "*P 3"]) -> Float[Tensor, "*P K"]:
        c = (n @ self.axes.T).clamp(-1.0, 1.0)
        x = (c + 1.0) * (0.5 * (self.nodes - 1))
        # NaN normals (a line search may probe them) must not become invalid indices.
        i = x.detach().nan_to_num(0.0).floor().clamp(0, self.nodes - 2).long()
        t = x - i.to(x.dtype)
        # One flat gather per end point (index_select is the fast gather on CPU).
        j = (i + self.nodes * torch.arange(self.values.shape[0], device=n.device)).reshape(-1)
        flat = self.values.reshape(-1)
        lo = flat.index_select(0, j).reshape(t.shape)
        hi = flat.index_select(0, j + 1).reshape(t.shape)
        return lo + t * (hi - lo)


def shade(basis: Float[Tensor, "*P K"], amplitudes: Float[Tensor, "K C"]) -> Float[Tensor, "*P C"]:
    """Diffuse shading `S(n) = (1/π) Σ_k μ_k B_k(n)`: the radiance of a white Lambertian
    surface, so that an image is reflectance × shading (`basis` from `shading_basis` or a
    `ShadingTable`)."""
    return basis @ amplitudes.to(basis) / math.pi
