"""Monte Carlo reference: the environment sampler, a furnace, the SG renderer, Mitsuba 3."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relight.lighting import fit
from relight.render import reference, shading
from relight.render import scene as sc


def _rel_rmse(a, b):
    return float(np.sqrt(((a - b) ** 2).sum(-1).mean() / (b**2).sum(-1).mean()))


def test_environment_sampler_pdf_and_integral():
    sky = sc.demo_sky(32, sun_radiance=500.0, sun_radius_deg=6.0)
    s = reference.EnvironmentSampler(sky)
    # the pdf is normalised over the sphere (exact per-pixel solid angles)
    from relight.lighting import envmap

    dirs = envmap.directions(32, 64).reshape(-1, 3)
    assert abs(float((s.pdf(dirs) * s.omega.reshape(-1)).sum()) - 1.0) < 1e-12
    u = torch.rand(200_000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    d, pdf = s.sample(u)
    torch.testing.assert_close(pdf, s.pdf(d))
    # E[L/pdf] is the map's integral; for the luminance it is exact sample by sample
    estimate = (s.radiance(d) / pdf[:, None]).mean(0)
    integral = (s.image * s.omega[..., None]).sum((0, 1))
    torch.testing.assert_close(estimate, integral, rtol=0.02, atol=0.0)
    lum = s.radiance(d) @ reference.LUMINANCE / pdf
    torch.testing.assert_close(lum, torch.full_like(lum, float(integral @ reference.LUMINANCE)))


def test_furnace_diffuse_convex_mesh_reflects_its_albedo():
    scene = sc.ShadedMesh(sc.demo_mesh(3), sc.Material((0.6, 0.5, 0.4), 0.0, 0.3))
    camera = sc.demo_cameras(1, 24)[0]
    image, cover = reference.render(scene, camera, np.ones((16, 32, 3), np.float32), 32)
    mean = image[cover > 0].mean(0)
    np.testing.assert_allclose(mean, [0.6, 0.5, 0.4], rtol=0.01)


def _view(scene, camera):
    o, d = camera.pixel_rays()
    return scene.trace(o.reshape(-1, 3), d.reshape(-1, 3))


def test_sg_diffuse_agrees_with_the_reference_under_a_sunny_sky():
    scene = sc.ShadedMesh(sc.demo_mesh(3), sc.Material((0.6, 0.5, 0.4), 0.0, 0.3))
    camera = sc.demo_cameras(1, 24)[0]
    sky = sc.demo_sky(64)
    light = fit.fit(torch.from_numpy(sky), levels=3)
    image, _ = reference.render(scene, camera, sky, 64)
    g = _view(scene, camera)
    out = shading.shade(sc.surface(g, torch.float64), light.axes, light.sharpness, light.amplitudes).numpy()
    ref = image.reshape(-1, 3)[g.hit]
    assert _rel_rmse(out, ref) < 0.04
    assert abs(out.mean() / ref.mean() - 1.0) < 0.01


def test_shadowed_path_with_ray_visibility_matches_the_reference():
    import trimesh

    ground = trimesh.creation.box(extents=(6.0, 0.1, 6.0))
    ground.apply_translation((0.0, -0.9, 0.0))
    mesh = trimesh.util.concatenate([sc.demo_mesh(3), ground])
    scene = sc.ShadedMesh(mesh, sc.Material((0.5, 0.5, 0.5), 0.0, 0.3))
    camera = sc.demo_cameras(1, 32, distance=4.5)[0]
    full = sc.demo_sky(64, sun_radiance=2000.0, sun_radius_deg=3.0)
    sky = np.where(full > 1e3, full, 0.0).astype(np.float32)  # the sun alone: hard shadows
    light = fit.fit(torch.from_numpy(sky), levels=2)
    g = _view(scene, camera)
    surface = sc.surface(g, torch.float64)
    # test helper: a lobe is visible where a ray towards its axis escapes (exact for a sun lobe)
    axes = light.axes.numpy()
    P, J = len(g.position), len(axes)
    dirs = np.broadcast_to(axes[None], (P, J, 3)).reshape(-1, 3)
    pts = np.repeat(g.position, J, 0)
    origins = scene.caster.offset_origins(pts, np.repeat(g.ng, J, 0), dirs)
    V = torch.from_numpy(~scene.caster.occluded(origins, dirs)).reshape(P, J).double()
    out = shading.shade(surface, light.axes, light.sharpness, light.amplitudes, visibility=V).numpy()
    unshadowed = shading.shade(surface, light.axes, light.sharpness, light.amplitudes).numpy()
    image, _ = reference.render(scene, camera, sky, 16)
    ref = image.reshape(-1, 3)[g.hit]
    assert (V == 0).any() and (V == 1).any()
    assert _rel_rmse(out, ref) < 0.1 < _rel_rmse(unshadowed, ref)


@pytest.fixture(scope="module")
def shadowed_glossy():
    """A non-convex scene (pebble on a ground slab) under a soft sun and sky, glossy, with
    its MC reference: (mesh, G-buffer, float64 surface, lobe basis, amplitudes, reference)."""
    import trimesh

    ground = trimesh.creation.box(extents=(6.0, 0.1, 6.0))
    ground.apply_translation((0.0, -0.9, 0.0))
    mesh = trimesh.util.concatenate([sc.demo_mesh(3), ground])
    scene = sc.ShadedMesh(mesh, sc.Material((0.5, 0.5, 0.5), 0.3, 0.3))
    camera = sc.demo_cameras(1, 16, distance=4.5)[0]  # ~170 points: the cone tracer's cost
    sky = sc.demo_sky(64, sun_radiance=300.0, sun_radius_deg=5.0)
    light = fit.fit(torch.from_numpy(sky), levels=2)
    xi, lam, (mu,), _ = shading.lobe_union([(light.axes, light.sharpness, light.amplitudes)], 1e-6)
    g = _view(scene, camera)
    image, _ = reference.render(scene, camera, sky, 1024)
    return mesh, g, sc.surface(g, torch.float64), xi, lam, mu, image.reshape(-1, 3)[g.hit]


@pytest.mark.parametrize("method, tol", [("rays", 0.12), ("cones", 0.15)])
def test_shadowed_path_with_relight_visibility_matches_the_reference(shadowed_glossy, method, tol):
    from relight.render.cli import lobe_visibility

    mesh, g, surface, xi, lam, mu, ref = shadowed_glossy
    V = lobe_visibility(mesh, g.position, surface, xi, lam, method)
    assert V.shape == (len(surface), len(lam)) and (V < 0.5).any() and (V > 0.99).any()
    out = shading.shade(surface, xi, lam, mu, visibility=V).numpy()
    unshadowed = shading.shade(surface, xi, lam, mu).numpy()
    # measured: rays 9 %, cones 11 % (glossy SG error included), unshadowed 22 % (the pebble's
    # shadow on the slab and the slab hiding the lower sky)
    assert _rel_rmse(out, ref) < tol < _rel_rmse(unshadowed, ref)
    assert abs(out.mean() / ref.mean() - 1.0) < 0.06


def test_reference_agrees_with_mitsuba():
    import mitsuba  # noqa: F401  (a dev dependency: a missing one must fail, not skip)
    from relight.bench.render import mitsuba_render

    scene = sc.ShadedMesh(sc.demo_mesh(3), sc.Material((0.4, 0.3, 0.2), 0.5, 0.3))
    camera = sc.demo_cameras(1, 24)[0]
    sky = sc.demo_sky(64, sun_radiance=50.0, sun_radius_deg=4.0)
    theirs = mitsuba_render(scene, camera, sky, 256)
    ours, cover = reference.render(scene, camera, sky, 256, jitter=True)
    inside = cover == 1
    ratio = ours[inside].mean(0) / theirs[inside].mean(0)
    np.testing.assert_allclose(ratio, 1.0, atol=0.015)
    assert ((theirs.sum(-1) > 0) == (cover > 0)).mean() > 0.97  # same camera, same silhouette


def test_reference_agrees_with_mitsuba_under_a_tiny_sun_near_the_zenith():
    """A sun of a few pixels 8° from the zenith (as in noon_grass): Mitsuba's bilinear
    reconstruction with rows at v = i/(H − 1) gave it 5 % less energy than our pixel cells
    before `mitsuba_render` repeated the map; now the two agree within 1.5 %."""
    import mitsuba  # noqa: F401  (a dev dependency: a missing one must fail, not skip)
    from relight.bench.render import mitsuba_render

    scene = sc.ShadedMesh(sc.demo_mesh(3), sc.Material((0.5, 0.5, 0.5), 0.0, 0.3))
    camera = sc.demo_cameras(1, 24)[0]
    sky = sc.demo_sky(64, sun_elevation_deg=82.0, sun_radiance=2.0e4, sun_radius_deg=2.0)
    theirs = mitsuba_render(scene, camera, sky, 256)
    ours, cover = reference.render(scene, camera, sky, 256, jitter=True)
    inside = cover == 1
    np.testing.assert_allclose(ours[inside].mean(0) / theirs[inside].mean(0), 1.0, atol=0.015)
