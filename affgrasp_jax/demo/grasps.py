"""The demo's grasp stage: the paper's candidate order against AffordanceNet's on the predicted masks.

The scenes are the first ``DemoConfig.grasp_scenes`` samples of ``synth_val_seen``, re-rendered
(``data.synthetic.scene_of``) for the geometry their files do not keep, so each chosen grasp is
judged against the true parts by ``DemoConfig.grasp_judge`` (``grasp.physics`` executes it in MuJoCo).
Both orders run on the masks the last ablation
row predicted, and again on the true masks (what the orders do with a perfect segmenter). The first
scenes are drawn (``views/``): the mask, boxes and points and the chosen grasp, and that grasp
on the true part mask executed in MuJoCo, phase by phase (``*_executed.png``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from affgrasp_jax.data.ragnet import open_subset
from affgrasp_jax.data.sample import AffordanceSample, read_mask
from affgrasp_jax.data.synthetic import scene_of
from affgrasp_jax.demo.config import GRASP_SPLITS
from affgrasp_jax.eval.evaluate import MASKS_DIR, SAMPLES_DIR, read_records
from affgrasp_jax.grasp.compare import MODES, compare_orders
from affgrasp_jax.grasp.filtering import Gripper
from affgrasp_jax.grasp.physics import PhysicsJudge
from affgrasp_jax.grasp.physics_view import execution_strip
from affgrasp_jax.grasp.pipeline import grasp_scene
from affgrasp_jax.grasp.view import render_grasp_view, write_png

VIEWS = 4  # scenes drawn into PNG views
BOX_COLOUR, POINT_COLOUR = (0, 160, 255), (255, 255, 0)


def sample_index(sample: AffordanceSample) -> int:
    """The split index of a synthetic sample (its files are ``<split>_<index>.*``)."""
    return int(Path(sample.mask_path).stem.rsplit("_", 1)[1])


def predicted_mask(eval_dir: Path, subset: str, sample: AffordanceSample, shape: tuple[int, int]) -> np.ndarray:
    """The mask an ablation row wrote for ``sample`` of ``subset`` (all False where it wrote none: an
    unparsed answer)."""
    path = eval_dir / MASKS_DIR / subset / f"{sample.sample_id}.png"
    return read_mask(path) if path.is_file() else np.zeros(shape, bool)


def grasp_rows(cfg: Any, data: Path, eval_dir: Path, views: Path) -> dict[str, Any]:
    """``compare_orders`` on the predicted and on the true masks of the first ``cfg.grasp_scenes``
    scenes of each of ``cfg.grasp_subsets`` (pooled, and per subset under ``subsets``); PNG views of
    the first subset's first scenes."""
    samples, scenes, masks, groups = [], [], [], []
    for subset in cfg.grasp_subsets:
        chosen = open_subset(data, subset).samples[: cfg.grasp_scenes]
        for sample in chosen:
            scene = scene_of(cfg.synth, GRASP_SPLITS[subset], sample_index(sample))
            samples.append(sample)
            scenes.append(scene)
            masks.append(predicted_mask(eval_dir, subset, sample, scene.target_mask.shape))
            groups.append(subset)
    predicted = compare_orders(scenes, masks=masks, cfg=cfg.grasp, judge=cfg.grasp_judge, groups=groups)
    truth = compare_orders(scenes, cfg=cfg.grasp, judge=cfg.grasp_judge, groups=groups)
    first = cfg.grasp_subsets[0]
    records = {r["id"]: r for r in read_records(eval_dir / SAMPLES_DIR / f"{first}.jsonl")}
    shown = [(s, scene, mask) for s, scene, mask, g in zip(samples, scenes, masks, groups) if g == first][:VIEWS]
    drawn = [
        write_view(views / f"{s.sample_id}.png", scene, mask, records.get(s.sample_id), cfg.grasp)
        for s, scene, mask in shown
    ]
    executed = [
        path
        for s, scene, _ in shown
        if (path := write_execution(views / f"{s.sample_id}_executed.png", scene, cfg.grasp)) is not None
    ]
    return {
        "judge": cfg.grasp_judge,
        "scenes": len(scenes),
        "orders": predicted["orders"],
        "true_masks": truth["orders"],
        "subsets": {
            name: {
                "scenes": group["scenes"],
                "orders": {mode: group[mode] for mode in MODES},
                "true_masks": {mode: truth["groups"][name][mode] for mode in MODES},
            }
            for name, group in predicted["groups"].items()
        },
        "per_scene": [dict(row, subset=g) for row, g in zip(predicted["per_scene"], groups)],
        "views": [str(p) for p in drawn],
        "executions": [str(p) for p in executed],
    }


def write_view(path: Path, scene: Any, mask: np.ndarray, record: dict[str, Any] | None, grasp_cfg: Any) -> Path:
    """The scene with the predicted mask, its boxes and points, the true part outlined, and the
    paper order's chosen grasp."""
    result = grasp_scene(scene.depth, scene.K, mask, scene.E, cfg=dataclasses.replace(grasp_cfg, mode="paper"))
    image = render_grasp_view(
        scene.rgb,
        scene.K,
        mask,
        result.grasps[:1],
        scene.E,
        others=0,
        finger_length=grasp_cfg.finger_length,
        finger_width=grasp_cfg.finger_width,
    )
    contours, _ = cv2.findContours(scene.target_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (255, 255, 255), 1)
    for box in (record or {}).get("boxes", []):
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(image, (x1, y1), (x2, y2), BOX_COLOUR, 1)
    for x, y in (record or {}).get("points", []):
        cv2.circle(image, (int(round(x)), int(round(y))), 2, POINT_COLOUR, -1)
    scale = max(1, 336 // max(image.shape[:2]))  # small images are enlarged to be seen
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return write_png(path, image)


def write_execution(path: Path, scene: Any, grasp_cfg: Any) -> Path | None:
    """The paper order's chosen grasp on the true part mask executed in MuJoCo, its phases in one
    strip (``grasp.physics_view``); ``None`` when the order finds no grasp."""
    mask = scene.target_mask
    result = grasp_scene(scene.depth, scene.K, mask, scene.E, cfg=dataclasses.replace(grasp_cfg, mode="paper"))
    if result.status != "ok":
        return None
    gripper = Gripper(grasp_cfg.finger_width, grasp_cfg.finger_length, grasp_cfg.approach_dist)
    judge = PhysicsJudge(scene, gripper, grasp_cfg.grasp_height)
    g = result.grasps
    strip, _ = execution_strip(judge, g.rotation_matrices[0], g.translations[0], g.widths[0], g.depths[0])
    return write_png(path, strip)
