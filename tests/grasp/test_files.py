"""Reading depth images and camera matrices."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from affgrasp_jax.grasp.errors import GraspError
from affgrasp_jax.grasp.files import read_depth, read_matrix


def test_depth_png_and_npy(tmp_path):
    raw = np.random.default_rng(0).integers(0, 4000, (6, 8)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "depth.png"), raw)
    np.testing.assert_array_equal(read_depth(tmp_path / "depth.png"), raw)
    np.save(tmp_path / "depth.npy", raw.astype(np.float32) / 1000)
    np.testing.assert_allclose(read_depth(tmp_path / "depth.npy"), raw / 1000, rtol=1e-6)
    np.save(tmp_path / "rgb.npy", np.zeros((2, 2, 3)))
    with pytest.raises(GraspError, match="single-channel"):
        read_depth(tmp_path / "rgb.npy")
    with pytest.raises(GraspError, match="not found"):
        read_depth(tmp_path / "missing.png")


def test_matrices_in_every_format(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.save(tmp_path / "k.npy", K)
    (tmp_path / "k.json").write_text(json.dumps(K.tolist()))
    (tmp_path / "kf.json").write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240}))
    np.savetxt(tmp_path / "k.txt", K)
    for name in ("k.npy", "k.json", "kf.json", "k.txt"):
        np.testing.assert_array_equal(read_matrix(tmp_path / name, (3, 3)), K)
    with pytest.raises(GraspError, match="expected 4 x 4"):
        read_matrix(tmp_path / "k.txt", (4, 4))
    (tmp_path / "bad.json").write_text('{"a": 1}')
    with pytest.raises(GraspError, match="numeric matrix|expected"):
        read_matrix(tmp_path / "bad.json", (3, 3))
