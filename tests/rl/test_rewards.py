"""Rewards: exact hand-made values for both presets, the straightforward reference on thousands
of generated responses, and ranges on arbitrary text."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from affgrasp_jax.config import ConfigError, preset_names
from affgrasp_jax.rl import rewards
from affgrasp_jax.rl.parsing import encode_targets, parse_responses
from affgrasp_jax.rl.rewards import RewardConfig, reward_components, score
from tests.helpers import reference_rewards, synthetic_responses

VR = RewardConfig.preset("visionreasoner")
PAPER = RewardConfig.preset("paper")
SIZE = (840, 840)


def vr_item(box, point, **extra):
    return {"bbox_2d": box, "point_2d": point, **extra}


def paper_item(box, point, method="grasp", part="handle", **extra):
    return {"bbox": box, "point": point, "aff_methods": method, "aff_parts": part, **extra}


def truth(box, point, method="grasp", part="handle"):
    return {"bbox": box, "point": point, "aff_methods": method, "aff_parts": part}


def respond(items, reasoning="The mug stands on the table. Its handle points right."):
    return f"<think>{reasoning}</think><answer>{json.dumps(items)}</answer>"


def one(response, target, cfg, size=SIZE):
    """Scores one response; returns plain floats."""
    return {k: float(v[0]) for k, v in score([response], [target], [size], cfg).items()}


# ------------------------------------------------------------------------------------------
# VisionReasoner preset, hand-made.


def test_vr_perfect_answer_scores_seven():
    gt = [truth([10, 10, 100, 100], [50, 50])]
    out = one(respond([vr_item([10, 10, 100, 100], [50, 50])]), gt, VR)
    assert out == {
        "thinking_format": 1.0,
        "answer_format": 2.0,
        "accuracy": 3.0,
        "non_repeat": 1.0,
        "affordance": 0.0,
        "box_iou": 1.0,
        "total": 7.0,
    }


@pytest.mark.parametrize(
    "pred_box, pred_point, gt_box, gt_point, met",
    [
        # IoU 8100 / 11900 > 0.5, mean L1 exactly 10 (not < 10), point on the spot and inside.
        ([0, 0, 99, 99], [50, 50], [10, 10, 109, 109], [50, 50], 2),
        # +1 convention: 100 / 200 is exactly 0.5 (fails); 100 / 190 passes.
        ([0, 0, 9, 9], [5, 5], [0, 0, 9, 19], [5, 5], 2),
        ([0, 0, 9, 9], [5, 5], [0, 0, 9, 18], [5, 5], 3),
        # Mean L1 9.75 passes; the point is 30 px away (18, 24): fails, 29.4 px (18, 23.3) passes.
        ([0, 0, 200, 200], [100, 100], [9, 9, 210, 211], [118, 124], 2),
        ([0, 0, 200, 200], [100, 100], [9, 9, 210, 211], [118, 123.3], 3),
        # A point next to the true one but outside its own predicted box does not count.
        ([0, 0, 99, 99], [101, 50], [0, 0, 99, 99], [100, 50], 2),
        # An inverted box: areas multiply two negative widths, the intersection is empty.
        ([100, 100, 0, 0], [50, 50], [0, 0, 100, 100], [50, 50], 0),
    ],
)
def test_vr_each_criterion_at_its_boundary(pred_box, pred_point, gt_box, gt_point, met):
    out = one(respond([vr_item(pred_box, pred_point)]), [truth(gt_box, gt_point)], VR)
    assert out["accuracy"] == met


def test_vr_reordered_items_and_extra_predictions():
    gts = [truth([10, 10, 100, 100], [50, 50]), truth([300, 300, 400, 380], [350, 340])]
    preds = [
        vr_item([600, 600, 700, 700], [650, 650]),
        vr_item([300, 300, 400, 380], [350, 340]),
        vr_item([10, 10, 100, 100], [50, 50]),
    ]
    out = one(respond(preds), gts, VR)
    assert out["accuracy"] == pytest.approx(6 / 3)
    assert one(respond(preds[1:]), gts[:1], VR)["accuracy"] == pytest.approx(3 / 2)


def test_vr_answer_format_partial_items_and_loop_stop():
    good = vr_item([1, 2, 3, 4], [1, 2])
    assert one(respond([good, {"bbox_2d": [1, 2, 3]}]), [], VR)["answer_format"] == 1.0
    assert one(respond([good, {"bbox_2d": ["a", 2, 3, 4]}]), [], VR)["answer_format"] == 1.5
    # The string holding a key stops the loop: the last good item is never counted.
    stopped = one(respond([good, "bbox_2d", good]), [], VR)["answer_format"]
    assert stopped == pytest.approx(2 / 3)
    assert one(respond(good), [], VR)["answer_format"] == 0.0  # a lone object is not a list


def test_vr_accuracy_needs_every_item_well_formed():
    gt = [truth([10, 10, 100, 100], [50, 50])]
    preds = [vr_item([10, 10, 100, 100], [50, 50]), vr_item([10, 10, 100, 100], ["50", 50])]
    assert one(respond(preds), gt, VR)["accuracy"] == 0.0
    loose = dataclasses.replace(VR, strict_items=False)
    assert one(respond(preds), gt, loose)["accuracy"] == pytest.approx(3 / 2)


def test_vr_non_repeat_allows_one_repeat_over_the_whole_response():
    gt = [truth([1, 1, 5, 5], [2, 2])]
    answer = json.dumps([vr_item([1, 1, 5, 5], [2, 2])])
    # The first piece is "<think>Start": the tags are part of the text that is split.
    once = f"<think>Start. A cup. A mug. A cup.</think><answer>{answer}</answer>"
    twice = f"<think>Start. A cup. A mug. A cup. A mug.</think><answer>{answer}</answer>"
    assert one(once, gt, VR)["non_repeat"] == 1.0
    assert one(twice, gt, VR)["non_repeat"] == 0.0
    capped = dataclasses.replace(VR, max_sentences=3)  # sentences beyond the cap go unchecked
    assert one(twice, gt, capped)["non_repeat"] == 1.0


@pytest.mark.parametrize(
    "response",
    [
        "Sure. <think>a</think><answer>[]</answer>",
        "<think>a</think><answer>[]</answer> Done.",
        "<answer>[]</answer>",
        "<think>a</think> [] ",
    ],
)
def test_vr_thinking_format_rejects_text_outside_the_blocks(response):
    assert one(response, [], VR)["thinking_format"] == 0.0


# ------------------------------------------------------------------------------------------
# Paper preset, hand-made.


def test_paper_answer_format_keys_types_and_bounds():
    gt = [truth([10, 10, 100, 100], [50, 50])]
    good = paper_item([10, 10, 100, 100], [50, 50])
    assert one(respond([good]), gt, PAPER)["answer_format"] == 1.0
    assert one(respond(good), gt, PAPER)["answer_format"] == 1.0  # one object is one item
    broken = [
        paper_item([10, 10, 100, 100], [50, 50], score=1),  # unknown key
        {k: v for k, v in good.items() if k != "aff_parts"},  # missing key
        paper_item([10, 10, 100, 100], [50, "50"]),  # wrong type
        paper_item([10, 10, 100, 900], [50, 50]),  # beyond the 840 px height
        paper_item([-1, 10, 100, 100], [50, 50]),  # left of the image
    ]
    for item in broken:
        assert one(respond([good, item]), gt, PAPER)["answer_format"] == 0.0, item
    assert one(respond([]), gt, PAPER)["answer_format"] == 0.0
    # Bounds are each sample's own image size.
    edge = respond([paper_item([0, 0, 120, 90], [120, 90])])
    out = score([edge, edge], [gt, gt], [(120, 90), (119, 90)], PAPER)["answer_format"]
    assert list(out) == [1.0, 0.0]


@pytest.mark.parametrize(
    "pred_box, pred_point, gt_box, gt_point, met",
    [
        # Plain IoU (no +1): 100 / 200 fails, 100 / 190 passes; L1 over the four coordinates: 10
        # fails, 9 passes.
        ([0, 0, 10, 10], [5, 5], [0, 0, 10, 20], [5, 5], 1),
        ([0, 0, 10, 10], [5, 5], [0, 0, 10, 19], [5, 5], 3),
        ([0, 0, 100, 100], [50, 50], [2, 2, 102, 103], [50, 50], 3),
        ([0, 0, 100, 100], [50, 50], [3, 3, 103, 103], [50, 50], 2),
        # Point L1: 20 + 9 passes, 20 + 10 fails; no in-box gate.
        ([0, 0, 100, 100], [50, 50], [0, 0, 100, 100], [70, 59], 3),
        ([0, 0, 100, 100], [50, 50], [0, 0, 100, 100], [70, 60], 2),
        ([0, 0, 100, 100], [101, 50], [0, 0, 100, 100], [101, 50], 3),
    ],
)
def test_paper_criteria_at_their_boundaries(pred_box, pred_point, gt_box, gt_point, met):
    out = one(respond([paper_item(pred_box, pred_point)]), [truth(gt_box, gt_point)], PAPER)
    assert out["accuracy"] == met


def test_paper_malformed_items_count_but_do_not_zero_the_rest():
    gt = [truth([10, 10, 100, 100], [50, 50])]
    preds = [paper_item([10, 10, 100, 100], [50, 50]), {"bbox": "nope"}]
    assert one(respond(preds), gt, PAPER)["accuracy"] == pytest.approx(3 / 2)


def test_paper_non_repeat_checks_the_think_block_only():
    gt = [truth([1, 1, 5, 5], [2, 2])]
    answer = json.dumps([paper_item([1, 1, 5, 5], [2, 2])])
    assert one(f"<think>A. B. A.</think><answer>{answer}</answer>", gt, PAPER)["non_repeat"] == 0.0
    tail = f"<think>A. B.</think><answer>{answer}</answer>"
    assert one(tail, gt, PAPER)["non_repeat"] == 1.0


def test_affordance_extension_and_weights():
    cfg = dataclasses.replace(PAPER, w_affordance=1.0, w_accuracy=0.5)
    gts = [
        truth([10, 10, 100, 100], [50, 50], "grasp", "handle"),
        truth([300, 300, 400, 400], [350, 350], "pull", ["rim", "lid"]),
    ]
    preds = [
        paper_item([300, 300, 400, 400], [350, 350], "Pull", ["lid", "rim"]),
        paper_item([10, 10, 100, 100], [50, 50], "grasp", "blade"),
    ]
    out = one(respond(preds), gts, cfg)
    assert out["affordance"] == pytest.approx((2 + 1) / 2)
    assert out["accuracy"] == 3.0
    assert out["total"] == pytest.approx(1 + 1 + 0.5 * 3 + 1 + 1.5)
    assert one(respond(preds), gts, PAPER)["total"] == pytest.approx(1 + 1 + 3 + 1)


# ------------------------------------------------------------------------------------------
# Against the straightforward reference.


@pytest.fixture(scope="module")
def generated():
    return synthetic_responses.make_batch(3000, seed=7)


def test_matches_reference_on_generated_responses(generated):
    responses, targets, sizes, kinds = generated
    ours = score(responses, targets, sizes, VR)
    ref = reference_rewards.score(responses, targets, max_objects=VR.max_items)
    kinds = np.array(kinds)
    for name, expected in ref.items():
        bad = np.flatnonzero(~np.isclose(ours[name], expected, atol=1e-5))
        assert bad.size == 0, f"{name}: {bad.size} differ, e.g. {kinds[bad[:5]]} {responses[bad[0]]!r}"
    # The batch exercises both ends of every component, and every kind of response.
    for name in ("thinking_format", "answer_format", "accuracy", "non_repeat"):
        assert ref[name].min() == 0 and ref[name].max() > 0, name
    assert ref["accuracy"].max() == 3 and 0 < np.mean(ref["accuracy"] == 0) < 1
    assert set(kinds) == set(synthetic_responses.KINDS)


coordinate = st.one_of(
    st.integers(-50, 250), st.sampled_from([float("nan"), float("inf"), 1e39, 10**30, -(10**20), 0.5, True, "7"])
)
answer_item = st.one_of(
    st.fixed_dictionaries(
        {
            "bbox_2d": st.lists(coordinate, min_size=3, max_size=5),
            "point_2d": st.lists(coordinate, min_size=1, max_size=3),
        },
        optional={"label": st.text(max_size=3)},
    ),
    st.fixed_dictionaries(
        {
            "bbox_2d": st.lists(coordinate, min_size=4, max_size=4),
            "point_2d": st.lists(coordinate, min_size=2, max_size=2),
        }
    ),
    st.sampled_from([5, None, "bbox_2d", "text", ["point_2d"], [], {}]),
)


@settings(max_examples=150, deadline=None)
@given(
    st.one_of(st.lists(answer_item, max_size=5), answer_item),
    st.sampled_from(["", " ", "x"]),
    st.sampled_from(["A. B.", "A. A. A.", ""]),
)
def test_matches_reference_on_random_answers(answer, outside, reasoning):
    text = f"<think>{reasoning}</think><answer>{json.dumps(answer)}</answer>{outside}"
    gts = [truth([0, 0, 100, 100], [50, 50]), truth([90, 90, 200, 200], [120, 150])]
    ours = score([text], [gts], [SIZE], VR)
    ref = reference_rewards.score([text], [gts], max_objects=VR.max_items)
    for name, expected in ref.items():
        assert ours[name][0] == pytest.approx(expected[0], abs=1e-5), name


# ------------------------------------------------------------------------------------------
def test_the_box_iou_term_pays_every_pixel_the_thresholds_pay_in_steps():
    gts = [truth([0, 0, 100, 100], [50, 50]), truth([200, 200, 300, 300], [250, 250])]
    near = [paper_item([200, 200, 300, 350], [250, 250]), paper_item([0, 0, 100, 120], [50, 50])]
    nearer = [paper_item([200, 200, 300, 320], [250, 250]), paper_item([0, 0, 100, 110], [50, 50])]
    a, b = one(respond(near), gts, PAPER), one(respond(nearer), gts, PAPER)
    assert a["accuracy"] == b["accuracy"]  # both pass the IoU and point criteria, fail the L1 one
    # matched as the accuracy matches them: IoU 100/150 and 100/120, then 100/120 and 100/110, over max(N, K) = 2
    assert a["box_iou"] == pytest.approx((100 / 150 + 100 / 120) / 2, rel=1e-5)
    assert b["box_iou"] == pytest.approx((100 / 120 + 100 / 110) / 2, rel=1e-5) and b["box_iou"] > a["box_iou"]
    assert a["total"] == b["total"]  # weight 0 in the presets
    weighted = dataclasses.replace(PAPER, w_box_iou=2.0)
    assert one(respond(nearer), gts, weighted)["total"] == pytest.approx(b["total"] + 2 * b["box_iou"], rel=1e-6)
    assert one(respond([paper_item([500, 500, 600, 600], [550, 550])]), gts, PAPER)["box_iou"] == 0.0


# Ranges, shapes and the entry point.

RANGES = {
    "thinking_format": (0, 1),
    "answer_format": (0, 2),
    "accuracy": (0, 3),
    "non_repeat": (0, 1),
    "affordance": (0, 2),
    "box_iou": (0, 1),
}


@settings(max_examples=150, deadline=None)
@given(st.lists(st.text(max_size=300), min_size=1, max_size=3), st.sampled_from(["paper", "visionreasoner"]))
def test_arbitrary_text_never_raises_and_stays_in_range(texts, name):
    cfg = dataclasses.replace(RewardConfig.preset(name), w_affordance=1.0, w_box_iou=1.0)
    targets = [[truth([0, 0, 10, 10], [5, 5])]] * len(texts)
    out = score(texts, targets, [SIZE] * len(texts), cfg)
    for key, (lo, hi) in RANGES.items():
        assert np.all((out[key] >= lo) & (out[key] <= hi)), key
    assert np.allclose(out["total"], sum(out[k] for k in RANGES))


def test_batch_padding_and_chunking_do_not_change_scores(generated, monkeypatch):
    responses, targets, sizes, _ = generated
    alone = score(responses[:3], targets[:3], sizes[:3], VR)
    within = score(responses[:20], targets[:20], sizes[:20], VR)
    monkeypatch.setattr(rewards, "_MAX_BUCKET", 8)
    chunked = score(responses[:20], targets[:20], sizes[:20], VR)
    # A long answer and a long text widen the item and sentence axes of the whole batch.
    long_answer = respond(
        [vr_item([i, i, i + 9, i + 9], [i, i]) for i in range(16)], " ".join(f"Step {i}." for i in range(200))
    )
    widened = score([*responses[:3], long_answer], [*targets[:3], targets[0]], [*sizes[:3], SIZE], VR)
    for name in alone:
        np.testing.assert_array_equal(alone[name], within[name][:3])
        np.testing.assert_array_equal(chunked[name], within[name])
        np.testing.assert_array_equal(alone[name], widened[name][:3])
    assert widened["answer_format"][3] == 2.0 and widened["non_repeat"][3] == 1.0
    assert {k: v.shape for k, v in score([], [], np.zeros((0, 2)), VR).items()} == {k: (0,) for k in alone}


def test_jitted_core_is_usable_directly():
    responses = [respond([vr_item([1, 1, 9, 9], [5, 5])]), "nothing"]
    parsed = parse_responses(responses, schema="visionreasoner", single_object=False, repeat_scope="response")
    targets = encode_targets([[truth([1, 1, 9, 9], [5, 5])]] * 2)
    sizes = np.full((2, 2), 840.0)
    out = jax.jit(reward_components, static_argnames="cfg")(parsed, targets, sizes, VR)
    assert list(np.asarray(out["total"])) == [7.0, 1.0]
    singles = {
        "thinking_format": jax.jit(rewards.thinking_format_reward)(parsed),
        "answer_format": jax.jit(rewards.answer_format_reward, static_argnums=2)(parsed, sizes, VR),
        "accuracy": jax.jit(rewards.accuracy_reward, static_argnums=2)(parsed, targets, VR),
        "non_repeat": jax.jit(rewards.non_repeat_reward, static_argnums=1)(parsed, VR),
    }
    for name, value in singles.items():
        np.testing.assert_array_equal(value, out[name], err_msg=name)
    assert np.asarray(rewards.criteria_matrix(parsed, targets, VR))[0, 0, 0] == 3
    np.testing.assert_array_equal(rewards.score_parsed(parsed, targets, sizes, VR)["total"], [7.0, 1.0])
    # arrays of different batches are refused before padding could make their shapes agree
    with pytest.raises(AssertionError, match="prefix"):
        rewards.score_parsed(parsed, encode_targets([[truth([1, 1, 9, 9], [5, 5])]] * 3), np.full((3, 2), 840.0), VR)
    with pytest.raises(AssertionError):
        rewards.score_parsed(parsed, targets, np.full((2, 3), 840.0), VR)


def test_presets_and_config_checks():
    assert preset_names(RewardConfig)[:2] == ["paper", "visionreasoner"]
    assert RewardConfig.preset("paper") == RewardConfig() == RewardConfig.preset("default")
    assert VR.schema == "visionreasoner" and VR.iou_plus_one and VR.allowed_repeats == 1
    assert VR.w_affordance == PAPER.w_affordance == 0.0
    hash(VR)  # a static jit argument
    with pytest.raises(ConfigError, match="unknown preset"):
        RewardConfig.preset("grpo")
    with pytest.raises(ConfigError, match="max_items"):
        RewardConfig(max_items=0)
    with pytest.raises(ConfigError, match="allowed_repeats"):
        RewardConfig(allowed_repeats=-1)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="2 responses but 1 targets"):
        score(["a", "b"], [[]], [SIZE, SIZE])
    with pytest.raises(ValueError, match="image_sizes must be 1"):
        score(["a"], [[]], [SIZE, SIZE])
    with pytest.raises(ValueError, match="positive"):
        score(["a"], [[]], [(0, 840)])
    with pytest.raises(ValueError, match=r"targets\[0\]\[0\]"):
        score(["a"], [[{"bbox": [1, 2]}]], [SIZE])


@pytest.mark.parametrize(
    "sizes",
    [
        [SIZE, {"w": 840, "h": 840}],
        [SIZE, {840, 841}],
        [SIZE, "ab"],
        [SIZE, b"ab"],
        [SIZE, None],
        [SIZE, (840,)],
        [SIZE, ("840", "840")],
        [SIZE, (True, True)],
        [SIZE, (840, float("inf"))],
        [SIZE, (10**400, 840)],
    ],
)
def test_malformed_image_sizes_raise_naming_the_item(sizes):
    with pytest.raises(ValueError, match=r"image_sizes\[1\]: expected \(width, height\)"):
        score(["a", "b"], [[], []], sizes)


def test_pixel_thresholds_scale_with_the_image_when_their_size_is_given():
    """threshold_size=840: the paper's 10 px box L1 and 30 px point distance are 1.33 px and 4 px at 112 px."""
    response = (
        '<think>x</think><answer>[{"bbox": [12, 10, 50, 40], "point": [22, 21], '
        '"aff_methods": "grasp", "aff_parts": "handle"}]</answer>'
    )
    target = [[{"bbox": [10, 10, 50, 40], "point": [20, 20], "aff_methods": "grasp", "aff_parts": "handle"}]]
    scaled = RewardConfig(threshold_size=840.0)
    for size, plain_accuracy, scaled_accuracy in (((112, 112), 3.0, 2.0), ((840, 630), 3.0, 3.0), ((28, 20), 3.0, 1.0)):
        # box L1 2 px, point L1 3 px: at 112 px the box misses 1.33 px and the point passes 4 px;
        # at 28 px (1 px box, 1 px point) both miss; at 840 px nothing changes
        assert rewards.score([response], target, [size])["accuracy"][0] == pytest.approx(plain_accuracy)
        assert rewards.score([response], target, [size], scaled)["accuracy"][0] == pytest.approx(scaled_accuracy)
    with pytest.raises(ConfigError, match="threshold_size"):
        RewardConfig(threshold_size=-1.0)
