"""Masks made from cameras and sparse points (relight.geometry.masks) on a synthetic capture
with a textured floor and backdrop, and `relight reconstruct --masks auto|given|none`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relight.cli import main
from relight.errors import UserError
from relight.geometry import masks
from relight.geometry.cameras import write_colmap
from relight.geometry.scene import Scene
from tests.geometry import scenes


def iou(a, b):
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def cluttered(tmp_path_factory):
    """12 views of an object on a textured floor before a textured backdrop, no masks."""
    root = tmp_path_factory.mktemp("cluttered")
    obj, background = scenes.object_on_floor()
    cameras = scenes.ring(12, width=160, height=120, focal=220.0)
    truth, points, observations, on_object = scenes.write_cluttered_capture(root, obj, background, cameras)
    return root, cameras, truth, points, observations, on_object


def test_find_object_keeps_the_object_and_drops_floor_and_backdrop(cluttered):
    _, cameras, _, points, _, on_object = cluttered
    found = masks.find_object(cameras, points)
    assert found.support is not None and found.support[0][1] > 0.99  # the floor, normal +Y
    precision = (found.inside & on_object).sum() / found.inside.sum()
    recall = (found.inside & on_object).sum() / on_object.sum()
    assert precision > 0.99 and recall > 0.9, (precision, recall)
    assert 0.5 < found.radius < 0.9  # the object's half-diagonal is ≈ 0.6


def test_made_masks_match_the_true_silhouettes(cluttered):
    root, cameras, truth, points, observations, _ = cluttered
    result = masks.make_masks(cameras, points, observations, lambda name: masks.read_image(root / "images" / name),
                              masks.MaskOptions(threads=1))
    scores = [iou(result.masks[cam.name], truth[cam.name]) for cam in cameras]
    assert min(scores) > 0.85 and np.mean(scores) > 0.9, scores
    assert result.stats["masks_made"] == 12
    area = np.mean([truth[cam.name].mean() for cam in cameras])
    assert abs(result.stats["mask_area_mean"] - area) < 0.2 * area


def test_cross_view_agreement_removes_what_other_views_call_background(cluttered):
    """A blob of background one view's GrabCut calls object is outside the others' masks:
    the agreed silhouette drops it."""
    root, cameras, truth, points, observations, _ = cluttered
    import cv2

    calls = {"n": 0}
    real = masks.grabcut

    def faulty(image, labels, iterations=5, seed=0):
        mask = real(image, labels, iterations)
        calls["n"] += 1
        if calls["n"] == 1:  # round one, view 0: a false object region in a corner
            mask = mask.copy()
            mask[:30, :40] = True
        return mask

    masks.grabcut = faulty
    try:
        result = masks.make_masks(cameras, points, observations, lambda n: masks.read_image(root / "images" / n),
                                  masks.MaskOptions(threads=1))
    finally:
        masks.grabcut = real
    first = cameras[0].name
    assert not result.masks[first][:30, :40].any()
    assert iou(result.masks[first], truth[first]) > 0.85
    assert cv2 is not None


def test_seed_labels():
    import cv2

    labels = masks.seed_labels((60, 80), np.array([[30.0, 20.0], [50.0, 20.0], [40.0, 40.0]]),
                               background_xy=np.array([[5.0, 5.0], [40.0, 30.0]]), margin=0.1)
    assert labels[20, 30] == cv2.GC_FGD and labels[5, 5] == cv2.GC_BGD
    assert labels[30, 40] == cv2.GC_BGD  # a background point observed inside the hull
    assert labels[27, 38] == cv2.GC_PR_FGD and labels[45, 40] == cv2.GC_PR_BGD and labels[59, 0] == cv2.GC_BGD
    # GrabCut needs both colour models: all probable object comes back unchanged
    everything = np.full((10, 10), cv2.GC_PR_FGD, np.uint8)
    assert masks.grabcut(np.zeros((10, 10, 3), np.uint8), everything).all()


def test_grabcut_is_seeded():
    """The same image and labels give the same mask whatever set OpenCV's random state before
    (on this image its k-means start changes the mask: 200 vs 79 object pixels)."""
    import cv2

    rng = np.random.default_rng(0)
    palette, cells = rng.integers(0, 256, (12, 3)), rng.integers(0, 12, (12, 16))
    image = palette[np.kron(cells, np.ones((5, 5), int))].astype(np.uint8)
    image = np.clip(image + rng.normal(0, 20, image.shape), 0, 255).astype(np.uint8)
    labels = np.full((60, 80), cv2.GC_BGD, np.uint8)
    labels[10:50, 15:65] = cv2.GC_PR_BGD
    labels[15:45, 20:60] = cv2.GC_PR_FGD
    labels[28:32, 38:42] = cv2.GC_FGD
    first = masks.grabcut(image, labels, 3)
    for seed in (1, 2, 3):
        cv2.setRNGSeed(seed)  # other work left the random state elsewhere
        np.testing.assert_array_equal(masks.grabcut(image, labels, 3), first)
    assert not np.array_equal(masks.grabcut(image, labels, 3, seed=1), first)  # the seed is what fixes it


def test_find_object_needs_an_orbit():
    cameras = scenes.ring(8)
    with pytest.raises(UserError, match="common focus"):
        masks.find_object(cameras, np.random.default_rng(0).normal(size=(50, 3)) * 20 + 40)


@pytest.fixture(scope="module")
def auto_scene(cluttered, tmp_path_factory):
    """`relight reconstruct` of the capture with the true cameras and points as sparse/, no masks."""
    root, cameras, _, points, _, _ = cluttered
    write_colmap(cameras, root / "sparse", points=points[::3])
    out = tmp_path_factory.mktemp("auto") / "scene"
    code = main(["reconstruct", str(root), "--out", str(out), "--resolution", "64", "--texture", "128",
                 "--faces", "4000", "--gbuffer-scale", "1", "--threads", "1"])
    assert code == 0
    return out


def test_reconstruct_makes_masks_and_meshes_them(cluttered, auto_scene):
    _, cameras, truth, _, _, _ = cluttered
    info = json.loads((auto_scene / "scene.json").read_text())
    assert info["masks"] == "auto" and info["masks_made"] == 12 and info["frames_kept"] == 12
    assert info["frames_dropped"] == 0 and 0 < info["mask_area_mean"] < 0.5
    import cv2

    written = {cam.name: cv2.imread(str(auto_scene / "masks" / cam.name), cv2.IMREAD_GRAYSCALE) > 0 for cam in cameras}
    assert np.mean([iou(written[n], truth[n]) for n in truth]) > 0.9
    scene = Scene.load(auto_scene)  # the frame is the capture's (sparse/ given)
    silhouettes = {g.camera.name: g.hit for g in scene.gbuffers()}
    assert np.mean([iou(silhouettes[n], truth[n]) for n in truth]) > 0.88


def test_masks_given_and_none(cluttered, auto_scene, tmp_path, capsys):
    root, _, _, _, _, _ = cluttered
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "g"), "--masks", "given"]) == 2
    err = capsys.readouterr().err
    assert "masks: no such folder" in err and "Traceback" not in err and not (tmp_path / "g").exists()
    # --masks none and no mesh: the cameras come out, the error says the meshing failed
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "n"), "--masks", "none"]) == 2
    err = capsys.readouterr().err
    assert "mesh failed" in err and "visual hull needs masks" in err and str(tmp_path / "n") in err
    info = json.loads((tmp_path / "n" / "scene.json").read_text())
    assert info["incomplete"].startswith("mesh:") and info["registered"] == 12
    assert (tmp_path / "n" / "sparse" / "images.txt").is_file() and not (tmp_path / "n" / "mesh.ply").exists()
    with pytest.raises(UserError, match="incomplete scene"):
        Scene.load(tmp_path / "n")
    # the masks written by the auto run, copied into the capture, are used as given
    import shutil

    capture = tmp_path / "capture"
    shutil.copytree(root, capture)
    shutil.copytree(auto_scene / "masks", capture / "masks")
    assert main(["reconstruct", str(capture), "--out", str(tmp_path / "m"), "--masks", "given", "--resolution", "32",
                 "--texture", "64", "--gbuffer-scale", "0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["masks"] == "given" and result["masks_made"] == 0 and not (tmp_path / "m" / "masks").exists()


def test_a_given_mesh_registers_to_the_object_among_cluttered_points(cluttered):
    """SfM on whole frames has floor and backdrop points: the mesh registers to the object's
    (reconstruct.object_points), where all the points do not fit it."""
    from scipy.spatial.transform import Rotation

    from relight.geometry.reconstruct import Stages, object_points, register_mesh
    from relight.geometry.synthetic import object_on_floor

    _, cameras, _, points, _, on_object = cluttered
    obj, _ = object_on_floor()
    R = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    s, t = 2.5, np.array([1.0, 2.0, -3.0])  # SfM's arbitrary frame
    from relight.geometry.camera_formats import transform_cameras

    moved_cameras = transform_cameras(cameras, s, R, t)
    moved = s * points @ R.T + t
    stages = Stages()
    stages.begin("mesh", "registration test")

    def error(matrix):
        back = moved[on_object] @ matrix[:3, :3].T + matrix[:3, 3]
        return np.abs(back - points[on_object]).max()

    # all the points: ICP with scale shrinks the clutter onto part of the mesh (median distance
    # small, pose off by ~0.5): the coverage guard refuses it
    with pytest.raises(UserError, match="cover only"):
        register_mesh(obj, moved, stages)
    assert error(register_mesh(obj, object_points(moved_cameras, moved), stages)) < 0.03


def test_masks_from_a_folder_rerun_in_place(cluttered, auto_scene, tmp_path, capsys):
    """The masks a run made, corrected, are read back with --masks FOLDER — even from the scene
    being replaced (the new scene keeps a copy)."""
    import shutil

    import cv2

    root = cluttered[0]
    scene = tmp_path / "scene"
    shutil.copytree(auto_scene, scene)
    first = min((scene / "masks").glob("*.png"))
    corrected = cv2.imread(str(first), cv2.IMREAD_GRAYSCALE)
    corrected[:10] = 0  # an edit the user made
    cv2.imwrite(str(first), corrected)
    assert main(["reconstruct", str(root), "--out", str(scene), "--force", "--masks", str(scene / "masks"),
                 "--resolution", "32", "--texture", "64", "--gbuffer-scale", "0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["masks"] == "given" and result["masks_made"] == 0
    np.testing.assert_array_equal(cv2.imread(str(scene / "masks" / first.name), cv2.IMREAD_GRAYSCALE), corrected)
    (scene / "masks" / first.name).unlink()
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "x"), "--masks", str(scene / "masks")]) == 2
    assert f"masks missing for 1 of 12 images (first: {first.stem}.png)" in capsys.readouterr().err
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "x"), "--masks", str(tmp_path / "nowhere")]) == 2
    assert "--masks: expected auto, given, none or a masks folder" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _cast_shadow(obj, background, cameras, light):
    """Per view, bool [H, W]: the pixels that see the floor where `obj` hides it from `light`."""
    import trimesh

    from relight.geometry.rays import RayCaster

    both = trimesh.util.concatenate([obj, background])
    caster, blocker = RayCaster(both.vertices, both.faces), RayCaster(obj.vertices, obj.faces)
    out = {}
    for cam in cameras:
        o, d = (x.reshape(-1, 3) for x in cam.pixel_rays())
        hits = caster.intersect(o, d)
        p = o + hits.t[:, None] * d
        floor = hits.hit & (hits.face >= len(obj.faces)) & (np.abs(p[:, 1] + 0.25) < 0.02)
        dark = np.zeros(len(p), bool)
        dark[floor] = blocker.occluded(p[floor] + 1e-4 * light, np.tile(light, (int(floor.sum()), 1)), unit=True)
        out[cam.name] = dark.reshape(cam.height, cam.width)
    return out


def test_floor_seen_before_the_object_is_background(cluttered):
    """The pixels `floor_before_object` calls floor are none of the object's, and most of the
    floor's, the object's cast shadow included."""
    _, cameras, truth, points, _, _ = cluttered
    found = masks.find_object(cameras, points)
    obj, background = scenes.object_on_floor()
    light = np.array([0.6, 0.5, 0.3]) / np.linalg.norm([0.6, 0.5, 0.3])  # 40° up: a long shadow
    shadow = _cast_shadow(obj, background, cameras, light)
    seen = hidden = 0
    for cam in cameras:
        floor = masks.floor_before_object(cam, points[found.inside], found.support, 0.1 * found.radius)
        assert not (floor & truth[cam.name]).any()
        seen += (floor & shadow[cam.name]).sum()
        hidden += shadow[cam.name].sum()
    assert hidden > 1000
    assert seen > 0.7 * hidden  # the rest lies behind the object, or beside it within the hull's growth


def _masks_with(grabcut, root, cameras, points, observations, **options):
    """`make_masks` of the capture at `root` with `masks.grabcut` replaced by `grabcut`."""
    real = masks.grabcut
    masks.grabcut = grabcut
    try:
        return masks.make_masks(cameras, points, observations, lambda n: masks.read_image(root / "images" / n),
                                masks.MaskOptions(threads=1, **options))
    finally:
        masks.grabcut = real


def _share(result, region, cameras) -> float:
    """The fraction of `region`'s pixels (over the views) the masks take in."""
    return sum((result.masks[c.name] & region[c.name]).sum() for c in cameras) / sum(region[c.name].sum() for c in cameras)


def test_the_cast_shadow_is_kept_out_of_the_masks(cluttered):
    """GrabCut keeps a hard cast shadow as object when its colours fit (it does on rendered
    captures); every view agrees, so the cross-view hull keeps it too. The floor seen before the
    object is certain background, which GrabCut never relabels: the shadow stays out."""
    root, cameras, truth, points, observations, _ = cluttered
    import cv2

    obj, background = scenes.object_on_floor()
    light = np.array([0.6, 0.5, 0.3]) / np.linalg.norm([0.6, 0.5, 0.3])
    shadow = _cast_shadow(obj, background, cameras, light)
    from relight.geometry.rays import RayCaster

    # a hard shadow has no texture to match: structure from motion finds no points in it
    dark = RayCaster(obj.vertices, obj.faces).occluded(points + 1e-4 * light, np.tile(light, (len(points), 1)), unit=True)
    dark &= np.abs(points[:, 1] + 0.25) < 0.02
    observations = {name: (xy[~dark[i]], i[~dark[i]]) for name, (xy, i) in observations.items()}
    real, calls = masks.grabcut, {"n": 0}

    def shadow_keeping(image, labels, iterations=5, seed=0):  # round one, view by view, in camera order
        mask = real(image, labels, iterations, seed)
        name = cameras[calls["n"] % len(cameras)].name
        calls["n"] += 1
        return mask | (shadow[name] & (labels != cv2.GC_BGD))  # GrabCut keeps certain labels

    def run(floor):
        calls["n"] = 0
        return _masks_with(shadow_keeping, root, cameras, points, observations, floor=floor)

    def shadow_kept(result):
        return _share(result, shadow, cameras)

    without = run(False)
    assert shadow_kept(without) > 0.25  # the failure this guards against
    result = run(True)
    # what stays lies behind the object or beside it within the hull's growth (10 % of its radius)
    assert shadow_kept(result) < 0.65 * shadow_kept(without)
    scores = [iou(result.masks[cam.name], truth[cam.name]) for cam in cameras]
    assert min(scores) > 0.85 and np.mean(scores) > 0.9, scores
    assert np.mean(scores) > np.mean([iou(without.masks[c.name], truth[c.name]) for c in cameras])


@pytest.fixture(scope="module")
def shadowed(tmp_path_factory):
    """The cluttered capture with the object's hard cast shadow rendered (light 40° up)."""
    root = tmp_path_factory.mktemp("shadowed")
    obj, background = scenes.object_on_floor()
    cameras = scenes.ring(12, width=160, height=120, focal=220.0)
    light = (0.6, 0.5, 0.3)
    truth, points, observations, _ = scenes.write_cluttered_capture(root, obj, background, cameras, shadow=0.3,
                                                                    light=light)
    shadow = _cast_shadow(obj, background, cameras, np.array(light) / np.linalg.norm(light))
    return root, cameras, truth, points, observations, shadow


def test_refining_inside_the_agreed_silhouette_drops_the_cast_shadow(shadowed):
    """Round two (`MaskOptions.refine`) learns its colour models inside the silhouette the views
    agree on, which leaves out most of the floor GrabCut took in with the shadow: its masks keep
    less of the shadow and match the truth better; its certain background (outside the agreed
    silhouette, grown) holds none of the object's pixels."""
    import cv2

    root, cameras, truth, points, observations, shadow = shadowed
    real, calls = masks.grabcut, []

    def recording(image, labels, iterations=5, seed=0):
        calls.append(labels.copy())
        return real(image, labels, iterations, seed)

    def run(refine):
        calls.clear()
        return _masks_with(recording, root, cameras, points, observations, refine=refine)

    def kept(result):
        return _share(result, shadow, cameras)

    def scores(result):
        return [iou(result.masks[c.name], truth[c.name]) for c in cameras]

    without = run(False)
    result = run(True)
    assert len(calls) == 2 * len(cameras)
    for cam, labels in zip(cameras, calls[len(cameras):], strict=True):  # round two, in camera order
        assert not ((labels == cv2.GC_BGD) & truth[cam.name]).any(), cam.name
    assert kept(result) <= kept(without)
    assert np.mean(scores(result)) >= np.mean(scores(without)) and min(scores(result)) > 0.85


def test_refining_follows_the_supporting_plane(cluttered, monkeypatch):
    """`MaskOptions.refine` None (the default): GrabCut runs a second round only when a
    supporting plane was found (DTU scan 37 has none, and a second round hurts there)."""
    import dataclasses

    root, cameras, _, points, observations, _ = cluttered
    real_grabcut, real_find = masks.grabcut, masks.find_object
    calls = []

    def counting(image, labels, iterations=5, seed=0):
        calls.append(1)
        return real_grabcut(image, labels, iterations, seed)

    monkeypatch.setattr(masks, "grabcut", counting)
    for plane in (True, False):
        calls.clear()
        monkeypatch.setattr(masks, "find_object", lambda *a, **k: (lambda o: o if plane else dataclasses.replace(
            o, support=None))(real_find(*a, **k)))
        result = masks.make_masks(cameras, points, observations, lambda n: masks.read_image(root / "images" / n),
                                  masks.MaskOptions(threads=1), keep_rounds=True)
        assert len(calls) == (2 if plane else 1) * len(cameras)
        if not plane:  # round one's mask inside the agreed silhouette
            for first, silhouette, mask in result.rounds.values():
                np.testing.assert_array_equal(mask, first & silhouette)
