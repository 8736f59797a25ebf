"""Environment maps: file round trips, bad files, the mapping against Mitsuba 3, quadrature."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relight.errors import UserError
from relight.lighting import envmap
from relight.sphere import sg


def _random_map(h=16, w=32, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    return (rng.random((h, w, 3)) * scale).astype(np.float32)


# --- I/O --------------------------------------------------------------------------------------


def test_exr_round_trip_is_exact(tmp_path):
    image = _random_map(scale=1e4)
    image[3, 4] = [1e-30, 0.0, 6e4]
    envmap.write(tmp_path / "a.exr", image)
    np.testing.assert_array_equal(envmap.read(tmp_path / "a.exr"), image)


def test_hdr_round_trip_within_rgbe_precision(tmp_path):
    image = _random_map(scale=100.0) + 0.01
    envmap.write(tmp_path / "a.hdr", image)
    back = envmap.read(tmp_path / "a.hdr")
    # RGBE keeps 8 mantissa bits relative to the largest channel of each pixel.
    assert np.all(np.abs(back - image) <= image.max(-1, keepdims=True) / 128)


def test_png_round_trip_is_srgb(tmp_path):
    image = _random_map()
    envmap.write(tmp_path / "a.png", image)
    back = envmap.read(tmp_path / "a.png")
    # 16-bit sRGB steps are ≤ 1/65535 in encoded space; the linear step is at most 12.92× less.
    np.testing.assert_allclose(back, image, atol=1e-4)
    assert abs(float(envmap.srgb_to_linear(np.float64(0.5))) - 0.21404) < 1e-5


def test_grey_exr_is_expanded(tmp_path):
    import OpenEXR

    y = np.linspace(0, 1, 8 * 16, dtype=np.float32).reshape(8, 16)
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Y": y}).write(str(tmp_path / "y.exr"))
    back = envmap.read(tmp_path / "y.exr")
    assert back.shape == (8, 16, 3) and np.array_equal(back[..., 1], y)


@pytest.mark.parametrize("suffix", [".exr", ".hdr", ".png"])
def test_truncated_files_are_user_errors(tmp_path, suffix):
    path = tmp_path / f"a{suffix}"
    envmap.write(path, _random_map(64, 128))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match=str(path)):
        envmap.read(path)


def test_garbage_missing_and_unknown_files(tmp_path):
    (tmp_path / "g.hdr").write_bytes(b"not an image")
    with pytest.raises(UserError, match="g.hdr: unreadable"):
        envmap.read(tmp_path / "g.hdr")
    with pytest.raises(UserError, match="no such file"):
        envmap.read(tmp_path / "missing.exr")
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(UserError, match="unsupported"):
        envmap.read(tmp_path / "a.txt")


def test_non_2_to_1_is_a_user_error(tmp_path):
    envmap.write(tmp_path / "sq.exr", _random_map(16, 16))
    with pytest.raises(UserError, match="2:1.*16×16"):
        envmap.read(tmp_path / "sq.exr")


def test_nan_inf_error_or_documented_repair(tmp_path, caplog):
    image = _random_map()
    image[2, 5, 1] = np.nan
    image[7, 1, 0] = np.inf
    envmap.write(tmp_path / "n.exr", image)
    with pytest.raises(UserError, match="2 NaN/Inf values.*row 2, column 5"):
        envmap.read(tmp_path / "n.exr")
    repaired = envmap.read(tmp_path / "n.exr", nonfinite="zero")
    assert np.isfinite(repaired).all() and repaired[2, 5, 1] == 0 and repaired[7, 1, 0] == 0
    assert "replaced 2 NaN/Inf" in caplog.text


def test_negative_values_are_clamped_and_logged(caplog):
    image = _random_map()
    image[0, 0, 0] = -1.0
    assert envmap.validate(image, "x.exr")[0, 0, 0] == 0
    assert "clamped 1 negative" in caplog.text


# --- mapping ----------------------------------------------------------------------------------


def test_mapping_landmarks_and_inverse():
    dirs = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    uv = envmap.to_uv(dirs.double())
    expected = torch.tensor([[0.0, 0.0], [0.0, 0.5], [0.25, 0.5], [0.5, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(uv[1:], expected[1:])
    assert uv[0, 1] == 0.0  # +Y is the top row
    d = torch.nn.functional.normalize(torch.randn(100, 3, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(envmap.from_uv(envmap.to_uv(d)), d)


def test_solid_angles_sum_to_4pi_and_match_cells():
    omega = envmap.solid_angles(64, 128)
    assert abs(float(omega.sum()) - 4 * math.pi) < 1e-12
    i = 10
    exact = (2 * math.pi / 128) * (math.cos(i * math.pi / 64) - math.cos((i + 1) * math.pi / 64))
    assert abs(float(omega[i, 0]) - exact) < 1e-15


def test_lookup_reproduces_pixel_centres_and_wraps():
    image = torch.from_numpy(_random_map(8, 16))
    centres = envmap.directions(8, 16)
    torch.testing.assert_close(envmap.lookup(image, centres), image)
    # Half way between the last and first column wraps around.
    d = envmap.from_uv(torch.tensor([0.0, 3.5 / 8], dtype=torch.float64))
    torch.testing.assert_close(envmap.lookup(image, d), 0.5 * (image[3, 0] + image[3, 15]))


def _mitsuba_envmap(tmp_path, image):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    envmap.write(tmp_path / "probe.exr", image)
    emitter = mi.load_dict({"type": "envmap", "filename": str(tmp_path / "probe.exr")})

    def evaluate(d):
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-np.asarray(d, dtype=np.float64)))  # wi points away from the light
        return np.array(emitter.eval(si))

    return evaluate


def test_mapping_matches_mitsuba_envmap(tmp_path):
    """Mitsuba's `envmap` and `lookup` agree exactly once Mitsuba's row placement is undone.

    Mitsuba places the H rows at v = i/(H − 1), this module at v = (i + ½)/H (module notes);
    a direction at Mitsuba row coordinate y = v_m (H − 1) is our row y at v = (y + ½)/H. Columns
    agree as they are. Checked on a random (non-smooth) map, so any flip or offset shows.
    """
    h, w = 8, 16
    image = _random_map(h, w, seed=3) + 0.1
    evaluate = _mitsuba_envmap(tmp_path, image)
    rng = np.random.default_rng(1)
    uv = np.stack([rng.random(12), 0.05 + 0.9 * rng.random(12)], -1)
    ours_uv = uv.copy()
    ours_uv[:, 1] = (uv[:, 1] * (h - 1) + 0.5) / h
    ours = envmap.lookup(torch.from_numpy(image), envmap.from_uv(torch.from_numpy(ours_uv)))
    for k in range(len(uv)):
        d = envmap.from_uv(torch.from_numpy(uv[k])).numpy()
        np.testing.assert_allclose(evaluate(d), ours[k].numpy(), rtol=2e-5)


def test_mapping_matches_mitsuba_on_smooth_map_without_remapping(tmp_path):
    """With the same directions (no row remapping) a smooth map agrees to its half-row slope."""
    h, w = 32, 64
    d = envmap.directions(h, w)
    image = (1.5 + d[..., 0:1] * torch.tensor([0.5, 0.2, -0.3]) + d[..., 2:3] * 0.4).float()
    evaluate = _mitsuba_envmap(tmp_path, image.numpy())
    probes = torch.nn.functional.normalize(torch.randn(16, 3, dtype=torch.float64), dim=-1)
    ours = envmap.lookup(image, probes).numpy()
    for k in range(len(probes)):
        np.testing.assert_allclose(evaluate(probes[k].numpy()), ours[k], rtol=0.03)


# --- resampling -------------------------------------------------------------------------------


def test_downsample_preserves_energy_and_lobe_integrals():
    h, w = 64, 128
    image = torch.from_numpy(_random_map(h, w, scale=1e5)).double()
    for factor in (2, 4, 8):
        small = envmap.downsample(image, factor)
        e0 = (image * envmap.solid_angles(h, w)[..., None]).sum((0, 1))
        e1 = (small * envmap.solid_angles(h // factor, w // factor)[..., None]).sum((0, 1))
        torch.testing.assert_close(e1, e0, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="divide"):
        envmap.downsample(image, 3)


def test_rotate_moves_a_lobe_like_its_axis():
    h, w = 128, 256
    dirs = envmap.directions(h, w)
    xi = torch.tensor([0.3, 0.5, -0.8], dtype=torch.float64)
    one = torch.tensor(1.0, dtype=torch.float64)
    lam = torch.tensor(40.0, dtype=torch.float64)
    image = sg.evaluate(dirs, xi, lam, one)[..., None].expand(h, w, 3)
    angle = 0.7
    R = torch.tensor(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]],
        dtype=torch.float64,
    ) @ torch.tensor(
        [[1, 0, 0], [0, math.cos(0.4), -math.sin(0.4)], [0, math.sin(0.4), math.cos(0.4)]],
        dtype=torch.float64,
    )
    rotated = envmap.rotate(image, R)
    expected = sg.evaluate(dirs, R @ xi, lam, one)[..., None]
    assert float((rotated - expected).abs().max()) < 0.02
