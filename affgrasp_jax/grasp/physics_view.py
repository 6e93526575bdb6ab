"""Pictures of an executed grasp: the simulation's snapshots drawn by the synthetic scenes' own ray caster.

MuJoCo's renderer needs an OpenGL context, which a headless CPU machine may lack; the scenes'
primitives are MuJoCo's own shapes, so each snapshot's geoms (objects in their colours, the hand in
grey) become primitives again and are ray-cast through the scene's camera
(``data.synthetic.raster.render``), side by side in one strip with the phase named under each.
"""

from __future__ import annotations

import cv2
import numpy as np

from affgrasp_jax.data.synthetic.raster import Surface, render
from affgrasp_jax.data.synthetic.shapes import Box, Capsule, Cylinder, Ellipsoid, Primitive
from affgrasp_jax.grasp.physics import PhysicsJudge, Snapshot

HAND_COLOUR = (0.55, 0.55, 0.6)


def _primitive(kind: int, size: np.ndarray, centre: np.ndarray, rotation: np.ndarray) -> Primitive | None:
    """A MuJoCo geom (type, size, pose) as the ray caster's primitive; ``None`` for other types."""
    import mujoco

    geom = mujoco.mjtGeom
    if kind == geom.mjGEOM_BOX:
        return Box(centre, rotation, half=size.copy())
    if kind == geom.mjGEOM_CYLINDER:
        return Cylinder(centre, rotation, radius=float(size[0]), half_height=float(size[1]))
    if kind == geom.mjGEOM_CAPSULE:
        return Capsule(centre, rotation, radius=float(size[0]), half_length=float(size[1]))
    if kind == geom.mjGEOM_ELLIPSOID:
        return Ellipsoid(centre, rotation, radii=size.copy())
    return None


def snapshot_image(judge: PhysicsJudge, snapshot: Snapshot, scale: int = 3) -> np.ndarray:
    """``snapshot`` seen by the scene's camera at ``scale`` times its resolution, (H, W, 3) uint8."""
    import mujoco

    m, scene = judge.model, judge.scene
    colours = {
        f"obj{i}": [obj.albedo(material) for _, _, material in obj.primitives] for i, obj in enumerate(scene.objects)
    }
    surfaces = []
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name == "table":
            continue
        prim = _primitive(
            int(m.geom_type[g]), m.geom_size[g], snapshot.positions[g], snapshot.rotations[g].reshape(3, 3)
        )
        if prim is None:
            continue
        if name.startswith("obj"):
            body, _, k = name.split("/")
            albedo = colours[body][int(k)]
        else:
            albedo = HAND_COLOUR
        surfaces.append(Surface(prim, albedo, 0.3))
    height, width = scene.depth.shape
    K = scene.K.copy()
    K[:2] *= scale
    frame = render(np.random.default_rng(0), surfaces, K, scene.E, width * scale, height * scale)
    return frame.rgb


def execution_strip(
    judge: PhysicsJudge, rotation: np.ndarray, translation: np.ndarray, width: float, depth: float
) -> tuple[np.ndarray, str]:
    """The grasp executed with its phases drawn in one strip, and its outcome."""
    snapshots: list[Snapshot] = []
    reason, _ = judge.judge_one(rotation, translation, width, depth, snapshots)
    frames = []
    for snapshot in snapshots:
        image = np.ascontiguousarray(snapshot_image(judge, snapshot))
        label = snapshot.phase if snapshot is not snapshots[-1] else f"{snapshot.phase}: {reason}"
        cv2.putText(image, label, (4, image.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        frames.append(image)
    return np.concatenate(frames, axis=1), reason
