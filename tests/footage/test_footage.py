"""`relight footage` end to end on SG-rendered footage with known poses, and its pieces."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relight.footage import frames as fio
from relight.footage import shade


def _cli(*args):
    from relight.cli import main

    return main(["footage", *map(str, args)])


def _read_png(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1]


def test_combine_against_float64(blend_inputs):
    _, frame, old, new, coverage = blend_inputs(0, 40, 50, slice(5, 35), slice(8, 45))
    old[10, 10] = 0.0  # the recovered light leaves this pixel black: the floor keeps the ratio finite
    new[10, 11] = 1e6  # a model error: the clamp bounds the gain
    o = shade.Options(edge=2.0)
    r = shade.combine(frame, old, new, coverage, ldr=False, options=o)
    eps = o.floor * old[coverage].astype(np.float64).mean(0)
    ratio = np.clip((new.astype(np.float64) + eps) / (old + eps), 0, o.max_ratio)
    m = shade.soft_mask(coverage, 2.0)[..., None].astype(np.float64)
    expected = (1 - m) * frame + m * frame * ratio
    np.testing.assert_allclose(r.image, expected, rtol=1e-5, atol=1e-6)
    assert np.isfinite(r.image).all()
    assert (r.mask[~coverage] == 0).all() and r.mask[20, 25] == pytest.approx(1.0, abs=1e-6)
    assert r.image[10, 11].max() <= o.max_ratio * frame[10, 11].max() + 1e-6
    # off the object the frame is untouched, bit for bit
    assert np.array_equal(r.image[~coverage], frame[~coverage])


def test_exposure_least_squares_ignores_clipped():
    rng = np.random.default_rng(1)
    coverage = np.ones((30, 30), bool)
    old = rng.uniform(0.1, 2.0, (30, 30, 3)).astype(np.float32)
    frame = np.minimum(0.45 * old, 1.0)
    frame[:5] = 1.0  # clipped rows would bias a plain fit
    assert shade.exposure(frame, old, coverage, ldr=True) == pytest.approx(0.45, rel=1e-5)


def test_srgb_round_trip_is_exact():
    pixels = np.arange(256, dtype=np.uint8)
    assert np.array_equal(fio.srgb_encode(fio.srgb_decode(pixels)), pixels)


@pytest.mark.parametrize("mode", ["ratio", "replace"])
def test_relit_frames_match_truth(tiny_footage, tmp_path, capsys, mode):
    from relight.inverse.metrics import relit_scores

    f = tiny_footage
    out = tmp_path / "relit"
    assert _cli(f.run, "--input", f.frames, "--light", f.new_light, "--out", out, "--cameras", f.cameras,
                "--mode", mode, "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_relit"] == 6 and summary["frames_passed_through"] == 0
    assert summary["exposure_median"] == pytest.approx(0.7, rel=0.02)
    for k, (truth, mask) in enumerate(zip(f.truth, f.masks)):
        got = fio.srgb_decode(_read_png(out / f"{k:05d}.png"))
        scores = relit_scores(np.minimum(truth, 1.0), got, mask)
        assert scores["psnr_h_masked"] > 38, (k, scores)
    assert not (tmp_path / ".relit.work").exists()


# the fast renderer's own error against the per-pixel one (footage.fast, measured in
# experiments/results/footage_speed.md: ≤ 1.3 % on this scene), on top of the floor's bias
FAST_RTOL = 0.03


@pytest.mark.parametrize("renderer", ["per-pixel", "fast"])
def test_exr_frames_stay_linear(tiny_footage, tmp_path, renderer):
    from relight.lighting import envmap

    f = tiny_footage
    # the model is exact here: ratio × frame = new × exposure but for the floor ε, which biases
    # a pixel by ε·(old − new)/(old + ε); with a tiny floor the result is the truth (to the
    # renderer's own 1e-3 between plans made for other light unions)
    extra = 0.0 if renderer == "per-pixel" else FAST_RTOL
    for floor, rtol in ((1e-5, 1e-3 + extra), (0.05, 0.08 + extra)):
        out = tmp_path / f"relit_exr_{floor}"
        assert _cli(f.run, "--input", f.exr_frames, "--light", f.new_light, "--out", out, "--cameras", f.cameras,
                    "--floor", floor, "--renderer", renderer) == 0
        for k, (truth, mask) in enumerate(zip(f.truth, f.masks)):
            got = envmap.read_image(out / f"{k:05d}.exr")
            inner = shade.soft_mask(mask, 1.0) > 0.999
            np.testing.assert_allclose(got[inner], truth[inner], rtol=rtol, atol=1e-5)
    assert max(t.max() for t in f.truth) > 1.0  # HDR values, kept unclipped above


def test_unposed_frame_passes_through_unchanged(tiny_footage, tmp_path, capsys):
    import shutil

    from relight.geometry.cameras import read_colmap, write_colmap

    f = tiny_footage
    cams = [c for c in read_colmap(f.cameras) if c.name != "00002.png"]
    write_colmap(cams, tmp_path / "cams")
    out = tmp_path / "out"
    assert _cli(f.run, "--input", f.frames, "--light", f.new_light, "--out", out, "--cameras", tmp_path / "cams",
                "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_passed_through"] == 1 and summary["passed_through"][0]["frame"] == 2
    assert np.array_equal(_read_png(out / "00002.png"), _read_png(f.frames / "00002.png"))
    assert not np.array_equal(_read_png(out / "00001.png"), _read_png(f.frames / "00001.png"))
    shutil.rmtree(out)


def test_mp4_keeps_frame_rate(tiny_footage, tmp_path, capsys):
    import av

    f = tiny_footage
    clip = tmp_path / "clip.mp4"
    writer = fio.VideoWriter(clip, fio.fractions.Fraction(24), (48, 48))
    for k in range(6):
        writer.write(_read_png(f.frames / f"{k:05d}.png"))
    writer.close()
    out = tmp_path / "relit.mp4"
    assert _cli(f.run, "--input", clip, "--light", f.new_light, "--out", out, "--cameras", f.cameras, "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_relit"] == 6 and summary["fps_input"] == 24
    with av.open(str(out)) as c:
        stream = c.streams.video[0]
        assert stream.average_rate == 24 and stream.codec_context.name == "h264"
        assert sum(1 for _ in c.decode(video=0)) == 6
    assert summary["flicker_output"] is not None and summary["flicker_input"] is not None


@pytest.mark.parametrize("args, needle", [
    (["--mode", "bogus"], "--mode"),
    (["--background", "sky"], "--background"),
    (["--out", "x.avi"], "x.avi"),
    (["--light", "missing.hdr"], "missing.hdr"),
])
def test_bad_input_is_one_line(tiny_footage, tmp_path, capsys, args, needle):
    f = tiny_footage
    base = {"--input": f.frames, "--light": f.new_light, "--out": tmp_path / "o", "--cameras": f.cameras}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = tmp_path / v if k in ("--out", "--light") else v
    flat = [x for kv in base.items() for x in kv]
    assert _cli(f.run, *flat) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()


def test_missing_run_and_input(tiny_footage, tmp_path, capsys):
    f = tiny_footage
    assert _cli(tmp_path / "norun", "--input", f.frames, "--light", f.new_light, "--out", tmp_path / "o") == 2
    assert "norun" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _cli(f.run, "--input", empty, "--light", f.new_light, "--out", tmp_path / "o") == 2
    assert "no frames" in capsys.readouterr().err


def test_mp4_audio_is_copied(tiny_footage, tmp_path):
    """A clip's audio track comes out in the relit MP4, remuxed packet for packet."""
    import av

    f = tiny_footage
    clip = tmp_path / "clip.mp4"
    with av.open(str(clip), mode="w") as c:
        video = c.add_stream("libx264", rate=24)
        video.pix_fmt, video.height, video.width = "yuv420p", 48, 48
        audio = c.add_stream("aac", rate=48000)
        audio.layout = "mono"
        for k in range(6):
            for packet in video.encode(av.VideoFrame.from_ndarray(_read_png(f.frames / f"{k:05d}.png"), format="rgb24")):
                c.mux(packet)
        tone = (0.2 * np.sin(np.arange(12000) * 2 * np.pi * 440 / 48000)).astype(np.float32)[None]
        for start in range(0, tone.shape[1], 1024):
            frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(tone[:, start:start + 1024]), format="fltp",
                                               layout="mono")
            frame.sample_rate = 48000
            frame.pts = start
            for packet in audio.encode(frame):
                c.mux(packet)
        for stream in (video, audio):
            for packet in stream.encode():
                c.mux(packet)
    out = tmp_path / "relit.mp4"
    assert _cli(f.run, "--input", clip, "--light", f.new_light, "--out", out, "--cameras", f.cameras) == 0

    def audio_packets(path):
        with av.open(str(path)) as c:
            return [bytes(p) for p in c.demux(c.streams.audio[0]) if p.size]

    assert audio_packets(out) == audio_packets(clip) and len(audio_packets(clip)) > 5


def test_light_video_relights_each_frame_under_its_light(tiny_footage, tmp_path, capsys):
    """A light video of two maps (the new light's map, then twice it): frame k is relit under
    the sequence's light k mod 2 — equal to a single-light run with that light (replace mode,
    linear EXR frames), and the odd frames twice as bright as the even ones."""
    from relight.lighting import envmap, fit

    f = tiny_footage
    base = fit.render(fit.load(f.new_light), 32, 64).numpy().astype(np.float32)
    maps = tmp_path / "lights"
    envmap.write(maps / "000.exr", base)
    envmap.write(maps / "001.exr", 2 * base)
    video = tmp_path / "video"
    common = ["--input", f.exr_frames, "--cameras", f.cameras, "--mode", "replace", "--json"]
    assert _cli(f.run, "--light-video", maps, "--out", video, "--keep-work", *common) == 0
    assert json.loads(capsys.readouterr().out)["lights"] == 2
    fitted = (tmp_path / ".video.work" / "lights.jsonl").read_text().splitlines()
    singles = []
    for i, line in enumerate(fitted):
        fit.save(tmp_path / f"light{i}.json", fit.from_dict(json.loads(line), "lights.jsonl"))
        singles.append(tmp_path / f"single{i}")
        assert _cli(f.run, "--light", tmp_path / f"light{i}.json", "--out", singles[i], *common) == 0
        capsys.readouterr()
    ratios = []
    for k in range(6):
        a = envmap.read_image(singles[k % 2] / f"{k:05d}.exr")
        b = envmap.read_image(video / f"{k:05d}.exr")
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
        if k % 2:
            even = envmap.read_image(singles[0] / f"{k:05d}.exr")
            inside = f.masks[k] & (even.max(-1) > 0)
            ratios.append(float(np.median(b[inside] / even[inside])))
    assert np.allclose(ratios, 2.0, rtol=0.01), ratios


def test_light_video_that_is_not_a_sequence_is_a_clear_error(tiny_footage, tmp_path, capsys):
    f = tiny_footage
    assert _cli(f.run, "--input", f.exr_frames, "--cameras", f.cameras, "--light-video", f.new_light,
                "--out", tmp_path / "o") == 2
    assert "not a light video" in capsys.readouterr().err


def test_frames_decoded_ahead_keep_order_and_errors():
    from relight.footage.pipeline import _ahead

    assert list(_ahead(iter(range(50)), 2)) == list(range(50))

    def failing():
        yield 1
        raise ValueError("unreadable frame")

    with pytest.raises(ValueError, match="unreadable"):
        list(_ahead(failing()))
    early = _ahead(iter(range(1000)), 2)
    assert next(early) == 0
    early.close()  # stops the thread (a join that would hang otherwise)


def test_frames_as_codes_decode_to_the_same_values(tiny_footage, tmp_path):
    """Workers get LDR frames as their sRGB codes (a quarter of the float frame) and decode
    them: the same float32 values as reading the frames decoded, for 8- and 16-bit PNGs."""
    import cv2

    from relight.footage import frames as fio

    source = fio.open_source(tiny_footage.frames)
    for (k, want), (j, codes) in zip(source.frames(), source.frames(codes=True), strict=True):
        assert k == j and codes.dtype == np.uint8 and np.array_equal(fio.decoded(codes), want)
    deep = tmp_path / "deep"
    deep.mkdir()
    rng = np.random.default_rng(1)
    cv2.imwrite(str(deep / "00000.png"), rng.integers(0, 65536, (8, 10, 3), dtype=np.uint16))
    source = fio.open_source(deep)
    (_, want), (_, codes) = next(source.frames()), next(source.frames(codes=True))
    assert codes.dtype == np.uint16 and np.array_equal(fio.decoded(codes), want)


def test_frames_only_reads_the_frames_asked_for(tiny_footage, tmp_path):
    """`frames(only=…)` gives exactly those frames, the same arrays as reading them all, from
    a folder and from a video (which stops after the last one asked for)."""
    from relight.footage import frames as fio

    folder = fio.open_source(tiny_footage.frames)
    every = dict(folder.frames())
    clip = tmp_path / "clip.mp4"
    writer = fio.VideoWriter(clip, fio.fractions.Fraction(24), folder.size)
    for k in range(len(every)):
        writer.write(fio.srgb_encode(every[k]))
    writer.close()
    video = fio.open_source(clip)
    for source, want in ((folder, every), (video, dict(video.frames()))):
        wanted = [len(want) - 1, 1]
        got = list(source.frames(only=wanted))
        assert [k for k, _ in got] == sorted(wanted)
        assert all(np.array_equal(image, want[k]) for k, image in got)
        assert list(source.frames(only=[])) == []
