"""The GRPO update step on a tiny random Qwen2.5-VL with LoRA, fed by real group rollouts."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from affgrasp_jax.config import ConfigError, preset
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import TEXT_LORA_TARGET, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
from affgrasp_jax.rl.grpo import group_advantages, grpo_loss
from affgrasp_jax.train.grpo_step import (
    GrpoStepConfig, completion_logprobs, make_update_step, micro_batch_weights, prepare_update_batch,
)
from affgrasp_jax.train.optim import OptimConfig, make_optimizer

CONFIG = preset(Qwen2_5_VLConfig, "tiny")
IMAGE, VISION_START, VISION_END, PAD = CONFIG.image_token_id, CONFIG.vision_start_token_id, CONFIG.vision_end_token_id, 0
STOPS = tuple(range(110, 128))  # about one token in seven stops a row: completions of different lengths
SAMPLER = SamplerConfig(max_new_tokens=6, temperature=1.0, group_size=4, pad_token_id=PAD, stop_token_ids=STOPS,
                        prompt_buckets=(16,))
# the GRPO optimizer (clipped AdamW, constant rate), at a rate that moves a tiny model in a few steps
OPTIM = OptimConfig(learning_rate=5e-3, schedule="constant", weight_decay=0.0, grad_clip=1.0)
STEP = GrpoStepConfig(beta=0.04)


def prompts(grids):
    """Left-padded prompts of different text lengths, one image of ``grids[i]`` each, and random pixels."""
    texts = [(3, 4, 5), (6,)]
    rows = [list(t) + [VISION_START] + [IMAGE] * (h * w // 4) + [VISION_END] + [12, 13] for t, (_, h, w) in zip(texts, grids)]
    width = max(map(len, rows))
    ids = np.full((len(rows), width), PAD, np.int32)
    mask = np.zeros_like(ids)
    for i, row in enumerate(rows):
        ids[i, width - len(row):], mask[i, width - len(row):] = row, 1
    patches = sum(t * h * w for t, h, w in grids)
    pixels = np.random.RandomState(0).randn(patches, CONFIG.vision.patch_dim).astype(np.float32)
    return {"input_ids": ids, "attention_mask": mask, "pixel_values": pixels, "image_grid_thw": np.asarray(grids)}


def copy(tree):
    """A copy whose buffers survive being donated to the step."""
    return jax.tree.map(jnp.copy, tree)


@pytest.fixture(scope="module")
def model():
    """(graphdef, zero-initialised adapters, trained-looking adapters, frozen base) of a tiny LoRA model."""
    net = Qwen2_5_VLForConditionalGeneration(CONFIG, rngs=nnx.Rngs(0))
    lora.apply_lora(net, lora.LoraConfig(rank=4, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    graphdef, zero, frozen = lora.split_trainable(net)
    rng = np.random.RandomState(2)
    trained = nnx.from_flat_state([
        (path, var.replace(jnp.asarray(rng.randn(*var.get_value().shape) * 0.5, jnp.float32)) if path[-1] == "lora_b" else var)
        for path, var in nnx.to_flat_state(zero)
    ])
    return graphdef, zero, trained, frozen


def rollout(model, sampler, adapters, batch, seed):
    graphdef, *_, frozen = model
    engine = RolloutEngine(graphdef, CONFIG, sampler)
    with jax.default_matmul_precision("highest"):
        return engine.generate((adapters, frozen), batch["input_ids"], batch["attention_mask"], batch["pixel_values"],
                               batch["image_grid_thw"], key=jax.random.key(seed))


@pytest.fixture(scope="module")
def first_rollout(model):
    """A temperature-1 rollout (B = 2, G = 4) of the policy with zero adapters: GRPO's first step; equal image grids."""
    batch = prompts([(1, 4, 4), (1, 4, 4)])
    return batch, rollout(model, SAMPLER, model[1], batch, seed=3)


@pytest.fixture(scope="module")
def tempered_rollout(model):
    """A temperature-0.7, top-k rollout (G = 2) of trained-looking adapters; images of different grids."""
    batch = prompts([(1, 4, 4), (1, 4, 8)])
    sampler = dataclasses.replace(SAMPLER, temperature=0.7, top_k=40, group_size=2)
    return batch, rollout(model, sampler, model[2], batch, seed=4)


def update_batch(rollout_pair, advantages, group_size, micro_batches=1):
    batch, out = rollout_pair
    return prepare_update_batch(CONFIG, out, advantages, batch["pixel_values"], batch["image_grid_thw"],
                                group_size=group_size, micro_batches=micro_batches)


@functools.cache
def jitted_logprobs(graphdef, temperature):
    return jax.jit(functools.partial(completion_logprobs, graphdef, temperature=temperature))


def policy_logprobs(model, adapters, batch, temperature=1.0):
    """``completion_logprobs`` of every row of a one-chunk update batch."""
    graphdef, *_, frozen = model
    inputs = {k: (None if v is None else jax.tree.map(lambda x: x[0], v)) for k, v in batch.items()
              if k not in ("old_logps", "advantages")}
    with jax.default_matmul_precision("highest"):
        return jitted_logprobs(graphdef, temperature)(adapters, frozen, **inputs)


@pytest.fixture(scope="module")
def steps(model):
    """``(tx, {micro_batches: update step})`` for 1 and 4 micro-batches, compiled once for the module."""
    tx, _ = make_optimizer(OPTIM, 10)
    return tx, {m: make_update_step(model[0], tx, dataclasses.replace(STEP, micro_batches=m)) for m in (1, 4)}


def run_step(steps, micro_batches, adapters, frozen, batch):
    """One update from a fresh optimizer state: (adapters, opt_state, metrics as floats)."""
    tx, step = steps[0], steps[1][micro_batches]
    with jax.default_matmul_precision("highest"):
        new, opt_state, metrics = step(copy(adapters), tx.init(adapters), frozen, batch)
    return new, opt_state, {k: float(v) for k, v in metrics.items()}


@pytest.mark.parametrize("which", ["first_rollout", "tempered_rollout"])
def test_logprobs_equal_the_rollouts(model, which, request):
    pair = request.getfixturevalue(which)
    out = pair[1]
    group = len(out.prompt_ids) // len(pair[0]["input_ids"])
    temperature = 0.7 if which == "tempered_rollout" else 1.0
    adapters = model[1] if which == "first_rollout" else model[2]
    batch = update_batch(pair, np.zeros(len(out.prompt_ids)), group)
    logps, entropy = policy_logprobs(model, adapters, batch, temperature)
    valid = np.asarray(batch["completion_mask"][0]).astype(bool)
    assert not valid.all() and valid.sum(1).min() >= 1  # some rows stopped early
    diff = float(np.abs(np.asarray(logps) - np.asarray(out.logprobs))[valid].max())
    print(f"{which}: teacher-forced vs rollout log-probs, max abs diff {diff:.2e} over {valid.sum()} tokens")
    assert diff <= 1e-4
    entropy = np.asarray(entropy)
    assert (np.asarray(logps)[~valid] == 0).all() and (entropy[~valid] == 0).all()
    assert (entropy[valid] > 0).all() and (entropy[valid] <= np.log(CONFIG.text.vocab_size) + 1e-5).all()


def test_a_sampled_image_token_is_fed_as_text_and_ends_the_trained_tokens_of_its_row(model, first_rollout):
    batch, out = first_rollout
    lengths = np.asarray(out.lengths)
    row = int(np.argmax(lengths >= 4))
    assert lengths[row] >= 4
    ids = np.asarray(out.completion_ids).copy()
    ids[row, 1] = IMAGE
    ids[:, :-1][np.asarray(out.completion_ids)[:, :-1] == IMAGE] = 5  # no other image token in the feed
    with_image = update_batch((batch, out.replace(completion_ids=jnp.asarray(ids))), np.zeros(8), 4)
    mask = np.asarray(with_image["completion_mask"][0])
    want = np.asarray(out.completion_mask).copy()
    want[row, 2:] = 0  # the image token itself is still predicted from the prompt's context
    np.testing.assert_array_equal(mask, want)
    logps = np.asarray(policy_logprobs(model, model[1], with_image)[0])
    # every other row keeps its own image features: its log-probs are still the rollout's
    others = mask.astype(bool)
    others[row] = False
    changed = (ids != np.asarray(out.completion_ids)).any(1)
    others[changed] = False
    assert others.sum() > 10
    np.testing.assert_allclose(logps[others], np.asarray(out.logprobs)[others], atol=1e-4)


def test_zero_adapters_make_the_reference_the_policy_so_the_first_kl_is_zero(model, first_rollout, steps):
    _, zero, _, frozen = model
    rewards = np.asarray([1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    batch = update_batch(first_rollout, group_advantages(rewards, 4), 4)
    _, _, metrics = run_step(steps, 1, zero, frozen, batch)
    assert metrics["kl"] == 0.0 and metrics["clip_fraction"] == 0.0
    assert abs(metrics["ratio_mean"] - 1.0) < 1e-4  # the policy is the one that sampled
    assert metrics["skipped"] == 0.0 and metrics["grad_norm"] > 0 and metrics["entropy"] > 0


def test_micro_batches_accumulate_the_full_batch_gradient(model, first_rollout, steps):
    _, _, trained, frozen = model
    advantages = np.random.RandomState(5).randn(8).astype(np.float32)
    full = update_batch(first_rollout, advantages, 4)
    split = update_batch(first_rollout, advantages, 4, micro_batches=4)
    tokens = np.asarray(split["completion_mask"]).sum(axis=(1, 2))
    assert len(set(tokens.tolist())) > 1  # unequal chunks: equal weights would give a different gradient
    one, one_state, one_metrics = run_step(steps, 1, trained, frozen, full)
    four, four_state, four_metrics = run_step(steps, 4, trained, frozen, split)
    # Adam's first moment after one step is (1 - b1) times the (clipped) gradient; grad_norm is the unclipped norm
    gradient = lambda state: jax.tree.map(lambda mu: mu / (1 - OPTIM.b1), optax.tree_utils.tree_get(state, "mu"))
    chex.assert_trees_all_close(gradient(four_state), gradient(one_state), atol=1e-5)
    chex.assert_trees_all_close(four, one, atol=1e-5)
    assert one_metrics.keys() == four_metrics.keys()
    for name, value in one_metrics.items():  # float32 sums in another order: agreement to 1e-4
        assert four_metrics[name] == pytest.approx(value, rel=1e-4, abs=1e-6), name
    # the trained adapters differ from the policy that sampled: the comparison covers KL and clipping
    assert one_metrics["kl"] > 1e-3 and one_metrics["clip_fraction"] > 0
    largest = jax.tree.map(lambda g: float(jnp.abs(g).max()), gradient(one_state))
    assert min(jax.tree.leaves(largest)) > 1e-4  # every adapter matrix, A and B, has a gradient


@pytest.mark.parametrize("aggregation", ["token_mean", "seq_mean_token_mean"])
def test_weighted_chunk_losses_sum_to_the_full_loss(aggregation):
    rs = np.random.RandomState(6)
    logps = jnp.asarray(-rs.rand(8, 5).astype(np.float32))
    old, ref = logps + 0.1 * rs.randn(8, 5).astype(np.float32), logps + 0.1 * rs.randn(8, 5).astype(np.float32)
    adv = jnp.asarray(rs.randn(8).astype(np.float32))
    mask = jnp.asarray(np.arange(5)[None] < np.asarray([1, 5, 2, 2, 5, 5, 0, 3])[:, None], jnp.float32)
    loss_fn = jax.jit(functools.partial(grpo_loss, aggregation=aggregation))
    full, full_metrics = loss_fn(logps, old, ref, adv, mask)
    chunks = lambda x: x.reshape(4, 2, *x.shape[1:])
    loss_w, token_w = micro_batch_weights(chunks(mask), aggregation)
    parts = [loss_fn(*(chunks(x)[i] for x in (logps, old, ref, adv, mask))) for i in range(4)]
    assert float(sum(w * loss for w, (loss, _) in zip(loss_w, parts))) == pytest.approx(float(full), rel=1e-5)
    for name, value in full_metrics.items():
        assert float(sum(w * m[name] for w, (_, m) in zip(token_w, parts))) == pytest.approx(float(value), rel=1e-5)


@pytest.fixture(scope="module")
def trained_run(model, first_rollout, steps):
    """Five updates on one rollout from zero adapters, rewards favouring half of each group."""
    _, zero, _, frozen = model
    tx, step = steps[0], steps[1][1]
    advantages = np.asarray(group_advantages(np.asarray([1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]), 4))
    batch = update_batch(first_rollout, advantages, 4)
    frozen_before = copy(frozen)
    adapters, opt_state = copy(zero), tx.init(zero)
    history = []
    with jax.default_matmul_precision("highest"):
        for _ in range(5):
            adapters, opt_state, metrics = step(adapters, opt_state, frozen, batch)
            history.append({k: float(v) for k, v in metrics.items()})
    return {"batch": batch, "advantages": advantages, "adapters": adapters, "frozen_before": frozen_before, "history": history}


def test_updates_raise_the_log_probs_of_rows_with_positive_advantages(model, trained_run):
    _, zero, _, _ = model
    batch, advantages = trained_run["batch"], trained_run["advantages"]
    mask = np.asarray(batch["completion_mask"][0])
    before = (np.asarray(policy_logprobs(model, zero, batch)[0]) * mask).sum(1)
    after = (np.asarray(policy_logprobs(model, trained_run["adapters"], batch)[0]) * mask).sum(1)
    print("row log-prob changes", np.round(after - before, 3), "advantages", np.round(advantages, 2))
    assert (after - before)[advantages > 0].min() > 0
    assert (after - before)[advantages < 0].max() < 0
    history = trained_run["history"]
    assert all(h["skipped"] == 0.0 for h in history)
    assert history[0]["kl"] == 0.0 and history[-1]["kl"] > 0  # the policy has left the reference
    assert history[-1]["loss"] < history[0]["loss"]


def test_only_lora_params_train_and_the_base_stays_the_reference(model, trained_run):
    graphdef, zero, _, frozen = model
    adapters = trained_run["adapters"]
    chex.assert_trees_all_equal_structs(adapters, zero)
    assert all(isinstance(var, lora.LoRAParam) for _, var in nnx.to_flat_state(adapters))
    assert not any(isinstance(var, lora.LoRAParam) for _, var in nnx.to_flat_state(frozen))
    chex.assert_trees_all_equal(frozen, trained_run["frozen_before"])
    moved = jax.tree.map(lambda new, old: float(jnp.abs(new - old).max()), adapters, zero)
    assert min(jax.tree.leaves(moved)) > 0
    # the reference (adapters zeroed) is still the untrained policy
    batch = trained_run["batch"]
    chex.assert_trees_all_close(policy_logprobs(model, lora.without_adapters(adapters), batch), policy_logprobs(model, zero, batch),
                                atol=1e-6)


def test_non_finite_steps_leave_the_state_unchanged(model, trained_run, steps):
    _, zero, _, frozen = model
    advantages = trained_run["advantages"].copy()
    advantages[2] = np.nan
    batch = dict(trained_run["batch"], advantages=jnp.asarray(advantages)[None])
    new, opt_state, metrics = run_step(steps, 1, zero, frozen, batch)
    assert metrics["skipped"] == 1.0
    chex.assert_trees_all_equal(new, zero)
    chex.assert_trees_all_equal(opt_state, steps[0].init(zero))


def test_without_kl_the_reference_pass_and_its_metric_are_left_out(model, trained_run, steps):
    graphdef, zero, _, frozen = model
    tx = steps[0]
    shapes = lambda cfg: jax.eval_shape(make_update_step(graphdef, tx, cfg), zero, tx.init(zero), frozen, trained_run["batch"])[2]
    assert set(shapes(dataclasses.replace(STEP, beta=0.0))) == set(trained_run["history"][0]) - {"kl"}
    with pytest.raises(ValueError, match="holds 1 micro-batches, the step is configured for 2"):
        shapes(dataclasses.replace(STEP, micro_batches=2))


def test_bad_configs_and_batches_are_named(model, first_rollout):
    with pytest.raises(ConfigError, match="micro_batches"):
        GrpoStepConfig(micro_batches=0)
    with pytest.raises(ConfigError, match="aggregation"):
        GrpoStepConfig(aggregation="sum")
    with pytest.raises(ConfigError, match="temperature"):
        GrpoStepConfig(temperature=0.0)
    with pytest.raises(ValueError, match="into 3 equal micro-batches"):
        update_batch(first_rollout, np.zeros(8), 4, micro_batches=3)
    with pytest.raises(ValueError, match="advantages have shape"):
        update_batch(first_rollout, np.zeros(4), 4)
    # chunks holding images of different grids cannot share one compiled step
    batch = prompts([(1, 4, 4), (1, 4, 8)])
    out = first_rollout[1]
    out = out.replace(prompt_ids=jnp.repeat(jnp.asarray(batch["input_ids"]), 4, 0),
                      prompt_mask=jnp.repeat(jnp.asarray(batch["attention_mask"]), 4, 0))
    with pytest.raises(ValueError, match="different shapes"):
        prepare_update_batch(CONFIG, out, np.zeros(8), batch["pixel_values"], batch["image_grid_thw"], group_size=4, micro_batches=2)
