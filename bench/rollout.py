"""Group rollout of Qwen2.5-VL ``bench-small``: our jitted engine vs transformers' ``generate`` on the same weights.

4 prompts, each one 224 x 224 image (64 image tokens) and 96 text tokens; G = 8 samples per prompt;
exactly 128 new tokens per sample (no stop tokens) at temperature 1 without truncation; float32 and
bfloat16. Reports generated tokens per second, the prefill / decode split, and per decode step the
memory-bound floor (bytes of weights + KV cache read per step / this machine's measured memory
bandwidth), the compute-bound floor (matmul FLOPs per step / this machine's measured rate for a
matmul of the LM head's shape) and the matmul-loop floor (a jitted loop of just the step's matmuls
with the model's weights: no attention, sampling or cache) next to the measured step time, and the
ratios our engine would reach with every decode step at those floors. transformers runs ``REF_NEW_TOKENS``
new tokens (lower it to fit a slow machine's time budget; its tokens/s is then over that many). The
LAST line printed is one JSON object with the figures.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time

# A decode step is many small operations: on a CPU they run about 10 % faster without Eigen's
# intra-op threading (the matmuls keep their own thread pool). An XLA_FLAGS already set is kept.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers
from benchlib import device_figures, qwen_image_prompts, torch_device, torch_qwen_inputs, torch_sync
from flax import nnx

from affgrasp_jax.config import preset
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, to_hf_config
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig

PROMPTS, TEXT_TOKENS, IMAGE_SIDE, GROUP, NEW_TOKENS = 4, 96, 224, 8, 128
REF_NEW_TOKENS = 128
REPEATS = 3
REF_REPEATS = 2


def best_seconds(fn, repeats: int = 5) -> float:
    """The shortest of ``repeats`` timed calls of ``fn`` (which waits for its result), after one untimed call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def memory_bandwidth() -> float:
    """Bytes per second (read + write) of a 256 MiB copy in the memory ours decodes from, best of several.

    On the CPU a numpy copy (XLA:CPU's elementwise loops reach about a third of the bandwidth);
    on an accelerator a jitted pass over an array in its memory.
    """
    if jax.devices()[0].platform == "cpu":
        src = np.ones(64 << 20, np.float32)
        dst = np.empty_like(src)

        def copy():
            return np.copyto(dst, src)
    else:
        src = jnp.ones(64 << 20, jnp.float32)
        run = jax.jit(lambda a: a + 1.0)

        def copy():
            return run(src).block_until_ready()

    return 2 * src.nbytes / best_seconds(copy)


def matmul_rate(rows: int, dim: int, vocab: int, dtype: str) -> float:
    """FLOP/s of a jitted (rows, dim) x (vocab, dim)^T matmul, the LM head of one decode step, best of several."""
    x, w = jnp.ones((rows, dim), dtype), jnp.ones((vocab, dim), dtype)
    run = jax.jit(lambda a, b: jnp.einsum("rd,vd->rv", a, b, preferred_element_type=jnp.float32))
    return 2 * rows * dim * vocab / best_seconds(lambda: run(x, w).block_until_ready(), 10)


def matmul_loop_step(state: nnx.State, cfg: Qwen2_5_VLConfig, rows: int, dtype: str, steps: int = 16) -> float:
    """Seconds per step of a jitted loop of one decode step's matmuls alone, best of several.

    Every decoder projection and the LM head run on (rows, hidden) activations with the model's
    weights, layouts, dtype and float32 accumulation, chained as in the decoder (with a cheap
    normalisation so the values stay finite). Attention, sampling and the cache are left out: a
    decode step cannot be faster than this on this machine's matmuls.
    """
    flat = {path: var.get_value() for path, var in nnx.to_flat_state(state)}
    names = (
        ("self_attn", "q_proj"),
        ("self_attn", "k_proj"),
        ("self_attn", "v_proj"),
        ("self_attn", "o_proj"),
        ("mlp", "gate_proj"),
        ("mlp", "up_proj"),
        ("mlp", "down_proj"),
    )
    # the decoder's kernels are stacked (layers, in, out): one layer's is a row of each
    layers = [
        {proj: flat[("model", "layers", part, proj, "kernel")][i] for part, proj in names}
        for i in range(cfg.text.num_hidden_layers)
    ]
    head = flat[("lm_head", "weight")] if not cfg.tie_word_embeddings else flat[("model", "embed_tokens", "weight")]

    def dot(x, w):
        return jnp.dot(x, w, preferred_element_type=jnp.float32).astype(x.dtype)

    def norm(x):
        return x * jax.lax.rsqrt(jnp.mean(jnp.square(x.astype(jnp.float32)), -1, keepdims=True) + 1e-6).astype(x.dtype)

    def step(_, x):
        for p in layers:
            h = norm(x)
            q, k, v = dot(h, p["q_proj"]), dot(h, p["k_proj"]), dot(h, p["v_proj"])
            x = x + dot(q, p["o_proj"]) + (1e-6 * (k.mean() + v.mean())).astype(x.dtype)
            h = norm(x)
            x = x + dot(jax.nn.silu(dot(h, p["gate_proj"])) * dot(h, p["up_proj"]), p["down_proj"])
        logits = jnp.einsum("rd,vd->rv", norm(x), head, preferred_element_type=jnp.float32)
        return x + (1e-6 * logits.max(-1, keepdims=True)).astype(x.dtype)

    run = jax.jit(lambda x, layers, head: jax.lax.fori_loop(0, steps, step, x))
    x = jnp.ones((rows, cfg.text.hidden_size), dtype)
    return best_seconds(lambda: run(x, layers, head).block_until_ready()) / steps


def decode_bytes_per_step(
    state: nnx.State, cfg: Qwen2_5_VLConfig, prompt_slots: int, own_slots: int
) -> tuple[int, int]:
    """(weights, KV cache) bytes read by one decode step: the text decoder and LM head; the shared
    prompt cache (``prompt_slots`` = prompts x prompt length) and the rows' own slots (rows x new tokens)."""
    weights = 0
    for path, var in nnx.to_flat_state(state):
        if path[0] == "visual" or path[:2] == ("model", "embed_tokens") and not cfg.tie_word_embeddings:
            continue  # the vision tower is not run, and one embedding row per token is negligible
        weights += var.get_value().nbytes
    t = cfg.text
    per_slot = 2 * t.num_hidden_layers * t.num_key_value_heads * t.head_dim * np.dtype(cfg.dtype).itemsize
    cache = per_slot * (prompt_slots + own_slots)
    return weights, cache


def time_ours(folder: str, dtype: str, inputs: dict[str, np.ndarray]) -> dict[str, float]:
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, dtype=dtype)
    graphdef, state = nnx.split(model)
    sampler = dataclasses.replace(
        preset(SamplerConfig, "grpo"),
        max_new_tokens=NEW_TOKENS,
        stop_token_ids=(),
        pad_token_id=0,
        prompt_buckets=(192,),
    )
    engine = RolloutEngine(graphdef, model.config, sampler)
    prepared = engine.prepare(inputs["input_ids"], None, inputs["image_grid_thw"])
    pixels = jnp.asarray(inputs["pixel_values"], model.config.dtype)
    rows = PROMPTS * GROUP

    def once(seed: int) -> tuple[float, float]:
        start = time.perf_counter()
        logits, cache = jax.block_until_ready(engine.run_prefill((state,), prepared, pixels))
        middle = time.perf_counter()
        out = jax.block_until_ready(
            engine.run_decode((state,), prepared, logits, cache, engine.row_keys(jax.random.key(seed), PROMPTS))
        )
        assert int(out["completion_mask"].sum()) == rows * NEW_TOKENS
        return middle - start, time.perf_counter() - middle

    once(0)  # compilation
    runs = [once(seed) for seed in range(1, REPEATS + 1)]
    prefill, decode = statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)
    weights, cache = decode_bytes_per_step(
        state, model.config, PROMPTS * prepared["input_ids"].shape[1], rows * NEW_TOKENS
    )
    # every decode-step matmul weight is read once per row: 2 FLOPs per weight and row
    flops = 2 * rows * weights // np.dtype(dtype).itemsize
    rate = matmul_rate(rows, model.config.text.hidden_size, model.config.text.vocab_size, dtype)
    return {
        "prefill_s": prefill,
        "decode_s": decode,
        "step_s": decode / (NEW_TOKENS - 1),
        "weights_bytes": weights,
        "cache_bytes": cache,
        "compute_floor_s": flops / rate,
        "gflop_s": rate / 1e9,
        "matmul_loop_s": matmul_loop_step(state, model.config, rows, dtype),
        "tok_s": rows * NEW_TOKENS / (prefill + decode),
        "compilations": engine.num_compilations,
    }


def time_reference(model, dtype, inputs: dict[str, np.ndarray], new_tokens: int, device: str) -> float:
    """Generated tokens per second of transformers' sampling ``generate``: one warm-up, then the best of
    ``REF_REPEATS`` timed runs (its time swings by about 10 % from run to run on a small machine)."""
    model = model.to(device=device, dtype=dtype)
    args = torch_qwen_inputs(inputs, dtype, model.config.image_token_id, device)

    def call(tokens: int) -> float:
        torch.manual_seed(0)
        start = time.perf_counter()
        with torch.no_grad():
            out = model.generate(
                **args,
                do_sample=True,
                temperature=1.0,
                top_k=0,
                top_p=1.0,
                num_return_sequences=GROUP,
                min_new_tokens=tokens,
                max_new_tokens=tokens,
                pad_token_id=0,
            )
        torch_sync(device)
        assert out.shape == (PROMPTS * GROUP, inputs["input_ids"].shape[1] + tokens)
        return time.perf_counter() - start

    call(2)  # warm-up
    return PROMPTS * GROUP * new_tokens / min(call(new_tokens) for _ in range(REF_REPEATS))


def main() -> None:
    cfg = preset(Qwen2_5_VLConfig, "bench-small")
    torch.manual_seed(0)
    reference = transformers.Qwen2_5_VLForConditionalGeneration(
        transformers.Qwen2_5_VLConfig(**to_hf_config(cfg))
    ).eval()
    inputs = qwen_image_prompts(cfg, PROMPTS, TEXT_TOKENS, IMAGE_SIDE)
    bandwidth = memory_bandwidth()
    print(f"memory bandwidth (numpy copy): {bandwidth / 1e9:.1f} GB/s", file=sys.stderr)
    device = torch_device()
    figures: dict[str, object] = {
        "bench": "rollout",
        "bandwidth_gb_s": round(bandwidth / 1e9, 2),
        **device_figures(device),
    }
    with tempfile.TemporaryDirectory() as folder:
        reference.save_pretrained(folder)
        for name, ours_dtype, torch_dtype in (("f32", "float32", torch.float32), ("bf16", "bfloat16", torch.bfloat16)):
            ours = time_ours(folder, ours_dtype, inputs)
            ref_tok_s = time_reference(reference, torch_dtype, inputs, REF_NEW_TOKENS, device)
            floor = (ours["weights_bytes"] + ours["cache_bytes"]) / bandwidth

            # the ratios with our prefill, then every step at the compute floor / at the matmul loop's time
            def at_step(seconds):
                return PROMPTS * GROUP * NEW_TOKENS / (ours["prefill_s"] + (NEW_TOKENS - 1) * seconds)

            best_tok_s, loop_tok_s = at_step(ours["compute_floor_s"]), at_step(ours["matmul_loop_s"])
            print(
                f"{name}: ours {ours['tok_s']:.0f} tok/s (prefill {ours['prefill_s'] * 1e3:.0f} ms,"
                f" decode {ours['decode_s']:.2f} s,"
                f" step {ours['step_s'] * 1e3:.1f} ms vs memory floor {floor * 1e3:.1f} ms for"
                f" {ours['weights_bytes'] / 1e6:.0f} MB weights + {ours['cache_bytes'] / 1e6:.0f} MB KV cache,"
                f" compute floor {ours['compute_floor_s'] * 1e3:.1f} ms at {ours['gflop_s']:.0f} GFLOP/s,"
                f" matmul loop {ours['matmul_loop_s'] * 1e3:.1f} ms),"
                f" transformers {ref_tok_s:.0f} tok/s over {REF_NEW_TOKENS} new tokens,"
                f" ratio {ours['tok_s'] / ref_tok_s:.2f}"
                f" (at the compute floor: {best_tok_s / ref_tok_s:.2f},"
                f" at the matmul loop: {loop_tok_s / ref_tok_s:.2f})",
                file=sys.stderr,
            )
            figures.update(
                {
                    f"ours_{name}_tok_s": round(ours["tok_s"], 1),
                    f"ref_{name}_tok_s": round(ref_tok_s, 1),
                    f"ratio_{name}": round(ours["tok_s"] / ref_tok_s, 2),
                    f"ratio_at_compute_floor_{name}": round(best_tok_s / ref_tok_s, 2),
                    f"ratio_at_matmul_loop_{name}": round(loop_tok_s / ref_tok_s, 2),
                    f"matmul_loop_{name}_ms": round(ours["matmul_loop_s"] * 1e3, 2),
                    f"ref_{name}_new_tokens": REF_NEW_TOKENS,
                    f"prefill_{name}_s": round(ours["prefill_s"], 4),
                    f"decode_{name}_s": round(ours["decode_s"], 4),
                    f"step_{name}_ms": round(ours["step_s"] * 1e3, 2),
                    f"floor_{name}_ms": round(floor * 1e3, 2),
                    f"compute_floor_{name}_ms": round(ours["compute_floor_s"] * 1e3, 2),
                    f"matmul_{name}_gflop_s": round(ours["gflop_s"], 1),
                    f"weights_{name}_mb": round(ours["weights_bytes"] / 1e6, 1),
                    f"kv_cache_{name}_mb": round(ours["cache_bytes"] / 1e6, 1),
                    f"compilations_{name}": ours["compilations"],
                }
            )
    figures.update(
        rows=PROMPTS * GROUP,
        new_tokens=NEW_TOKENS,
        torch_threads=torch.get_num_threads(),
        jax=jax.__version__,
        torch=torch.__version__,
        transformers=transformers.__version__,
        xla_flags=os.environ["XLA_FLAGS"],
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
