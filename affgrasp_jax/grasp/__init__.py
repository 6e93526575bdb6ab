"""Affordance-aware grasping: point clouds, grasp candidates, filtering and ranking."""

from affgrasp_jax.grasp._open3d import open3d

__all__ = ["open3d"]
