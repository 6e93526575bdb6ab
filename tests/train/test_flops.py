"""Matmul FLOP counts of Qwen2.5-VL against hand counts of one-layer toys and XLA's own count."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from affgrasp_jax.config import preset
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    TextConfig,
    VisionConfig,
    forward,
    prepare_inputs,
    vision_layout,
)
from affgrasp_jax.models.qwen2_5_vl.vision import layout_as_arrays
from affgrasp_jax.train.flops import (
    grpo_iteration_flops,
    lora_flops,
    measure_matmul_peak,
    text_forward_flops,
    vision_flops,
)

TINY = preset(Qwen2_5_VLConfig, "tiny")
# one window block then one full block; windows of 56 pixels = 2 x 2 merged tokens = 16 patches
TOY = dataclasses.replace(
    TINY,
    vision=VisionConfig(
        depth=2,
        hidden_size=8,
        intermediate_size=16,
        num_heads=2,
        window_size=56,
        fullatt_block_indexes=(1,),
        out_hidden_size=16,
    ),
    text=TextConfig(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=4,
        num_key_value_heads=2,
        rope_theta=1e4,
        mrope_section=(1, 1, 2),
    ),
)
# q: 32 -> 32, k and v: 32 -> 16 (2 kv heads of 8), o: 32 -> 32, gate and up: 32 -> 64, down: 64 -> 32
TOY_PROJECTIONS = 2 * (32 * 32 + 2 * 32 * 16 + 32 * 32 + 2 * 32 * 64 + 64 * 32)


def xla_flops(fn, *args) -> float:
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    return float((analysis[0] if isinstance(analysis, list) else analysis)["flops"])


def test_vision_hand_count():
    # 8 x 8 patches of 1176 values, hidden 8: embed, 2 blocks of qkv + proj + gated MLP
    embed = 2 * 64 * 1176 * 8
    blocks = 2 * 2 * 64 * (8 * 24 + 8 * 8 + 3 * 8 * 16)
    # window block: 4 windows of 16 patches; full block: one frame of 64; scores + values over width 8
    attention = 4 * 8 * (4 * 16**2 + 64**2)
    # 16 merged tokens of width 32: fc1 32 -> 32, fc2 32 -> 16
    merger = 2 * 16 * 32 * (32 + 16)
    assert vision_flops(TOY, 64) == embed + blocks + attention + merger


def test_vision_partial_windows_and_grid_checks():
    square = vision_flops(TOY, 24, grid=(1, 6, 4))
    # 3 x 2 merged tokens: windows of 2 x 2 and 1 x 2 merged tokens (16 and 8 patches)
    lighter = dataclasses.replace(TOY, vision=dataclasses.replace(TOY.vision, fullatt_block_indexes=()))
    assert square - vision_flops(lighter, 24, grid=(1, 6, 4)) == 4 * 8 * (24**2 - (16**2 + 8**2))
    with pytest.raises(ValueError, match="square"):
        vision_flops(TOY, 24)
    with pytest.raises(ValueError, match="holds 32 patches"):
        vision_flops(TOY, 24, grid=(1, 8, 4))


def test_text_forward_hand_count_and_scaling():
    # 2 rows x 3 positions, each attending to 5 keys (scores + values over 4 heads of 8), LM head on 1 position
    expected = 2 * (3 * (TOY_PROJECTIONS + 4 * 32 * 5) + 2 * 32 * 64)
    assert text_forward_flops(TOY, 2, 3, 5, 1) == expected
    assert text_forward_flops(TOY, 6, 3, 5, 1) == 3 * expected
    assert text_forward_flops(TOY, 3, 0, 0, 7) == 3 * 7 * 2 * 32 * 64
    cfg = preset(Qwen2_5_VLConfig, "bench-small")
    head = text_forward_flops(cfg, 4, 10, 20, 11) - text_forward_flops(cfg, 4, 10, 20, 10)
    assert head == 4 * 2 * cfg.text.hidden_size * cfg.text.vocab_size


def test_lora_hand_count():
    per_token = 2 * 4 * ((32 + 32) + 2 * (32 + 16) + (32 + 32) + 2 * (32 + 64) + (64 + 32))
    assert lora_flops(TOY, 4, TEXT_LORA_TARGET, 10) == 10 * per_token
    assert lora_flops(TOY, 4, r"q_proj$", 10) == 10 * 2 * 4 * (32 + 32)
    assert lora_flops(TOY, 4, r"^visual/", 10) == 0


def test_grpo_iteration_parts():
    shape = dict(prompts=2, group=4, prompt_tokens=30, image_patches=64, completion_tokens=12)
    flops = grpo_iteration_flops(TOY, **shape)
    vision = 2 * vision_flops(TOY, 64)
    prefill = text_forward_flops(TOY, 2, 30, 15.5, 1)
    decode = text_forward_flops(TOY, 8, 11, 36, 11)
    assert flops["rollout"] == vision + prefill + decode
    assert flops["update"] == vision + 4 * (prefill + decode)
    assert flops["total"] == flops["rollout"] + flops["update"]
    no_ref = grpo_iteration_flops(TOY, **shape, reference=False)
    assert flops["update"] - no_ref["update"] == prefill + decode
    # a training vision tower runs forward and backward for the policy, forward for the reference
    assert grpo_iteration_flops(TOY, **shape, vision_trains=True)["update"] == flops["update"] + 3 * vision
    assert (
        grpo_iteration_flops(TOY, **shape, vision_trains=True, reference=False)["update"]
        == no_ref["update"] + 2 * vision
    )
    # a row-per-prompt update recomputes the prefix for every sample; with G = 1 both are the same pass
    assert grpo_iteration_flops(TOY, **shape, shared_prefix=False)["update"] > flops["update"]
    single = {**shape, "group": 1}
    assert grpo_iteration_flops(TOY, **single, shared_prefix=False) == pytest.approx(
        grpo_iteration_flops(TOY, **single)
    )
    lora = grpo_iteration_flops(TOY, **shape, lora_rank=4)
    tokens = 2 * 30 + 8 * 11
    assert lora["rollout"] - flops["rollout"] == lora_flops(TOY, 4, TEXT_LORA_TARGET, tokens)
    # the policy's adapters forward and backward; the reference runs without them
    assert lora["update"] - flops["update"] == pytest.approx(3 * lora_flops(TOY, 4, TEXT_LORA_TARGET, tokens))


# XLA's count also holds the elementwise work (norms, rotary, softmax, SwiGLU, GELU, residuals):
# a few tens of FLOPs per hidden unit and token, 1-2 % of the matmuls at these widths (128 and up).
# It never counts less than the matmuls.
XLA_TOLERANCE = 0.03


def test_text_forward_matches_xla_cost_analysis():
    cfg = dataclasses.replace(
        TINY,
        text=TextConfig(
            vocab_size=1024,
            hidden_size=128,
            intermediate_size=512,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            rope_theta=1e4,
            mrope_section=(4, 4, 8),
        ),
        scan_layers=False,  # XLA's cost analysis counts a loop body once: the layers unrolled
    )
    graphdef, state = nnx.split(Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))
    rows, length = 2, 32
    positions = prepare_inputs(cfg, np.ones((rows, length), np.int32))["position_ids"]
    xla = xla_flops(
        lambda s, ids, pos: forward(graphdef, s, input_ids=ids, position_ids=pos).logits,
        state,
        jnp.ones((rows, length), jnp.int32),
        positions,
    )
    # without a cache the decoder computes every (query, key) score and masks the later half
    ours = text_forward_flops(cfg, rows, length, length, length)
    assert ours <= xla <= ours * (1 + XLA_TOLERANCE)


def test_vision_matches_xla_cost_analysis():
    cfg = dataclasses.replace(
        TINY,
        vision=VisionConfig(
            depth=2,
            hidden_size=128,
            intermediate_size=256,
            num_heads=2,
            window_size=56,
            fullatt_block_indexes=(1,),
            out_hidden_size=64,
        ),
        scan_layers=False,  # XLA's cost analysis counts a loop body once: the blocks unrolled
    )
    graphdef, state = nnx.split(Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))
    layout = layout_as_arrays(vision_layout(np.asarray([[1, 8, 8]]), cfg.vision))
    xla = xla_flops(
        lambda s, pixels, lay: nnx.merge(graphdef, s).get_image_features(pixels, lay),
        state,
        jnp.ones((64, cfg.vision.patch_dim)),
        layout,
    )
    ours = vision_flops(cfg, 64)
    assert ours <= xla <= ours * (1 + XLA_TOLERANCE)


def test_measure_matmul_peak_is_a_rate():
    assert measure_matmul_peak("float32", size=128, repeats=2) > 1e6
