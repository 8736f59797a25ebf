"""Synthetic captures: the Mitsuba construction of the BRDF sum against `relight.brdf.DEFAULT`
(pointwise) and against the Monte Carlo reference renderer (a rendered view), the capture
folder's layout and contents, and bad input."""

import json
import math

import numpy as np
import pytest
import torch

import mitsuba as mi  # noqa: E402  (a dev dependency: a missing one must fail, not skip)

from relight.errors import UserError  # noqa: E402
from relight.geometry.atlas import parametrize  # noqa: E402
from relight.inverse import captures  # noqa: E402
from relight.inverse.rundir import Materials  # noqa: E402
from relight.inverse.synthetic import procedural_materials  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _torus():
    import trimesh

    return trimesh.creation.torus(0.65, 0.3, major_sections=48, minor_sections=24)  # occludes itself


def _materials(resolution=8, seed=0):
    rng = np.random.default_rng(seed)
    albedo = rng.uniform(0.0, 0.95, (resolution, resolution, 3)).astype(np.float32)
    weights = rng.uniform(0.0, 0.7, (resolution, resolution, 3)).astype(np.float32)
    weights[0, 0] = 0.0  # a purely diffuse texel
    return Materials(albedo, weights, np.array([0.05, 0.2, 0.6], np.float32), np.ones((resolution, resolution), bool))


def _ours(n, wi, wo, albedo, weights, alphas):
    from relight.brdf import DEFAULT

    t = lambda x: torch.as_tensor(np.asarray(x, np.float64))  # noqa: E731
    zero = torch.zeros(len(n), 3, dtype=torch.float64)
    f = DEFAULT.evaluate(t(n), t(wi), t(wo), {"albedo": t(albedo), "specular": zero,
                                             "alpha": torch.full((len(n),), 0.3, dtype=torch.float64)})
    for k, a in enumerate(alphas):
        f = f + DEFAULT.evaluate(t(n), t(wi), t(wo), {"albedo": zero, "specular": t(weights[:, k:k + 1]).expand(-1, 3),
                                                     "alpha": torch.full((len(n),), float(a), dtype=torch.float64)})
    return f.numpy()


def test_bsdf_sum_matches_default_brdf_pointwise():
    """Nested blendbsdf of diffuse + 3 rough conductors = albedo/π + Σ w_m GGX_m, per texel,
    including grazing directions and reflectances that need the emitter boost."""
    m = _materials()
    boost = captures._boost(m)
    assert boost > 1.0  # 4 × albedo > 1: the boost path is exercised
    bsdf = mi.load_dict(captures.mitsuba_bsdf(m, boost))
    rng = np.random.default_rng(1)
    r = m.resolution
    rows, cols, wis, wos, got = [], [], [], [], []
    for trial in range(300):
        i, j = (0, 0) if trial == 0 else rng.integers(0, r, 2)
        si = mi.SurfaceInteraction3f()
        # anywhere inside the texel: nearest lookup of the atlas convention (row = ⌊v·R⌋ from the top)
        si.uv = mi.Point2f((j + rng.uniform(0.05, 0.95)) / r, (i + rng.uniform(0.05, 0.95)) / r)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        si.n = mi.Vector3f(0, 0, 1)
        pair = []
        for _ in range(2):
            v = rng.normal(size=3)
            v[2] = abs(v[2]) * (0.02 if trial % 10 == 0 else 1.0)  # every 10th pair grazing
            pair.append(v / np.linalg.norm(v))
        wo, wi = pair  # Mitsuba: si.wi = towards the viewer (our ωo), eval's argument = towards the light
        si.wi = mi.Vector3f(*wo)
        value = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wi))) * boost
        rows.append(i), cols.append(j), wis.append(wi), wos.append(wo), got.append(value)
    wi, wo = np.array(wis), np.array(wos)
    n = np.tile([0.0, 0.0, 1.0], (len(wi), 1))
    expected = _ours(n, wi, wo, m.albedo[rows, cols], m.weights[rows, cols], m.alphas) * wi[:, 2:3]  # Mitsuba: f·cos
    got = np.array(got)
    assert np.abs(got - expected).max() <= 2e-6 * max(1.0, np.abs(expected).max()) + 1e-5 * np.abs(expected).max()
    rel = np.abs(got - expected) / np.maximum(np.abs(expected), 1e-3)
    assert rel.max() < 1e-4


class _TexelScene:
    """`relight.render.scene.Scene` of an atlas mesh whose points take one component of the
    per-texel materials: the albedo (`lobe` None) or basis lobe `lobe` (weight, α)."""

    def __new__(cls, atlas, materials, lobe):
        from relight.render import scene as sc

        class Scene(sc.Scene):
            def trace(self, origins, directions):
                g = super().trace(origins, directions)
                hits = self.caster.intersect(origins, directions)
                sub = type(hits)(t=hits.t[hits.hit], face=hits.face[hits.hit], bary=hits.bary[hits.hit])
                uv = self.caster.interpolate(sub, atlas.uv)
                r = atlas.resolution
                texel = np.clip((uv[:, 1] * r).astype(int), 0, r - 1) * r + np.clip((uv[:, 0] * r).astype(int), 0, r - 1)
                albedo, weights = materials.flat()
                if lobe is None:
                    g.albedo, g.specular = albedo[texel].astype(np.float64), np.zeros(len(texel))
                else:
                    g.albedo = np.zeros((len(texel), 3))
                    g.specular = weights[texel, lobe].astype(np.float64)
                    g.alpha = np.full(len(texel), float(materials.alphas[lobe]))
                return g

        s = Scene(atlas.to_trimesh(), sc.Material())
        s.vertex_normals = atlas.normals  # smooth across the atlas seams, as Mitsuba receives them
        return s


def test_mitsuba_view_matches_reference_monte_carlo():
    """A textured torus with 2 basis lobes under a sky with a sun: Mitsuba (box filter) against
    our MC reference with pixel jitter (the same footprint), the sum of its per-component renders.
    Each side renders twice (two seeds), so the test knows the noise of the comparison: the
    difference of the means must be within noise plus 1.5 % (a bias of a few % fails)."""
    from relight.render import reference
    from relight.render import scene as sc

    atlas, _ = parametrize(_torus(), 64)
    materials = procedural_materials(atlas, seed=3, patches=6, alphas=(0.1, 0.4), specular_range=(0.2, 0.8))
    sky = sc.demo_sky(32, sun_radiance=300.0, sun_radius_deg=4.0)
    camera = captures.sphere_cameras(3, 20)[1]
    spp = 144
    scene = captures.MitsubaScene(atlas, materials, sky)
    theirs = [scene.render(camera, spp, seed=s).astype(np.float64) for s in (5, 6)]
    sampler = reference.EnvironmentSampler(sky)
    ours = []
    for seed in (7, 8):
        total = 0.0
        for lobe in (None, 0, 1):
            image, cover = reference.render(_TexelScene(atlas, materials, lobe), camera, sky, spp, seed=seed,
                                            jitter=True, sampler=sampler)
            total = total + image * cover[..., None]  # the reference averages over hits, Mitsuba over samples
        ours.append(total)
    inside = cover == 1.0
    assert inside.sum() > 60

    def rel(a, b):
        a, b = a[inside], b[inside]
        return math.sqrt(((a - b) ** 2).mean() / (b**2).mean())

    mean_ours, mean_theirs = (ours[0] + ours[1]) / 2, (theirs[0] + theirs[1]) / 2
    noise = math.sqrt((rel(*ours) ** 2 + rel(*theirs) ** 2) / 4)  # of the difference of the two means
    error = rel(mean_ours, mean_theirs)
    assert error < 1.3 * noise + 0.015, (error, noise)
    assert mean_ours[inside].mean() == pytest.approx(mean_theirs[inside].mean(), rel=0.015)


def _tiny(tmp_path, **kw):
    from relight.lighting import envmap
    from relight.render import scene as sc

    _torus().export(tmp_path / "torus.obj")
    envmap.write(tmp_path / "sky.exr", sc.demo_sky(32))
    envmap.write(tmp_path / "dim.exr", 0.3 * sc.demo_sky(32, sun_azimuth_deg=200.0))
    envmap.write(tmp_path / "grey.exr", np.full((16, 32, 3), 0.7, np.float32))
    args = dict(views=3, test_views=2, size=32, spp=4, texture_resolution=64, patches=4)
    args.update(kw)
    return captures.make_capture(tmp_path / "torus.obj", tmp_path / "cap", tmp_path / "sky.exr",
                                 [tmp_path / "dim.exr", tmp_path / "grey.exr"], progress=False, **args)


def test_tiny_capture_layout_and_contents(tmp_path):
    import cv2

    from relight.geometry import gbuffer as gb
    from relight.geometry.atlas import AtlasMesh
    from relight.geometry.cameras import read_colmap
    from relight.geometry.capture import open_capture, read_masks
    from relight.geometry.mesh import load_mesh
    from relight.inverse.rundir import load_materials
    from relight.intrinsic.io import read_image

    truth = _tiny(tmp_path)
    out = tmp_path / "cap"
    assert not (tmp_path / "cap.partial").exists()
    capture = open_capture(out)  # the capture contract: images/, masks/, sparse/, mesh.ply
    assert capture.names == ["view_000.exr", "view_001.exr", "view_002.exr"]
    assert (capture.width, capture.height) == (32, 32)
    masks = read_masks(capture)
    train = read_colmap(out / "sparse")
    test = read_colmap(out / "truth" / "sparse")
    assert [c.name for c in train] == capture.names and [c.name for c in test] == ["test_000.exr", "test_001.exr"]
    assert truth["min_train_test_separation_deg"] > 1.0
    for c in train + test:  # looking at the origin from the sphere, 40° field of view
        assert np.linalg.norm(c.center) == pytest.approx(captures.DISTANCE)
        assert c.project(np.zeros((1, 3)))[0][0] == pytest.approx([16.0, 16.0])
        assert math.degrees(2 * math.atan(16.0 / c.K[0, 0])) == pytest.approx(40.0)
    mesh = load_mesh(out / "mesh.ply")
    assert np.abs(mesh.vertices).max() <= 1.0 + 1e-6
    atlas = AtlasMesh.from_trimesh(mesh, truth["texture_resolution"])
    # the saved normals are the rendered ones, smooth across the atlas seams (copies of a vertex agree)
    _, first, inverse = np.unique(np.round(atlas.vertices, 6), axis=0, return_index=True, return_inverse=True)
    assert len(first) < len(atlas.vertices)  # there are seams
    assert np.abs(atlas.normals - atlas.normals[first][inverse.ravel()]).max() < 1e-5
    materials = load_materials(out / "truth" / "materials.safetensors")
    assert materials.resolution == 64 and materials.weights.shape == (64, 64, 2)
    # masks are the primary hits through pixel centres of the saved mesh; the images are
    # dark off the object (box-filtered edge pixels may be partly covered)
    for cam, g in zip(train, gb.cast(atlas, train)):
        mask = masks[cam.name] if cam.name in masks else masks[cam.name.rsplit(".", 1)[0]]
        assert (mask == g.hit).all() and mask.any()
        image = read_image(out / "images" / cam.name)
        assert np.isfinite(image).all() and image[mask].mean() > 0
        far = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0
        assert (image[far] == 0).all()
        ldr = cv2.imread(str(out / "images_ldr" / f"{cam.name[:-4]}.png"))
        assert ldr.dtype == np.uint8 and ldr.shape == (32, 32, 3)
    for cam, g in zip(test, gb.cast(atlas, test)):
        albedo = read_image(out / "truth" / "albedo" / cam.name)
        assert np.array_equal(albedo[g.hit], materials.flat()[0][g.texel[g.hit]])
        assert (albedo[~g.hit] == 0).all()
        for stem in ("dim", "grey"):
            assert read_image(out / "truth" / stem / cam.name).shape == (32, 32, 3)
    saved = json.loads((out / "truth" / "truth.json").read_text())
    assert saved["train_map"] == "sky" and saved["test_maps"] == ["dim", "grey"] and saved["spp"] == 4 == saved["spp_asked"] and saved["test_spp"] == 16
    assert saved["ldr_saturated_max"] <= captures.SATURATED
    assert set(saved["times_s"]) >= {"train_render", "test_render", "total"}
    assert set(saved["noise_test"]) <= {"dim", "grey"}
    # the held-out truth again, under one map at other spp: the other map's folder goes
    before = read_image(out / "truth" / "grey" / "test_000.exr")
    again = captures.rerender_truth(out, [tmp_path / "grey.exr"], 9)
    assert again["test_maps"] == ["grey"] and again["test_spp"] == 9 and not (out / "truth" / "dim").exists()
    assert json.loads((out / "truth" / "truth.json").read_text()) == again
    assert again["views"] == 3 and again["spp"] == 4  # the training part is kept
    assert not np.array_equal(read_image(out / "truth" / "grey" / "test_000.exr"), before)
    with pytest.raises(UserError, match="no such environment map"):
        captures.rerender_truth(out, [tmp_path / "none.exr"], 9)


def test_furnace_diffuse_sphere_radiance_is_its_albedo():
    """Exact case: a convex diffuse object under a constant map L = 1 has radiance albedo × L
    (albedo given as one colour; Mitsuba's emitter boost undone)."""
    import trimesh

    atlas, _ = parametrize(trimesh.creation.icosphere(3, radius=0.8), 32)
    m = procedural_materials(atlas, seed=1, patches=1, variation=0.0, specular_range=(0.0, 0.0))
    colour = m.albedo[m.observed][0]
    assert np.allclose(m.albedo[m.observed], colour)
    m = Materials(np.where(m.observed[..., None], 0.9 / colour.max() * colour, 0.0).astype(np.float32), m.weights,
                  m.alphas, m.observed)  # 3 × 0.9 > 1: the boost path
    cam = captures.sphere_cameras(2, 24)[0]
    image = captures.render_view(atlas, m, np.ones((16, 32, 3), np.float32), cam, 64, seed=1)
    from relight.geometry import gbuffer as gb

    inside = gb.cast(atlas, [cam])[0].hit
    inside = inside & (np.roll(inside, 1, 0) & np.roll(inside, -1, 0) & np.roll(inside, 1, 1) & np.roll(inside, -1, 1))
    expected = m.albedo[m.observed][0]
    assert inside.sum() > 100
    assert image[inside].mean(0) == pytest.approx(expected, rel=0.005)
    rms = float(np.sqrt(((image[inside] / expected - 1) ** 2).mean()))
    assert rms < 0.08, rms  # per-pixel noise at 64 spp (env + BSDF sampling of a uniform map)


@pytest.mark.parametrize("change, match", [
    (dict(mesh="missing.obj"), "no such mesh"),
    (dict(envmap="missing.hdr"), "no such environment map"),
    (dict(test_envmaps=["missing.exr"]), "no such environment map"),
    (dict(test_envmaps=[]), "at least one"),
    (dict(views=0), "views"),
    (dict(size=2), "size"),
    (dict(spp=1.5), "spp"),
    (dict(texture_resolution=-1), "texture_resolution"),
    (dict(alphas=(0.0,)), "alphas"),
])
def test_bad_input_is_a_user_error(tmp_path, change, match):
    from relight.lighting import envmap
    from relight.render import scene as sc

    _torus().export(tmp_path / "torus.obj")
    envmap.write(tmp_path / "sky.exr", sc.demo_sky(16))
    args = dict(mesh=tmp_path / "torus.obj", envmap=tmp_path / "sky.exr", test_envmaps=[tmp_path / "sky.exr"])
    args.update(change)
    for key in ("mesh", "envmap"):
        if isinstance(args[key], str):
            args[key] = tmp_path / args[key]
    args["test_envmaps"] = [tmp_path / p if isinstance(p, str) else p for p in args["test_envmaps"]]
    mesh = args.pop("mesh")
    with pytest.raises(UserError, match=match):
        captures.make_capture(mesh, tmp_path / "out", progress=False, **args)
    assert not (tmp_path / "out").exists()


def test_existing_output_is_refused(tmp_path):
    (tmp_path / "cap").mkdir()
    (tmp_path / "cap" / "x").write_text("")
    with pytest.raises(UserError, match="not an empty folder"):
        _tiny(tmp_path)


def test_script_bad_input_exits_2_with_one_line(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    run = subprocess.run([sys.executable, str(root / "tools" / "make_capture.py"), "--mesh", str(tmp_path / "no.obj"),
                          "--map", str(tmp_path / "no.hdr"), "--test-maps", str(tmp_path / "no2.hdr"),
                          "--out", str(tmp_path / "cap")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.strip().count("\n") == 0 and "no such mesh file" in run.stderr
    assert not (tmp_path / "cap").exists()


DATA = __import__("pathlib").Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.mark.skipif(not (DATA / "mesh" / "suzanne.obj").is_file(), reason="shared data not present")
def test_script_resolves_bare_names_in_the_shared_data():
    import importlib.util

    root = __import__("pathlib").Path(__file__).resolve().parents[2]
    spec = importlib.util.spec_from_file_location("make_capture", root / "tools" / "make_capture.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool._resolve("suzanne", "mesh", ".obj").resolve() == (DATA / "mesh" / "suzanne.obj").resolve()
    assert tool._resolve("noon_grass_1k", "hdri", ".hdr").is_file()
    assert str(tool._resolve("some/where.obj", "mesh", ".obj")) == "some/where.obj"  # paths stay paths
