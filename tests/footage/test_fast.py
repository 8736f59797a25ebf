"""`footage.fast` against the per-pixel path (`relighting.render_run`, itself checked against
Monte Carlo in tests/render) and its tables against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relight.footage import fast


@pytest.fixture(scope="module")
def glossy_run(tmp_path_factory):
    """A run with two basis α (0.12, 0.35) under a sky whose sun is a fitted peak (a lobe far
    sharper than either slice: the exact route), a second light, and views of 64²."""
    import trimesh

    from relight.geometry import atlas
    from relight.inverse import rundir, synthetic
    from relight.lighting import fit
    from relight.lighting.light import Light
    from relight.render.scene import demo_sky

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("fast")
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices *= np.array([1.0, 0.8, 0.9])
    am, _ = atlas.parametrize(mesh, 48)
    materials = synthetic.procedural_materials(am, seed=5, patches=12, alphas=(0.12, 0.35), specular_range=(0.2, 0.8))
    old = fit.fit(torch.from_numpy(demo_sky(32, sun_radiance=3.0, sun_radius_deg=8.0)), levels=2)
    sky = fit.fit(torch.from_numpy(demo_sky(32, sun_elevation_deg=35.0, sun_azimuth_deg=-60.0, sun_radius_deg=8.0)),
                  levels=2)
    # a sun as fit-light's peaks give it: one lobe of ~1.5° (λ = 3000) with half the sky's ∫G
    axis = torch.tensor([[0.5, 0.6, -0.62]], dtype=torch.float64)
    energy = float((2 * math.pi * sky.amplitudes.mean(-1) * -torch.expm1(-2 * sky.sharpness) / sky.sharpness).sum())
    sun = Light(axis / axis.norm(), torch.tensor([3000.0], dtype=torch.float64),
                torch.tensor([[1.0, 0.97, 0.9]], dtype=torch.float64) * 0.5 * energy * 3000.0 / (2 * math.pi))
    new = sky.cat(sun)
    train = synthetic.orbit_cameras(4, 32, prefix="v", distance=3.0)
    rundir.write_run(root / "run", am, train, old, materials)
    views = synthetic.orbit_cameras(4, 64, offset=0.4, prefix="f", elevations=(15.0, -10.0), distance=3.0)
    return rundir.Run.load(root / "run"), new, views


def test_frames_match_the_per_pixel_path(glossy_run):
    from relight.inverse.relighting import render_run

    run, new, views = glossy_run
    renderer = fast.FrameRenderer(run, [run.light, new])
    assert (renderer.bright[1] >= 3000).any(), "the sun should be evaluated per pixel"
    errors = []
    for camera in views:
        reference = render_run(run, [camera], [run.light, new])[0]
        images, alpha = renderer.render(camera)
        assert np.array_equal(alpha > 0, reference.alpha > 0)
        covered = reference.alpha > 0
        for got, want in zip(images, reference.images, strict=True):
            scale = want[covered].mean()
            errors.append(np.abs(got - want)[covered].max(-1) / scale)
    errors = np.concatenate(errors)
    # measured: mean 0.4 %, 99th percentile 4 % (experiments/results/footage_speed.md)
    assert errors.mean() < 0.01 and np.percentile(errors, 99) < 0.08, (errors.mean(), np.percentile(errors, 99))


def test_diffuse_only_is_the_per_pixel_diffuse(glossy_run):
    """With no specular weight the fast path's one approximation is the irradiance table's
    bilinear lookup over the normal."""
    import copy

    from relight.inverse.relighting import render_run

    run, new, views = glossy_run
    matte = copy.copy(run)
    matte.materials = copy.copy(run.materials)
    matte.materials.weights = np.zeros_like(run.materials.weights)
    renderer = fast.FrameRenderer(matte, [new])
    for camera in views[:2]:
        want = render_run(matte, [camera], [new])[0].images[0]
        got = renderer.render(camera)[0][0]
        covered = want.max(-1) > 0
        rel = np.abs(got - want)[covered] / want[covered].mean()
        assert rel.mean() < 2e-3 and rel.max() < 0.05, (rel.mean(), rel.max())


def test_prefiltered_light_against_inner_products():
    """F(b, λ) from the tables against Σ_j μ_j ∫ G(b, λ) G_j by `sg.inner_product`."""
    from relight.sphere import sg

    g = torch.Generator().manual_seed(1)
    J = 40
    xi = torch.randn(J, 3, generator=g, dtype=torch.float64)
    xi = xi / xi.norm(dim=-1, keepdim=True)
    lam_j = torch.exp(torch.rand(J, generator=g, dtype=torch.float64) * math.log(300.0))
    mu = torch.rand(J, 3, generator=g, dtype=torch.float64)
    table = fast.prefilter(xi, lam_j, mu, (1.0, 500.0))
    b = torch.randn(4000, 3, generator=g, dtype=torch.float64)
    b = b / b.norm(dim=-1, keepdim=True)
    lam = torch.exp(torch.rand(4000, generator=g, dtype=torch.float64) * math.log(500.0))
    one = torch.ones((), dtype=torch.float64)
    want = sg.inner_product(b[:, None], lam[:, None], one, xi[None], lam_j[None], one) @ mu
    got = table.lookup(b.float(), lam.float()).double()
    rel = (got - want).abs() / want.mean(0)
    assert rel.mean() < 0.01 and np.percentile(rel.numpy(), 99) < 0.08, (rel.mean(), np.percentile(rel.numpy(), 99))


def test_bilinear_reproduces_a_linear_function_of_direction():
    """Bilinear lookup of a grid sampled from d ↦ a·d (smooth, and exact for bilinear
    interpolation in the lat-long coordinates up to the curvature of the map)."""
    rows = 128
    d = fast.grid_directions(rows)
    a = torch.tensor([[0.3, -0.2, 0.5], [0.1, 0.4, -0.3]], dtype=torch.float64)
    values = (d @ a.T).float()
    g = torch.Generator().manual_seed(2)
    q = torch.randn(2000, 3, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    got = fast.bilinear(values, torch.zeros(len(q), dtype=torch.long), torch.full((len(q),), rows), q)
    np.testing.assert_allclose(got.numpy(), (q.double() @ a.T).numpy(), atol=2e-3)


@pytest.fixture(scope="module")
def concave_run(tmp_path_factory, glossy_run):
    """A torus (it shadows itself: the hole, the inner rim) with per-texel visibility
    ("shared"), the glossy run's materials recipe and lights, and views of 64²."""
    import trimesh

    from relight.geometry import atlas
    from relight.inverse import rundir, synthetic

    _, new, views = glossy_run
    root = tmp_path_factory.mktemp("concave")
    mesh = trimesh.creation.torus(1.0, 0.45, major_sections=48, minor_sections=24)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 0, 0]))
    mesh.vertices *= 0.9
    am, _ = atlas.parametrize(mesh, 48)
    materials = synthetic.procedural_materials(am, seed=5, patches=12, alphas=(0.12, 0.35), specular_range=(0.2, 0.8))
    old = glossy_run[0].light
    rundir.write_run(root / "run", am, synthetic.orbit_cameras(4, 32, prefix="v", distance=3.0), old, materials)
    run = rundir.Run.load(root / "run")
    run.info = {**run.info, "visibility": "shared"}
    return run, new, views


def _unshadowed(run):
    import copy

    plain = copy.copy(run)
    plain.info = {**run.info, "visibility": "off"}
    return plain


def test_frames_with_visibility_match_the_per_pixel_path(concave_run):
    """A self-shadowing object: the per-texel factors (diffuse ratio, specular visibility around
    each slice lobe's axis, the bright lobes' own V) against the per-pixel path, which is exact
    for the SG model with visibility; and the same frames unshadowed are far off (the shadows
    matter here)."""
    from relight.inverse.relighting import render_run

    run, new, views = concave_run
    renderer = fast.FrameRenderer(run, [run.light, new])
    plain = fast.FrameRenderer(_unshadowed(run), [run.light, new])
    assert renderer.shadow is not None and plain.shadow is None
    assert (renderer.bright[1] >= 3000).any(), "the sun should be evaluated per pixel"
    errors, unshadowed = [], []
    for camera in views:
        reference = render_run(run, [camera], [run.light, new])[0]
        images, alpha = renderer.render(camera)
        assert np.array_equal(alpha > 0, reference.alpha > 0)
        covered = reference.alpha > 0
        for got, bare, want in zip(images, plain.render(camera)[0], reference.images, strict=True):
            scale = want[covered].mean()
            errors.append(np.abs(got - want)[covered].max(-1) / scale)
            unshadowed.append(np.abs(bare - want)[covered].max(-1) / scale)
    errors, unshadowed = np.concatenate(errors), np.concatenate(unshadowed)
    # measured: mean 0.8 %, 99th percentile 8.6 % (unshadowed: 5.6 %, 91 %)
    assert errors.mean() < 0.02 and np.percentile(errors, 99) < 0.15, (errors.mean(), np.percentile(errors, 99))
    assert np.percentile(unshadowed, 99) > 0.3


def test_shadowed_pixels_are_darker(concave_run):
    """Where the per-pixel path finds a lit pixel strongly shadowed (under 0.6 × its
    unshadowed fast render: the hole, the inner rim, the sun hidden), the fast render with
    visibility is darker than without there too; and the compiled loop matches its eager
    reference with the factors."""
    from relight.inverse.relighting import render_run

    run, new, views = concave_run
    renderer = fast.FrameRenderer(run, [new])
    plain = fast.FrameRenderer(_unshadowed(run), [new])
    dark, darker = 0, 0
    for camera in views:
        (got,), alpha = renderer.render(camera)
        (bare,), _ = plain.render(camera)
        (want,), _ = renderer.render_reference(camera, torch.float64)
        covered = alpha > 0
        assert (np.abs(got - want)[covered].max(-1) / want[covered].mean()).max() < 1e-4
        reference = render_run(run, [camera], [new])[0].images[0]
        lit = covered & (bare.sum(-1) > 0.05 * bare[covered].sum(-1).mean())
        shadowed = lit & (reference.sum(-1) < 0.6 * bare.sum(-1))
        dark += int(shadowed.sum())
        darker += int((got.sum(-1)[shadowed] < 0.75 * bare.sum(-1)[shadowed]).sum())
    assert dark > 20, "the views should hold shadowed pixels"
    assert darker > 0.9 * dark, (darker, dark)


def test_runs_with_visibility_take_the_fast_path(glossy_run, concave_run):
    from relight.footage.pipeline import Context, uses_fast
    from relight.footage.shade import Options

    run, new, _ = glossy_run
    shadowed = concave_run[0]
    assert fast.supported(run) and fast.supported(shadowed)
    assert uses_fast(Context(run, [new], [], Options(), True))
    assert uses_fast(Context(shadowed, [new], [], Options(), True))
    assert not uses_fast(Context(shadowed, [new], [], Options(renderer="per-pixel"), True))
    assert fast.FrameRenderer(run, [new]).shadow is None  # unoccluded: no factors, today's loop


def test_renderer_travels_pickled(glossy_run):
    """`relight footage` builds the tables once and hands the renderer to its workers pickled
    (its Embree caster travels as its mesh): the unpickled one renders the same bits."""
    import pickle

    run, new, views = glossy_run
    renderer = fast.FrameRenderer(run, [run.light, new])
    copy = pickle.loads(pickle.dumps(renderer, protocol=pickle.HIGHEST_PROTOCOL))
    assert copy.caster is not renderer.caster
    for camera in views[:2]:
        (a, b), alpha = renderer.render(camera)
        (c, d), beta = copy.render(camera)
        assert alpha.any() and np.array_equal(alpha, beta) and np.array_equal(a, c) and np.array_equal(b, d)


def test_threads_render_the_same_bits(glossy_run):
    """`render(camera, threads)` splits the covered pixels over threads; each pixel is shaded
    alone, so any split gives the single thread's image bit for bit."""
    run, new, views = glossy_run
    renderer = fast.FrameRenderer(run, [run.light, new])
    camera = views[1].scaled(4.0)  # 256²: enough covered pixels to split (≥ 4096 per thread)
    (a, b), alpha = renderer.render(camera)
    assert (alpha > 0).sum() >= 3 * 4096
    for threads in (2, 3):
        (c, d), beta = renderer.render(camera, threads)
        assert np.array_equal(alpha, beta) and np.array_equal(a, c) and np.array_equal(b, d)
