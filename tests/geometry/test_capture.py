"""Capture folder validation: the errors name the file and the problem."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from relight.errors import UserError
from relight.geometry import capture


def _capture(tmp_path, sizes=((40, 30), (40, 30), (40, 30)), masks=True):
    (tmp_path / "images").mkdir()
    if masks:
        (tmp_path / "masks").mkdir()
    for i, (w, h) in enumerate(sizes):
        cv2.imwrite(str(tmp_path / "images" / f"{i:02d}.jpg"), np.full((h, w, 3), 100, np.uint8))
        if masks:
            mask = np.zeros((h, w), np.uint8)
            mask[5:20, 10:30] = 200
            cv2.imwrite(str(tmp_path / "masks" / f"{i:02d}.png"), mask)
    return tmp_path


def test_valid_capture(tmp_path):
    cap = capture.open_capture(_capture(tmp_path))
    assert cap.names == ["00.jpg", "01.jpg", "02.jpg"] and (cap.width, cap.height) == (40, 30)
    assert cap.sparse_dir is None and cap.mesh_path is None
    masks = capture.read_masks(cap)
    assert masks["01.jpg"].dtype == bool and masks["01.jpg"].sum() == 15 * 20


def test_missing_images_folder(tmp_path):
    with pytest.raises(UserError, match="images"):
        capture.open_capture(tmp_path)


def test_mixed_sizes(tmp_path):
    with pytest.raises(UserError, match="mixed sizes.*01.jpg is 41x30"):
        capture.open_capture(_capture(tmp_path, sizes=((40, 30), (41, 30), (40, 30))))


def test_missing_masks(tmp_path):
    _capture(tmp_path)
    (tmp_path / "masks" / "02.png").unlink()
    with pytest.raises(UserError, match="masks missing for 1 of 3 images.*02.png"):
        capture.open_capture(tmp_path)


def test_mask_of_wrong_size_and_unreadable_image(tmp_path):
    _capture(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "01.png"), np.zeros((10, 10), np.uint8))
    cap = capture.open_capture(tmp_path)
    with pytest.raises(UserError, match="01.png: mask is 10x10"):
        capture.read_masks(cap)
    (tmp_path / "images" / "00.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(UserError, match="00.jpg: cannot read"):
        capture.open_capture(tmp_path)
