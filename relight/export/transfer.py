"""What the exported relighter computes, in torch: the lobe basis, the linear map → lobe
operator, the per-view packed transfer with the run's materials baked in, and the reference
relight (the renderer's own `shading.relight`) the ONNX graph is checked against.

Radiance at a covered pixel p of a view, for lobe amplitudes μ `[J, 3]` of the basis:

    rgb_c(p) = a_c(p) · (D μ_c)(p) + Σ_m w_m(p) · (S_m μ_c)(p) = (T_c μ_c)(p),
    T_c = diag(a_c) D + Σ_m diag(w_m) S_m                                   [N, J] per channel

with D the diffuse and S_m the specular transfer of basis lobe m (GGX α_m, specular 1) from
`shading.precompute` + `shading.dense`, a the texel's albedo and w_m its basis weights
(`rundir.Materials`, the texel under the pixel centre, nearest texel). Visibility (when given)
is folded into D and S_m by the precompute.

The basis is the HEALPix grid of the run's light (`fit.level_lobes`, levels 0..L−1 and the
light's `sharpness_c`): map-independent, so one transfer serves any map. The run light's
peak lobes belong to its training map and are not part of it.

The projection (`projection_operator`): by default `fit.fit`'s objective (blurred L2 plus the
spectral term on low SH degrees) without its non-negativity and energy scale, so that its
normal equations are one fixed matrix `[J, He·We]` applied to the map; "ls" is the plain
regularised least squares on the grid with cell-averaged lobes. Linear, so it may give
negative amplitudes where the map has detail finer than the finest level (a sun). Its error
against the NNLS fit is measured (`onnx_export.projection_errors`, `bench export`).

Tensors: float64 for operators and the packed transfer's construction; the precompute runs
in `dtype` (float32 by default, as `relight render`). CPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from relight.errors import UserError

SUPERSAMPLE = 4
REGULARIZATION = 1e-4


@dataclass
class LobeBasis:
    """SG lobes `axes [J, 3]` (unit, float64) and `sharpness [J]`: HEALPix `levels` with
    λ_ℓ = c / spacing_ℓ² (`fit.level_lobes`)."""

    axes: Float[Tensor, "J 3"]
    sharpness: Float[Tensor, "J"]
    levels: int
    c: float

    def __len__(self) -> int:
        return self.axes.shape[0]

    def to_dict(self) -> dict:
        return {"kind": "spherical Gaussian G(ω) = μ exp(λ(ω·ξ − 1)) on HEALPix centres (RING order per level)",
                "levels": self.levels, "sharpness_c": self.c, "lobes": len(self),
                "axes": self.axes.tolist(), "sharpness": self.sharpness.tolist()}


def lobe_basis(light=None, levels: int | None = None, c: float | None = None) -> LobeBasis:
    """The grid basis of a fitted light (`light.meta` levels and sharpness_c), or of
    `levels` / `c` when given (`c` defaults to `fit.SHARPNESS_C`)."""
    from relight.lighting import fit

    meta = {} if light is None else light.meta
    levels = int(levels if levels is not None else meta.get("levels", 3))
    c = float(c if c is not None else meta.get("sharpness_c", fit.SHARPNESS_C))
    if not 1 <= levels <= 5:
        raise UserError(f"--levels: expected 1..5 HEALPix levels, got {levels}")
    axes, lam = zip(*(fit.level_lobes(level, c) for level in range(levels)), strict=True)
    return LobeBasis(torch.cat(axes), torch.cat(lam), levels, c)


def cell_averages(basis: LobeBasis, he: int, we: int, supersample: int = SUPERSAMPLE) -> Float[Tensor, "P J"]:
    """B `[He·We, J]` float64: each unit lobe averaged over each pixel cell of an He × We
    lat-long map (solid-angle weighted, `supersample`² sub-pixels), row-major pixels."""
    from relight.lighting import envmap

    s = supersample
    dirs = envmap.directions(he * s, we * s)  # [He s, We s, 3]
    omega = envmap.solid_angles(he * s, we * s)
    axes, lam = basis.axes, basis.sharpness
    out = torch.empty(he, we, len(basis), dtype=torch.float64)
    for i in range(he):
        d = dirs[i * s : (i + 1) * s].reshape(s, we, s, 3)
        w = omega[i * s : (i + 1) * s].reshape(s, we, s)
        g = torch.exp(lam * ((d @ axes.T).clamp(max=1.0) - 1.0))  # [s, We, s, J]
        out[i] = (g * w[..., None]).sum((0, 2)) / w.sum((0, 2))[:, None]
    return out.reshape(he * we, len(basis))


def projection_operator(
    basis: LobeBasis, he: int, we: int, regularization: float = REGULARIZATION, method: str = "fit"
) -> Float[Tensor, "J P"]:
    """The map → amplitude operator `[J, He·We]` (float64) of the module notes: μ = P · map
    for a map `[He·We, 3]` of linear radiance in row-major pixel order (DESIGN's lat-long).

    method "ls": plain least squares on the grid, `(BᵀΩB + εI)⁻¹ BᵀΩ`. "fit" (default):
    `fit.fit`'s objective without its non-negativity and energy scale — the blurred L2
    (`fit.FIT_BLUR`) plus the spectral term on degrees < `fit.SPECTRAL_BANDS` — whose normal
    equations are linear in the map, `(A + εI)⁻¹ (K⊛K⊛G)ᵀΩ + (A + εI)⁻¹ β Sᵀ diag(w) Yᵀ Ω`
    with Y the real SH at the pixel centres. On a smooth map (tests) "ls" left 1.7 %
    irradiance error where NNLS leaves 0.1 %: it matches the pixels but not the low
    degrees the shading sees."""
    from relight.lighting import envmap, fit

    omega = envmap.solid_angles(he, we).reshape(-1, 1)
    eye = torch.eye(len(basis), dtype=torch.float64)
    if method == "ls":
        B = cell_averages(basis, he, we)
        BtW = (B * omega).T  # [J, P]
        A = BtW @ B
        return torch.linalg.solve(A + regularization * float(A.diagonal().mean()) * eye, BtW)
    if method != "fit":
        raise ValueError(f"projection method: expected 'fit' or 'ls', got {method!r}")
    from relight.sphere import sh

    finest = basis.c / __import__("relight.sphere.healpix", fromlist=["x"]).angular_spacing(2 ** (basis.levels - 1)) ** 2
    lam_blur = fit.FIT_BLUR * finest
    _, _, gram, projector, _ = fit._grid_lobes(basis.levels, basis.c, lam_blur, fit.SPECTRAL_WEIGHT, fit.SPECTRAL_BANDS)
    A = gram.double()
    design = torch.cat([fit._design(level, basis.c, lam_blur, he, we) for level in range(basis.levels)]).double()
    rhs = design * omega.T  # [J, P]
    Y = sh.evaluate(envmap.directions(he, we).reshape(-1, 3), fit.SPECTRAL_BANDS)  # [P, N]
    rhs = rhs + projector.double() @ (Y * omega).T
    return torch.linalg.solve(A + regularization * float(A.diagonal().mean()) * eye, rhs)


def rotate_map(env: Float[Tensor, "H W 3"], rotation: Float[Tensor, "3 3"]) -> Float[Tensor, "H W 3"]:
    """L'(ω) = L(Rᵀω), bilinear at the pixel centres (`envmap.rotate`; the graph does the same)."""
    from relight.lighting import envmap

    return envmap.rotate(env.to(torch.float64), rotation.to(torch.float64))


def rotation_y(degrees: float) -> np.ndarray:
    """The rotation by `degrees` about +Y (up), float64 `[3, 3]`."""
    a = math.radians(degrees)
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])


@dataclass
class ViewTransfer:
    """One view's shading points: `pixels [N]` (row-major index into H × W of the covered pixel
    centres), per-pixel `albedo [N, 3]` and basis `weights [N, M]`, the transfers D `[N, J]`
    and S `[M, N, J]` (float32), and the renderer's `Transfer`s (one per basis α) kept for the
    reference relight."""

    camera: object
    pixels: np.ndarray
    albedo: Tensor
    weights: Tensor
    D: Tensor
    S: Tensor
    transfers: list = field(repr=False, default_factory=list)
    report: dict = field(default_factory=dict)

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    def packed(self) -> Float[Tensor, "3 N J"]:
        """T_c = diag(a_c) D + Σ_m diag(w_m) S_m (module notes), float32 (built in float64)."""
        D, S = self.D.double(), self.S.double()
        spec = torch.einsum("nm,mnj->nj", self.weights.double(), S)
        return torch.stack([self.albedo[:, c].double()[:, None] * D + spec for c in range(3)]).float()


def view_transfer(run, camera, gbuffer, basis: LobeBasis, visibility: str = "off", quality: str = "default",
                  dtype=torch.float32) -> ViewTransfer:
    """The transfer of one view of a loaded `rundir.Run` (`gbuffer`: its
    `geometry.gbuffer.GBuffer`). `visibility`: "off" (unoccluded) or a `relight.visibility`
    method ("rays", "cones") for the lobe visibility of each point."""
    from relight.render import shading

    hit = gbuffer.hit.reshape(-1)
    pixels = np.flatnonzero(hit)
    texel = gbuffer.texel.reshape(-1)[pixels]
    albedo_flat, weights_flat = run.materials.flat()
    position = gbuffer.position.reshape(-1, 3)[pixels].astype(np.float64)
    normal = gbuffer.normal.reshape(-1, 3)[pixels].astype(np.float64)
    view = camera.center[None] - position
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-30)

    def t(x):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

    n = len(pixels)
    alphas = [float(a) for a in run.materials.alphas]
    V = None
    if visibility != "off" and n:
        from relight import visibility as vis

        occluder = vis.Occluder.from_mesh(run.scene.mesh.to_trimesh())
        V = torch.as_tensor(vis.lobe_visibility(occluder, t(position), t(normal), basis.axes.to(dtype),
                                                basis.sharpness.to(dtype), method=visibility), dtype=dtype)
    transfers, S = [], []
    D = torch.zeros(n, len(basis), dtype=dtype)
    for m, alpha in enumerate(alphas):
        surface = shading.Surface(t(normal), t(view), torch.ones(n, 1, dtype=dtype), torch.ones(n, 1, dtype=dtype),
                                  torch.full((n,), alpha, dtype=dtype))
        tr = shading.precompute(surface, basis.axes, basis.sharpness, V, quality)
        d, s = shading.dense(tr)
        if m == 0:
            D = d
        S.append(s if s is not None else torch.zeros_like(d))
        transfers.append(tr)
    report = {"points": n, "left_out": transfers[0].report.get("left_out", []) if transfers else [],
              "precompute_s": sum(tr.report.get("precompute_s", 0.0) for tr in transfers)}
    return ViewTransfer(camera, pixels, t(albedo_flat[texel]), t(weights_flat[texel]), D,
                        torch.stack(S) if S else torch.zeros(0, n, len(basis), dtype=dtype), transfers, report)


def relight_reference(view: ViewTransfer, mu: Float[Tensor, "J 3"]) -> Float[Tensor, "N 3"]:
    """The view's radiance under amplitudes `mu` with the renderer's own `shading.relight`
    (not the dense or packed matrices): Σ_m relight(Transfer_m with albedo a·[m = 0] and
    specular w_m). float64 result."""
    from relight.render import shading

    total = None
    for m, tr in enumerate(view.transfers):
        s = tr.surface
        albedo = view.albedo if m == 0 else torch.zeros_like(view.albedo)
        surface = replace(s, albedo=albedo.to(s.normals.dtype), specular=view.weights[:, m : m + 1].to(s.normals.dtype))
        value = shading.relight(replace(tr, surface=surface), mu).double()
        total = value if total is None else total + value
    return total


def images(views: list[ViewTransfer], rgbs: list[Tensor]) -> Float[np.ndarray, "V H W 4"]:
    """Per-view radiance `[N_v, 3]` scattered into `[V, H, W, 4]` (alpha = coverage), float64."""
    h, w = views[0].size
    out = np.zeros((len(views), h * w, 4))
    for v, (view, rgb) in enumerate(zip(views, rgbs, strict=True)):
        out[v, view.pixels, :3] = rgb.detach().double().numpy()
        out[v, view.pixels, 3] = 1.0
    return out.reshape(len(views), h, w, 4)
