"""UV atlas: charts inside the texture and disjoint, smooth normals across seams, utilisation."""

from __future__ import annotations

import numpy as np
import pytest

from relight.geometry import atlas
from tests.geometry import scenes


@pytest.fixture(scope="module")
def parametrized():
    mesh, _ = scenes.blob_and_ball(subdivisions=2)
    return mesh, *atlas.parametrize(mesh, resolution=128)


def test_atlas_layout(parametrized):
    mesh, result, stats = parametrized
    assert result.uv.min() >= 0 and result.uv.max() <= 1
    np.testing.assert_allclose(result.vertices, mesh.vertices[result.source_vertex])
    # Same triangles as the input, in the same order, with seam vertices duplicated.
    np.testing.assert_array_equal(result.source_vertex[result.faces], mesh.faces)
    # Charts do not overlap: the covered texels are about the UV area of all the triangles.
    a, b, c = (result.uv[result.faces[:, i]] * 128 for i in range(3))
    area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]).sum()
    assert abs(stats["texels"] - area) < 0.1 * area
    assert stats["utilization"] == stats["texels"] / 128**2 and 0.2 < stats["utilization"] < 0.95


def test_normals_are_smooth_across_seams(parametrized):
    mesh, result, _ = parametrized
    assert len(result.vertices) > len(mesh.vertices), "xatlas should have cut seams"
    np.testing.assert_allclose(result.normals, mesh.vertex_normals[result.source_vertex])


def test_scene_mesh_file_round_trip(parametrized, tmp_path):
    from relight.geometry.mesh import load_mesh

    _, result, _ = parametrized
    result.to_trimesh().export(tmp_path / "mesh.ply")
    back = atlas.AtlasMesh.from_trimesh(load_mesh(tmp_path / "mesh.ply"), 128)
    np.testing.assert_array_equal(back.faces, result.faces)
    np.testing.assert_allclose(back.uv, result.uv, atol=1e-12)
    np.testing.assert_allclose(back.vertices, result.vertices, atol=1e-6)  # PLY stores float32
    np.testing.assert_allclose(back.normals, result.normals, atol=1e-6)
