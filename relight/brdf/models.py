"""Analytic BRDFs (the exact references) with importance sampling and SG approximations.

Conventions:
- Directions are world-space `[*B, 3]`, pointing away from the surface: `wi` towards the light,
  `wo` towards the viewer, `n` the shading normal. All three are normalised here (unnormalised
  normals are accepted). Every model is one-sided: f = 0 unless n·ωi > 0 and n·ωo > 0.
- `evaluate(n, wi, wo, params)` returns the BRDF **f itself, without the cosine** (DESIGN.md's
  formula). The quantity rendered is the cosine-weighted slice `f · (n·ωi)⁺`; that is what
  `to_sg` approximates. (Mitsuba's `BSDF.eval` returns f·(n·ωi), with its `si.wi` = our `wo`
  and its `wo` = our `wi`; tests/brdf check against it.)
- `params` is a dict of tensors: colour parameters (`albedo`, `specular`) `[*B, C]` with a
  trailing channel dim (C = 1 or 3), scalar ones (`alpha`, `exponent`) `[*B]`; results are
  `[*B, C]`. Any float dtype and device; everything is differentiable in directions and
  parameters. Every method checks its parameters (a `TypeError` or `ValueError` naming the
  model and key): the dict's keys and the tensors' types always, and with `validate=True` (the
  default) their values too — finite, within the parameter's range. That value check reads the
  tensors back on the host (a device sync), so code that evaluates a model many times on
  parameters it has checked once (an optimiser's inner loop, chunked precomputes) passes
  `validate=False`; the checks run at the public entry points (`validate`, the commands).
- `sample(n, wo, params, u)` maps `u ∈ [0, 1)²` (`[*B, 2]`) to `(wi, pdf)`, pdf per unit solid
  angle. As in Mitsuba, `pdf` is zero where ωi falls below the horizon or the view is below it
  (such samples carry no value and must be discarded), so it integrates to ≤ 1.
- `to_sg(n, wo, params, lobes=K)` returns `(xi [*B, L, 3], lam [*B, L], mu [*B, L, C])`:
  L = K lobes (K ∈ 1..4) whose sum approximates the cosine-weighted slice as a function of ωi
  on the whole sphere (see `relight.brdf.lobes` for the construction and grazing behaviour).

Models (parameters; f):
- `Lambert` (albedo): albedo/π. Its SG lobes fit the clamped cosine; for SG lighting render it
  instead with `lambert_radiance` (`sg.clamped_cosine_integral`, ≤ 0.64 % off), not with lobes.
- `Phong` (specular, exponent p ≥ 1): specular·(p+2)/(2π)·max(0, r·ωi)^p, r the mirror
  direction of ωo (energy-normalised modified Phong). The thesis's diffuse / glossy / specular
  Phong are ranges of p, taken here as lobe widths (the half-power angle ≈ acos(2^{−1/p})):
  diffuse p ≲ 10 (> 21°), glossy 10 ≲ p ≲ 300 (21°–4°), specular p ≳ 300 (< 4°).
- `BlinnPhong` (specular, exponent): specular·N(p)·(n·h)^p with the exact normal-view
  normalisation N(p) = (p+2)(p+4)/(8π(p + 2^{−p/2})) (albedo = specular at normal view; the
  usual (p+8)/(8π) exceeds 1 by up to 6 %).
- `Ward` (specular, alpha): isotropic Ward 1992, specular·exp(−tan²θh/α²)/(4πα²√(cosθi cosθo)).
  Not energy-conserving near grazing view for large α (its known flaw), see the tests.
- `CookTorrance` (specular, alpha; ndf "ggx" | "beckmann", fresnel "none" | "schlick"):
  specular·D·G1(ωi)G1(ωo)/(4 cosθi cosθo) with Fresnel 1, or with "schlick" `specular` is F0
  and f = D·G·F(ωi·h)/(4 cosθi cosθo). GGX with Fresnel 1 is Mitsuba's
  `roughconductor(material='none', distribution='ggx')`; it samples visible normals as Mitsuba
  does, Beckmann samples the NDF.
- `Sum(a, b, …)`: the sum of models with disjoint parameter names; `DEFAULT` is DESIGN.md's
  `albedo/π + specular·GGX` (= Mitsuba diffuse + roughconductor). It samples one component
  with probability ∝ the channel mean of its colour parameter; to_sg concatenates K lobes
  per component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from relight.brdf import microfacet as mf
from relight.brdf import lobes as sg_lobes  # (`lobes` is the lobe count below)
from relight.sphere import sg
from relight.sphere.directions import normalize

__all__ = [
    "Parameter",
    "BRDF",
    "Lambert",
    "Phong",
    "BlinnPhong",
    "Ward",
    "CookTorrance",
    "Sum",
    "DEFAULT",
    "MODELS",
    "lambert_radiance",
]

Params = dict[str, Tensor]
SGLobes = tuple[Float[Tensor, "*B L 3"], Float[Tensor, "*B L"], Float[Tensor, "*B L C"]]

ALPHA_RANGE = mf.ALPHA_RANGE  # the SG tables cover this range
EXPONENT_RANGE = (1.0, 1e6)


@dataclass(frozen=True)
class Parameter:
    """One BRDF parameter: a colour `[*B, C]` (range [0, ∞)) or a scalar `[*B]` in a range."""

    name: str
    colour: bool
    low: float = 0.0
    high: float = math.inf

    def check(self, model: str, value, values: bool = True) -> Tensor:
        """`value` as this parameter of `model`: a floating-point tensor (a colour with a
        trailing channel dim), else a `TypeError`/`ValueError` naming `model.name`; with
        `values`, also finite and within [low, high] (this part syncs with the host)."""
        key = f"{model}.{self.name}"
        if not isinstance(value, Tensor):
            raise TypeError(f"{key}: expected a tensor, got {type(value).__name__}")
        if not value.dtype.is_floating_point:
            raise TypeError(f"{key}: expected a floating-point tensor, got {value.dtype}")
        if self.colour and value.dim() == 0:
            raise ValueError(f"{key}: a colour needs a trailing channel dim [..., C], got a scalar")
        if not values:
            return value
        v = value.detach()
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{key}: contains NaN or Inf")
        if v.numel() and not bool(((v >= self.low) & (v <= self.high)).all()):
            raise ValueError(
                f"{key}: values must lie in [{self.low:g}, {self.high:g}],"
                f" got [{float(v.min()):g}, {float(v.max()):g}]"
            )
        return value


def _geometry(n: Tensor, wi: Tensor, wo: Tensor):
    """Normalised (n, ωi, ωo), cosines, and the mask of configurations above the horizon."""
    n, wi, wo = normalize(n), normalize(wi), normalize(wo)
    c_i, c_o = mf.dot(n, wi), mf.dot(n, wo)
    return n, wi, wo, c_i, c_o, (c_i > 0) & (c_o > 0)


def _masked(value: Tensor, mask: Tensor) -> Tensor:
    return torch.where(mask, value, torch.zeros_like(value))


def _one_minus_cos_power(u: Tensor, exponent: Tensor) -> Tensor:
    """1 − u^{1/(p+1)}: the polar sample of a (p+1)/(2π) cos^p θ lobe, kept precise for large p."""
    return -torch.expm1(torch.log(u.clamp_min(torch.finfo(u.dtype).tiny)) / (exponent + 1.0))


def _cosine_power(one_minus_t: Tensor, exponent: Tensor) -> Tensor:
    """t^p for t = 1 − one_minus_t > 0, else 0 (formed as exp(p log1p(−(1−t))))."""
    return mf.cosine_power(one_minus_t, exponent)


class BRDF:
    """Base class: parameter validation and the shared signatures (see the module notes)."""

    name: str = "brdf"
    parameters: tuple[Parameter, ...] = ()
    colour_parameter: str = "specular"  # the one that weights this model when sampling a Sum

    def validate(self, params: Params, values: bool = True) -> Params:
        """The parameters this model uses, checked: keys and tensor types (`TypeError`,
        `ValueError`), and with `values` finiteness and ranges (a host sync; module notes)."""
        if not isinstance(params, dict):
            raise TypeError(f"{self.name}: parameters must be a dict of tensors")
        expected = {p.name for p in self.parameters}
        missing = sorted(expected - params.keys())
        unknown = sorted(params.keys() - expected)
        if missing:
            raise ValueError(f"{self.name}.{missing[0]}: missing (expects {sorted(expected)})")
        if unknown:
            raise ValueError(f"{self.name}.{unknown[0]}: unknown parameter (expects {sorted(expected)})")
        return {p.name: p.check(self.name, params[p.name], values) for p in self.parameters}

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Tensor:
        raise NotImplementedError

    def pdf(self, n, wi, wo, params: Params, validate: bool = True) -> Tensor:
        raise NotImplementedError

    def sample(self, n, wo, params: Params, u, validate: bool = True) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        raise NotImplementedError


class Lambert(BRDF):
    """f = albedo/π."""

    name = "lambert"
    parameters = (Parameter("albedo", colour=True),)
    colour_parameter = "albedo"

    def evaluate(
        self,
        n: Float[Tensor, "*B 3"],
        wi: Float[Tensor, "*B 3"],
        wo: Float[Tensor, "*B 3"],
        params: Params,
        validate: bool = True,
    ) -> Float[Tensor, "*B C"]:
        p = self.validate(params, validate)
        *_, up = _geometry(n, wi, wo)
        return up[..., None].to(p["albedo"].dtype) * p["albedo"] / math.pi

    def pdf(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B"]:
        """Cosine-weighted hemisphere: (n·ωi)/π."""
        self.validate(params, validate)
        _, _, _, c_i, _, up = _geometry(n, wi, wo)
        return _masked(c_i / math.pi, up)

    def sample(self, n, wo, params: Params, u, validate: bool = True) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"]]:
        self.validate(params, validate)
        n = normalize(n)
        wi = mf.sample_around(n, 1.0 - torch.sqrt(u[..., 0]), u[..., 1])
        return wi, self.pdf(n, wi, wo, params, validate=False)

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        """K co-axial lobes around n fitted to the clamped cosine, times albedo/π.

        Positive co-axial SGs cannot follow the concave clamped cosine better than one lobe
        does, so K > 1 splits the same shape; use `lambert_radiance` under SG light."""
        p = self.validate(params, validate)
        n = normalize(n)
        albedo = p["albedo"]
        one = torch.ones(n.shape[:-1], dtype=n.dtype, device=n.device)
        lam, mu = sg_lobes.profile_lobes("phong", one, lobes)
        xi = n[..., None, :].expand(*lam.shape, 3)
        return xi, lam, mu[..., None] * albedo[..., None, :] / math.pi


def lambert_radiance(
    n: Float[Tensor, "*B 3"],
    albedo: Float[Tensor, "*B C"],
    xi: Float[Tensor, "*B J 3"],
    lam: Float[Tensor, "*B J"],
    mu: Float[Tensor, "*B J C"],
    validate: bool = True,
) -> Float[Tensor, "*B C"]:
    """Outgoing radiance of a Lambertian surface under SG light: (albedo/π) Σ_j ∫ G_j (n·ω)⁺ dω.

    The preferred way to render the diffuse term with SG lighting: Tokuyoshi's clamped-cosine
    integral (≤ 0.64 % relative above the horizon, `sg.clamped_cosine_integral`) instead of
    lobes fitted to the cosine. Unoccluded light only (visibility is the renderer's business).
    `validate`: check the albedo's values (module notes)."""
    DEFAULT_DIFFUSE.validate({"albedo": albedo}, validate)
    per_lobe = sg.clamped_cosine_integral(xi, lam, mu, n[..., None, :])
    return albedo / math.pi * per_lobe.sum(-2)


class Phong(BRDF):
    """f = specular·(p+2)/(2π)·max(0, r·ωi)^p, r the mirror direction of ωo about n."""

    name = "phong"
    parameters = (Parameter("specular", True), Parameter("exponent", False, *EXPONENT_RANGE))

    def _lobe(self, n, wi, wo, exponent):
        n, wi, wo, c_i, c_o, up = _geometry(n, wi, wo)
        r = mf.reflect(wo, n)
        return _masked(_cosine_power(0.5 * (r - wi).square().sum(-1), exponent), up)

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B C"]:
        p = self.validate(params, validate)
        e = p["exponent"]
        return ((e + 2.0) / (2.0 * math.pi) * self._lobe(n, wi, wo, e))[..., None] * p["specular"]

    def pdf(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B"]:
        """(p+1)/(2π)·max(0, r·ωi)^p on the upper hemisphere."""
        p = self.validate(params, validate)
        e = p["exponent"]
        return (e + 1.0) / (2.0 * math.pi) * self._lobe(n, wi, wo, e)

    def sample(self, n, wo, params: Params, u, validate: bool = True) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"]]:
        p = self.validate(params, validate)
        n, wo = normalize(n), normalize(wo)
        r = mf.reflect(wo, n)
        wi = mf.sample_around(r, _one_minus_cos_power(u[..., 0], p["exponent"]), u[..., 1])
        return wi, self.pdf(n, wi, wo, params, validate=False)

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        """Fitted lobes around r, times the normalisation, with (n·ωi) folded in to first order."""
        p = self.validate(params, validate)
        n, wo = normalize(n), normalize(wo)
        e = p["exponent"]
        lam, mu = sg_lobes.profile_lobes("phong", e, lobes)
        c_o = mf.dot(n, wo)
        r = normalize(mf.reflect(wo, n))
        xi, lam, factor = sg_lobes.times_cosine_power(r[..., None, :].expand(*lam.shape, 3), lam, n, 1.0)
        scale = _masked((e + 2.0) / (2.0 * math.pi), c_o > 0)[..., None] * mu * factor
        return xi, lam, scale[..., None] * p["specular"][..., None, :]


class _HalfVectorLobe(BRDF):
    """Shared half-vector machinery: sampling h, pdf by the reflection Jacobian, the warp."""

    profile: str

    def _pdf_h(self, n, h, wo, p):
        """Density of the sampled h per unit solid angle of h (unit vectors, n·ωo > 0)."""
        raise NotImplementedError

    def _sample_h(self, n, wo, p, u):
        raise NotImplementedError

    def pdf(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B"]:
        """pdf_h(h)/(4 ωo·h), zero below the horizon."""
        p = self.validate(params, validate)
        n, wi, wo, c_i, c_o, up = _geometry(n, wi, wo)
        h = mf.half_vector(wi, wo)
        wo_h = mf.dot(wo, h)
        up = up & (wo_h > 0)
        wo_h = torch.where(up, wo_h, torch.ones_like(wo_h))
        return _masked(self._pdf_h(n, h, wo, p) / (4.0 * wo_h), up)

    def sample(self, n, wo, params: Params, u, validate: bool = True) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"]]:
        p = self.validate(params, validate)
        n, wo = normalize(n), normalize(wo)
        h = self._sample_h(n, wo, p, u)
        wi = mf.reflect(wo, h)
        return wi, self.pdf(n, wi, wo, params, validate=False)

    def _lobe_sg(self, n, wo, param, lobes):
        """Warped profile lobes: (n, c_o, axes, sharpness, profile amplitudes)."""
        n, wo = normalize(n), normalize(wo)
        lam_h, mu = sg_lobes.profile_lobes(self.profile, param, lobes)
        r, c, lam = sg_lobes.warp(n, wo, lam_h)
        return n, mf.dot(n, wo), r[..., None, :].expand(*lam.shape, 3), lam, mu


def _blinn_phong_norm(p: Tensor) -> Tensor:
    """(p+2)(p+4) / (8π(p + 2^{−p/2})): makes ∫ (n·h)^p (n·ωi) dωi = 1 at normal view
    (the common (p+8)/(8π) overshoots by up to 6 %, at p ≈ 20)."""
    return (p + 2.0) * (p + 4.0) / (8.0 * math.pi * (p + torch.exp2(-0.5 * p)))


class BlinnPhong(_HalfVectorLobe):
    """f = specular·N(p)·(n·h)^p, N(p) = (p+2)(p+4)/(8π(p + 2^{−p/2}))."""

    name = "blinn_phong"
    profile = "phong"
    parameters = (Parameter("specular", True), Parameter("exponent", False, *EXPONENT_RANGE))

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B C"]:
        p = self.validate(params, validate)
        n, wi, wo, c_i, c_o, up = _geometry(n, wi, wo)
        h = mf.half_vector(wi, wo)
        e = p["exponent"]
        value = _blinn_phong_norm(e) * _cosine_power(0.5 * (n - h).square().sum(-1), e)
        return _masked(value, up)[..., None] * p["specular"]

    def _pdf_h(self, n, h, wo, p):
        e = p["exponent"]
        return (e + 1.0) / (2.0 * math.pi) * _cosine_power(0.5 * (n - h).square().sum(-1), e)

    def _sample_h(self, n, wo, p, u):
        return mf.sample_around(n, _one_minus_cos_power(u[..., 0], p["exponent"]), u[..., 1])

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        p = self.validate(params, validate)
        e = p["exponent"]
        n, c_o, xi, lam, mu = self._lobe_sg(n, wo, e, lobes)
        xi, lam, factor = sg_lobes.times_cosine_power(xi, lam, n, 1.0)
        scale = _masked(_blinn_phong_norm(e), c_o > 0)[..., None] * mu * factor
        return xi, lam, scale[..., None] * p["specular"][..., None, :]


def _beckmann_sample_h(n: Tensor, alpha: Tensor, u: Tensor) -> Tensor:
    """h with density D_Beckmann(h)(n·h): tan²θ = −α² log(1 − u0)."""
    tan2 = -(alpha * alpha) * torch.log1p(-u[..., 0])
    root = torch.sqrt(1.0 + tan2)
    return mf.sample_around(n, tan2 / (root * (1.0 + root)), u[..., 1])  # 1 − 1/√(1+tan²)


class Ward(_HalfVectorLobe):
    """f = specular·exp(−tan²θh/α²)/(4πα²√(cosθi cosθo)) (isotropic Ward 1992)."""

    name = "ward"
    profile = "ward"
    parameters = (Parameter("specular", True), Parameter("alpha", False, *ALPHA_RANGE))

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B C"]:
        p = self.validate(params, validate)
        n, wi, wo, c_i, c_o, up = _geometry(n, wi, wo)
        h = mf.half_vector(wi, wo)
        a = p["alpha"]
        lobe = mf.ward_lobe(0.5 * (n - h).square().sum(-1), a)
        cc = torch.where(up, c_i * c_o, torch.ones_like(c_i))
        value = lobe / (4.0 * math.pi * a * a * torch.sqrt(cc))
        return _masked(value, up)[..., None] * p["specular"]

    def _pdf_h(self, n, h, wo, p):
        c_h = mf.dot(n, h)
        return mf.beckmann_d(c_h, mf.sin2(n, h), p["alpha"]) * c_h.clamp_min(0.0)

    def _sample_h(self, n, wo, p, u):
        return _beckmann_sample_h(n, p["alpha"], u)

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        """Warped lobes × specular/(4πα²√cosθo) × √(n·ωi) folded in to first order."""
        p = self.validate(params, validate)
        a = p["alpha"]
        n, c_o, xi, lam, mu = self._lobe_sg(n, wo, a, lobes)
        xi, lam, factor = sg_lobes.times_cosine_power(xi, lam, n, 0.5)
        c = c_o.clamp_min(sg_lobes.GRAZING_EPS)
        scale = _masked(1.0 / (4.0 * math.pi * a * a * torch.sqrt(c)), c_o > 0)[..., None] * mu * factor
        return xi, lam, scale[..., None] * p["specular"][..., None, :]


class CookTorrance(_HalfVectorLobe):
    """f = specular·D·G1(ωi)G1(ωo)/(4 cosθi cosθo) (Fresnel 1), or D·G·F_Schlick(F0 = specular)/(…)."""

    parameters = (Parameter("specular", True), Parameter("alpha", False, *ALPHA_RANGE))

    def __init__(self, ndf: str = "ggx", fresnel: str = "none"):
        if ndf not in mf.NDFS:
            raise ValueError(f"cook_torrance.ndf: expected one of {mf.NDFS}, got {ndf!r}")
        if fresnel not in ("none", "schlick"):
            raise ValueError(f"cook_torrance.fresnel: expected 'none' or 'schlick', got {fresnel!r}")
        self.ndf, self.fresnel, self.profile = ndf, fresnel, ndf
        self.name = ndf if fresnel == "none" else f"{ndf}_schlick"
        self._d = mf.ggx_d if ndf == "ggx" else mf.beckmann_d
        self._g1 = mf.ggx_g1 if ndf == "ggx" else mf.beckmann_g1

    def _fresnel(self, specular: Tensor, cos_theta: Tensor) -> Tensor:
        if self.fresnel == "none":
            return specular
        return mf.fresnel_schlick(specular, cos_theta)

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B C"]:
        p = self.validate(params, validate)
        a = p["alpha"]
        n, wi, wo, c_i, c_o, up = _geometry(n, wi, wo)
        h = mf.half_vector(wi, wo)
        wi_h, wo_h = mf.dot(wi, h), mf.dot(wo, h)
        up = up & (wi_h > 0) & (wo_h > 0)  # Smith's side condition (v·h)(n·v) > 0
        d = self._d(mf.dot(n, h), mf.sin2(n, h), a)
        g = self._g1(c_i, mf.sin2(n, wi), a) * self._g1(c_o, mf.sin2(n, wo), a)
        cc = torch.where(up, c_i * c_o, torch.ones_like(c_i))
        value = _masked(d * g / (4.0 * cc), up)
        return value[..., None] * self._fresnel(p["specular"], wi_h)

    def _pdf_h(self, n, h, wo, p):
        a = p["alpha"]
        c_h = mf.dot(n, h)
        d = self._d(c_h, mf.sin2(n, h), a)
        if self.ndf == "beckmann":
            return d * c_h.clamp_min(0.0)
        # visible normals: G1(ωo)·(ωo·h)·D(h)/(n·ωo)
        c_o = mf.dot(n, wo).clamp_min(torch.finfo(d.dtype).tiny)
        return self._g1(c_o, mf.sin2(n, wo), a) * mf.dot(wo, h).clamp_min(0.0) * d / c_o

    def _sample_h(self, n, wo, p, u):
        if self.ndf == "ggx":
            return mf.sample_ggx_visible(n, wo, p["alpha"], u)
        return _beckmann_sample_h(n, p["alpha"], u)

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        """GGX: lobes fitted to the cosine-weighted slice itself (`lobes.slice_lobes`), axes in
        the plane of incidence, × specular (or Schlick's F at each lobe's half vector).
        Beckmann: warped NDF lobes × specular·F·G1(ωo)²/(4 n·ωo), all taken at the centre
        ωi = r (there n·ωi = n·ωo, and the slice's cosine cancels f's 1/(n·ωi))."""
        p = self.validate(params, validate)
        a = p["alpha"]
        if self.ndf in sg_lobes.SLICE_NDFS:
            return self._slice_sg(n, wo, p, lobes)
        n, c_o, xi, lam, mu = self._lobe_sg(n, wo, a, lobes)
        c = c_o.clamp_min(sg_lobes.GRAZING_EPS)
        g1 = self._g1(c, (1.0 - c * c).clamp_min(0.0), a)
        scale = _masked(g1 * g1 / (4.0 * c), c_o > 0)[..., None] * mu
        colour = self._fresnel(p["specular"], c)
        return xi, lam, scale[..., None] * colour[..., None, :]

    def _slice_sg(self, n, wo, p: Params, lobes: int) -> SGLobes:
        n, wo = normalize(n), normalize(wo)
        c_o = mf.dot(n, wo)
        s_o = torch.sqrt(mf.sin2(n, wo).clamp_min(torch.finfo(c_o.dtype).tiny))  # no NaN grad at 0
        alpha, theta_o = torch.broadcast_tensors(p["alpha"], torch.atan2(s_o, c_o))
        angle, lam, mu = sg_lobes.slice_lobes(self.ndf, alpha, theta_o, lobes)
        # unit tangent towards the mirror direction (zero at normal view, where the angles are 0)
        t = normalize(c_o[..., None] * n - wo)
        xi = normalize(torch.cos(angle)[..., None] * n[..., None, :] + torch.sin(angle)[..., None] * t[..., None, :])
        mu = _masked(mu, (c_o > 0)[..., None])
        cos_h = mf.dot(xi, mf.half_vector(xi, wo[..., None, :].expand_as(xi)))
        colour = self._fresnel(p["specular"][..., None, :], cos_h)
        return xi, lam, mu[..., None] * colour


class Sum(BRDF):
    """The sum of several models with disjoint parameter names (e.g. diffuse + specular)."""

    def __init__(self, *models: BRDF):
        names = [p.name for m in models for p in m.parameters]
        if len(set(names)) != len(names):
            raise ValueError(f"Sum: parameter names clash: {names}")
        self.models = models
        self.name = "+".join(m.name for m in models)
        self.parameters = tuple(p for m in models for p in m.parameters)

    def _split(self, params: Params) -> list[Params]:
        """Each component's parameters (keys and types checked here; the components check values)."""
        self.validate(params, values=False)
        return [{q.name: params[q.name] for q in m.parameters} for m in self.models]

    def evaluate(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B C"]:
        return sum(m.evaluate(n, wi, wo, q, validate) for m, q in zip(self.models, self._split(params)))

    def _weights(self, parts: list[Params]) -> Float[Tensor, "M *B"]:
        means = [q[m.colour_parameter].mean(-1) for m, q in zip(self.models, parts)]
        w = torch.stack(torch.broadcast_tensors(*means))
        total = w.sum(0, keepdim=True)
        uniform = torch.full_like(w, 1.0 / len(self.models))
        return torch.where(total > 0, w / torch.where(total > 0, total, torch.ones_like(total)), uniform)

    def pdf(self, n, wi, wo, params: Params, validate: bool = True) -> Float[Tensor, "*B"]:
        """The mixture Σ_k P(k) pdf_k, P(k) ∝ mean colour parameter of component k."""
        parts = self._split(params)
        w = self._weights(parts)
        return sum(w[k] * m.pdf(n, wi, wo, q, validate) for k, (m, q) in enumerate(zip(self.models, parts)))

    def sample(self, n, wo, params: Params, u, validate: bool = True) -> tuple[Float[Tensor, "*B 3"], Float[Tensor, "*B"]]:
        """Choose component k with P(k) by u0, rescale u0 within its interval, sample it."""
        parts = self._split(params)
        w = self._weights(parts)
        upper = torch.cumsum(w, 0)
        lower = upper - w
        u0 = u[..., 0]
        wi = None
        for k, (m, q) in enumerate(zip(self.models, parts)):
            last = k == len(self.models) - 1
            chosen = (u0 >= lower[k]) & ((u0 < upper[k]) | last)
            uk = ((u0 - lower[k]) / w[k].clamp_min(1e-30)).clamp(0.0, 1.0 - 1e-7)
            wk, _ = m.sample(n, wo, q, torch.stack([uk, u[..., 1]], -1), validate)
            wi = wk if wi is None else torch.where(chosen[..., None], wk, wi)
        return wi, self.pdf(n, wi, wo, params, validate=False)

    def to_sg(self, n, wo, params: Params, lobes: int = 1, validate: bool = True) -> SGLobes:
        """K lobes per component, concatenated along the lobe dim (L = K × components)."""
        out = [m.to_sg(n, wo, q, lobes, validate) for m, q in zip(self.models, self._split(params))]
        shape = torch.broadcast_shapes(*[x[1].shape[:-1] for x in out])
        cat = [torch.cat([x[i].expand(*shape, *x[i].shape[len(shape):]) for x in out], len(shape)) for i in range(2)]
        channels = max(x[2].shape[-1] for x in out)
        mu = torch.cat([x[2].expand(*shape, x[2].shape[-2], channels) for x in out], len(shape))
        return cat[0], cat[1], mu


DEFAULT_DIFFUSE = Lambert()
DEFAULT_SPECULAR = CookTorrance("ggx")
DEFAULT = Sum(DEFAULT_DIFFUSE, DEFAULT_SPECULAR)  # DESIGN.md's BRDF: albedo/π + specular · GGX

MODELS: dict[str, BRDF] = {
    m.name: m
    for m in (
        Lambert(),
        Phong(),
        BlinnPhong(),
        Ward(),
        CookTorrance("ggx"),
        CookTorrance("beckmann"),
        CookTorrance("ggx", "schlick"),
        CookTorrance("beckmann", "schlick"),
        DEFAULT,
    )
}
