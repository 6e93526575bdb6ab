"""The grasp pipeline: from a depth image and a part mask to ranked grasps, in either order.

``mode="paper"`` (AffordanceGrasp-R1): candidates come from the whole scene (given, or sampled
on the whole cloud); those that break the width limits or collide with the whole scene are
dropped, and so are empty ones; the rest are scored by the 3D IoU of their closing volume with
the target region of the mask's sub-cloud S_hat; the top-K by IoU are ranked by grasp score and
thinned by NMS. ``mode="affordancenet"`` (its baseline): the cloud is cropped to S_hat first and
candidates are sampled and collision-checked on the crop only, then ranked by score and NMS.

Either way the survivors are finally measured against the whole scene (collision and IoU), so
the two orders can be compared on the same footing; ``counts`` records how many grasps are
left after each stage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import cv2
import numpy as np

from affgrasp_jax.grasp.candidates import GraspGroup
from affgrasp_jax.grasp.cloud import backproject, check_rigid, estimate_normals, voxel_downsample
from affgrasp_jax.grasp.config import GraspConfig
from affgrasp_jax.grasp.errors import GraspError
from affgrasp_jax.grasp.filtering import (
    Gripper,
    closing_iou,
    collides,
    gripper_counts,
    is_empty,
    top_k_by_iou,
    width_ok,
)
from affgrasp_jax.grasp.nms import nms_indices
from affgrasp_jax.grasp.sampler import sample_grasps


@dataclass(frozen=True)
class GraspResult:
    """Ranked grasps (best first) with their whole-scene IoU and collision, and stage counts.

    ``status`` is ``"ok"``, ``"no_target"`` (the mask selects no valid point) or ``"no_grasp"``
    (every candidate was filtered out; ``message`` names the stage).
    """

    mode: str
    status: str
    message: str
    grasps: GraspGroup = field(default_factory=GraspGroup)
    ious: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scene_collision: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def best(self) -> GraspGroup | None:
        """The chosen grasp as a one-row group, or None."""
        return self.grasps[:1] if len(self.grasps) else None

    def to_dict(self, max_grasps: int = 5) -> dict:
        """JSON-ready summary: the best grasp, up to ``max_grasps`` ranked grasps, the counts."""
        rows = [self._grasp_dict(i) for i in range(min(max_grasps, len(self.grasps)))]
        return {
            "mode": self.mode,
            "status": self.status,
            "message": self.message,
            "best": rows[0] if rows else None,
            "grasps": rows,
            "counts": dict(self.counts),
        }

    def to_json(self, max_grasps: int = 5) -> str:
        """:meth:`to_dict` as indented JSON text."""
        return json.dumps(self.to_dict(max_grasps), indent=2)

    def _grasp_dict(self, i: int) -> dict:
        g = self.grasps
        return {
            "score": float(g.scores[i]),
            "width": float(g.widths[i]),
            "height": float(g.heights[i]),
            "depth": float(g.depths[i]),
            "iou": float(self.ious[i]),
            "collides_with_scene": bool(self.scene_collision[i]),
            "translation": g.translations[i].tolist(),
            "rotation": g.rotation_matrices[i].tolist(),
            "pose": g.poses()[i].tolist(),
        }


def target_mask(mask: np.ndarray, shape: tuple[int, ...], erode_px: int = 0) -> np.ndarray:
    """The mask as booleans of the depth's shape, optionally eroded by ``erode_px`` pixels."""
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise GraspError(f"mask shape {mask.shape} does not match the depth shape {shape}")
    mask = mask != 0
    if erode_px > 0:
        kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        mask = cv2.erode(mask.astype(np.uint8), kernel, borderValue=0) > 0
    return mask


def grasp_scene(
    depth: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray,
    E: np.ndarray | None = None,
    candidates: GraspGroup | None = None,
    cfg: GraspConfig = GraspConfig(),
) -> GraspResult:
    """Ranked grasps on the mask's part of an RGB-D scene (``E`` camera-to-world, world-frame grasps).

    Raises ``GraspError`` on a bad shape or pose, or when no depth pixel is valid.
    """
    E = np.eye(4) if E is None else check_rigid(E)
    points, valid = backproject(depth, K, E, cfg.depth_scale, cfg.max_depth)
    if not valid.any():
        raise GraspError("depth has no valid pixel (every value is zero, NaN, inf or beyond max_depth)")
    target = target_mask(mask, valid.shape, cfg.mask_erode_px) & valid
    return grasp_cloud(points[valid], target[valid], E[:3, 3], candidates, cfg)


def grasp_cloud(
    points: np.ndarray,
    target: np.ndarray,
    viewpoint: np.ndarray,
    candidates: GraspGroup | None = None,
    cfg: GraspConfig = GraspConfig(),
) -> GraspResult:
    """:func:`grasp_scene` on a world-frame cloud whose S_hat points are flagged by ``target``.

    ``viewpoint`` (the camera centre) orients the normals of the sampler.
    """
    points = np.asarray(points, np.float64)
    target = np.asarray(target, bool)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise GraspError(f"the scene cloud must be a non-empty N x 3 array, got shape {points.shape}")
    if target.shape != (len(points),):
        raise GraspError(f"target flags must hold one value per point ({len(points)}), got shape {target.shape}")
    counts = {"scene_points": len(points), "target_points": int(target.sum())}
    if not target.any():
        return GraspResult(
            cfg.mode, "no_target", "no target region: the mask selects no valid depth point", counts=counts
        )
    gripper = Gripper(cfg.finger_width, cfg.finger_length, cfg.approach_dist)
    scene = voxel_downsample(points, cfg.voxel_size)
    scene_target = scene.any_of(target)
    if cfg.mode == "paper":
        cloud, cloud_target = scene.points, scene_target
    else:
        cloud = voxel_downsample(points[target], cfg.voxel_size).points
        cloud_target = np.ones(len(cloud), bool)
    counts["scene_voxels"], counts["target_voxels"] = len(scene.points), int(scene_target.sum())

    if candidates is None:
        normals = estimate_normals(cloud, cfg.normal_radius, viewpoint)
        candidates = sample_grasps(cloud, normals, cfg)
    grasps = candidates
    counts["candidates"] = len(grasps)
    stages = ["candidates"]

    def stage(name: str, keep: np.ndarray) -> None:
        nonlocal grasps
        grasps = grasps[keep]
        counts[name] = len(grasps)
        stages.append(name)

    stage("width_ok", width_ok(grasps, cfg.min_width, cfg.max_width))
    measured = gripper_counts(grasps, cloud, cloud_target, gripper)
    free = ~collides(measured, grasps, cfg.voxel_size, cfg.collision_thresh, gripper)
    filled = ~is_empty(measured, grasps, cfg.voxel_size, cfg.empty_thresh, gripper) | (not cfg.drop_empty)
    stage("collision_free", free)
    stage("non_empty", filled[free])
    if cfg.mode == "paper":
        iou = closing_iou(measured, int(cloud_target.sum()))[free][filled[free]]
        counts["iou_above_min"] = int((iou > cfg.min_iou).sum())
        stages.append("iou_above_min")
        stage("top_k", top_k_by_iou(iou, cfg.top_k, cfg.min_iou))
    if cfg.rank == "purity":
        held = gripper_counts(grasps, cloud, cloud_target, gripper)
        grasps = GraspGroup(grasps.array.copy())
        grasps.array[:, 0] *= held.closing_target / np.maximum(held.closing, 1)
    stage("after_nms", nms_indices(grasps, cfg.nms_translation, cfg.nms_rotation_deg))

    final = gripper_counts(grasps, scene.points, scene_target, gripper)
    result = dict(
        grasps=grasps,
        counts=counts,
        ious=closing_iou(final, counts["target_voxels"]),
        scene_collision=collides(final, grasps, cfg.voxel_size, cfg.collision_thresh, gripper),
    )
    if len(grasps) == 0:
        lost = next(s for s in stages if counts[s] == 0)
        return GraspResult(cfg.mode, "no_grasp", f"no grasp left after the {lost!r} stage", **result)
    return GraspResult(cfg.mode, "ok", "", **result)
