"""Frame selection from a video clip (relight.geometry.video): the sharpest frame per window,
blurred and near-duplicate frames dropped, time order in the names."""

from __future__ import annotations

import numpy as np
import pytest

from relight.errors import UserError
from relight.geometry import video

write_clip = video.write_video


def panning_frames(count, width=160, height=120, seed=0):
    """A camera panning over a random texture: each frame shifted by 3 pixels."""
    import cv2

    rng = np.random.default_rng(seed)
    texture = cv2.resize(rng.integers(0, 255, (60, 200, 3), dtype=np.uint8), (800, 240), interpolation=cv2.INTER_NEAREST)
    return [np.ascontiguousarray(texture[:height, 3 * k:3 * k + width]) for k in range(count)]


def test_blurred_and_still_frames_are_dropped(tmp_path):
    import cv2

    frames = panning_frames(20)
    frames[5] = cv2.GaussianBlur(frames[5], (0, 0), 4.0)  # a whipped frame
    frames[12:16] = [frames[11]] * 4  # the camera stops for 4 frames
    write_clip(tmp_path / "clip.mp4", frames)
    selection = video.extract_frames(tmp_path / "clip.mp4", tmp_path / "out", rate=10.0)
    assert selection.decoded == 20 and selection.fps == 10
    assert selection.blurred == [5]
    assert selection.duplicates == [12, 13, 14, 15]
    kept = [int(name[:5]) for name in selection.names]
    assert kept == [k for k in range(20) if k not in (5, 12, 13, 14, 15)]
    assert sorted(p.name for p in (tmp_path / "out" / "images").iterdir()) == selection.names
    image = cv2.imread(str(tmp_path / "out" / "images" / selection.names[0]))
    grey = [cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).astype(float) for x in (image, frames[0])]
    assert image.shape == (120, 160, 3) and np.abs(grey[0] - grey[1]).mean() < 6  # yuv420 blurs the colours


def test_the_sharpest_frame_of_each_window_is_kept(tmp_path):
    import cv2

    frames = panning_frames(12)
    for k in range(12):
        if k % 4 != 2:  # in every window of 4 frames only the third is sharp
            frames[k] = cv2.GaussianBlur(frames[k], (0, 0), 1.5)
    write_clip(tmp_path / "clip.mp4", frames)
    selection = video.extract_frames(tmp_path / "clip.mp4", tmp_path / "out", rate=2.5)  # windows of 4
    assert selection.names == ["00002.jpg", "00006.jpg", "00010.jpg"]
    # max_frames lowers the rate: 12 frames, at most 3 kept → windows of 4 even at rate 10
    again = video.extract_frames(tmp_path / "clip.mp4", tmp_path / "again", rate=10.0, max_frames=3)
    assert again.names == selection.names


def test_bad_videos(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    with pytest.raises(UserError, match="unreadable video"):
        video.extract_frames(tmp_path / "broken.mp4", tmp_path / "out")
    write_clip(tmp_path / "still.mp4", [panning_frames(1)[0]] * 10)
    with pytest.raises(UserError, match="only 1 usable frames of 10"):
        video.extract_frames(tmp_path / "still.mp4", tmp_path / "out2", rate=10.0)


@pytest.mark.slow
def test_reconstruct_a_clip_without_masks(tmp_path):
    """A 24-frame clip of an object on a textured floor before a textured backdrop, handheld
    path, no masks: every frame registers, the masks made and the mesh's silhouettes match
    the true ones (≈ 30 s: pycolmap on the frames)."""
    import json

    import cv2

    from relight.cli import main
    from relight.geometry.scene import Scene
    from tests.geometry import scenes

    obj, background = scenes.object_on_floor()
    cameras = scenes.handheld(24)
    truth, _, _, _ = scenes.write_cluttered_capture(tmp_path / "render", obj, background, cameras)
    frames = [cv2.imread(str(tmp_path / "render" / "images" / cam.name)) for cam in cameras]
    write_clip(tmp_path / "clip.mp4", frames, fps=10)
    out = tmp_path / "scene"
    assert main(["reconstruct", str(tmp_path / "clip.mp4"), "--out", str(out), "--frame-rate", "10",
                 "--resolution", "64", "--texture", "128", "--faces", "4000", "--gbuffer-scale", "1",
                 "--threads", "1"]) == 0
    info = json.loads((out / "scene.json").read_text())
    assert info["input"] == "video" and info["frames_extracted"] == 24 and info["registered"] >= 22
    assert info["masks"] == "auto" and info["options"]["matcher"] == "auto" and info["capture"] == str(out)
    truth = {name[:5]: mask for name, mask in truth.items()}  # frames are named by their index
    made = {p.stem: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0 for p in (out / "masks").glob("*.png")}
    assert np.mean([(made[k] & truth[k]).sum() / (made[k] | truth[k]).sum() for k in made]) > 0.88
    scene = Scene.load(out)
    iou = [(g.hit & truth[g.camera.name[:5]]).sum() / (g.hit | truth[g.camera.name[:5]]).sum() for g in scene.gbuffers()]
    assert np.mean(iou) > 0.85, iou


def test_reconstruct_refuses_bad_clips_cleanly(tmp_path, capsys):
    from relight.cli import main

    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    assert main(["reconstruct", str(tmp_path / "broken.mp4"), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "unreadable video" in err and "Traceback" not in err
    write_clip(tmp_path / "still.mp4", [panning_frames(1)[0]] * 10)
    assert main(["reconstruct", str(tmp_path / "still.mp4"), "--out", str(tmp_path / "s"), "--frame-rate", "10"]) == 2
    assert "usable frames" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path / "still.mp4"), "--out", str(tmp_path / "s"), "--masks", "given"]) == 2
    assert "a video has no masks" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.mp4", "still.mp4"]  # nothing left behind
