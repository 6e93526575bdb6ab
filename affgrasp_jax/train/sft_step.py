"""The jitted supervised (SFT) step of Qwen2.5-VL: cross-entropy of target completions given their prompt.

The SFT cold start teaches the answer's form before GRPO: each prompt (image + chat turn, as
``train.chat_batches`` builds it) is followed by its target text and the end-of-turn token, and
the loss is the token-mean negative log-likelihood of those tokens. It runs through the same
teacher-forced forward as the GRPO update (``grpo_step.teacher_forced_inputs`` /
``completion_logprobs``, with one completion per prompt), so the two stages score a completion
identically, image features, M-RoPE positions and the shared prompt prefix included.

Three parts:

- ``sft_target`` (host): the target text of a sample, ``<think>`` a short templated reasoning
  ``</think><answer>`` the true items as JSON ``</answer>``.
- ``sft_batch`` (host): a ``ChatBatch`` and its target texts become the step's arrays, prompts
  and completions padded to bucket lengths so that a run compiles a handful of programs.
- ``make_sft_step`` (jit): the loss, its gradient and ``optim.guarded_update``.
"""

from __future__ import annotations

import json
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh

from affgrasp_jax.data.cot.facts import colour_before
from affgrasp_jax.data.sample import AffordanceSample
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig
from affgrasp_jax.models.qwen2_5_vl.processing import chat_stop_tokens
from affgrasp_jax.padding import pow2_bucket
from affgrasp_jax.parallel import logical
from affgrasp_jax.train.chat_batches import ChatBatch
from affgrasp_jax.train.grpo_step import completion_logprobs, micro_batch_weights, teacher_forced_inputs
from affgrasp_jax.train.optim import guarded_update

SftStep = Callable[
    [nnx.State, optax.OptState, nnx.State, dict[str, Any]], tuple[nnx.State, optax.OptState, dict[str, jax.Array]]
]

# Below these, lengths are padded up to them: short batches then share one program.
MIN_PROMPT_LENGTH, MIN_COMPLETION_LENGTH = 64, 32


def sft_target(sample: AffordanceSample, items: Sequence[dict[str, Any]]) -> str:
    """The target response of ``sample`` whose true answer is ``items`` (``data.box_points.answer_items``).

    The reasoning names the part, the object and, when the instruction names the object's colour
    (right before its class, not another object's: "the mug left of the blue can"), the colour:
    ``<think>the handle of the red mug</think>``, or ``the whole ball`` for whole-object targets.
    The answer is ``json.dumps(items)``, the schema the rewards parse.
    """
    colour = colour_before(sample.question or "", sample.object_class)
    thing = f"{colour} {sample.object_class}" if colour else sample.object_class
    parts = " and ".join(sample.aff_parts)
    reasoning = f"the whole {thing}" if parts in ("", "whole") else f"the {parts} of the {thing}"
    return f"<think>{reasoning}</think><answer>{json.dumps(list(items))}</answer>"


def _bucket(needed: int, length: int | None, minimum: int, what: str) -> int:
    if length is None:
        return pow2_bucket(needed, minimum)
    if needed > length:
        raise ValueError(f"the longest {what} has {needed} tokens, more than the fixed length {length}")
    return length


def sft_batch(
    model_config: Qwen2_5_VLConfig,
    tokenizer: Any,
    prompts: ChatBatch,
    answers: Sequence[str],
    *,
    prompt_length: int | None = None,
    completion_length: int | None = None,
    micro_batches: int = 1,
) -> dict[str, Any]:
    """The SFT step's batch: ``prompts`` each followed by its target text ``answers[i]`` and ``<|im_end|>``.

    The prompts are left-padded to ``prompt_length`` and the completions (the tokenized answer
    and the end-of-turn token) right-padded to ``completion_length``; ``None`` picks the power of
    two that holds the longest (at least ``MIN_PROMPT_LENGTH`` / ``MIN_COMPLETION_LENGTH``), so
    batches of similar lengths share a program. Every array has a leading ``micro_batches`` axis of
    equal chunks of rows (the step accumulates the gradient over them). Keys: those of
    ``grpo_step.teacher_forced_inputs`` (``completion_mask`` is 1 exactly on each valid row's
    answer tokens and its end-of-turn token) and ``pixel_values`` (each chunk's images) in the
    model's dtype. Placeholder rows (``prompts.valid`` False) keep their place and train nothing.
    """
    rows = len(prompts.valid)
    if len(answers) != rows:
        raise ValueError(f"{len(answers)} answers for {rows} prompts")
    if micro_batches < 1 or rows % micro_batches:
        raise ValueError(f"{rows} rows do not split into {micro_batches} equal micro-batches")
    (end_of_turn, *_), pad = chat_stop_tokens(tokenizer)
    completions = [
        tokenizer(text, add_special_tokens=False)["input_ids"] + [end_of_turn] if ok else []
        for text, ok in zip(answers, prompts.valid)
    ]
    width = _bucket(max(map(len, completions)), completion_length, MIN_COMPLETION_LENGTH, "completion")
    completion_ids = np.full((rows, width), pad, np.int32)
    completion_mask = np.zeros((rows, width), np.int32)
    for i, row in enumerate(completions):
        completion_ids[i, : len(row)], completion_mask[i, : len(row)] = row, 1
    prompt_mask = np.asarray(prompts.attention_mask, np.int32)
    if not prompt_mask[:, -1].all():
        raise ValueError("the prompts must be left-padded: the last prompt position predicts the first answer token")
    span = _bucket(prompt_mask.shape[1], prompt_length, MIN_PROMPT_LENGTH, "prompt")
    extra = span - prompt_mask.shape[1]
    prompt_ids = np.pad(np.asarray(prompts.input_ids, np.int32), ((0, 0), (extra, 0)), constant_values=pad)
    prompt_mask = np.pad(prompt_mask, ((0, 0), (extra, 0)))
    grids = np.asarray(prompts.image_grid_thw, np.int64).reshape(rows, 3)  # one image per prompt
    patches = np.split(np.asarray(prompts.pixel_values), np.cumsum(grids.prod(axis=1))[:-1])
    chunk = rows // micro_batches
    chunks = []
    for start in range(0, rows, chunk):
        part = slice(start, start + chunk)
        chunks.append(
            {
                **teacher_forced_inputs(
                    model_config,
                    prompt_ids[part],
                    prompt_mask[part],
                    completion_ids[part],
                    completion_mask[part],
                    grids[part],
                ),
                "pixel_values": np.concatenate(patches[part]),
            }
        )
    shapes = [jax.tree.map(np.shape, c) for c in chunks]
    if any(s != shapes[0] for s in shapes[1:]):
        raise ValueError("the micro-batches' images have different grids: use one image size per run")
    batch = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *chunks)
    batch["pixel_values"] = batch["pixel_values"].astype(jnp.dtype(model_config.dtype))
    return batch


def sft_loss(
    graphdef: nnx.GraphDef, trainable: nnx.State, frozen: nnx.State, batch: dict[str, Any]
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The token-mean cross-entropy of one micro-batch's completions and the ``token_accuracy`` metric, pure.

    ``batch`` is one chunk of ``sft_batch`` (no leading micro-batch axis). ``token_accuracy`` is
    the fraction of completion tokens given a probability above 1/2: each such token is the
    argmax, so at 1.0 greedy decoding reproduces every target (it is a lower bound of the argmax
    accuracy, equal to it once the model is confident).
    """
    logps, _ = completion_logprobs(graphdef, trainable, frozen, inputs=batch)
    mask = batch["completion_mask"].astype(jnp.float32)
    tokens = jnp.maximum(mask.sum(), 1.0)
    loss = -(logps * mask).sum() / tokens
    accuracy = ((logps > jnp.log(0.5)) * mask).sum() / tokens
    return loss, {"token_accuracy": accuracy}


def make_sft_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation, mesh: Mesh | None = None) -> SftStep:
    """The jitted ``step(trainable, opt_state, frozen, batch) -> (trainable, opt_state, metrics)``.

    ``graphdef``, ``trainable`` and ``frozen`` are ``lora.split_trainable``'s (an SFT from random
    weights trains everything: ``train_extra="^"``); ``batch`` is ``sft_batch``'s. The gradient is
    accumulated over its micro-batches by a ``lax.scan``, each weighted by its share of the batch's
    target tokens, so the loss is the whole batch's token mean whatever the split. ``trainable``
    and ``opt_state`` are donated: use the returned ones. Metrics: ``loss``, ``token_accuracy``
    (``sft_loss``), ``tokens`` (target tokens in the batch), ``grad_norm`` and ``skipped`` (1.0
    when a non-finite loss or gradient left the state unchanged). ``mesh``: the mesh the arrays are
    placed on, whose activation shardings the model pins (``parallel.logical.pin``).
    """

    def step(
        trainable: nnx.State, opt_state: optax.OptState, frozen: nnx.State, batch: dict[str, Any]
    ) -> tuple[nnx.State, optax.OptState, dict[str, jax.Array]]:
        weights, _ = micro_batch_weights(batch["completion_mask"], "dapo")  # the batch's token mean

        def accumulate(grads: nnx.State, xs: tuple[dict[str, Any], jax.Array]) -> tuple[nnx.State, tuple]:
            chunk, weight = xs
            (loss, metrics), g = jax.value_and_grad(
                lambda params: sft_loss(graphdef, params, frozen, chunk), has_aux=True
            )(trainable)
            return jax.tree.map(lambda a, b: a + weight * b, grads, g), (loss, metrics)

        grads, (losses, metrics) = jax.lax.scan(accumulate, jax.tree.map(jnp.zeros_like, trainable), (batch, weights))
        loss = jnp.sum(weights * losses)
        metrics = {name: jnp.sum(weights * value) for name, value in metrics.items()}
        trainable, opt_state, guard = guarded_update(tx, trainable, opt_state, grads, loss)
        return trainable, opt_state, {"loss": loss, **metrics, "tokens": batch["completion_mask"].sum(), **guard}

    return jax.jit(logical.traced_on(mesh, step), donate_argnums=(0, 1))
