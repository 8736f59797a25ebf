"""Analytic BRDFs (exact references, importance sampling) and their spherical-Gaussian
approximations. Conventions are in `relight.brdf.models`; the SG construction in
`relight.brdf.lobes` (tables fitted by `tools/fit_brdf_lobes.py`); exact
microfacet pieces and lobe profiles in `relight.brdf.microfacet`."""

from relight.brdf.models import (
    BRDF,
    DEFAULT,
    DEFAULT_DIFFUSE,
    DEFAULT_SPECULAR,
    MODELS,
    BlinnPhong,
    CookTorrance,
    Lambert,
    Parameter,
    Phong,
    Sum,
    Ward,
    lambert_radiance,
)

__all__ = [
    "BRDF",
    "DEFAULT",
    "DEFAULT_DIFFUSE",
    "DEFAULT_SPECULAR",
    "MODELS",
    "BlinnPhong",
    "CookTorrance",
    "Lambert",
    "Parameter",
    "Phong",
    "Sum",
    "Ward",
    "lambert_radiance",
]
