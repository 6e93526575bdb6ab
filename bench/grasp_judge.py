"""The grasp judges' time per grasp: MuJoCo's execution against the geometric check.

On ``SCENES`` synthetic scenes, the paper order's ranked grasps (true masks, the ``fast`` grasp
preset) are judged by both: ``physics`` (``grasp.physics``: build the scene, settle, then approach,
close, lift and hold per grasp) and ``geometric`` (``grasp.success``: the solid grid of the scene,
then the jaws' boxes). Each figure is the judge's wall time over the grasps it judged, scene
building included. The outcomes of both are printed as counts.

Prints, as its last line, one JSON object with the figures.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections import Counter

import benchlib

from affgrasp_jax import config as C
from affgrasp_jax.grasp.compare import SceneJudge, synthetic_scenes
from affgrasp_jax.grasp.config import GraspConfig
from affgrasp_jax.grasp.pipeline import grasp_scene

SCENES, SEED = 16, 1234
CFG = dataclasses.replace(C.preset(GraspConfig, "fast"), mode="paper")


def main() -> None:
    scenes = synthetic_scenes(SCENES, 112, 112, seed=SEED)
    results = [grasp_scene(s.depth, s.K, s.target_mask, s.E, cfg=CFG) for s in scenes]
    figures: dict[str, dict] = {}
    for judge in ("physics", "geometric"):
        grasps, reasons = 0, Counter()
        start = time.perf_counter()
        for scene, result in zip(scenes, results):
            if result.status != "ok":
                continue
            reasons.update(str(r) for r in SceneJudge(scene, judge, CFG).reasons(result.grasps))
            grasps += len(result.grasps)
        seconds = time.perf_counter() - start
        figures[judge] = {"grasps": grasps, "ms_per_grasp": 1e3 * seconds / max(grasps, 1), "outcomes": dict(reasons)}
        print(f"{judge:9s}: {grasps} grasps, {figures[judge]['ms_per_grasp']:.1f} ms a grasp, {dict(reasons)}")
    ratio = figures["physics"]["ms_per_grasp"] / figures["geometric"]["ms_per_grasp"]
    print(f"physics / geometric time per grasp: {ratio:.2f}")
    print(
        json.dumps(
            {
                "bench": "grasp_judge",
                "scenes": SCENES,
                "cpu": benchlib.cpu_model(),
                "python": platform.python_version(),
                **{f"{judge}_ms_per_grasp": round(f["ms_per_grasp"], 2) for judge, f in figures.items()},
                "grasps": figures["physics"]["grasps"],
                "physics_over_geometric": round(ratio, 2),
                "outcomes": {judge: f["outcomes"] for judge, f in figures.items()},
            }
        )
    )


if __name__ == "__main__":
    main()
