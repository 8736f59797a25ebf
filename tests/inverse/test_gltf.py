"""RUN/mesh.glb: read back by trimesh (an independent glTF reader) and checked by the Khronos
glTF validator (npm's gltf-validator, installed by `make web`; without it that test skips,
except under CI=true where it fails)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from relight.colour import linear_to_srgb
from relight.inverse import gltf

WEB = Path(__file__).resolve().parents[2] / "web"


@pytest.fixture(scope="module")
def glb(tmp_path_factory):
    import trimesh

    from relight.geometry import atlas
    from relight.inverse import synthetic

    mesh, _ = atlas.parametrize(trimesh.creation.icosphere(3), 32)
    materials = synthetic.procedural_materials(mesh, seed=3, patches=4, alphas=(0.1, 0.4), specular_range=(0.0, 0.3))
    materials.albedo *= 0.6  # most texels representable: albedo / (1 − w) ≤ 1
    path = tmp_path_factory.mktemp("glb") / "mesh.glb"
    clamped = gltf.write_glb(path, mesh, materials)
    return path, mesh, materials, clamped


def _texture(document, binary, index):
    import cv2

    view = document["bufferViews"][document["images"][index]["bufferView"]]
    data = np.frombuffer(binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]], np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return image[..., [2, 1, 0, 3]] if image.shape[-1] == 4 else image[..., ::-1]


def test_trimesh_reads_back_the_mesh_and_uvs(glb):
    import trimesh

    path, mesh, _, _ = glb
    loaded = trimesh.load(path, force="mesh", process=False)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)
    # trimesh flips v to OpenGL's bottom-up convention on load; glTF's (and the atlas's) v is top-down
    np.testing.assert_allclose(1.0 - loaded.visual.uv[:, 1], mesh.uv[:, 1], atol=1e-6)
    np.testing.assert_allclose(loaded.visual.uv[:, 0], mesh.uv[:, 0], atol=1e-6)


def test_textures_carry_the_model(glb):
    path, mesh, materials, clamped = glb
    document, binary = gltf.read_glb(path)
    inside = mesh.texel_coverage()
    w = np.clip(materials.specular, 0, 1)
    base = _texture(document, binary, 0).astype(np.float64)
    orm = _texture(document, binary, 1).astype(np.float64) / 255
    expected = linear_to_srgb(materials.albedo / (1 - w)[..., None]) * 255
    ok = inside & ((materials.albedo / (1 - w)[..., None]) <= 1).all(-1)
    assert ok.sum() > 0.8 * inside.sum()
    assert np.abs(base[ok] - expected[ok]).max() <= 0.51
    # glTF's dielectric: base·(1 − w) + w·GGX reproduces the run's albedo where unclamped
    assert clamped["base_color_above_1"] == int((inside & ~ok).sum())
    np.testing.assert_allclose(orm[..., 1][inside], np.sqrt(materials.alpha)[inside], atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(orm[..., 3][inside], w[inside], atol=0.5 / 255 + 1e-9)
    assert (orm[..., 2] == 0).all()
    # texels outside the charts copy a chart texel: no black bleeding under bilinear filtering
    assert base[inside].min() > 0 and base[~inside].min() > 0
    material = document["materials"][0]
    spec = material["extensions"]["KHR_materials_specular"]
    assert spec["specularTexture"]["index"] == material["pbrMetallicRoughness"]["metallicRoughnessTexture"]["index"]
    # F0 = min(((1.5 − 1)/(1.5 + 1))² · factor, 1) = 1: Schlick's Fresnel is 1 at every angle
    assert min(0.04 * spec["specularColorFactor"][0], 1.0) == 1.0


def test_khronos_validator_finds_no_issue(glb):
    validator = WEB / "node_modules" / "gltf-validator"
    if not validator.is_dir():
        message = "gltf-validator missing (make web)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    script = ("const v=require('gltf-validator');const fs=require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
              ".then(r=>console.log(JSON.stringify(r.issues))).catch(e=>{console.error(String(e));process.exit(1)})")
    out = subprocess.run(["node", "-e", script, str(glb[0])], cwd=WEB, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    issues = json.loads(out.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_empty_mesh_is_refused(glb, tmp_path):
    from dataclasses import replace

    _, mesh, materials, _ = glb
    empty = replace(mesh, faces=mesh.faces[:0])
    with pytest.raises(ValueError, match="no faces"):
        gltf.write_glb(tmp_path / "x.glb", empty, materials)
    assert not (tmp_path / "x.glb").exists()


def test_known_run_has_no_black_texels_at_chart_edges(tiny_capture, tmp_path):
    """Every covered pixel of a relit view reads a chart texel: the albedo AOV is never the
    zeros outside the charts (the nearest texel of a pixel at a chart's edge can lie outside)."""
    from relight.geometry.cameras import read_colmap
    from relight.inverse import rundir
    from relight.inverse.relighting import render_run

    capture, materials, light, mesh = tiny_capture
    assert materials.albedo[materials.observed].min() > 0
    cameras = read_colmap(capture / "sparse")
    rundir.write_run(tmp_path / "run", mesh, cameras, light, materials, info={"visibility": "off"})
    rendered = render_run(rundir.Run.load(tmp_path / "run"), cameras[:2], [light], aovs=("albedo",))
    for r in rendered:
        covered = r.alpha > 0
        assert (r.aovs["albedo"][covered].max(-1) > 0).all()
