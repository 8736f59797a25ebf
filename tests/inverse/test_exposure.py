"""Per-view exposure / white-balance gains (`data.exposure`, relight.inverse.exposure): the
closed form and its normalisation, the solvers' per-channel weights, and end to end on the
tiny synthetic capture with known per-view gains: recovery, `off` unchanged, --resume, stiff
views (almost black, no pixels)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from relight.inverse import exposure, solve

from .test_train import FAST, _albedo_psnr, _train

ROUNDS = 12  # alternation rounds of the recovery runs (the gains converge more slowly than 6 rounds)
TOLERANCE = {"gain": 0.02, "rgb": 0.03}  # max relative error of a recovered gain (after normalisation)


def _truth_gains(mode: str, views: int = 8) -> np.ndarray:
    rng = np.random.default_rng(7)
    if mode == "rgb":
        return rng.uniform(0.5, 2.0, size=(views, 3))
    return np.repeat(rng.uniform(0.5, 2.0, size=(views, 1)), 3, 1)


def _perturbed(capture, folder, gains: np.ndarray):
    """A copy of `capture` with view i's image × gains[i] (per channel)."""
    from relight.lighting import envmap

    shutil.copytree(capture, folder)
    for i, path in enumerate(sorted((folder / "images").glob("*.exr"))):
        envmap.write(path, envmap.read_image(path) * gains[i].astype(np.float32))
    return folder


def _gains(run) -> tuple[np.ndarray, dict]:
    info = json.loads((run / "run.json").read_text())["exposure"]
    values = [info["gains"][name] for name in sorted(info["gains"])]
    g = np.array([[np.nan] * 3 if v is None else (v if isinstance(v, list) else [v] * 3) for v in values], float)
    return g, info


def _normalised(truth: np.ndarray) -> np.ndarray:
    return truth / np.exp(np.log(truth).mean(0))


# --- the closed form and the solvers -----------------------------------------------------------------


def test_view_gains_closed_form_normalised_and_clamped():
    torch.manual_seed(0)
    views = torch.arange(5).repeat_interleave(40)
    pred = torch.rand(200, 3) + 0.1
    weight = torch.rand(200) + 0.5
    truth = torch.tensor([[1.0, 1.0, 1.0], [2.0, 1.5, 0.5], [0.5, 0.7, 1.2], [1.3, 1.3, 1.3], [0.9, 1.1, 1.0]])
    rgb = pred * truth[views]
    gain, factor, outside = exposure.view_gains(pred, rgb, weight, views, 5, "rgb")
    expect = truth / truth.log().mean(0).exp()
    assert torch.allclose(gain, expect, rtol=1e-5) and not outside.any()
    assert torch.allclose(gain.log().mean(0), torch.zeros(3), atol=1e-6)  # the reference: geometric mean 1
    assert torch.allclose(factor, truth.log().mean(0).exp(), rtol=1e-5)  # what the light absorbs
    # "gain": one scale per view, the least squares over its pixels and channels
    gain1, _, _ = exposure.view_gains(pred, rgb, weight, views, 5, "gain")
    assert torch.equal(gain1[:, 0], gain1[:, 1]) and torch.equal(gain1[:, 0], gain1[:, 2])
    # an almost black view (× 1e-6), a black one and a view without pixels (6th): finite, clamped, left out
    dark = rgb.clone()
    dark[views == 1] *= 1e-6
    dark[views == 2] = 0.0
    gain2, factor2, outside2 = exposure.view_gains(pred, dark, weight, views, 6, "gain")
    assert torch.isfinite(gain2).all() and torch.isfinite(factor2).all()
    assert outside2[:, 0].tolist() == [False, True, True, False, False, False]
    assert float(gain2[1, 0]) == pytest.approx(1 / exposure.GAIN_LIMIT) and float(gain2[5, 0]) == 1.0
    inside = torch.tensor([0, 3, 4])
    assert float(gain2[inside, 0].log().mean()) == pytest.approx(0.0, abs=1e-6)  # the mean of the views inside
    # and nothing divides by zero in what the solvers see; left-out views weigh 0
    obs, w = exposure.effective(dark, weight, views, gain2[:5], outside2[:5], "gain")
    assert torch.isfinite(obs).all() and torch.isfinite(w).all() and bool((w[views == 1] == 0).all())


def test_effective_observations_keep_the_objective():
    """Σ ω g² (pred − I/g)² = Σ ω (g pred − I)²: the solvers see the model's data term."""
    torch.manual_seed(1)
    views = torch.arange(3).repeat_interleave(30)
    pred, rgb, weight = torch.rand(90, 3), torch.rand(90, 3), torch.rand(90)
    gain = torch.rand(3, 3) + 0.5
    none = torch.zeros(3, 3, dtype=torch.bool)
    direct = (weight[:, None] * (gain[views] * pred - rgb).square()).sum(-1).mean()
    obs, w = exposure.effective(rgb, weight, views, gain, none, "rgb")
    assert w.shape == (90, 3)
    assert float((w * (pred - obs).square()).sum(-1).mean()) == pytest.approx(float(direct), rel=1e-5)
    g1 = gain[:, :1].expand(3, 3)
    obs1, w1 = exposure.effective(rgb, weight, views, g1, none, "gain")
    direct1 = (weight[:, None] * (g1[views] * pred - rgb).square()).sum(-1).mean()
    assert w1.shape == (90,) and float((w1 * (pred - obs1).square().sum(-1)).mean()) == pytest.approx(float(direct1), rel=1e-5)


def test_per_channel_weights_match_shared_weights():
    """The solvers' [P, 3] weights: equal columns give the [P] weights' normal equations."""
    torch.manual_seed(2)
    P, M, T = 60, 2, 7
    d, s, rgb = torch.rand(P, 3).double(), torch.rand(M, P, 3).double(), torch.rand(P, 3).double()
    weight, texel = torch.rand(P).double(), torch.randint(0, T, (P,))
    gram, rhs = solve.texel_normal_equations(d, s, rgb, weight, texel, T)
    gram3, rhs3 = solve.texel_normal_equations(d, s, rgb, weight[:, None].expand(P, 3), texel, T)
    assert torch.allclose(gram, gram3, rtol=1e-12) and torch.allclose(rhs, rhs3, rtol=1e-12)
    # a channel with weight 0 drops out of its albedo entry only
    w0 = weight[:, None].repeat(1, 3)
    w0[:, 1] = 0
    gram0, _ = solve.texel_normal_equations(d, s, rgb, w0, texel, T)
    assert float(gram0[:, 1, 1].abs().max()) == 0.0 and float(gram0[:, 0, 0].min()) >= 0


def test_gains_reduced_step_moves_towards_the_truth():
    """With the materials free, one reduced step from wrong gains lands much closer than the
    closed form given the materials fitted to the wrong gains."""
    torch.manual_seed(3)
    V, T = 4, 30
    texel = torch.arange(T).repeat(V)  # every texel seen once by every view
    view = torch.arange(V).repeat_interleave(T)
    P = len(texel)
    d = torch.rand(P, 3) + 0.2
    s = torch.zeros(0, P, 3)
    albedo = torch.rand(T, 3) * 0.6 + 0.2
    truth = torch.tensor([1.0, 1.6, 0.7, 1.2])[:, None].expand(V, 3)
    rgb = truth[view] * albedo[texel] * d
    weight = torch.ones(P)
    start = torch.ones(V, 3)
    none = torch.zeros(V, 3, dtype=torch.bool)
    # the materials fitted given the starting gains
    obs, w = exposure.effective(rgb, weight, view, start, none, "gain")
    gram, rhs = solve.texel_normal_equations(d, s, obs, w, texel, T)
    fitted = rhs / gram.diagonal(dim1=1, dim2=2)
    new = exposure.gains_reduced_step(d, s, fitted, torch.zeros(T, 0), rgb, weight, view, texel, start, none,
                                      "gain", torch.full((3,), 1e-9), torch.full((3,), 10.0), 1e-6)
    assert torch.isfinite(new).all()

    def error(g):  # gauge-free: the ratios to view 0
        return float(((g[:, 0] / g[0, 0]) / (truth[:, 0] / truth[0, 0]) - 1).abs().max())

    closed, _, _ = exposure.view_gains(fitted[texel] * d, rgb, weight, view, V, "gain")
    # measured: start 0.60, closed form 0.082 (materials that absorbed the wrong gains hold it
    # back), reduced step 0.030 (the model is bilinear: one Gauss–Newton step is not exact)
    assert error(start) > 0.3
    assert error(new) < 0.05 and error(new) < 0.5 * error(closed)


# --- end to end -------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["gain", "rgb"])
def test_exposure_recovers_known_gains(tiny_capture, tmp_path, mode):
    """Views × known random gains in [0.5, 2] (per channel for "rgb"): the recovered gains
    match the truth divided by its geometric mean within TOLERANCE, and the scale-aligned
    albedo PSNR is far better than with exposure off on the same perturbed capture (measured:
    gain 0.7 % error, 28.8 vs 8.3 dB; rgb 1.2 %, 29.6 vs 8.9 dB)."""
    capture, truth_materials, _, _ = tiny_capture
    truth = _truth_gains(mode)
    perturbed = _perturbed(capture, tmp_path / "capture", truth)
    on, off = tmp_path / "on", tmp_path / "off"
    assert _train(perturbed, on, f"iterations={ROUNDS}", f"data.exposure={mode}") == 0
    assert _train(perturbed, off, f"iterations={ROUNDS}") == 0
    gains, info = _gains(on)
    error = np.abs(gains / _normalised(truth) - 1).max()
    assert error <= TOLERANCE[mode], (error, gains)
    assert info["mode"] == mode and not info["left_out"]
    psnr_on, psnr_off = _albedo_psnr(on, truth_materials), _albedo_psnr(off, truth_materials)
    assert psnr_on > 26.0 and psnr_on > psnr_off + 10.0, (psnr_on, psnr_off)
    assert "Exposure gains per view" in (on / "report.md").read_text()


def test_gain_on_unperturbed_views_stays_neutral(tiny_capture, tmp_path):
    capture, _, _, _ = tiny_capture
    assert _train(capture, tmp_path / "run", "iterations=6", "data.exposure=gain") == 0
    gains, _ = _gains(tmp_path / "run")
    assert np.abs(gains - 1).max() <= 0.02, gains


def test_off_is_the_unchanged_path(tiny_capture, tmp_path):
    """`data.exposure: off` (the default) trains exactly as without the key: the same
    materials and light bit for bit, no gains in run.json or the checkpoints."""
    from safetensors import safe_open

    from relight.inverse.rundir import Run

    capture, _, _, _ = tiny_capture
    plain, off = tmp_path / "plain", tmp_path / "off"
    assert _train(capture, plain, "iterations=3", "refine.steps=5") == 0
    assert _train(capture, off, "iterations=3", "refine.steps=5", "data.exposure=off") == 0
    a, b = Run.load(plain), Run.load(off)
    assert np.array_equal(a.materials.albedo, b.materials.albedo) and np.array_equal(a.materials.weights, b.materials.weights)
    assert (plain / "light/light.json").read_text() == (off / "light/light.json").read_text()
    assert "exposure" not in json.loads((off / "run.json").read_text())
    with safe_open(str(max((off / "checkpoints").glob("*.safetensors"))), framework="pt") as f:
        assert not any(k.startswith("exposure.") for k in f.keys())  # noqa: SIM118 (safe_open is no dict)


def test_resume_keeps_the_gains(tiny_capture, tmp_path):
    """A run resumed from a mid-alternation checkpoint carries its gains on and ends where
    the uninterrupted run ends."""
    from safetensors import safe_open

    capture, _, _, _ = tiny_capture
    perturbed = _perturbed(capture, tmp_path / "capture", _truth_gains("rgb"))
    args = ["iterations=4", "refine.steps=4", "checkpoint_every=2", "data.exposure=rgb"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert _train(perturbed, full, *args) == 0
    assert _train(perturbed, cut, "iterations=4", "refine.steps=0", "checkpoint_every=2", "data.exposure=rgb") == 0
    (cut / "checkpoints" / "step_000004.safetensors").unlink()  # as if killed after step 2
    with safe_open(str(cut / "checkpoints" / "step_000002.safetensors"), framework="pt") as f:
        saved = f.get_tensor("exposure.gain")
    assert saved.shape == (8, 3) and float((saved - 1).abs().max()) > 0.1
    from relight import config as cfg
    from relight.inverse.train import TrainConfig

    cfg.save(cfg.load(TrainConfig, None, FAST + args), cut / "config.yaml")  # the full run's config
    assert _train(perturbed, cut, *args, extra=["--resume"]) == 0
    g_full, _ = _gains(full)
    g_cut, _ = _gains(cut)
    assert np.array_equal(g_full, g_cut)
    assert json.loads((cut / "run.json").read_text())["loss"] == pytest.approx(
        json.loads((full / "run.json").read_text())["loss"], rel=1e-6)


@pytest.mark.parametrize("mode", ["gain", "rgb"])
def test_stiff_views_stay_finite(tiny_capture, tmp_path, mode, capsys):
    """View 0 almost black (× 1e-5), view 1 without an observed pixel (empty mask): no NaN;
    the black view is clamped at 1/GAIN_LIMIT and left out of the loss, the empty one has no
    gain (null in run.json, 1 inside) and the others stay near neutral."""
    import cv2

    from relight.lighting import envmap

    capture, _, _, _ = tiny_capture
    folder = tmp_path / "capture"
    shutil.copytree(capture, folder)
    names = sorted(p.stem for p in (folder / "images").glob("*.exr"))
    path = folder / "images" / f"{names[0]}.exr"
    envmap.write(path, envmap.read_image(path) * np.float32(1e-5))
    mask = folder / "masks" / f"{names[1]}.png"
    cv2.imwrite(str(mask), np.zeros_like(cv2.imread(str(mask), cv2.IMREAD_UNCHANGED)))
    assert _train(folder, tmp_path / "run", "iterations=4", "refine.steps=3", f"data.exposure={mode}",
                  extra=["--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert np.isfinite(summary["loss"]) and np.isfinite(summary["train_psnr"])
    gains, info = _gains(tmp_path / "run")
    assert info["gains"][f"{names[1]}.png"] is None
    assert info["left_out"] == [f"{names[0]}.png"]
    assert np.allclose(gains[0], 1 / exposure.GAIN_LIMIT)
    # the others near 1 (measured ≤ 7.6 % for gain, ≤ 14.4 % for rgb after these 4 rounds:
    # round 0, before the gains exist, fits the black view at gain 1 and the alternation takes
    # a few rounds to recover; this test is about the stiff views, not the rate)
    assert np.abs(gains[2:] - 1).max() <= {"gain": 0.1, "rgb": 0.2}[mode], gains
