"""Open3D imports through the project's one entry point, also where the system lacks libusb."""

from __future__ import annotations

import subprocess
import sys


def test_open3d_imports_in_a_fresh_interpreter():
    code = (
        "import affgrasp_jax.grasp\n"
        "from affgrasp_jax.grasp._open3d import open3d\n"
        "o3d = open3d()\n"
        "cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))\n"
        "print(len(cloud.points))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "2"
