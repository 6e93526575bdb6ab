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
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    forward,
    prepare_inputs,
)
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
from affgrasp_jax.rl.grpo import group_advantages, grpo_loss
from affgrasp_jax.train.grpo_step import (
    GrpoStepConfig,
    completion_logprobs,
    image_features,
    make_update_step,
    micro_batch_weights,
    prepare_update_batch,
    reference_weights,
)
from affgrasp_jax.train.optim import OptimConfig, make_optimizer

CONFIG = preset(Qwen2_5_VLConfig, "tiny")
IMAGE, VISION_START, VISION_END, PAD = (
    CONFIG.image_token_id,
    CONFIG.vision_start_token_id,
    CONFIG.vision_end_token_id,
    0,
)
STOPS = tuple(range(110, 128))  # about one token in seven stops a row: completions of different lengths
SAMPLER = SamplerConfig(
    max_new_tokens=6, temperature=1.0, group_size=4, pad_token_id=PAD, stop_token_ids=STOPS, prompt_buckets=(16,)
)
# the GRPO optimizer (clipped AdamW, constant rate), at a rate that moves a tiny model in a few steps
OPTIM = OptimConfig(learning_rate=5e-3, schedule="constant", weight_decay=0.0, grad_clip=1.0)
STEP = GrpoStepConfig(beta=0.04)


def left_padded(rows):
    """``(input_ids, attention_mask)`` of token rows of different lengths, left-padded to the longest."""
    width = max(map(len, rows))
    ids = np.full((len(rows), width), PAD, np.int32)
    mask = np.zeros_like(ids)
    for i, row in enumerate(rows):
        ids[i, width - len(row) :], mask[i, width - len(row) :] = row, 1
    return ids, mask


def prompts(grids):
    """Left-padded prompts of different text lengths, one image of ``grids[i]`` each, and random pixels."""
    texts = [(3, 4, 5), (6,)]
    ids, mask = left_padded(
        [
            list(t) + [VISION_START] + [IMAGE] * (h * w // 4) + [VISION_END] + [12, 13]
            for t, (_, h, w) in zip(texts, grids)
        ]
    )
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
    trained = nnx.from_flat_state(
        [
            (
                path,
                var.replace(jnp.asarray(rng.randn(*var.get_value().shape) * 0.5, jnp.float32))
                if path[-1] == "lora_b"
                else var,
            )
            for path, var in nnx.to_flat_state(zero)
        ]
    )
    return graphdef, zero, trained, frozen


def rollout(model, sampler, adapters, batch, seed):
    graphdef, *_, frozen = model
    engine = RolloutEngine(graphdef, CONFIG, sampler)
    with jax.default_matmul_precision("highest"):
        return engine.generate(
            (adapters, frozen),
            batch["input_ids"],
            batch["attention_mask"],
            batch["pixel_values"],
            batch["image_grid_thw"],
            key=jax.random.key(seed),
        )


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
    return batch, rollout(model, sampler, model[2], batch, seed=13)


@pytest.fixture(scope="module")
def text_rollout(model):
    """A rollout (B = 3, G = 2) of text-only prompts of trained-looking adapters."""
    ids, mask = left_padded([[3, 4, 5, 6, 7], [8, 9], [10, 11, 12, 13, 14, 15, 16]])
    batch = {"input_ids": ids, "attention_mask": mask, "pixel_values": None, "image_grid_thw": None}
    return batch, rollout(model, dataclasses.replace(SAMPLER, group_size=2), model[2], batch, seed=5)


def update_batch(rollout_pair, advantages, group_size, micro_batches=1):
    batch, out = rollout_pair
    return prepare_update_batch(
        CONFIG,
        out,
        advantages,
        batch["pixel_values"],
        batch["image_grid_thw"],
        group_size=group_size,
        micro_batches=micro_batches,
    )


def group_of(rollout_pair) -> int:
    return len(rollout_pair[1].prompt_ids) // len(rollout_pair[0]["input_ids"])


def first_chunk(batch):
    """The inputs of ``completion_logprobs``: a one-chunk update batch without its micro-batch axis."""
    return {k: (None if v is None else jax.tree.map(lambda x: x[0], v)) for k, v in batch.items()}


def unshared_inputs(rollout_pair, batch):
    """A plain teacher-forced forward's inputs: every rollout row's prompt + completion feed,
    its prompt's image repeated."""
    prompt_batch, out = rollout_pair
    group, chunk = group_of(rollout_pair), first_chunk(batch)
    ids = np.concatenate([np.asarray(out.prompt_ids), np.asarray(chunk["feed_ids"])], axis=1)
    mask = np.concatenate([np.asarray(out.prompt_mask), np.asarray(chunk["feed_mask"])], axis=1)
    pixels = grids = None
    if prompt_batch["pixel_values"] is not None:  # one image per prompt
        grids = np.repeat(prompt_batch["image_grid_thw"], group, axis=0)
        images = np.split(prompt_batch["pixel_values"], np.cumsum(prompt_batch["image_grid_thw"].prod(1))[:-1])
        pixels = np.concatenate([images[row // group] for row in range(len(ids))])
    prepared = prepare_inputs(CONFIG, ids, mask, grids)
    return {
        "input_ids": ids,
        "attention_mask": mask,
        "position_ids": prepared["position_ids"],
        "pixel_values": pixels,
        "vision_layout": prepared["vision_layout"],
        "completion_ids": chunk["completion_ids"],
        "completion_mask": chunk["completion_mask"],
    }


def unshared_logprobs(graphdef, *states, inputs, temperature):
    """Log-probs and entropy of the completions from the logits of ``forward`` over the whole repeated rows."""
    n = inputs["completion_ids"].shape[1]
    logits = forward(
        graphdef,
        *states,
        input_ids=inputs["input_ids"],
        attention_mask=inputs["attention_mask"],
        position_ids=inputs["position_ids"],
        pixel_values=inputs["pixel_values"],
        vision_layout=inputs["vision_layout"],
        logits_to_keep=n,
    ).logits
    logp_all = jax.nn.log_softmax(logits / temperature, axis=-1)
    logps = jnp.take_along_axis(logp_all, inputs["completion_ids"][..., None], axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)
    valid = inputs["completion_mask"].astype(bool)
    return jnp.where(valid, logps, 0.0), jnp.where(valid, entropy, 0.0)


@functools.cache
def jitted(fn, graphdef, temperature):
    return jax.jit(functools.partial(fn, graphdef, temperature=temperature))


def policy_logprobs(model, adapters, batch, temperature=1.0):
    """``completion_logprobs`` of every row of a one-chunk update batch."""
    graphdef, *_, frozen = model
    with jax.default_matmul_precision("highest"):
        return jitted(completion_logprobs, graphdef, temperature)(adapters, frozen, inputs=first_chunk(batch))


@pytest.fixture(scope="module")
def steps(model):
    """``(tx, {micro_batches: update step})`` for 1 and 2 micro-batches, compiled once for the module."""
    tx, _ = make_optimizer(OPTIM, 10)
    return tx, {m: make_update_step(model[0], tx, dataclasses.replace(STEP, micro_batches=m)) for m in (1, 2)}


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
    temperature = 0.7 if which == "tempered_rollout" else 1.0
    adapters = model[1] if which == "first_rollout" else model[2]
    batch = update_batch(pair, np.zeros(len(out.prompt_ids)), group_of(pair))
    logps, entropy = policy_logprobs(model, adapters, batch, temperature)
    valid = np.asarray(batch["completion_mask"][0]).astype(bool)
    assert not valid.all() and valid.sum(1).min() >= 1  # some rows stopped early
    diff = float(np.abs(np.asarray(logps) - np.asarray(out.logprobs))[valid].max())
    print(f"{which}: teacher-forced vs rollout log-probs, max abs diff {diff:.2e} over {valid.sum()} tokens")
    assert diff <= 1e-4
    entropy = np.asarray(entropy)
    assert (np.asarray(logps)[~valid] == 0).all() and (entropy[~valid] == 0).all()
    assert (entropy[valid] > 0).all() and (entropy[valid] <= np.log(CONFIG.text.vocab_size) + 1e-5).all()


@pytest.mark.parametrize("which", ["first_rollout", "tempered_rollout", "text_rollout"])
def test_the_shared_prefix_forward_equals_the_forward_over_repeated_rows(model, which, request):
    graphdef, _, trained, frozen = model
    pair = request.getfixturevalue(which)
    batch = update_batch(pair, np.zeros(len(pair[1].prompt_ids)), group_of(pair))
    chunk = first_chunk(batch)
    with jax.default_matmul_precision("highest"):
        shared = jitted(completion_logprobs, graphdef, 0.7)(trained, frozen, inputs=chunk)
        unshared = jitted(unshared_logprobs, graphdef, 0.7)(trained, frozen, inputs=unshared_inputs(pair, batch))
        if chunk["pixel_values"] is not None:  # the step's path: features computed once, shared by its passes
            features = image_features(
                graphdef, trained, frozen, pixel_values=chunk["pixel_values"], vision_layout=chunk["vision_layout"]
            )
            chex.assert_trees_all_close(
                completion_logprobs(graphdef, trained, frozen, inputs=chunk, image_features=features, temperature=0.7),
                shared,
                atol=1e-6,
            )
    for name, got, want in zip(("log-probs", "entropy"), shared, unshared):
        diff = float(jnp.abs(got - want).max())
        print(f"{which}: shared vs repeated-row {name}, max abs diff {diff:.2e}")
        assert diff <= 1e-5, name


@pytest.fixture(scope="module")
def remat_graphdef():
    """The tiny LoRA model's graph with the decoder layers under ``jax.checkpoint`` (same state layout)."""
    net = Qwen2_5_VLForConditionalGeneration(dataclasses.replace(CONFIG, remat=True), rngs=nnx.Rngs(0))
    lora.apply_lora(net, lora.LoraConfig(rank=4, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    return lora.split_trainable(net)[0]


@pytest.mark.parametrize(
    "which,remat", [("first_rollout", False), ("tempered_rollout", False), ("tempered_rollout", True)]
)
def test_lora_gradients_through_the_shared_prefix_equal_the_unshared_ones(model, remat_graphdef, which, remat, request):
    graphdef, zero, trained, frozen = model
    # the trained-looking adapters scaled down: at full scale the tiny model's activations are large
    # enough that float32 rounding alone moves its gradients by about 1e-4 (in float64 both paths
    # agree to 1e-14), which would hide a real difference below that
    adapters = jax.tree.map(lambda z, x: z + 0.2 * (x - z), zero, trained)
    pair = request.getfixturevalue(which)
    out = pair[1]
    advantages = np.random.RandomState(7).randn(len(out.prompt_ids)).astype(np.float32)
    batch = update_batch(pair, advantages, group_of(pair))
    chunk = first_chunk(batch)

    def gradient(fn, graph, inputs):
        def loss(adapters):
            logps, entropy = fn(graph, adapters, frozen, inputs=inputs, temperature=0.7)
            return grpo_loss(
                logps,
                chunk["old_logps"],
                chunk["old_logps"] - 0.1,
                chunk["advantages"],
                chunk["completion_mask"],
                beta=0.04,
                entropy=entropy,
                entropy_coeff=0.01,
            )[0]

        with jax.default_matmul_precision("highest"):
            return jax.jit(jax.grad(loss))(adapters)

    shared = gradient(completion_logprobs, remat_graphdef if remat else graphdef, chunk)
    unshared = gradient(unshared_logprobs, graphdef, unshared_inputs(pair, batch))

    def norm(tree):
        return float(optax.tree.norm(tree))

    error = norm(jax.tree.map(jnp.subtract, shared, unshared)) / norm(unshared)
    print(f"{which}, remat {remat}: relative error of the adapters' gradient {error:.2e}")
    assert error <= 1e-5
    assert min(float(jnp.abs(u).max()) for u in jax.tree.leaves(unshared)) > 1e-4  # every matrix, A and B, is compared


def test_the_batch_holds_each_prompt_and_image_once_per_group(first_rollout, tempered_rollout):
    out = first_rollout[1]
    split = update_batch(first_rollout, np.zeros(8), 4, micro_batches=2)
    width, new = out.prompt_ids.shape[1], out.completion_ids.shape[1]
    assert split["prompt_ids"].shape == split["prompt_mask"].shape == (2, 1, width)
    assert split["prompt_position_ids"].shape == (2, 3, 1, width)
    assert split["completion_ids"].shape == split["old_logps"].shape == (2, 4, new)
    assert split["feed_ids"].shape == (2, 4, new - 1) and split["feed_position_ids"].shape == (2, 3, 4, new - 1)
    assert split["pixel_values"].shape == (2, 16, CONFIG.vision.patch_dim)  # one (1, 4, 4) image per chunk
    np.testing.assert_array_equal(np.asarray(split["prompt_ids"]).reshape(2, width), np.asarray(out.prompt_ids)[::4])
    np.testing.assert_array_equal(np.asarray(split["completion_ids"]).reshape(8, new), np.asarray(out.completion_ids))
    full = update_batch(tempered_rollout, np.zeros(4), 2)
    assert full["pixel_values"].shape == (1, 16 + 32, CONFIG.vision.patch_dim)
    # the completions' positions continue each prompt's M-RoPE positions
    prompt_end = np.asarray(full["prompt_position_ids"])[0, :, :, -1].max(0)
    np.testing.assert_array_equal(
        np.asarray(full["feed_position_ids"])[0, :, :, 0], np.repeat(prompt_end + 1, 2)[None].repeat(3, 0)
    )


def test_sampled_image_pad_tokens_are_fed_as_text_and_trained_like_any_token(model, first_rollout):
    """The completions' forward gives no image features: it feeds a sampled image-pad token as decoding did."""
    trained = model[2]
    batch = first_rollout[0]
    sampler = dataclasses.replace(SAMPLER, suppress_vision_tokens=False, stop_token_ids=())
    out = rollout(model, sampler, trained, batch, seed=3)
    sampled = np.asarray(out.completion_ids)[:, :-1] == IMAGE
    assert sampled[:4].any() and sampled[4:].any()  # samples of both prompts hold one
    update = update_batch((batch, out), np.zeros(8), 4)
    np.testing.assert_array_equal(np.asarray(update["feed_ids"][0]), np.asarray(out.completion_ids)[:, :-1])
    np.testing.assert_array_equal(np.asarray(update["completion_mask"][0]), np.asarray(out.completion_mask))
    logps = np.asarray(policy_logprobs(model, trained, update)[0])
    np.testing.assert_allclose(logps, np.asarray(out.logprobs), atol=1e-4)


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
    split = update_batch(first_rollout, advantages, 4, micro_batches=2)  # one prompt and its 4 samples each
    tokens = np.asarray(split["completion_mask"]).sum(axis=(1, 2))
    assert len(set(tokens.tolist())) > 1  # unequal chunks: equal weights would give a different gradient
    one, one_state, one_metrics = run_step(steps, 1, trained, frozen, full)
    two, two_state, two_metrics = run_step(steps, 2, trained, frozen, split)

    # Adam's first moment after one step is (1 - b1) times the (clipped) gradient; grad_norm is the unclipped norm
    def gradient(state):
        return jax.tree.map(lambda mu: mu / (1 - OPTIM.b1), optax.tree_utils.tree_get(state, "mu"))

    chex.assert_trees_all_close(gradient(two_state), gradient(one_state), atol=1e-5)
    chex.assert_trees_all_close(two, one, atol=1e-5)
    assert one_metrics.keys() == two_metrics.keys()
    for name, value in one_metrics.items():  # float32 sums in another order: agreement to 1e-4
        assert two_metrics[name] == pytest.approx(value, rel=1e-4, abs=1e-6), name
    # the trained adapters differ from the policy that sampled: the comparison covers KL and clipping
    assert one_metrics["kl"] > 1e-3 and one_metrics["clip_fraction"] > 0
    largest = jax.tree.map(lambda g: float(jnp.abs(g).max()), gradient(one_state))
    assert min(jax.tree.leaves(largest)) > 1e-4  # every adapter matrix, A and B, has a gradient


@pytest.mark.parametrize("aggregation", ["dapo", "grpo", "dr_grpo"])
def test_weighted_chunk_losses_sum_to_the_full_loss(aggregation):
    rs = np.random.RandomState(6)
    logps = jnp.asarray(-rs.rand(8, 5).astype(np.float32))
    old, ref = logps + 0.1 * rs.randn(8, 5).astype(np.float32), logps + 0.1 * rs.randn(8, 5).astype(np.float32)
    adv = jnp.asarray(rs.randn(8).astype(np.float32))
    mask = jnp.asarray(np.arange(5)[None] < np.asarray([1, 5, 2, 2, 5, 5, 0, 3])[:, None], jnp.float32)
    loss_fn = jax.jit(functools.partial(grpo_loss, aggregation=aggregation))
    full, full_metrics = loss_fn(logps, old, ref, adv, mask)

    def chunks(x):
        return x.reshape(4, 2, *x.shape[1:])

    loss_w, token_w = micro_batch_weights(chunks(mask), aggregation)
    parts = [loss_fn(*(chunks(x)[i] for x in (logps, old, ref, adv, mask))) for i in range(4)]
    assert float(sum(w * loss for w, (loss, _) in zip(loss_w, parts))) == pytest.approx(float(full), rel=1e-5)
    for name, value in full_metrics.items():
        assert float(sum(w * m[name] for w, (_, m) in zip(token_w, parts))) == pytest.approx(float(value), rel=1e-5)


def test_bnpo_over_micro_batches_averages_the_chunks_token_means():
    """TRL's bnpo normalises each accumulated chunk by its own tokens; dapo by the whole batch's."""
    mask = jnp.asarray(np.arange(5)[None] < np.asarray([1, 1, 5, 5])[:, None], jnp.float32).reshape(2, 2, 5)
    bnpo, _ = micro_batch_weights(mask, "bnpo")
    dapo, _ = micro_batch_weights(mask, "dapo")
    np.testing.assert_allclose(np.asarray(bnpo), [0.5, 0.5])
    np.testing.assert_allclose(np.asarray(dapo), [2 / 12, 10 / 12], rtol=1e-6)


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
    return {
        "batch": batch,
        "advantages": advantages,
        "adapters": adapters,
        "frozen_before": frozen_before,
        "history": history,
    }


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
    chex.assert_trees_all_close(
        policy_logprobs(model, lora.without_adapters(adapters), batch), policy_logprobs(model, zero, batch), atol=1e-6
    )


def test_full_fine_tuning_keeps_the_starting_weights_as_the_kl_reference(first_rollout):
    """Base weights train (``train_extra``, vision tower included): the reference is their copy from
    before the first update, not the moving weights with the adapters off."""
    net = Qwen2_5_VLForConditionalGeneration(CONFIG, rngs=nnx.Rngs(0))  # the fixture's base: it sampled first_rollout
    lora.apply_lora(net, lora.LoraConfig(rank=4, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    graphdef, start, frozen = lora.split_trainable(net, "^")
    reference = reference_weights(start)
    tx, _ = make_optimizer(OPTIM, 10)
    step = make_update_step(graphdef, tx, STEP)
    rewards = np.asarray([1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    batch = update_batch(first_rollout, group_advantages(rewards, 4), 4)
    with pytest.raises(ValueError, match="frozen copy"):
        jax.eval_shape(step, start, tx.init(start), frozen, batch)
    weights, opt_state, history = copy(start), tx.init(start), []
    with jax.default_matmul_precision("highest"):
        for _ in range(3):
            before = copy(weights)
            weights, opt_state, metrics = step(weights, opt_state, frozen, batch, reference)
            history.append({k: float(v) for k, v in metrics.items()})
        assert history[0]["kl"] == 0.0 and all(h["skipped"] == 0.0 for h in history)
        moved = {
            path: float(jnp.abs(new.get_value() - old.get_value()).max())
            for (path, new), (_, old) in zip(nnx.to_flat_state(weights), nnx.to_flat_state(start))
        }
        # base weights trained, the vision tower's too
        assert (
            moved[("visual", "merger", "fc1", "kernel")] > 0
            and moved[("model", "layers", "mlp", "up_proj", "kernel")] > 0
        )

        def logps(*states):
            return jitted(completion_logprobs, graphdef, 1.0)(*states, inputs=first_chunk(batch))[0]

        chunk = first_chunk(batch)

        def kl_to(ref):
            return float(
                grpo_loss(
                    logps(before, frozen),
                    chunk["old_logps"],
                    ref,
                    chunk["advantages"],
                    chunk["completion_mask"],
                    beta=STEP.beta,
                )[1]["kl"]
            )

        # the third step's KL is the one to the starting weights (before it, the policy was ``before``)
        assert history[2]["kl"] == pytest.approx(kl_to(logps(start, frozen)), rel=1e-4)
        # which is not the KL to the moved weights with their adapters off
        assert abs(kl_to(logps(lora.without_adapters(before), frozen)) - history[2]["kl"]) > 0.1 * history[2]["kl"]
    assert history[2]["kl"] > 1e-4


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

    def shapes(cfg):
        return jax.eval_shape(make_update_step(graphdef, tx, cfg), zero, tx.init(zero), frozen, trained_run["batch"])[2]

    assert set(shapes(dataclasses.replace(STEP, beta=0.0))) == set(trained_run["history"][0]) - {"kl"}
    with pytest.raises(ValueError, match="holds 1 micro-batches, the step is configured for 2"):
        shapes(dataclasses.replace(STEP, micro_batches=2))


def test_text_only_prompts_train(model, text_rollout, steps):
    _, _, trained, frozen = model
    rewards = np.asarray([1.0, 0.0, 0.0, 1.0, 1.0, 0.0])
    batch = update_batch(text_rollout, group_advantages(rewards, 2), 2)
    assert batch["pixel_values"] is None and batch["vision_layout"] is None
    new, _, metrics = run_step(steps, 1, trained, frozen, batch)
    assert metrics["skipped"] == 0.0 and metrics["grad_norm"] > 0 and metrics["kl"] > 0
    assert max(jax.tree.leaves(jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new, trained))) > 0


def test_bad_configs_and_batches_are_named(model, first_rollout):
    with pytest.raises(ConfigError, match="micro_batches"):
        GrpoStepConfig(micro_batches=0)
    with pytest.raises(ConfigError, match="aggregation"):
        GrpoStepConfig(aggregation="sum")
    with pytest.raises(ConfigError, match="temperature"):
        GrpoStepConfig(temperature=0.0)
    with pytest.raises(ValueError, match="into 3 equal micro-batches"):
        update_batch(first_rollout, np.zeros(8), 4, micro_batches=3)
    # 8 rows would split into 4 chunks, but 2 groups do not
    with pytest.raises(
        ValueError,
        match=r"2 prompts \(8 rollout rows in groups of 4\) do not split into 4 equal micro-batches of whole groups",
    ):
        update_batch(first_rollout, np.zeros(8), 4, micro_batches=4)
    with pytest.raises(ValueError, match="prompt_ids differ within a group of 8 rows"):
        update_batch(first_rollout, np.zeros(8), 8)
    out = first_rollout[1]
    right_padded = out.replace(prompt_mask=out.prompt_mask[:, ::-1])
    with pytest.raises(ValueError, match="left-padded"):
        update_batch((first_rollout[0], right_padded), np.zeros(8), 4)
    with pytest.raises(ValueError, match="advantages have shape"):
        update_batch(first_rollout, np.zeros(4), 4)
    # chunks holding images of different grids cannot share one compiled step
    batch = prompts([(1, 4, 4), (1, 4, 8)])
    out = out.replace(
        prompt_ids=jnp.repeat(jnp.asarray(batch["input_ids"]), 4, 0),
        prompt_mask=jnp.repeat(jnp.asarray(batch["attention_mask"]), 4, 0),
    )
    with pytest.raises(ValueError, match="different shapes"):
        prepare_update_batch(
            CONFIG, out, np.zeros(8), batch["pixel_values"], batch["image_grid_thw"], group_size=4, micro_batches=2
        )
