"""``GraspConfig``: every number of the grasp pipeline, with its named presets."""

from __future__ import annotations

import dataclasses
from typing import Literal

from affgrasp_jax.config import ConfigError, register_preset


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Gripper, filters, ranking and sampler of ``grasp_scene``; lengths in metres.

    The gripper numbers and thresholds default to graspnet-baseline's model-free collision
    detector. ``mode="paper"`` takes candidates from the whole scene and filters them by the
    mask; ``mode="affordancenet"`` crops the cloud by the mask first and samples on the crop.
    """

    mode: Literal["paper", "affordancenet"] = "paper"
    depth_scale: float = 1.0  # metres per raw depth unit (0.001 for millimetre PNGs)
    max_depth: float = 5.0  # farther depth counts as invalid
    voxel_size: float = 0.005  # scene downsampling, collision and 3D-IoU voxels
    finger_width: float = 0.01
    finger_length: float = 0.06
    approach_dist: float = 0.03  # corridor behind the palm that must be free
    collision_thresh: float = 0.05  # points in the gripper / its volume in voxels above this collides
    empty_thresh: float = 0.01  # points between the jaws / that volume in voxels below this is empty
    drop_empty: bool = True
    min_width: float = 0.0
    max_width: float = 0.1
    mask_erode_px: int = 0  # shrink the mask first, away from depth edges that mix in background
    min_iou: float = 0.0  # keep grasps whose closing-volume IoU with the target exceeds this
    top_k: int = 40  # then the top-K of those by IoU
    # what orders the survivors (and NMS): the grasp score, or the score times the share of what
    # lies between the jaws that is the target ("purity": fewer closes on a neighbouring part)
    rank: Literal["score", "purity"] = "purity"
    nms_translation: float = 0.03
    nms_rotation_deg: float = 30.0
    num_seeds: int = 1500  # sampler: surface points that seed grasps
    num_angles: int = 8  # closing directions per seed (22.5 degrees apart: clear of the NMS angle)
    grasp_depths: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04)
    grasp_height: float = 0.02
    width_margin: float = 0.005  # clearance added on each side of the part between the jaws
    normal_radius: float = 0.015  # neighbourhood of the normal estimate
    min_support: int = 3  # fewest scene voxels between the jaws of a sampled grasp
    seed: int = 0

    def __post_init__(self):
        positive = (
            "depth_scale",
            "max_depth",
            "voxel_size",
            "finger_width",
            "finger_length",
            "grasp_height",
            "normal_radius",
            "nms_translation",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"GraspConfig.{name} must be positive, got {getattr(self, name)}")
        if self.rank not in ("score", "purity"):
            raise ConfigError(f"GraspConfig.rank must be score or purity, got {self.rank!r}")
        if not 0 <= self.min_width <= self.max_width:
            raise ConfigError(f"GraspConfig needs 0 <= min_width <= max_width, got {self.min_width}, {self.max_width}")
        for name in ("top_k", "num_seeds", "num_angles", "min_support"):
            if getattr(self, name) < 1:
                raise ConfigError(f"GraspConfig.{name} must be at least 1, got {getattr(self, name)}")
        if self.mask_erode_px < 0 or self.approach_dist < 0 or self.width_margin < 0:
            raise ConfigError("GraspConfig.mask_erode_px, approach_dist and width_margin must be >= 0")
        if not self.grasp_depths or any(not 0 < d < self.finger_length for d in self.grasp_depths):
            raise ConfigError(f"GraspConfig.grasp_depths must lie in (0, finger_length), got {self.grasp_depths}")


register_preset(GraspConfig, "affordancenet")(lambda: GraspConfig(mode="affordancenet"))
register_preset(GraspConfig, "fast")(lambda: GraspConfig(num_seeds=400, num_angles=4, grasp_depths=(0.02,)))
