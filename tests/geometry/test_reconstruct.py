"""`relight reconstruct` end to end on a tiny synthetic capture (known cameras and object),
its errors, and pycolmap SfM on a downscaled subset of the real DTU capture."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from relight.cli import main
from relight.files import shared_data
from relight.geometry import camera_formats, capture, sfm
from relight.geometry.cameras import read_colmap, write_colmap
from relight.geometry.scene import Scene
from tests.geometry import scenes

DTU = shared_data("capture", "dtu_scan37")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A capture with masks and the true cameras as sparse/, and the scene built from it."""
    root = tmp_path_factory.mktemp("capture")
    mesh, _ = scenes.blob_and_ball()
    cameras = scenes.ring(10, width=120, height=90, focal=130.0)
    scenes.write_capture(root, mesh, cameras)
    write_colmap(cameras, root / "sparse", points=mesh.vertices[::50])
    out = root.parent / "scene"
    code = main(["reconstruct", str(root), "--out", str(out), "--resolution", "64", "--texture", "128",
                 "--faces", "4000", "--gbuffer-scale", "1", "--json"])
    assert code == 0
    return root, out, mesh, cameras


def test_scene_folder(synthetic):
    _, out, _, cameras = synthetic
    info = json.loads((out / "scene.json").read_text())
    for key in ("images", "registered", "points", "faces", "texels", "sfm", "mesh"):
        assert key in info
    assert info["images"] == info["registered"] == 10 and info["sfm"] == "given" and info["mesh"] == "visual_hull"
    assert 0 < info["faces"] <= 4000 and info["texels"] > 0
    assert not list(out.parent.glob(".scene.tmp-*")), "the temporary build folder is gone"
    scene = Scene.load(out)
    assert len(scene.cameras) == 10 and scene.mesh.resolution == 128
    # The capture's cameras were given: the scene keeps their frame.
    np.testing.assert_allclose(scene.cameras[3].R, cameras[3].R, atol=1e-9)


def test_scene_mesh_reprojects_onto_the_masks(synthetic):
    root, out, _, _ = synthetic
    scene = Scene.load(out)
    cap = capture.open_capture(root)
    for g in scene.gbuffers():
        mask = capture.read_mask(cap, g.camera.name)
        iou = (mask & g.hit).sum() / (mask | g.hit).sum()
        assert iou > 0.97, (g.camera.name, iou)


def test_novel_views_are_cast(synthetic):
    _, out, _, _ = synthetic
    scene = Scene.load(out)
    novel = scenes.look_at([0.0, 3.0, 0.5], width=64, height=48, focal=70.0, name="top.png")
    stored = scene.cameras[0]
    g_novel, g_stored = scene.gbuffers([novel, stored])
    assert g_novel.camera is novel and 0.05 < g_novel.hit.mean() < 0.95
    assert (g_novel.normal[g_novel.hit] @ [0, 1, 0] > -0.2).mean() > 0.95  # seen from above
    # The stored view: the same as casting it now, up to the float16 barycentrics.
    (fresh,) = __import__("relight.geometry.gbuffer", fromlist=["cast"]).cast(scene.mesh, [stored])
    np.testing.assert_array_equal(g_stored.face, fresh.face)
    assert np.abs(g_stored.position - fresh.position).max() < 1e-3


def test_json_summary_on_stdout(synthetic, tmp_path, capsys):
    root, _, _, _ = synthetic
    code = main(["reconstruct", str(root), "--out", str(tmp_path / "s"), "--resolution", "32", "--texture", "64",
                 "--gbuffer-scale", "0", "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["stage_times"]) == {"capture", "sfm", "mesh", "clean", "atlas"}
    assert result["time_s"] >= sum(result["stage_times"].values()) * 0.99

    # the library function the command runs (and train calls) builds the same scene
    from relight.geometry.reconstruct import ReconstructOptions, reconstruct

    options = ReconstructOptions(resolution=32, texture=64, gbuffer_scale=0.0)
    direct = reconstruct(root, tmp_path / "d", options)
    untimed = lambda r: {k: v for k, v in r.items() if k not in ("time_s", "stage_times", "out")}  # noqa: E731
    assert untimed(direct) == untimed(result)
    saved = [json.loads((tmp_path / name / "scene.json").read_text()) for name in ("s", "d")]
    assert untimed(saved[0]) == untimed(saved[1]) and saved[0]["options"] == options.to_dict()


def test_user_errors(synthetic, tmp_path, capsys):
    root, out, _, _ = synthetic
    assert main(["reconstruct", str(root), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "masks" / "004.png").unlink()
    assert main(["reconstruct", str(broken), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "masks missing" in err and "004.png" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()
    shutil.rmtree(broken / "masks")  # without masks/ they are made (test_masks); unless asked for
    assert main(["reconstruct", str(broken), "--out", str(tmp_path / "x"), "--masks", "given"]) == 2
    assert "--masks given needs the capture's masks" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "x"), "--texture", "3"]) == 2
    assert "--texture" in capsys.readouterr().err


def test_given_mesh_is_registered_to_the_sparse_points():
    """SfM frames are arbitrary: points in a moved frame are brought back onto the mesh."""
    from scipy.spatial.transform import Rotation

    from relight.geometry.reconstruct import Stages, register_mesh

    mesh = scenes.brick_and_ball()  # asymmetric, unlike the blob
    points = mesh.sample(400, seed=1)
    points = points[points[:, 1] > -0.2]  # the cameras do not see the bottom
    R = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    moved = 2.5 * points @ R.T + [1.0, 2.0, -3.0]
    stages = Stages()
    stages.begin("mesh", "registration test")
    matrix = register_mesh(mesh, moved, stages)
    back = moved @ matrix[:3, :3].T + matrix[:3, 3]
    assert np.abs(back - points).max() < 0.02


@pytest.mark.skipif(not DTU.is_dir(), reason="shared DTU capture not present")
def test_sfm_on_a_dtu_subset(tmp_path):
    """8 neighbouring DTU photos at 1/4 size: pycolmap registers them all and the poses match
    the calibration (the full-size, 49-view check is the slow test / experiment)."""
    import cv2

    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    names = [f"{i:06d}.png" for i in range(8)]
    for name in names:
        image = cv2.imread(str(DTU / "images" / name.replace(".png", ".jpg")))
        mask = cv2.imread(str(DTU / "masks" / name), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(tmp_path / "images" / name), cv2.resize(image, (400, 300), interpolation=cv2.INTER_AREA))
        cv2.imwrite(str(tmp_path / "masks" / name), cv2.resize(mask, (400, 300), interpolation=cv2.INTER_AREA))
    cap = capture.open_capture(tmp_path)
    model = sfm.structure_from_motion(cap.image_dir, cap.names, tmp_path / "work", masks=capture.read_masks(cap),
                            max_features=2048)
    assert model.num_reg_images() == 8
    model.write_text(str(tmp_path / "work"))
    estimate = read_colmap(tmp_path / "work")
    truth = camera_formats.read_idr(DTU / "cameras_sphere.npz", 1600, 1200,
                                    names=[f"{i:06d}.png" for i in range(49)])
    truth = [cam.scaled(0.25) for cam in truth[:8]]
    # The 8 centres lie on a short arc: align by orientations (see pose_errors).
    errors = camera_formats.pose_errors(estimate, truth, align="poses")
    assert errors["median_rotation_deg"] < 1.5, errors["rotation_deg"]
    assert errors["median_center_error"] < 0.05, errors["center_error"]  # unit-sphere frame


def _scene_files(folder):
    """The scene's files and bytes, scene.json without its timings and its own path."""
    files = {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
    info = json.loads(files.pop("scene.json"))
    return files, {k: v for k, v in info.items() if k not in ("time_s", "stage_times")}


def test_saved_config_replays_the_reconstruction(synthetic, tmp_path, capsys):
    """SCENE/config.yaml holds the resolved options and the capture; `--config` of it builds
    the same scene (same mesh, atlas, cameras, byte for byte); flags beat the file."""
    import yaml

    root, _, _, _ = synthetic
    assert main(["reconstruct", str(root), "--out", str(tmp_path / "a"), "--resolution", "32", "--texture", "64",
                 "--gbuffer-scale", "0"]) == 0
    saved = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    assert saved["capture"] == str(root) and saved["mesh"] is None
    assert (saved["resolution"], saved["texture"], saved["gbuffer_scale"], saved["faces"]) == (32, 64, 0.0, 100_000)
    assert main(["reconstruct", "--config", str(tmp_path / "a" / "config.yaml"), "--out", str(tmp_path / "b")]) == 0
    assert _scene_files(tmp_path / "b") == _scene_files(tmp_path / "a")
    assert main(["reconstruct", "--config", str(tmp_path / "a" / "config.yaml"), "--out", str(tmp_path / "c"),
                 "--texture", "32", "--set", "faces=500"]) == 0
    again = yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())
    assert (again["texture"], again["faces"], again["resolution"]) == (32, 500, 32)
    assert json.loads((tmp_path / "c" / "scene.json").read_text())["options"]["texture"] == 32


@pytest.mark.parametrize(
    "text, extra, message",
    [
        ("voxels: 32\n", (), "c.yaml: voxels: unknown config key"),
        ("faces: many\n", (), "c.yaml: faces: expected an integer"),
        ("mesh: [a, b]\n", (), "c.yaml: mesh: expected a path"),
        ("capture: null\n", (), "CAPTURE: required"),
        ("", ("--set", "min_views=lots"), "min_views: expected a number"),
        ("capture: nowhere\n", ("--set", "texture=0"), "--texture: value 0 out of range"),
    ],
)
def test_bad_configs_name_the_file_or_key(tmp_path, capsys, text, extra, message):
    (tmp_path / "c.yaml").write_text(text)
    capsys.readouterr()
    status = main(["reconstruct", "--config", str(tmp_path / "c.yaml"), *extra, "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]
