"""`footage._kernels` against the eager formulas they replace: the compiled frame against
`FrameRenderer.render_reference` in float64 (the same tables), its scalar sphere formulas
against `sg` in float64 on the stiff grid, the 8-bit encoding against the formula."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relight.footage import _kernels, fast
from relight.footage import frames as fio

from tests.footage.test_fast import glossy_run  # noqa: F401 (the module's fixture)


def _relative(got, want, covered):
    return np.abs(got - want)[covered].max(-1) / want[covered].mean()


def test_compiled_frames_match_the_eager_formulas(glossy_run):  # noqa: F811
    """Every covered pixel — silhouettes (n·ωo → 0) included — within float32 rounding of the
    eager float64 form, and of the eager float32 form (the fast path before the loop)."""
    run, new, views = glossy_run
    renderer = fast.FrameRenderer(run, [run.light, new])
    grazing = 0
    for camera in views:
        images, alpha = renderer.render(camera)
        want, want_alpha = renderer.render_reference(camera, torch.float64)
        before, _ = renderer.render_reference(camera, torch.float32)
        assert np.array_equal(alpha, want_alpha)
        covered = alpha > 0
        v = renderer.view(camera, torch.float64)
        grazing += int(((v.normal * v.view).sum(-1).abs() < 0.1).sum())
        for got, ref, old in zip(images, want, before, strict=True):
            assert np.isfinite(got).all()
            assert _relative(got, ref, covered).max() < 2e-5
            assert _relative(got, old, covered).max() < 2e-4
    assert grazing > 20, "the views should hold grazing pixels"


def test_a_sharp_hdr_sun_stays_finite_and_matches(glossy_run):  # noqa: F811
    """A sun of λ = 1e6 (0.06°) carrying 1e5 × the sky's peak radiance, with the ring rule of
    the exact route at its steepest: finite, and the eager float64 form's values."""
    from relight.lighting.light import Light

    run, new, views = glossy_run
    axis = torch.tensor([[-0.3, 0.8, 0.52]], dtype=torch.float64)
    peak = float(new.amplitudes.max()) * 1e5
    sun = Light(axis / axis.norm(), torch.tensor([1e6], dtype=torch.float64),
                torch.tensor([[1.0, 0.9, 0.8]], dtype=torch.float64) * peak)
    renderer = fast.FrameRenderer(run, [new.cat(sun)])
    assert (renderer.bright[1] >= 1e6).any()
    for camera in views[:2]:
        (got,), alpha = renderer.render(camera)
        (want,), _ = renderer.render_reference(camera, torch.float64)
        covered = alpha > 0
        assert np.isfinite(got).all() and got.max() > 10 * got[covered].mean()
        # per pixel (the highlight is far above the mean): float32 rounding of the pixel's inputs
        floor = 1e-3 * want[covered].mean()
        rel = np.abs(got - want)[covered] / np.maximum(want[covered], floor)
        assert rel.max() < 1e-4, rel.max()


def _stiff_grid():
    lam = torch.logspace(-6, 7, 53, dtype=torch.float64)
    c = torch.cat([torch.linspace(-1, 1, 41, dtype=torch.float64), torch.tensor([-1e-9, 0.0, 1e-9, 1 - 1e-12])])
    return torch.meshgrid(lam, c, indexing="ij")


@pytest.mark.parametrize("name", ["clamped_cosine", "hemisphere"])
def test_sphere_formulas_match_sg_on_the_stiff_grid(name):
    from relight.sphere import sg

    lam, c = _stiff_grid()
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    xi = torch.stack([torch.sqrt((1 - c * c).clamp_min(0)), torch.zeros_like(c), c], -1)
    one = torch.ones((), dtype=torch.float64)
    want = getattr(sg, f"{name}_integral" if name == "hemisphere" else "clamped_cosine_integral")(xi, lam, one, n)
    scalar = getattr(_kernels, name)
    got = np.array([[scalar(float(ci), float(li)) for ci, li in zip(cr, lr)] for cr, lr in zip(c, lam)])
    assert np.isfinite(got).all()
    total = sg.integral(lam, one).numpy()
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-12, atol=1e-13 * total.max())
    assert (np.abs(got - want.numpy()) <= 1e-12 * total + 1e-300).all()


def test_sg_specular_matches_log_product_and_hemisphere():
    """The SG-product route of a bright lobe against `sg.log_product` + `sg.hemisphere_integral`,
    for lobes from broad to 1e7 sharp, nearly identical and opposite axes, μ 1e-30..1e30."""
    from relight.sphere import sg

    g = torch.Generator().manual_seed(3)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    for _ in range(200):
        b = torch.randn(3, 3, generator=g, dtype=torch.float64)
        lam_k = torch.exp(torch.rand(3, generator=g, dtype=torch.float64) * 12 - 2)
        mu_k = torch.exp(torch.rand(3, generator=g, dtype=torch.float64) * 138 - 69)
        xi = torch.randn(3, generator=g, dtype=torch.float64)
        if torch.rand((), generator=g) < 0.3:
            xi = b[0] * (1 + 1e-9) * (-1 if torch.rand((), generator=g) < 0.5 else 1)
        lam_j = float(torch.exp(torch.rand((), generator=g, dtype=torch.float64) * 23 - 7))
        p_xi, p_lam, p_log_mu = sg.log_product(b, lam_k, torch.log(mu_k), xi[None], torch.tensor([lam_j], dtype=torch.float64),
                                               torch.zeros((), dtype=torch.float64))
        want = float(sg.hemisphere_integral(p_xi, p_lam, p_log_mu.exp(), n[None]).sum())
        got = _kernels._sg_specular(n.numpy(), b.numpy(), lam_k.numpy(), mu_k.numpy(), xi.numpy(), lam_j)
        assert math.isfinite(got)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-300)


def test_atan2_against_libm():
    rng = np.random.default_rng(4)
    y, x = rng.normal(size=(2, 20000))
    special = np.array([0.0, -0.0, 1e-300, -1e-300, 1.0, -1.0])
    y, x = np.concatenate([y, np.repeat(special, 6)]), np.concatenate([x, np.tile(special, 6)])
    got = np.array([_kernels.atan2(a, b) for a, b in zip(y, x)])
    want = np.arctan2(y, x)
    # ±π at y = ±0, x < 0 is one point of the same direction: compare on the circle
    error = np.abs(np.angle(np.exp(1j * (got - want))))
    assert error.max() < 4e-8, error.max()


def test_srgb_encode_is_the_formula_exactly():
    t = fio.encode_thresholds()
    assert (np.diff(t) > 0).all() and len(t) == 255
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(-0.1, 1.1, 200000), rng.uniform(0, 1, 200000) ** 6, t,
                        np.nextafter(t, np.float32(0)), np.nextafter(t, np.float32(2)),
                        [0.0, -0.0, 1e-45, 1e-38, 1.0, np.nextafter(np.float32(1), np.float32(0)), 2.0, np.inf, -np.inf]])
    x = x.astype(np.float32)
    np.testing.assert_array_equal(fio.srgb_encode(x), fio.srgb_code(x))
    image = x[:len(x) // 3 * 3].reshape(-1, 1, 3)
    np.testing.assert_array_equal(fio.srgb_encode(image), fio.srgb_code(image))
    codes = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(fio.srgb_decode(codes), fio.srgb_to_linear(codes / 255.0).astype(np.float32))


@pytest.mark.parametrize("mode,background", [("ratio", "env"), ("replace", "keep"), ("replace", "env")])
def test_blend_against_the_numpy_form(mode, background, blend_inputs):
    """`shade.combine`'s loop against its arithmetic in numpy float32 (ratio/keep: in
    tests/footage/test_footage.py)."""
    from relight.footage import shade

    h, w = 30, 40
    rng, frame, old, new, coverage = blend_inputs(6, h, w, slice(4, 26), slice(6, 33))
    env = rng.uniform(0, 3, (h, w, 3)).astype(np.float32)
    o = shade.Options(mode=mode, background=background, edge=2.0)
    r = shade.combine(frame, old, new, coverage, True, o, env)
    k = shade.exposure(frame, old, coverage, True)
    eps = np.maximum(o.floor * old[coverage].astype(np.float64).mean(0), 1e-12).astype(np.float32)
    relit = frame * np.clip((new + eps) / (old + eps), 0.0, o.max_ratio) if mode == "ratio" else np.float32(k) * new
    mm = shade.soft_mask(coverage, 2.0)[..., None]
    if background == "env":
        c = coverage[..., None].astype(np.float32)
        want = mm * relit + (c - mm) * frame + (1.0 - c) * (np.float32(k) * env)
    else:
        want = (1.0 - mm) * frame + mm * relit
    np.testing.assert_allclose(r.image, want, rtol=2e-7, atol=1e-7)
