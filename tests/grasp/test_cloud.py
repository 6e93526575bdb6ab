"""Back-projection, sub-clouds, voxel grids and point-cloud files."""

from __future__ import annotations

import numpy as np
import pytest

from affgrasp_jax.grasp import backproject, open3d
from affgrasp_jax.grasp.cloud import read_cloud, subcloud, voxel_downsample, write_cloud
from affgrasp_jax.grasp.errors import GraspError
from affgrasp_jax.grasp.view import project

K = np.array([[100.0, 0.0, 32.0], [0.0, 120.0, 24.0], [0.0, 0.0, 1.0]])
# Camera 0.5 m above the world origin looking straight down.
E = np.array([[1.0, 0, 0, 0.1], [0, -1, 0, 0.2], [0, 0, -1, 0.5], [0, 0, 0, 1]])


def test_backproject_follows_the_pinhole_model_and_extrinsics():
    depth = np.full((48, 64), 2.0)
    points, valid = backproject(depth, K)
    assert valid.all() and points.shape == (48, 64, 3)
    row, col = 5, 10  # pixel (u, v) = (column, row)
    np.testing.assert_allclose(points[row, col], [(col - 32) * 2 / 100, (row - 24) * 2 / 120, 2.0])
    world, _ = backproject(depth, K, E)
    np.testing.assert_allclose(world, points @ E[:3, :3].T + E[:3, 3])


def test_depth_scale_and_invalid_depth():
    raw = np.full((4, 5), 1000, dtype=np.uint16)
    raw[0, 0] = 0
    points, valid = backproject(raw, K, depth_scale=0.001)
    np.testing.assert_allclose(points[1, 1, 2], 1.0)
    assert not valid[0, 0] and np.isnan(points[0, 0]).all()
    depth = np.array([[1.0, np.nan, np.inf, -1.0, 9.0]])
    _, valid = backproject(depth, K, max_depth=5.0)
    assert valid.tolist() == [[True, False, False, False, False]]
    _, valid = backproject(np.zeros((3, 3)), K)
    assert not valid.any()


def test_backprojected_points_project_back_to_their_pixels():
    depth = np.random.default_rng(0).uniform(0.3, 1.0, (48, 64))
    points, _ = backproject(depth, K, E)
    pixels, in_front = project(points, K, E)
    v, u = np.mgrid[0:48, 0:64]
    assert in_front.all()
    np.testing.assert_allclose(pixels, np.stack([u, v], axis=-1), atol=1e-9)


@pytest.mark.parametrize("bad_K", [np.eye(2), np.diag([0.0, 1.0, 1.0]), np.array([[1, 0, 0], [0, 1, 0], [1, 0, 1.0]])])
def test_bad_intrinsics_are_rejected(bad_K):
    with pytest.raises(GraspError, match="intrinsics"):
        backproject(np.ones((2, 2)), bad_K)


def test_bad_extrinsics_and_depth_are_rejected():
    with pytest.raises(GraspError, match="4 x 4"):
        backproject(np.ones((2, 2)), K, np.eye(3))
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    with pytest.raises(GraspError, match="rotation"):
        backproject(np.ones((2, 2)), K, sheared)
    with pytest.raises(GraspError, match="H x W"):
        backproject(np.ones((2, 2, 3)), K)


def test_subcloud_selects_valid_masked_points():
    depth = np.ones((4, 4))
    depth[0, 1] = 0
    points, valid = backproject(depth, K)
    mask = np.zeros((4, 4), bool)
    mask[0, :2] = True
    np.testing.assert_array_equal(subcloud(points, valid, mask), points[0, :1])
    with pytest.raises(GraspError, match="mask shape"):
        subcloud(points, valid, np.ones((3, 4)))


def test_voxel_downsample_matches_open3d():
    points = np.random.default_rng(1).uniform(-0.1, 0.2, (5000, 3))
    grid = voxel_downsample(points, 0.02)
    o3d = open3d()
    expected = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(0.02).points)
    ours = grid.points[np.lexsort(grid.points.T)]
    theirs = expected[np.lexsort(expected.T)]
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    flags = np.zeros(len(points), bool)
    flags[0] = True
    assert grid.any_of(flags).sum() == 1 and grid.any_of(flags)[grid.inverse[0]]


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_cloud_files_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(2)
    points, colors = rng.uniform(-1, 1, (100, 3)), rng.uniform(0, 1, (100, 3))
    path = write_cloud(tmp_path / f"scene{suffix}", points, colors)
    read_points, read_colors, normals = read_cloud(path)
    np.testing.assert_allclose(read_points, points, atol=1e-6)
    np.testing.assert_allclose(read_colors, colors, atol=1 / 255)
    assert normals is None
    with pytest.raises(GraspError, match="not found"):
        read_cloud(tmp_path / f"missing{suffix}")
    with pytest.raises(GraspError, match=".ply or .pcd"):
        read_cloud(tmp_path / "scene.xyz")
