"""The physics judge (MuJoCo) on hand-made grasps of a mug: each outcome where it must be, repeatably."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from affgrasp_jax.data.synthetic.scene import SceneObject, render_scene
from affgrasp_jax.grasp.candidates import COLUMNS, GraspGroup
from affgrasp_jax.grasp.filtering import Gripper
from affgrasp_jax.grasp.physics import PhysicsCriteria, PhysicsJudge, scene_xml


def grasp_row(point, approach, closing, width: float, depth: float = 0.01) -> np.ndarray:
    """A graspnet row at ``point``: x along ``approach``, y the closing direction, z their normal."""
    x = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float) - (np.asarray(closing) @ x) * x
    y /= np.linalg.norm(y)
    row = np.zeros(COLUMNS)
    row[:4] = 1.0, width, 0.02, depth
    row[4:13] = np.stack([x, y, np.cross(x, y)], axis=1).reshape(-1)
    row[13:16] = point
    return row


def handle_grasp(mug: SceneObject, lift: float = 0.0) -> np.ndarray:
    """Squarely across the outer bar of ``mug``'s handle, from outside, fingers either side of it."""
    handle = np.array([p.centre for p in mug.part_primitives("handle")])
    body = mug.part_primitives("body")[0].centre
    out = handle.mean(0) - body
    out[2] = 0.0
    out /= np.linalg.norm(out)
    bar = handle[np.argmax(handle @ out)]
    return grasp_row(bar + [0.0, 0.0, lift], -out, np.cross([0.0, 0.0, 1.0], out), width=0.03)


@pytest.fixture(scope="module")
def twin_mugs():
    """A mug (the target, its handle the part) and a second mug beside it."""
    scene = render_scene(np.random.default_rng(5), ["mug"], 112, 112, num_objects=2, target_class="mug", twin=True)
    assert len(scene.objects) == 2 and scene.target.target_part == "handle"
    return scene, PhysicsJudge(scene)


def test_each_outcome_where_it_must_be(twin_mugs):
    scene, judge = twin_mugs
    target, other = scene.objects
    body = target.part_primitives("body")[0]
    side = np.cross([0.0, 0.0, 1.0], body.centre - other.position)
    rows = {
        "success": handle_grasp(target),  # across the handle: lifted and held
        "empty": handle_grasp(target, lift=0.10),  # 10 cm above it: nothing between the fingers
        "wrong_part": handle_grasp(other),  # the other mug's handle: not the target
        "collides": grasp_row(body.centre, [0.0, 0.0, -1.0], side, width=0.03, depth=0.06),  # into the body
    }
    outcome = judge.judge(GraspGroup(np.stack(list(rows.values()))))
    assert list(outcome.reasons) == list(rows)
    assert outcome.rise[0] > 0.08  # the lift is 10 cm
    assert outcome.counts()["success"] == 1


def test_the_same_grasp_gives_the_same_result_every_time(twin_mugs):
    scene, judge = twin_mugs
    grasps = GraspGroup(np.stack([handle_grasp(scene.target), handle_grasp(scene.objects[1])]))
    first, again = judge.judge(grasps), judge.judge(grasps)
    np.testing.assert_array_equal(first.reasons, again.reasons)
    np.testing.assert_array_equal(first.rise, again.rise)  # one model, one input: the same numbers
    fresh = PhysicsJudge(scene).judge(grasps)
    np.testing.assert_array_equal(first.rise, fresh.rise)


def test_a_weak_grip_drops_the_mug(twin_mugs):
    scene, _ = twin_mugs
    weak = PhysicsJudge(scene, criteria=dataclasses.replace(PhysicsCriteria(), grip_force=0.3))
    outcome = weak.judge(GraspGroup(handle_grasp(scene.target)[None]))
    assert list(outcome.reasons) == ["dropped"] and outcome.rise[0] < 0.06


def test_the_model_holds_the_scene_at_metric_size(twin_mugs):
    scene, judge = twin_mugs
    xml = scene_xml(scene, Gripper(), 0.02, PhysicsCriteria())
    assert xml.count("<freejoint/>") == len(scene.objects) + 1  # the objects and the hand
    masses = judge.model.body_mass[1:3]  # the two mugs (density 400 kg/m^3)
    assert np.all((masses > 0.05) & (masses < 0.6)), masses
