"""DAPO's dynamic sampling on host arrays: groups with reward spread kept in order, refills drawn
until the batch is full, placeholders where the refills run out, prompts of other widths re-padded."""

from __future__ import annotations

import numpy as np

from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout
from affgrasp_jax.train.chat_batches import ChatBatch
from affgrasp_jax.train.dynamic_sampling import ScoredGroups, fill_with_spread, join_groups, take_groups

G, PATCHES, DIM, TOKENS, PAD = 2, 3, 4, 5, 99


def scored(tag: int, width: int, group_rewards: list[tuple[float, float]]) -> ScoredGroups:
    """Groups whose prompt ids, patches and completions all carry ``tag`` and the group's index."""
    b = len(group_rewards)
    ids = np.full((b, width), tag * 10, np.int64) + np.arange(b)[:, None]
    prompts = ChatBatch(
        input_ids=ids,
        attention_mask=np.ones((b, width), np.int64),
        pixel_values=np.repeat(ids[:, :1].astype(np.float32), PATCHES * DIM).reshape(b * PATCHES, DIM),
        image_grid_thw=np.tile([1, 2, 2], (b, 1)),
        targets=[[{"bbox": [tag, i, 0, 0]}] for i in range(b)],
        image_sizes=np.full((b, 2), 112.0, np.float32),
        valid=np.ones(b, bool),
        sample_ids=[f"{tag}-{i}" for i in range(b)],
        instructions=[f"q{tag}{i}" for i in range(b)],
    )
    rows = np.repeat(ids[:, 0], G)
    rollout = Rollout(
        prompt_ids=np.repeat(ids, G, axis=0),
        prompt_mask=np.ones((b * G, width), np.int64),
        completion_ids=np.repeat(rows[:, None], TOKENS, axis=1),
        completion_mask=np.ones((b * G, TOKENS), np.int64),
        logprobs=-np.ones((b * G, TOKENS), np.float32),
        lengths=np.full(b * G, TOKENS),
        decode_steps=np.asarray(TOKENS),
        text=[f"a{r}" for r in rows],
    )
    total = np.asarray(group_rewards, np.float32).reshape(-1)
    return ScoredGroups(prompts, rollout, {"total": total, "accuracy": total * 2})


def test_take_keeps_every_field_of_the_chosen_groups_together():
    part = take_groups(scored(1, 4, [(0, 1), (1, 1), (2, 0)]), np.asarray([2, 0]))
    assert part.prompts.sample_ids == ["1-2", "1-0"] and part.prompts.instructions == ["q12", "q10"]
    np.testing.assert_array_equal(part.prompts.pixel_values[:PATCHES, 0], [12.0] * PATCHES)
    np.testing.assert_array_equal(part.rollout.completion_ids[:, 0], [12, 12, 10, 10])
    np.testing.assert_array_equal(part.rewards["total"], [2, 0, 0, 1])
    assert part.rollout.text == ["a12", "a12", "a10", "a10"]


def test_join_left_pads_prompts_of_other_widths():
    joined = join_groups([scored(1, 3, [(0, 1)]), scored(2, 5, [(1, 0)])], PAD)
    assert joined.rollout.prompt_ids.shape == (2 * G, 5) and joined.prompts.input_ids.shape == (2, 5)
    np.testing.assert_array_equal(joined.rollout.prompt_ids[0], [PAD, PAD, 10, 10, 10])
    np.testing.assert_array_equal(joined.rollout.prompt_mask[0], [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(joined.prompts.attention_mask[1], [1] * 5)
    assert joined.prompts.sample_ids == ["1-0", "2-0"]


def test_groups_without_spread_are_refilled_from_the_next_prompts():
    first = scored(1, 3, [(0, 1), (1, 1), (1, 1), (2, 0)])
    refills = {1: scored(2, 4, [(3, 3), (0, 2), (5, 5), (4, 1)])}
    calls = []

    def draw(index):
        calls.append(index)
        return refills[index]

    batch, metrics = fill_with_spread(first, draw, max_refills=3, pad_token_id=PAD)
    assert calls == [1]  # one refill completes the batch: no more rollouts
    assert batch.prompts.sample_ids == ["1-0", "1-3", "2-1", "2-3"] and batch.prompts.valid.all()
    assert metrics == {"dynamic/refills": 1.0, "dynamic/placeholder_groups": 0.0}
    totals = batch.rewards["total"].reshape(-1, G)
    assert (totals.std(axis=1) > 0).all()


def test_open_slots_become_placeholders_when_the_refills_run_out():
    first = scored(1, 3, [(1, 1), (0, 1), (1, 1)])
    batch, metrics = fill_with_spread(first, lambda i: scored(1 + i, 3, [(2, 2)] * 3), max_refills=2, pad_token_id=PAD)
    assert metrics == {"dynamic/refills": 2.0, "dynamic/placeholder_groups": 2.0}
    np.testing.assert_array_equal(batch.prompts.valid, [True, False, False])
    assert len(batch.prompts.valid) == 3 and batch.rollout.completion_ids.shape == (3 * G, TOKENS)


def test_a_full_batch_needs_no_refill():
    first = scored(1, 3, [(0, 1), (2, 1)])
    batch, metrics = fill_with_spread(first, lambda i: 1 / 0, max_refills=4, pad_token_id=PAD)
    assert metrics["dynamic/refills"] == 0.0 and batch.prompts.sample_ids == ["1-0", "1-1"]
