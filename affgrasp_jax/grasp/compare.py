"""The paper's grasp-order comparison on synthetic scenes, judged by the ground truth.

On each scene both orders of :func:`~affgrasp_jax.grasp.pipeline.grasp_scene` run on the same
mask: ``"paper"`` (candidates from the whole scene, then the mask's 3D IoU) and
``"affordancenet"`` (the cloud cropped by the mask first). Each order's top-ranked grasp is
judged by ``judge``: ``"physics"`` executes it in MuJoCo (:mod:`affgrasp_jax.grasp.physics`: lifted
and held by the target part), ``"geometric"`` checks the jaws' volumes against the exact solids
(:func:`~affgrasp_jax.grasp.success.grasp_success`); an order that returns no grasp fails that
scene with the reason ``"no_grasp"``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal, Sequence

import numpy as np

from affgrasp_jax.data.synthetic.catalogue import CLASSES
from affgrasp_jax.data.synthetic.scene import SyntheticScene, render_scene
from affgrasp_jax.grasp.candidates import GraspGroup
from affgrasp_jax.grasp.config import GraspConfig
from affgrasp_jax.grasp.filtering import Gripper
from affgrasp_jax.grasp.physics import PHYSICS_REASONS, PhysicsCriteria, PhysicsJudge
from affgrasp_jax.grasp.pipeline import grasp_scene
from affgrasp_jax.grasp.success import REASONS, SuccessCriteria, grasp_success, ground_truth_cloud

MODES = ("paper", "affordancenet")
Judge = Literal["physics", "geometric"]
JUDGES: tuple[str, ...] = ("physics", "geometric")


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % at ``z`` 1.96); ``(0, 1)`` without trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, float(centre - half)), min(1.0, float(centre + half))


def outcomes(judge: Judge) -> tuple[str, ...]:
    """A judge's outcomes, success first, then its failure reasons and ``no_grasp``."""
    return (PHYSICS_REASONS if judge == "physics" else REASONS) + ("no_grasp",)


class SceneJudge:
    """One scene's judge of ranked grasps: the reason of each, by ``judge``'s rules."""

    def __init__(
        self,
        scene: SyntheticScene,
        judge: Judge,
        cfg: GraspConfig,
        criteria: SuccessCriteria = SuccessCriteria(),
        physics: PhysicsCriteria = PhysicsCriteria(),
    ):
        if judge not in JUDGES:
            raise ValueError(f"judge must be one of {', '.join(JUDGES)}, got {judge!r}")
        self.scene, self.judge, self.criteria = scene, judge, criteria
        self.gripper = Gripper(cfg.finger_width, cfg.finger_length, cfg.approach_dist)
        if judge == "physics":
            self._physics = PhysicsJudge(scene, self.gripper, cfg.grasp_height, physics)
        else:
            self._cloud = ground_truth_cloud(scene, criteria)

    def reasons(self, grasps: GraspGroup) -> np.ndarray:
        """The outcome of every world-frame grasp of ``grasps``."""
        if self.judge == "physics":
            return self._physics.judge(grasps).reasons
        return grasp_success(self.scene, grasps, self.criteria, self.gripper, self._cloud).reasons


def synthetic_scenes(
    count: int, width: int = 112, height: int = 112, seed: int = 0, classes: Sequence[str] | None = None
) -> list[SyntheticScene]:
    """``count`` tabletop scenes with objects of ``classes`` (default all); scene ``i`` depends
    only on ``(seed, i)``, so a longer run starts with the scenes of a shorter one."""
    classes = list(CLASSES) if classes is None else list(classes)
    return [render_scene(np.random.default_rng([seed, i]), classes, width, height) for i in range(count)]


def compare_orders(
    scenes: int | Sequence[SyntheticScene] = 16,
    *,
    width: int = 112,
    height: int = 112,
    seed: int = 0,
    classes: Sequence[str] | None = None,
    masks: Sequence[np.ndarray | None] | None = None,
    cfg: GraspConfig = GraspConfig(),
    criteria: SuccessCriteria = SuccessCriteria(),
    judge: Judge = "physics",
    physics: PhysicsCriteria = PhysicsCriteria(),
    groups: Sequence[str] | None = None,
) -> dict:
    """Success of each order's best grasp over ``scenes`` (a count to render, or the scenes), by ``judge``.

    ``masks[i]`` (default: each scene's ground-truth ``target_mask``) is what both orders get
    on scene ``i``; success is always judged against the scene's true target part. ``cfg``
    sets everything but ``mode`` (sampler size, voxel, erosion). Returns a plain dict: per order
    the success rate of the best grasp, the count of each outcome (``outcomes``, success
    included) and of each failure (``failures``), the scenes with no grasp, the rate at which
    any returned grasp succeeds (affordancenet's order returns more grasps: not a like-for-like
    figure) and seconds; then one row per scene. Keys starting with ``seconds`` are timings,
    the rest is deterministic. ``judge`` names the judge in the report. ``groups[i]`` labels scene
    ``i`` (its subset, say); the report then holds the same figures per group under ``groups``.
    """
    if isinstance(scenes, int):
        scenes = synthetic_scenes(scenes, width, height, seed, classes)
    scenes = list(scenes)
    if masks is not None and len(masks) != len(scenes):
        raise ValueError(f"got {len(masks)} masks for {len(scenes)} scenes")
    if groups is not None and len(groups) != len(scenes):
        raise ValueError(f"got {len(groups)} group labels for {len(scenes)} scenes")
    names = outcomes(judge)
    orders = {mode: {"reasons": [], "any_success": [], "seconds": 0.0, "judge_seconds": 0.0} for mode in MODES}
    rows = []
    start = time.perf_counter()
    for index, scene in enumerate(scenes):
        mask = scene.target_mask if masks is None or masks[index] is None else masks[index]
        judged = SceneJudge(scene, judge, cfg, criteria, physics)
        row = {
            "index": index,
            "class": scene.target.object_class,
            "objects": len(scene.objects),
            "mask_pixels": int(np.count_nonzero(mask)),
        }
        for mode in MODES:
            tick = time.perf_counter()
            result = grasp_scene(scene.depth, scene.K, mask, scene.E, cfg=dataclasses.replace(cfg, mode=mode))
            orders[mode]["seconds"] += time.perf_counter() - tick
            if result.status != "ok":
                reason, any_success = "no_grasp", False
            else:
                tick = time.perf_counter()
                reasons = judged.reasons(result.grasps)
                orders[mode]["judge_seconds"] += time.perf_counter() - tick
                reason, any_success = str(reasons[0]), bool((reasons == "success").any())
            orders[mode]["reasons"].append(reason)
            orders[mode]["any_success"].append(any_success)
            row[mode] = reason
        rows.append(row)
    elapsed = time.perf_counter() - start
    n = max(len(scenes), 1)
    report = {
        "judge": judge,
        "scenes": len(scenes),
        "image_size": list(scenes[0].depth.shape[::-1]) if scenes else None,
        "orders": {},
        "per_scene": rows,
        "seconds_per_scene": elapsed / n,
    }
    for mode, state in orders.items():
        report["orders"][mode] = {
            **_figures(np.array(state["reasons"], dtype=str), np.array(state["any_success"], bool), names),
            "seconds_per_scene": state["seconds"] / n,
            "seconds_judging_per_scene": state["judge_seconds"] / n,
        }
    if groups is not None:
        labels = np.asarray(groups, dtype=str)
        report["groups"] = {
            str(group): {
                "scenes": int(np.sum(labels == group)),
                **{
                    mode: _figures(
                        np.array(state["reasons"], dtype=str)[labels == group],
                        np.array(state["any_success"], bool)[labels == group],
                        names,
                    )
                    for mode, state in orders.items()
                },
            }
            for group in dict.fromkeys(groups)
        }
    return report


def _figures(reasons: np.ndarray, any_success: np.ndarray, names: Sequence[str]) -> dict:
    """One order's figures over some scenes: its chosen grasps' ``reasons`` and whether any of its
    grasps succeeded, per scene."""
    successes = int(np.sum(reasons == "success"))
    return {
        "success_rate": successes / len(reasons) if len(reasons) else 0.0,
        "successes": successes,
        "success_interval": list(wilson_interval(successes, len(reasons))),
        "outcomes": {reason: int(np.sum(reasons == reason)) for reason in names},
        "failures": {reason: int(np.sum(reasons == reason)) for reason in names[1:]},
        "no_grasp_scenes": np.flatnonzero(reasons == "no_grasp").tolist(),
        "any_success_rate": float(np.mean(any_success)) if len(any_success) else 0.0,
    }


def format_comparison(report: dict) -> str:
    """The per-order figures of a :func:`compare_orders` report as a plain-text table."""
    failures = list(next(iter(report["orders"].values()))["failures"])
    header = ["order", "success", "95% interval", "any grasp ok", *failures, "s/scene"]
    lines = [header]
    for mode, figures in report["orders"].items():
        lines.append(
            [
                mode,
                f"{figures['success_rate']:.2f}",
                "{:.2f}-{:.2f}".format(*figures["success_interval"]),
                f"{figures['any_success_rate']:.2f}",
                *(str(figures["failures"][r]) for r in failures),
                f"{figures['seconds_per_scene']:.2f}",
            ]
        )
    widths = [max(len(line[k]) for line in lines) for k in range(len(header))]
    size = "x".join(map(str, report["image_size"] or []))
    title = (
        f"{report['scenes']} scenes at {size}, judged by {report['judge']}, "
        f"{report['seconds_per_scene']:.2f} s per scene in all"
    )
    return "\n".join([title] + ["  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in lines])
