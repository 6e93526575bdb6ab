"""The jitted GRPO update of Qwen2.5-VL's LoRA adapters from one group rollout.

Three parts, host to device:

- ``prepare_update_batch`` (host): a ``Rollout``, its advantages and the prompts' images become the
  step's arrays, split into ``micro_batches`` equal chunks of rows stacked on a leading axis. Each
  chunk carries the images of its rows (a prompt's image once per sample of its group) and the
  M-RoPE ``position_ids`` / ``vision_layout`` of its teacher-forced sequences, which need host-side
  index arithmetic: ``prepare_inputs`` for the prompts, text positions continuing them for the
  completions, exactly as the rollout engine decoded them.
- ``completion_logprobs`` (pure): the teacher-forced forward of prompt + completion through
  ``forward``, with the LM head only on the positions that predict completion tokens; the log-probs
  of the sampled tokens and the per-token entropy of ``softmax(logits / temperature)``.
- ``make_update_step`` (jit): policy log-probs with gradient, reference log-probs of the same
  trainable state with its adapters zeroed (``lora.without_adapters``: no second copy of the
  weights), ``rl.grpo.grpo_loss`` against the rollout's log-probs as the old policy (one optimizer
  step per rollout, so no old-policy pass), gradients accumulated over the micro-batches by a
  ``lax.scan``, and ``optim.guarded_update``.

Micro-batches are weighted so that the accumulated gradient is the full batch's: a chunk's
``token_mean`` loss is its own token mean, so it counts with its share of the batch's completion
tokens; a ``seq_mean_token_mean`` chunk counts with its share of the non-empty rows.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable, get_args

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from affgrasp_jax.config import ConfigError
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, continuation_position_ids, forward, prepare_inputs
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout
from affgrasp_jax.rl.grpo import Aggregation, grpo_loss
from affgrasp_jax.train.optim import guarded_update

log = logging.getLogger(__name__)

UpdateStep = Callable[[nnx.State, optax.OptState, nnx.State, dict[str, Any]],
                      tuple[nnx.State, optax.OptState, dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class GrpoStepConfig:
    """The numbers of one GRPO update.

    ``clip_eps`` the PPO ratio clip, ``beta`` the weight of the k3 KL to the reference policy (0:
    no reference pass, no ``kl`` metric), ``entropy_coeff`` the entropy bonus, ``aggregation`` how
    token losses average (``rl.grpo``), ``micro_batches`` how many chunks of rows the gradient is
    accumulated over, ``temperature`` the sampler's (``SamplerConfig.logprob_temperature``): the
    policy is ``softmax(logits / temperature)``, as the rollout's log-probs are.
    """

    clip_eps: float = 0.2
    beta: float = 0.01
    entropy_coeff: float = 0.0
    aggregation: Aggregation = "token_mean"
    micro_batches: int = 1
    temperature: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.clip_eps < 1:
            raise ConfigError(f"clip_eps must be in (0, 1), got {self.clip_eps}")
        if self.beta < 0 or self.entropy_coeff < 0:
            raise ConfigError(f"beta and entropy_coeff must be >= 0, got {self.beta}, {self.entropy_coeff}")
        if self.aggregation not in get_args(Aggregation):
            raise ConfigError(f"aggregation must be one of {get_args(Aggregation)}, got {self.aggregation!r}")
        if self.micro_batches < 1:
            raise ConfigError(f"micro_batches must be >= 1, got {self.micro_batches}")
        if self.temperature <= 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")


def completion_logprobs(
    graphdef: nnx.GraphDef,
    *states: nnx.State,
    input_ids: jax.Array,
    attention_mask: jax.Array,
    position_ids: jax.Array,
    completion_ids: jax.Array,
    completion_mask: jax.Array,
    pixel_values: jax.Array | None = None,
    vision_layout: Any = None,
    temperature: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Log-probs ``[rows, T]`` of ``completion_ids`` under ``softmax(logits / temperature)`` and the entropy ``[rows, T]``.

    A pure, teacher-forced forward over ``(graphdef, *states)``. ``input_ids`` / ``attention_mask``
    ``[rows, S + T - 1]`` are the left-padded prompt followed by the completion without its last
    token (which predicts nothing trained), so the last ``T`` positions are those whose logits
    predict the ``T`` tokens of ``completion_ids``; ``position_ids`` (3, rows, S + T - 1),
    ``pixel_values`` and ``vision_layout`` are as ``prepare_update_batch`` builds them. Both
    outputs are float32 and 0 where ``completion_mask`` is 0.
    """
    n = completion_ids.shape[1]
    logits = forward(graphdef, *states, input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids,
                     pixel_values=pixel_values, vision_layout=vision_layout, logits_to_keep=n).logits
    logp_all = jax.nn.log_softmax(logits.astype(jnp.float32) / temperature, axis=-1)
    logps = jnp.take_along_axis(logp_all, completion_ids[..., None].astype(jnp.int32), axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)
    valid = completion_mask.astype(bool)
    return jnp.where(valid, logps, 0.0), jnp.where(valid, entropy, 0.0)


def _row_images(prompt_ids: np.ndarray, prompt_mask: np.ndarray, grids: np.ndarray, config: Qwen2_5_VLConfig) -> list[list[int]]:
    """Indices of the images of each prompt row: images follow the image-pad tokens row by row."""
    merge = config.vision.spatial_merge_size
    tokens_per_image = grids.prod(axis=1) // (merge * merge)
    first_token = np.cumsum(tokens_per_image) - tokens_per_image
    row_ends = np.cumsum(((prompt_ids == config.image_token_id) & prompt_mask.astype(bool)).sum(axis=1))
    owner = np.searchsorted(row_ends, first_token, side="right")
    return [np.flatnonzero(owner == row).tolist() for row in range(len(prompt_ids))]


def teacher_forced_inputs(
    model_config: Qwen2_5_VLConfig, prompt_ids: Any, prompt_mask: Any, completion_ids: Any, completion_mask: Any,
    image_grid_thw: Any = None,
) -> dict[str, np.ndarray]:
    """Host-side inputs of ``completion_logprobs`` for rollout rows whose images have ``image_grid_thw``.

    The prompt's M-RoPE ids and vision layout come from ``prepare_inputs``; the completion's are
    text positions continuing the prompt, as the rollout decoded them. A sampled image-pad token
    would be given image features by the forward (and shift those of the rows after it), so it
    enters as token 0, and the tokens after it, whose context then differs from the rollout's,
    leave ``completion_mask``.
    """
    prompt_ids, prompt_mask = np.asarray(prompt_ids), np.asarray(prompt_mask)
    completion_ids, completion_mask = np.asarray(completion_ids), np.asarray(completion_mask)
    fed = completion_ids[:, :-1]
    is_image = fed == model_config.image_token_id
    sampled_image = is_image & completion_mask[:, :-1].astype(bool)
    if sampled_image.any():
        log.warning("%d completion(s) hold a sampled image-pad token: trained up to it", int(sampled_image.any(1).sum()))
    after_image = np.pad(np.cumsum(sampled_image, axis=1) > 0, ((0, 0), (1, 0)))
    prepared = prepare_inputs(model_config, prompt_ids, prompt_mask, image_grid_thw)
    completion_positions = continuation_position_ids(prompt_mask.sum(1), np.asarray(prepared["rope_deltas"]), fed.shape[1])
    return {
        "input_ids": np.concatenate([prompt_ids, np.where(is_image, 0, fed)], axis=1).astype(np.int32),
        "attention_mask": np.concatenate([prompt_mask, completion_mask[:, :-1]], axis=1).astype(np.int32),
        "position_ids": np.concatenate([np.asarray(prepared["position_ids"]), completion_positions], axis=2).astype(np.int32),
        "vision_layout": prepared["vision_layout"],
        "completion_ids": completion_ids.astype(np.int32),
        "completion_mask": (completion_mask.astype(bool) & ~after_image).astype(np.int32),
    }


def prepare_update_batch(
    model_config: Qwen2_5_VLConfig,
    rollout: Rollout,
    advantages: Any,
    pixel_values: Any = None,
    image_grid_thw: Any = None,
    *,
    group_size: int,
    micro_batches: int = 1,
) -> dict[str, Any]:
    """The update step's batch: every array with a leading ``micro_batches`` axis of equal chunks of rows.

    ``rollout`` holds B*G rows; ``advantages`` ``[B*G]``; ``pixel_values`` / ``image_grid_thw`` are
    the B prompts' images as given to ``RolloutEngine.generate``. Keys: those of
    ``teacher_forced_inputs`` (``input_ids``, ``attention_mask``, ``position_ids``, ``vision_layout``,
    ``completion_ids``, ``completion_mask``), ``pixel_values`` (the images of the chunk's rows, a
    prompt's image once per sample; ``None`` without images), ``old_logps`` (the rollout's) and
    ``advantages``. Chunks
    must have equal shapes to share one compiled step: the rows must divide evenly and the chunks'
    images must have the same grids (a fixed image resolution per run).
    """
    rows = len(rollout.prompt_ids)
    if group_size < 1 or rows % group_size:
        raise ValueError(f"{rows} rollout rows do not split into groups of {group_size}")
    if micro_batches < 1 or rows % micro_batches:
        raise ValueError(f"{rows} rollout rows do not split into {micro_batches} equal micro-batches")
    advantages = np.asarray(advantages, np.float32)
    if advantages.shape != (rows,):
        raise ValueError(f"advantages have shape {advantages.shape}, the rollout needs ({rows},)")
    if (pixel_values is None) != (image_grid_thw is None):
        raise ValueError("pass pixel_values and image_grid_thw together")
    row_images: list[list[int]] = [[] for _ in range(rows)]
    if pixel_values is not None:
        grids = np.asarray(image_grid_thw, np.int64).reshape(-1, 3)
        patches = np.split(np.asarray(pixel_values), np.cumsum(grids.prod(axis=1))[:-1])
        prompt_images = _row_images(np.asarray(rollout.prompt_ids)[::group_size], np.asarray(rollout.prompt_mask)[::group_size],
                                    grids, model_config)
        row_images = [prompt_images[row // group_size] for row in range(rows)]
    arrays = [np.asarray(x) for x in (rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask)]
    chunk = rows // micro_batches
    chunks = []
    for start in range(0, rows, chunk):
        part = slice(start, start + chunk)
        images = [i for row in row_images[part] for i in row]
        chunks.append({
            **teacher_forced_inputs(model_config, *(x[part] for x in arrays), grids[images] if images else None),
            "pixel_values": np.concatenate([patches[i] for i in images]) if images else None,
            "old_logps": np.asarray(rollout.logprobs)[part], "advantages": advantages[part],
        })
    shapes = [jax.tree.map(np.shape, c) for c in chunks]
    if any(s != shapes[0] for s in shapes[1:]):
        raise ValueError(f"the {micro_batches} micro-batches have inputs of different shapes (their images' grids differ): "
                         f"{[None if c['pixel_values'] is None else c['pixel_values'].shape for c in chunks]}")
    batch = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *chunks)
    if batch["pixel_values"] is not None:
        batch["pixel_values"] = batch["pixel_values"].astype(jnp.dtype(model_config.dtype))
    return batch


def micro_batch_weights(completion_mask: jax.Array, aggregation: Aggregation) -> tuple[jax.Array, jax.Array]:
    """``(loss weights, token weights)`` ``[micro_batches]`` of a stacked ``completion_mask``; each sums to 1.

    The loss weights make the weighted sum of the chunks' losses equal the full batch's loss under
    ``aggregation``; the token weights do the same for token-mean metrics.
    """
    lengths = completion_mask.astype(jnp.float32).sum(axis=-1)  # [micro_batches, rows]
    tokens = lengths.sum(axis=-1)
    token_weights = tokens / jnp.maximum(tokens.sum(), 1.0)
    if aggregation == "token_mean":
        return token_weights, token_weights
    rows = (lengths > 0).sum(axis=-1).astype(jnp.float32)
    return rows / jnp.maximum(rows.sum(), 1.0), token_weights


def make_update_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation, cfg: GrpoStepConfig) -> UpdateStep:
    """The jitted ``step(trainable, opt_state, frozen, batch) -> (trainable, opt_state, metrics)``.

    ``graphdef``, ``trainable`` and ``frozen`` are ``lora.split_trainable``'s; ``batch`` is
    ``prepare_update_batch``'s with ``cfg.micro_batches`` chunks. ``trainable`` and ``opt_state``
    are donated: use the returned ones. Metrics: ``loss``, ``clip_fraction``, ``ratio_mean``,
    ``entropy``, ``kl`` (when ``cfg.beta`` > 0), ``grad_norm`` and ``skipped`` (1.0 when a
    non-finite loss or gradient left the state unchanged).
    """

    def logprobs(states: tuple[nnx.State, ...], mb: dict[str, Any]) -> tuple[jax.Array, jax.Array]:
        return completion_logprobs(
            graphdef, *states, input_ids=mb["input_ids"], attention_mask=mb["attention_mask"], position_ids=mb["position_ids"],
            completion_ids=mb["completion_ids"], completion_mask=mb["completion_mask"], pixel_values=mb["pixel_values"],
            vision_layout=mb["vision_layout"], temperature=cfg.temperature)

    def step(trainable: nnx.State, opt_state: optax.OptState, frozen: nnx.State,
             batch: dict[str, Any]) -> tuple[nnx.State, optax.OptState, dict[str, jax.Array]]:
        if batch["completion_ids"].shape[0] != cfg.micro_batches:
            raise ValueError(f"the batch holds {batch['completion_ids'].shape[0]} micro-batches, the step is "
                             f"configured for {cfg.micro_batches} (prepare_update_batch(micro_batches=...))")
        loss_weights, token_weights = micro_batch_weights(batch["completion_mask"], cfg.aggregation)

        def accumulate(grads: nnx.State, xs: tuple[dict[str, Any], jax.Array]) -> tuple[nnx.State, tuple[jax.Array, dict]]:
            mb, weight = xs
            ref_logps = None
            if cfg.beta:
                ref_logps = jax.lax.stop_gradient(logprobs((lora.without_adapters(trainable), frozen), mb)[0])

            def loss_fn(params: nnx.State) -> tuple[jax.Array, dict[str, jax.Array]]:
                logps, entropy = logprobs((params, frozen), mb)
                loss, metrics = grpo_loss(logps, mb["old_logps"], ref_logps, mb["advantages"], mb["completion_mask"],
                                          clip_eps=cfg.clip_eps, beta=cfg.beta, aggregation=cfg.aggregation,
                                          entropy=entropy, entropy_coeff=cfg.entropy_coeff)
                return weight * loss, metrics

            (loss, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
            return jax.tree.map(jnp.add, grads, g), (loss, metrics)

        zeros = jax.tree.map(jnp.zeros_like, trainable)
        grads, (losses, metrics) = jax.lax.scan(accumulate, zeros, (batch, loss_weights))
        loss = losses.sum()
        metrics = {name: jnp.sum(token_weights * value) for name, value in metrics.items()}
        trainable, opt_state, guard = guarded_update(tx, trainable, opt_state, grads, loss)
        return trainable, opt_state, {"loss": loss, **metrics, **guard}

    return jax.jit(step, donate_argnums=(0, 1))
