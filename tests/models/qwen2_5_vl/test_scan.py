"""Scanned stacked layers against the same layers unrolled: forward, GRPO gradient, rollout (float32)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from affgrasp_jax.config import preset
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    forward,
    prepare_inputs,
)
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
from affgrasp_jax.rl.grpo import grpo_loss
from affgrasp_jax.train.grpo_step import completion_logprobs, prepare_update_batch

# two windowed vision blocks around a full-attention one: the scanned block switches kinds
CONFIG = dataclasses.replace(
    preset(Qwen2_5_VLConfig, "tiny"),
    vision=dataclasses.replace(preset(Qwen2_5_VLConfig, "tiny").vision, depth=3, fullatt_block_indexes=(1,)),
    text=dataclasses.replace(preset(Qwen2_5_VLConfig, "tiny").text, num_hidden_layers=3),
)
GRIDS = [(1, 4, 8), (1, 4, 4)]
SAMPLER = SamplerConfig(
    max_new_tokens=5, temperature=1.0, group_size=2, pad_token_id=0, stop_token_ids=(), prompt_buckets=(32,)
)


SETTINGS = ((True, False), (False, False), (True, True))  # (scan_layers, remat)


def policy(config: Qwen2_5_VLConfig) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """The same random weights and non-zero LoRA adapters for every setting."""
    model = Qwen2_5_VLForConditionalGeneration(config, rngs=nnx.Rngs(0))
    lora.apply_lora(model, lora.LoraConfig(rank=2, alpha=4.0, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    for i, (_, layer) in enumerate(lora.lora_layers(model)):
        b = layer.lora_b.get_value()
        layer.lora_b.set_value(0.3 * jax.random.normal(jax.random.key(i), b.shape, b.dtype))
    return lora.split_trainable(model)


@pytest.fixture(scope="module")
def batch():
    image, start, end = CONFIG.image_token_id, CONFIG.vision_start_token_id, CONFIG.vision_end_token_id
    rows = [[3, 4, start, *[image] * (h * w // 4), end, 12] for _, h, w in GRIDS]
    width = max(map(len, rows))
    ids = np.zeros((len(rows), width), np.int32)
    mask = np.zeros_like(ids)
    for i, row in enumerate(rows):
        ids[i, width - len(row) :], mask[i, width - len(row) :] = row, 1
    pixels = np.random.RandomState(0).randn(sum(h * w for _, h, w in GRIDS), CONFIG.vision.patch_dim)
    return ids, mask, pixels.astype(np.float32), np.asarray(GRIDS)


@pytest.fixture(scope="module")
def runs(batch):
    """Per setting: the rollout, and the GRPO loss gradient of its tokens."""
    ids, mask, pixels, grids = batch
    out = {}
    for scan, remat in SETTINGS:
        config = dataclasses.replace(CONFIG, scan_layers=scan, remat=remat)
        graphdef, trainable, frozen = policy(config)
        engine = RolloutEngine(graphdef, config, SAMPLER)
        with jax.default_matmul_precision("highest"):
            rollout = engine.generate((trainable, frozen), ids, mask, pixels, grids, key=jax.random.key(5))
            advantages = jnp.asarray([1.0, -1.0, 0.5, -0.5])
            update = prepare_update_batch(
                CONFIG, rollout, advantages, pixels, grids, group_size=SAMPLER.group_size, micro_batches=1
            )
            chunk = jax.tree.map(lambda x: x[0], update)

            def loss(params, chunk=chunk, graphdef=graphdef, frozen=frozen):
                logps, _ = completion_logprobs(graphdef, params, frozen, inputs=chunk)
                # old log-probs off the current ones, so the clip is in play for some tokens
                old = jax.lax.stop_gradient(logps) + 0.3 * jnp.sin(jnp.arange(logps.size).reshape(logps.shape))
                value, _ = grpo_loss(logps, old, None, chunk["advantages"], chunk["completion_mask"], beta=0.0)
                return value

            grads = jax.jit(jax.grad(loss))(trainable)
        out[scan, remat] = rollout, grads
    return out


def test_the_rollout_is_the_same_token_for_token(runs):
    (scanned, _), (unrolled, _) = runs[True, False], runs[False, False]
    np.testing.assert_array_equal(np.asarray(scanned.completion_ids), np.asarray(unrolled.completion_ids))
    np.testing.assert_array_equal(np.asarray(scanned.completion_mask), np.asarray(unrolled.completion_mask))
    np.testing.assert_allclose(np.asarray(scanned.logprobs), np.asarray(unrolled.logprobs), atol=1e-6, rtol=0)


@pytest.mark.parametrize("other", [(False, False), (True, True)], ids=["unrolled", "scanned-remat"])
def test_the_grpo_gradient_is_the_same(runs, other):
    flat_s, flat_o = nnx.to_flat_state(runs[True, False][1]), nnx.to_flat_state(runs[other][1])
    assert [p for p, _ in flat_s] == [p for p, _ in flat_o] and len(flat_s) == 14  # 7 projections, A and B
    norm = max(float(jnp.abs(v.get_value()).max()) for _, v in flat_s)
    assert norm > 1e-3  # a gradient to compare
    for (path, s), (_, o) in zip(flat_s, flat_o):
        assert s.get_value().shape[0] == CONFIG.text.num_hidden_layers, path  # stacked: one adapter per layer
        np.testing.assert_allclose(np.asarray(s.get_value()), np.asarray(o.get_value()), atol=1e-6, rtol=0)


def test_the_forward_is_the_same(batch):
    ids, mask, pixels, grids = batch
    prepared = prepare_inputs(CONFIG, ids, mask, grids)
    logits = {}
    for scan in (True, False):
        cfg = dataclasses.replace(CONFIG, scan_layers=scan)
        graphdef, state = nnx.split(Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))

        def run(state, graphdef=graphdef):
            out = forward(
                graphdef,
                state,
                input_ids=jnp.asarray(ids),
                attention_mask=jnp.asarray(mask),
                position_ids=prepared["position_ids"],
                pixel_values=jnp.asarray(pixels),
                vision_layout=prepared["vision_layout"],
            )
            return out.logits

        with jax.default_matmul_precision("highest"):
            logits[scan] = np.asarray(jax.jit(run)(state))
    assert np.abs(logits[True]).max() > 1e-3
    np.testing.assert_allclose(logits[True], logits[False], atol=1e-6, rtol=0)


def test_remat_recomputes_the_vision_blocks_with_the_same_gradient(batch):
    ids, mask, pixels, grids = batch
    layout = prepare_inputs(CONFIG, ids, mask, grids)["vision_layout"]
    grads = {}
    for remat in (False, True):
        graphdef, state = nnx.split(
            Qwen2_5_VLForConditionalGeneration(dataclasses.replace(CONFIG, remat=remat), rngs=nnx.Rngs(0))
        )

        def loss(state, graphdef=graphdef):
            return jnp.sum(jnp.sin(nnx.merge(graphdef, state).get_image_features(jnp.asarray(pixels), layout)))

        assert ("remat" in str(jax.make_jaxpr(loss)(state))) == remat  # the blocks run under jax.checkpoint
        with jax.default_matmul_precision("highest"):
            grads[remat] = nnx.to_flat_state(jax.jit(jax.grad(loss))(state)["visual"]["blocks"])
    assert max(float(jnp.abs(v.get_value()).max()) for _, v in grads[False]) > 1e-3
    for (path, plain), (_, recomputed) in zip(grads[False], grads[True]):
        np.testing.assert_allclose(
            np.asarray(plain.get_value()), np.asarray(recomputed.get_value()), atol=1e-6, err_msg=str(path)
        )
