"""Ground-truth grasp success on rendered synthetic scenes, and the two orders compared on it."""

from __future__ import annotations

import numpy as np
import pytest

from affgrasp_jax.data.synthetic.scene import render_scene
from affgrasp_jax.grasp import GraspConfig, GraspGroup
from affgrasp_jax.grasp.compare import compare_orders, format_comparison, outcomes, synthetic_scenes
from affgrasp_jax.grasp.success import TABLE, SuccessCriteria, grasp_success, ground_truth_cloud

UP = np.array([0.0, 0.0, 1.0])
FAST = GraspConfig(num_seeds=150, num_angles=4, grasp_depths=(0.01,))


def grasp_row(approach, closing, centre, width, depth=0.01, height=0.02):
    """One GraspGroup row: x = approach, y = closing, z = x cross y."""
    x = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float) / np.linalg.norm(closing)
    rotation = np.stack([x, y, np.cross(x, y)], axis=1)
    return np.concatenate([[1.0, width, height, depth], rotation.ravel(), centre, [-1.0]])


def capsule_ends(prim):
    axis = prim.rotation[:, 2] * prim.half_length
    return prim.centre - axis, prim.centre + axis


def mug_handle_grasp(mug, shift=(0.0, 0.0, 0.0)):
    """Horizontal grasp of the mug handle's outer bar, approaching towards the body's axis."""
    ends = np.concatenate([capsule_ends(p) for p in mug.part_primitives("handle")])
    centre = np.asarray(mug.position)
    outer = ends[np.argmax(np.hypot(*(ends[:, :2] - centre[:2]).T))]
    radial = np.append(outer[:2] - centre[:2], 0.0)
    radial /= np.linalg.norm(radial)
    return grasp_row(-radial, np.cross(UP, radial), outer + np.asarray(shift), width=0.03)


@pytest.fixture(scope="module")
def mug_and_can():
    return render_scene(np.random.default_rng(3), ["mug", "can"], 112, 112, num_objects=2, target_class="mug")


@pytest.fixture(scope="module")
def hammer():
    return render_scene(np.random.default_rng(0), ["hammer"], 112, 112, num_objects=1, target_class="hammer")


def test_mug_handle_grasp_succeeds_and_misplaced_copies_fail_for_their_reason(mug_and_can):
    scene = mug_and_can
    mug, can = scene.objects
    assert can.object_class == "can"
    handle = mug_handle_grasp(mug)
    body = mug.part_primitives("body")[0]  # the cylinder; the rim disc comes second
    body_top = body.centre + [0.0, 0.0, body.half_height]
    can_top = can.primitives[0][1].centre + [0.0, 0.0, can.primitives[0][1].half_height]
    radial = handle[13:16] - body.centre
    radial[2] = 0.0
    rows = [
        handle,
        mug_handle_grasp(mug, shift=body.centre - handle[13:16]),  # centred in the body
        mug_handle_grasp(mug, shift=(0.0, 0.0, -handle[15])),  # sunk into the table
        mug_handle_grasp(mug, shift=(0.0, 0.0, 0.3)),  # in the air above
        grasp_row(-UP, [1.0, 0.0, 0.0], can_top, width=0.09, depth=0.02),  # around the distractor can
        grasp_row(-UP, np.cross(UP, radial), body_top, width=2 * body.radius + 0.012, depth=0.02),  # mug body
    ]
    outcome = grasp_success(scene, GraspGroup(np.stack(rows)))
    assert outcome.reasons.tolist() == ["success", "collides", "collides", "empty", "wrong_part", "wrong_part"]
    assert outcome.target_points[0] >= SuccessCriteria().min_target_points
    assert outcome.hand_points[0] == 0 and outcome.hand_points[1:3].min() > 100
    assert outcome.closing_points[4] > 100 and outcome.target_points[4] == 0
    assert outcome.counts() == {"success": 1, "collides": 2, "empty": 1, "wrong_part": 2}


def test_hammer_handle_grasp_from_above_succeeds_and_collides_when_sunk_into_the_table(hammer):
    (handle,) = hammer.target.part_primitives("handle")
    across = np.cross(UP, handle.rotation[:, 2])
    width = 2 * handle.radius + 0.012
    rows = [
        grasp_row(-UP, across, handle.centre, width),
        grasp_row(-UP, across, handle.centre * [1, 1, 0], width, depth=0.02),
    ]  # tips 2 cm into the table
    outcome = grasp_success(hammer, GraspGroup(np.stack(rows)))
    assert outcome.reasons.tolist() == ["success", "collides"]
    # The result of the pipeline is judged the same way as its grasps.
    assert grasp_success(hammer, GraspGroup()).reasons.tolist() == []


def test_ground_truth_solid_matches_the_analytic_volume_and_the_table_lies_below_the_top(hammer):
    criteria = SuccessCriteria(spacing=0.002)
    cloud = ground_truth_cloud(hammer, criteria)
    (handle,) = hammer.target.part_primitives("handle")
    r = handle.radius + criteria.spacing / 2  # the solids are dilated by half a spacing
    expected = np.pi * r * r * 2 * handle.half_length + 4 / 3 * np.pi * r**3
    measured = cloud.of_part(0, "handle").sum() * criteria.spacing**3
    assert measured == pytest.approx(expected, rel=0.03)
    table = cloud.points[cloud.owner == TABLE]
    assert len(table) and table[:, 2].max() < 0 and table[:, 2].min() > -2 * criteria.spacing
    assert not cloud.of_part(0, "no such part").any()


@pytest.mark.parametrize("judge", ["geometric", "physics"])
def test_compare_orders_counts_add_up_and_repeat_per_seed(judge):
    scenes = synthetic_scenes(2, 112, 112, seed=5)
    masks = [None, np.zeros_like(scenes[1].target_mask)]  # scene 1: a segmenter that found nothing
    report = compare_orders(scenes, masks=masks, cfg=FAST, judge=judge)
    assert report["scenes"] == 2 and report["image_size"] == [112, 112] and report["judge"] == judge
    for mode in ("paper", "affordancenet"):
        figures = report["orders"][mode]
        assert 0.0 <= figures["success_rate"] <= 1.0 and 0.0 <= figures["any_success_rate"] <= 1.0
        assert figures["successes"] + sum(figures["failures"].values()) == 2
        assert figures["outcomes"] == {"success": figures["successes"], **figures["failures"]}
        assert figures["success_rate"] == pytest.approx(figures["successes"] / 2)
        assert 1 in figures["no_grasp_scenes"] and len(figures["no_grasp_scenes"]) == figures["failures"]["no_grasp"]
        assert [row[mode] for row in report["per_scene"]].count("success") == figures["successes"]
    assert set(outcomes(judge)[1:]) == set(report["orders"]["paper"]["failures"])
    again = compare_orders(scenes, masks=masks, cfg=FAST, judge=judge)
    assert without_timings(again) == without_timings(report)
    assert "paper" in format_comparison(report) and f"judged by {judge}" in format_comparison(report)
    # A scene depends only on (seed, index).
    np.testing.assert_array_equal(synthetic_scenes(3, 112, 112, seed=5)[1].depth, scenes[1].depth)


def without_timings(report):
    if isinstance(report, dict):
        return {k: without_timings(v) for k, v in report.items() if not k.startswith("seconds")}
    return report


def test_wilson_interval_matches_scipys():
    from scipy.stats import binomtest

    from affgrasp_jax.grasp.compare import wilson_interval

    for successes, trials in ((39, 64), (0, 10), (10, 10), (117, 200)):
        want = binomtest(successes, trials).proportion_ci(method="wilson")
        got = wilson_interval(successes, trials)
        assert got == pytest.approx((want.low, want.high), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
