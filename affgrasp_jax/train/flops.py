"""Matmul FLOPs of Qwen2.5-VL's forward passes and of one GRPO iteration, counted from its config.

The counts are arithmetic on a ``Qwen2_5_VLConfig``, for MFU figures (achieved FLOP/s over a peak
rate) on any backend. Conventions:

- Only matrix products count, at 2 FLOPs per multiply-add: the projections, the attention's score
  and probability-value products, the vision patch embedding and merger, the LM head. Norms,
  activations, softmax, rotary embeddings, residual adds, gathers and sampling are left out (on
  these models they are a few percent of the total).
- Attention counts the keys a query attends to (its window or frame in the vision tower; the
  causal context in the decoder), not the masked or padded blocks a kernel may also compute.
- A backward pass costs 2x its forward (gradients with respect to activations and to weights),
  the convention of MFU figures, although frozen weights need no weight gradient: an update of
  LoRA adapters executes about two thirds of what this counts.
- The vision tower holds no adapters: in an update it runs forward only, once per image, and its
  features serve both the policy and the reference pass.
- The reference pass is the base model: the adapters' products are not counted there.
"""

from __future__ import annotations

import math
import re
import time

import jax
import jax.numpy as jnp

from affgrasp_jax.models.qwen2_5_vl import TEXT_LORA_TARGET, Qwen2_5_VLConfig


def _windows(cells: int, window: int) -> list[int]:
    """Lengths of the tiles of ``cells`` merged tokens cut into windows of ``window`` (the last one partial)."""
    return [window] * (cells // window) + ([cells % window] if cells % window else [])


def vision_flops(config: Qwen2_5_VLConfig, patches: int, grid: tuple[int, int, int] | None = None) -> float:
    """Matmul FLOPs of the vision tower's forward over one image of ``patches`` patches (before the merge).

    The window blocks attend within windows of ``window_size`` pixels, the full blocks within the
    whole frame. ``grid`` is the image's ``(t, h, w)`` in patches (``image_grid_thw``); by default
    the image is one square frame.
    """
    v = config.vision
    if grid is None:
        side = math.isqrt(patches)
        if side * side != patches:
            raise ValueError(f"{patches} patches are not a square image: pass grid=(t, h, w)")
        grid = (1, side, side)
    t, h, w = grid
    if t * h * w != patches:
        raise ValueError(f"grid {grid} holds {t * h * w} patches, not {patches}")
    merge, width = v.spatial_merge_size, v.hidden_size
    unit = merge * merge
    window = v.window_size // v.patch_size // merge  # window side in merged tokens
    window_squares = t * sum(
        (a * b * unit) ** 2 for a in _windows(h // merge, window) for b in _windows(w // merge, window)
    )
    frame_squares = t * (h * w) ** 2
    full = len(set(v.fullatt_block_indexes))
    embed = 2 * patches * v.patch_dim * width
    # qkv, output projection and the gated MLP (gate, up, down) of every block
    blocks = v.depth * 2 * patches * (3 * width * width + width * width + 3 * width * v.intermediate_size)
    # scores and probability-value products over all heads: 2 x 2 x keys x (heads x head_dim) per query
    attention = 4 * width * ((v.depth - full) * window_squares + full * frame_squares)
    merged = patches // unit
    merger = 2 * merged * (width * unit) * (width * unit + v.out_hidden_size)
    return float(embed + blocks + attention + merger)


def _projections(config: Qwen2_5_VLConfig) -> dict[str, tuple[int, int]]:
    """(in, out) features of each projection of one decoder layer, by its name in the module tree."""
    t = config.text
    q, kv = t.num_attention_heads * t.head_dim, t.num_key_value_heads * t.head_dim
    hidden, inner = t.hidden_size, t.intermediate_size
    return {
        "self_attn/q_proj": (hidden, q),
        "self_attn/k_proj": (hidden, kv),
        "self_attn/v_proj": (hidden, kv),
        "self_attn/o_proj": (q, hidden),
        "mlp/gate_proj": (hidden, inner),
        "mlp/up_proj": (hidden, inner),
        "mlp/down_proj": (inner, hidden),
    }


def text_forward_flops(
    config: Qwen2_5_VLConfig, rows: int, new_tokens: float, context_tokens: float, lm_head_tokens: float
) -> float:
    """Matmul FLOPs of the text decoder's forward over ``rows`` sequences.

    Each row computes ``new_tokens`` positions, which attend on average to ``context_tokens`` keys
    (cached or in the same pass, themselves included), and the LM head runs on ``lm_head_tokens``
    positions of each row. Means may be fractional: a causal pass over S tokens attends to
    (S + 1) / 2 keys on average.
    """
    t = config.text
    projections = sum(2 * fan_in * fan_out for fan_in, fan_out in _projections(config).values())
    attention = 4 * t.num_attention_heads * t.head_dim * context_tokens
    head = 2 * t.hidden_size * t.vocab_size
    return float(rows * (t.num_hidden_layers * new_tokens * (projections + attention) + lm_head_tokens * head))


def lora_flops(config: Qwen2_5_VLConfig, rank: int, target_regex: str, tokens: float) -> float:
    """Matmul FLOPs of the LoRA products ``(x A) B`` over ``tokens`` positions, forward only.

    Counts the text-decoder projections whose path ``target_regex`` finds as ``lora.apply_lora``
    matches the stacked layers: the stacked path (``model/layers/self_attn/q_proj``) or the
    per-layer one (``model/layers/3/self_attn/q_proj``), with adapters of ``rank``.
    """
    regex = re.compile(target_regex)
    per_token = sum(
        2 * rank * (fan_in + fan_out)
        for layer in range(config.text.num_hidden_layers)
        for name, (fan_in, fan_out) in _projections(config).items()
        if regex.search(f"model/layers/{name}") or regex.search(f"model/layers/{layer}/{name}")
    )
    return float(per_token * tokens)


def grpo_iteration_flops(
    config: Qwen2_5_VLConfig,
    *,
    prompts: int,
    group: int,
    prompt_tokens: int,
    image_patches: int,
    completion_tokens: float,
    lora_rank: int = 0,
    lora_target: str = TEXT_LORA_TARGET,
    reference: bool = True,
    shared_prefix: bool = True,
    vision_trains: bool = False,
) -> dict[str, float]:
    """Matmul FLOPs of one GRPO iteration: ``rollout``, ``update`` and their ``total``.

    ``prompts`` prompts of ``prompt_tokens`` tokens (image tokens included), each with one image
    of ``image_patches`` patches (0: no image), draw ``group`` completions of ``completion_tokens``
    tokens on average (exact when all have that length).

    - ``rollout``: the vision tower once per image, the prefill of each prompt once (LM head on its
      last position), then the decoding of prompts x group rows: every sampled token but the last
      is fed back, attending to the prompt and the row's tokens so far, with the LM head on it.
    - ``update``: the vision tower once per image, forward only (with ``vision_trains``, some of
      its weights training, forward and backward for the policy and once more for the reference
      when ``reference``); the teacher-forced policy pass
      3x (forward and backward), whose prompt prefix runs once per group with ``shared_prefix``
      (its last position predicts the first token of all its samples) and once per row without;
      the LM head only on the positions that predict completion tokens; plus one forward of the
      same pass without adapters when ``reference``. One optimizer step per rollout, so no
      old-policy pass.

    With ``lora_rank`` > 0 the adapters of the projections matched by ``lora_target`` add their
    products wherever the policy runs (see the module docstring for the conventions).
    """
    rows, length, n = prompts * group, prompt_tokens, completion_tokens
    vision = prompts * vision_flops(config, image_patches) if image_patches else 0.0
    prefill = text_forward_flops(config, prompts, length, (length + 1) / 2, 1)
    # token j (1 <= j < n) is fed at a step attending to the prompt and the row's first j tokens
    decode = text_forward_flops(config, rows, n - 1, length + n / 2, n - 1)

    def lora(tokens):
        return lora_flops(config, lora_rank, lora_target, tokens)

    rollout = vision + prefill + decode + lora(prompts * length + rows * (n - 1))
    if shared_prefix:
        teacher = prefill + decode
        policy_tokens = prompts * length + rows * (n - 1)
    else:
        # the prompt's last position and every fed completion token predict a completion token
        teacher = text_forward_flops(config, rows, length + n - 1, (length + n) / 2, n)
        policy_tokens = rows * (length + n - 1)
    vision_passes = (3 + reference) if vision_trains else 1
    update = vision_passes * vision + 3 * (teacher + lora(policy_tokens)) + (teacher if reference else 0.0)
    return {"rollout": rollout, "update": update, "total": rollout + update}


def measure_matmul_peak(dtype: str = "float32", size: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of a jitted ``size``-cube matmul in ``dtype``, the best of ``repeats`` warm calls.

    The product accumulates in float32, as the models' products do (``precision.f32_accumulating_dot``),
    so a bfloat16 figure is the rate of the path the model runs on.
    """
    a, b = jax.random.normal(jax.random.key(0), (2, size, size), jnp.float32).astype(dtype)
    run = jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
    run(a, b).block_until_ready()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run(a, b).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best
