"""Reading the grasp command's inputs: depth images and camera matrices."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from affgrasp_jax.grasp.errors import GraspError


def read_depth(path: str | Path) -> np.ndarray:
    """Raw depth (H x W) from ``.npy`` or a single-channel image (16-bit PNG, TIFF, EXR).

    Values are returned as stored; multiply by ``depth_scale`` for metres (0.001 for the usual
    millimetre PNGs).
    """
    path = Path(path)
    if not path.is_file():
        raise GraspError(f"{path}: depth file not found")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except ValueError as err:
            raise GraspError(f"{path}: not a plain numeric .npy array ({err})") from None
    else:
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if depth is None:
            raise GraspError(f"{path}: not a readable image")
    if depth.ndim != 2:
        raise GraspError(f"{path}: depth must be a single-channel H x W image, got shape {depth.shape}")
    return depth


def read_matrix(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A ``shape`` float64 matrix from ``.npy``, ``.json`` (nested or flat list) or whitespace text.

    For 3 x 3 intrinsics a JSON object ``{"fx", "fy", "cx", "cy"}`` is accepted as well.
    """
    path = Path(path)
    if not path.is_file():
        raise GraspError(f"{path}: matrix file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            values = np.load(path, allow_pickle=False)
        elif suffix == ".json":
            data = json.loads(path.read_text())
            if isinstance(data, dict) and shape == (3, 3) and {"fx", "fy", "cx", "cy"} <= set(data):
                data = [[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]]
            values = np.asarray(data, dtype=np.float64)
        else:
            values = np.loadtxt(path, dtype=np.float64)
    except (ValueError, TypeError) as err:
        raise GraspError(f"{path}: not a numeric matrix ({err})") from None
    values = np.asarray(values, dtype=np.float64)
    if values.size != shape[0] * shape[1]:
        raise GraspError(f"{path}: expected {shape[0]} x {shape[1]} numbers, got shape {values.shape}")
    return values.reshape(shape)
