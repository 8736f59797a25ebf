"""texel_visibility (once per scene, cached) and the adaptive subsampling under it."""

import numpy as np
import pytest
import torch

from relight.visibility import adaptive, texel_visibility


@pytest.fixture(scope="module")
def atlas():
    import trimesh

    from relight.geometry.atlas import parametrize

    scene = trimesh.util.concatenate([
        trimesh.creation.icosphere(subdivisions=2, radius=0.3).apply_translation([0, 0.35, 0]),
        trimesh.creation.box([1.5, 0.05, 1.5]),
    ])  # fmt: skip
    mesh, _ = parametrize(scene, resolution=48)
    return mesh


def _lobes():
    from relight.lighting.fit import level_lobes

    axes, lam = zip(*(level_lobes(level) for level in range(2)))
    return torch.cat(axes).float(), torch.cat(lam).float()


def test_texel_visibility_matches_lobe_visibility_and_caches(atlas, tmp_path, monkeypatch):
    from relight.geometry.atlas import texel_samples
    from relight.visibility import Occluder, lobe_visibility, texels

    xi, lam = _lobes()
    ids, v = texel_visibility(atlas, xi, lam, step=1, cache=tmp_path)
    samples = texel_samples(atlas)
    assert torch.equal(ids, torch.from_numpy(np.sort(samples.texel)))
    assert v.shape == (len(ids), len(xi)) and v.dtype == torch.float32
    assert torch.all(torch.isfinite(v)) and torch.all((v >= 0) & (v <= 1))
    # The floor under the ball is shadowed from above, the ball's top is not.
    order = np.argsort(samples.texel)
    pos = samples.position[order]
    under = (np.abs(pos[:, 1] - 0.025) < 1e-3) & (np.hypot(pos[:, 0], pos[:, 2]) < 0.1)
    top = pos[:, 1] > 0.6
    up = int(torch.argmax(xi[:12, 1]))
    assert under.any() and top.any()
    assert v[under, up].mean() < 0.5 and v[top, up].mean() > 0.95
    # Same as lobe_visibility at the texel centres, to the method's noise.
    occ = Occluder.from_mesh(atlas.to_trimesh())
    direct = lobe_visibility(occ, torch.from_numpy(pos).float(), torch.from_numpy(samples.normal[order]).float(),
                             xi, lam, "shared", seed=5)  # fmt: skip
    assert (direct - v).abs().mean() < 0.03
    # Second call: loaded from the cache (nothing is traced), equal to float16 precision.
    files = list(tmp_path.glob("texel-visibility-*.npz"))
    assert len(files) == 1

    def fail(*args, **kwargs):
        raise AssertionError("traced again")

    monkeypatch.setattr(texels, "lobe_visibility", fail)
    ids2, v2 = texel_visibility(atlas, xi, lam, step=1, cache=tmp_path)
    assert torch.equal(ids, ids2) and (v - v2).abs().max() <= 2.5e-4
    # Other lobes or parameters: another key, recomputed.
    with pytest.raises(AssertionError, match="traced again"):
        texel_visibility(atlas, xi, lam * 2, step=1, cache=tmp_path)
    with pytest.raises(AssertionError, match="traced again"):
        texel_visibility(atlas, xi, lam, step=2, cache=tmp_path)


def test_subsampled_texels_stay_close_to_every_texel(atlas):
    xi, lam = _lobes()
    _, exact = texel_visibility(atlas, xi, lam, step=1, ray_nside=16)
    _, coarse = texel_visibility(atlas, xi, lam, step=3, tolerance=0.2, ray_nside=16)
    assert torch.all(torch.isfinite(coarse)) and torch.all((coarse >= 0) & (coarse <= 1))
    assert (coarse - exact).abs().mean() < 0.03


def test_adaptive_interpolates_smooth_fields_and_refines_edges():
    """A field smooth in x with a step at x = 0: exact near the step, interpolated elsewhere."""
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-1, 1, 81)), -1).reshape(-1, 2)
    points = np.concatenate([g, np.zeros((len(g), 1))], 1) + rng.normal(scale=1e-4, size=(len(g), 3))
    normals = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    field = lambda p: torch.from_numpy(np.stack([0.5 + 0.2 * p[:, 1], (p[:, 0] > 0).astype(float)], 1)).float()
    calls = []

    def compute(index):
        calls.append(len(index))
        return field(points[index])

    v, stats = adaptive.adaptive_visibility(compute, points, normals, 2, step=4, tolerance=0.05)
    exact = field(points)
    assert stats.samples == len(points) and stats.coarse + stats.refined + stats.interpolated == len(points)
    assert sum(calls) == stats.coarse + stats.refined and stats.computed_fraction < 0.35
    assert torch.allclose(v[:, 0], exact[:, 0], atol=0.01)  # inverse-distance weights: not linear-exact
    assert torch.equal(v[:, 1], exact[:, 1])  # the step: never blurred
    one, _ = adaptive.adaptive_visibility(compute, points, normals, 2, step=1)
    assert torch.equal(one, exact)


def test_bad_arguments(atlas):
    xi, lam = _lobes()
    with pytest.raises(ValueError, match="step"):
        texel_visibility(atlas, xi, lam, step=0)
    with pytest.raises(ValueError, match="xi"):
        texel_visibility(atlas, xi[:, :2], lam)
    with pytest.raises(ValueError, match="method"):
        texel_visibility(atlas, xi, lam, method="magic")
    with pytest.raises(ValueError, match="AtlasMesh"):
        texel_visibility(atlas.to_trimesh(), xi, lam)
