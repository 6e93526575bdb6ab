"""The rollout's decode with the stacked layers scanned against unrolled (``scan_layers``), in one process.

Unrolled, the decode splits the stacked weights and KV cache into per-layer arrays once before its
token loop (``models.stacked.unstack``); scanned, each token's loop reads every layer's row of the
stacked arrays, which XLA:CPU copies. The workload is bound by reading weights: ``bench-small``
widened to ``--width`` (heads of 64, a quarter as many KV heads, an MLP of 3x the width), random
weights, float32, ``--prompts`` x ``--group`` rows of one 224 x 224 image and 96 text tokens, 128
new tokens. Both engines are built first, then timed alternately ``REPEATS`` times after one
compiling call each; the LAST line printed is one JSON object with the medians and their ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
from benchlib import cpu_model, qwen_image_prompts
from flax import nnx

from affgrasp_jax.config import preset
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig

NEW_TOKENS, TEXT_TOKENS, IMAGE_SIDE, REPEATS = 128, 96, 224, 5


def widened(width: int) -> Qwen2_5_VLConfig:
    """``bench-small`` with the text decoder ``width`` wide."""
    cfg = preset(Qwen2_5_VLConfig, "bench-small")
    text = dataclasses.replace(
        cfg.text,
        hidden_size=width,
        intermediate_size=3 * width,
        num_attention_heads=width // 64,
        num_key_value_heads=width // 256,
    )
    return dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, out_hidden_size=width), text=text)


def decoder(cfg: Qwen2_5_VLConfig, inputs: dict, prompts: int, group: int):
    """A function running one decode of the prompts' rows (after their prefill), waiting for it."""
    graphdef, state = nnx.split(Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))
    sampler = dataclasses.replace(
        preset(SamplerConfig, "grpo"),
        group_size=group,
        max_new_tokens=NEW_TOKENS,
        stop_token_ids=(),
        pad_token_id=0,
        prompt_buckets=(192,),
    )
    engine = RolloutEngine(graphdef, cfg, sampler)
    prepared = engine.prepare(inputs["input_ids"], None, inputs["image_grid_thw"])
    logits, cache = engine.run_prefill((state,), prepared, jnp.asarray(inputs["pixel_values"], cfg.dtype))

    def run(seed: int) -> float:
        start = time.perf_counter()
        keys = engine.row_keys(jax.random.key(seed), prompts)
        jax.block_until_ready(engine.run_decode((state,), prepared, logits, cache, keys))
        return time.perf_counter() - start

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--prompts", type=int, default=1)
    parser.add_argument("--group", type=int, default=8)
    args = parser.parse_args()
    base = widened(args.width)
    inputs = qwen_image_prompts(base, args.prompts, TEXT_TOKENS, IMAGE_SIDE)
    runs = {}
    for name, scan in (("scanned", True), ("unrolled", False)):
        runs[name] = decoder(dataclasses.replace(base, scan_layers=scan), inputs, args.prompts, args.group)
        runs[name](0)  # compilation
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for seed in range(1, REPEATS + 1):
        for name, run in runs.items():
            seconds[name].append(run(seed))
    medians = {name: statistics.median(values) for name, values in seconds.items()}
    print(
        json.dumps(
            {
                "bench": "decode_layers",
                "rows": args.prompts * args.group,
                "width": args.width,
                "new_tokens": NEW_TOKENS,
                **{f"{name}_s": round(value, 3) for name, value in medians.items()},
                **{f"{name}_all_s": [round(v, 3) for v in values] for name, values in seconds.items()},
                "ratio": round(medians["scanned"] / medians["unrolled"], 2),
                "cpu": cpu_model(),
                "jax": jax.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
