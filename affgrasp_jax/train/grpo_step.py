"""The jitted GRPO update of Qwen2.5-VL's LoRA adapters from one group rollout.

The update shares work the way the rollout does: a rollout of B prompts and G samples each holds
every prompt once per group, so the step's forward runs

- the vision tower once per image, its features serving the reference pass too when nothing in it
  trains (``TEXT_LORA_TARGET`` adapts the text decoder only),
- the prompt prefill over the B prompts, keeping every layer's keys and values,
- the completions' forward over the B*G rows, each attending to its group's prompt keys and values
  as a ``SharedPrefix`` (read once per group, not copied G times; gradients flow back into the
  shared prefix through that broadcast) and causally to its own tokens,
- the LM head only on the positions that predict completion tokens: the prompt's last position
  (once per prompt, for the first token of its G samples) and the completion's own positions.

Three parts, host to device:

- ``prepare_update_batch`` (host): a ``Rollout``, its advantages and the prompts' images become the
  step's arrays, split into ``micro_batches`` chunks of whole groups stacked on a leading axis. Each
  chunk carries its prompts and their images once and its completions, with the M-RoPE positions
  (``prepare_inputs`` for the prompts, text positions continuing them for the completions, exactly
  as the rollout engine decoded them) and the vision layout computed on the host.
- ``completion_logprobs`` (pure): that forward of one chunk; the log-probs of the sampled tokens and
  the per-token entropy of ``softmax(logits / temperature)``.
- ``make_update_step`` (jit): policy log-probs with gradient, reference log-probs of the same
  trainable state with its adapters zeroed (``lora.without_adapters``: no second copy of the
  weights) or, where base weights train too (``train_extra``, full fine-tuning), of
  ``reference_weights``' frozen copy of those weights, ``rl.grpo.grpo_loss`` against the rollout's
  log-probs as the old policy (one optimizer step per rollout, so no old-policy pass), gradients
  accumulated over the micro-batches by a ``lax.scan``, and ``optim.guarded_update``.

Micro-batches are weighted so that the accumulated gradient is the one ``aggregation`` defines for
the batch (TRL's ``loss_type``): a ``dapo`` chunk's loss is its own token mean, so it counts with its
share of the batch's completion tokens; a ``grpo`` chunk counts with its share of the non-empty rows;
``bnpo`` and ``dr_grpo`` chunks count equally (TRL's division by the accumulation steps).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, get_args

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh

from affgrasp_jax.config import ConfigError
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import (
    KVCache,
    Qwen2_5_VLConfig,
    SharedPrefix,
    continuation_position_ids,
    prepare_inputs,
)
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout
from affgrasp_jax.parallel import logical
from affgrasp_jax.rl.grpo import Aggregation, RatioLevel, grpo_loss
from affgrasp_jax.train.optim import guarded_update

# step(trainable, opt_state, frozen, batch, reference=None)
UpdateStep = Callable[..., tuple[nnx.State, optax.OptState, dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class GrpoStepConfig:
    """The numbers of one GRPO update.

    ``clip_eps`` the PPO ratio clip (``clip_eps_high`` its upper side, DAPO's clip-higher; 0: the
    same as ``clip_eps``), ``ratio_level`` the ratio per ``token`` or per ``sequence`` (GSPO),
    ``beta`` the weight of the k3 KL to the reference policy (0:
    no reference pass, no ``kl`` metric), ``entropy_coeff`` the entropy bonus, ``aggregation`` how
    token losses average (``rl.grpo``), ``micro_batches`` how many chunks of whole groups the gradient
    is accumulated over, ``temperature`` the sampler's (``SamplerConfig.logprob_temperature``): the
    policy is ``softmax(logits / temperature)``, as the rollout's log-probs are. ``iterations``
    optimizer updates run on each rollout (TRL's ``num_iterations``, the GRPO paper's mu), all
    against the rollout's log-probs as the old policy. ``mask_truncated`` leaves the completions
    that reached the token budget without a stop token out of the loss (their rewards still count
    in their group's advantages).
    """

    clip_eps: float = 0.2
    clip_eps_high: float = 0.0
    ratio_level: RatioLevel = "token"
    beta: float = 0.01
    entropy_coeff: float = 0.0
    aggregation: Aggregation = "dapo"
    micro_batches: int = 1
    temperature: float = 1.0
    iterations: int = 1
    mask_truncated: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.clip_eps < 1:
            raise ConfigError(f"clip_eps must be in (0, 1), got {self.clip_eps}")
        if self.clip_eps_high < 0:
            raise ConfigError(f"clip_eps_high must be >= 0 (0: clip_eps), got {self.clip_eps_high}")
        if self.ratio_level not in get_args(RatioLevel):
            raise ConfigError(f"ratio_level must be one of {get_args(RatioLevel)}, got {self.ratio_level!r}")
        if self.beta < 0 or self.entropy_coeff < 0:
            raise ConfigError(f"beta and entropy_coeff must be >= 0, got {self.beta}, {self.entropy_coeff}")
        if self.aggregation not in get_args(Aggregation):
            raise ConfigError(f"aggregation must be one of {get_args(Aggregation)}, got {self.aggregation!r}")
        if self.micro_batches < 1:
            raise ConfigError(f"micro_batches must be >= 1, got {self.micro_batches}")
        if self.temperature <= 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1 (optimizer updates per rollout), got {self.iterations}")


def image_features(
    graphdef: nnx.GraphDef, *states: nnx.State, pixel_values: jax.Array, vision_layout: Any
) -> jax.Array:
    """The vision tower's merged image tokens of ``pixel_values`` (a chunk's images, each once), pure."""
    return nnx.merge(graphdef, *states).get_image_features(pixel_values, vision_layout)


def _token_logprobs(logits: jax.Array, ids: jax.Array, temperature: float) -> tuple[jax.Array, jax.Array]:
    """float32 log-probs ``[..., K]`` of ``ids`` ``[..., K]`` under ``softmax(logits [..., V] / temperature)``,
    and its entropy."""
    logp_all = jax.nn.log_softmax(logits.astype(jnp.float32) / temperature, axis=-1)
    logps = jnp.take_along_axis(logp_all, ids.astype(jnp.int32), axis=-1)
    return logps, -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)


def completion_logprobs(
    graphdef: nnx.GraphDef,
    *states: nnx.State,
    inputs: Mapping[str, Any],
    image_features: jax.Array | None = None,
    temperature: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Log-probs ``[B*G, T]`` of the sampled completion tokens under ``softmax(logits / temperature)``, and the entropy.

    A pure, teacher-forced forward over ``(graphdef, *states)`` of one chunk of
    ``prepare_update_batch`` (``inputs``: its arrays without the leading micro-batch axis): the
    prefill of the B left-padded prompts, whose last position predicts the first token of each of
    their G completions, then the completions without their last token (which predicts nothing
    trained) over B*G rows, attending to their prompt's keys and values as a ``SharedPrefix``.
    ``image_features`` (``image_features``'s output), when given, replace running the vision tower
    on ``inputs["pixel_values"]``. Both outputs are float32 and 0 where ``completion_mask`` is 0.
    """
    model = nnx.merge(graphdef, *states)
    text, dtype = model.config.text, jnp.dtype(model.config.dtype)
    prompts, width = inputs["prompt_ids"].shape
    completion_ids = inputs["completion_ids"]
    rows, n = completion_ids.shape
    group = rows // prompts
    images = (
        {"image_features": image_features}
        if image_features is not None
        else {"pixel_values": inputs["pixel_values"], "vision_layout": inputs["vision_layout"]}
    )
    prefill = model(
        input_ids=inputs["prompt_ids"],
        attention_mask=inputs["prompt_mask"],
        position_ids=inputs["prompt_position_ids"],
        cache=KVCache.init(text, prompts, width, dtype),
        logits_to_keep=1,
        **images,
    )
    # one softmax per prompt serves the first token of all its G samples
    first, first_entropy = _token_logprobs(
        prefill.logits[:, 0], completion_ids[:, 0].reshape(prompts, group), temperature
    )
    logps, entropy = first.reshape(rows, 1), jnp.repeat(first_entropy, group)[:, None]
    if n > 1:
        prefix = SharedPrefix(
            keys=prefill.cache.keys, values=prefill.cache.values, mask=inputs["prompt_mask"], group=group
        )
        logits = model(
            input_ids=inputs["feed_ids"],
            attention_mask=inputs["feed_mask"],
            position_ids=inputs["feed_position_ids"],
            cache=KVCache.init(text, rows, n - 1, dtype, prefix=prefix),
        ).logits
        rest, rest_entropy = _token_logprobs(logits, completion_ids[:, 1:, None], temperature)
        logps = jnp.concatenate([logps, rest[..., 0]], axis=1)
        entropy = jnp.concatenate([entropy, rest_entropy], axis=1)
    valid = inputs["completion_mask"].astype(bool)
    return jnp.where(valid, logps, 0.0), jnp.where(valid, entropy, 0.0)


def _prompt_images(
    prompt_ids: np.ndarray, prompt_mask: np.ndarray, grids: np.ndarray, config: Qwen2_5_VLConfig
) -> list[list[int]]:
    """Indices of the images of each prompt: images follow the image-pad tokens prompt by prompt."""
    merge = config.vision.spatial_merge_size
    tokens_per_image = grids.prod(axis=1) // (merge * merge)
    first_token = np.cumsum(tokens_per_image) - tokens_per_image
    row_ends = np.cumsum(((prompt_ids == config.image_token_id) & prompt_mask.astype(bool)).sum(axis=1))
    owner = np.searchsorted(row_ends, first_token, side="right")
    return [np.flatnonzero(owner == row).tolist() for row in range(len(prompt_ids))]


def teacher_forced_inputs(
    model_config: Qwen2_5_VLConfig,
    prompt_ids: Any,
    prompt_mask: Any,
    completion_ids: Any,
    completion_mask: Any,
    image_grid_thw: Any = None,
) -> dict[str, Any]:
    """Host-side inputs of ``completion_logprobs`` for B prompts (images of ``image_grid_thw``) and B*G completions.

    Row ``b * G + g`` of the completions is sample g of prompt b. The prompts' M-RoPE ids
    (``prompt_position_ids``) and ``vision_layout`` come from ``prepare_inputs``; the completions'
    (``feed_position_ids``) are text positions continuing their prompt, as the rollout decoded
    them. ``feed_ids`` / ``feed_mask`` are the completions without their last token. Only the
    prompts' image-pad tokens take image features: the completions' forward has none, so a sampled
    image-pad token is fed as its embedding, as the rollout's decoding fed it.
    """
    prompt_ids, prompt_mask = np.asarray(prompt_ids), np.asarray(prompt_mask)
    completion_ids, completion_mask = np.asarray(completion_ids), np.asarray(completion_mask)
    group = len(completion_ids) // len(prompt_ids)
    prepared = prepare_inputs(model_config, prompt_ids, prompt_mask, image_grid_thw)
    lengths, deltas = (
        np.repeat(prompt_mask.sum(1), group),
        np.repeat(np.asarray(prepared["rope_deltas"]), group, axis=0),
    )
    return {
        "prompt_ids": prompt_ids.astype(np.int32),
        "prompt_mask": prompt_mask.astype(np.int32),
        "prompt_position_ids": np.asarray(prepared["position_ids"], np.int32),
        "vision_layout": prepared["vision_layout"],
        "feed_ids": completion_ids[:, :-1].astype(np.int32),
        "feed_mask": completion_mask[:, :-1].astype(np.int32),
        "feed_position_ids": continuation_position_ids(lengths, deltas, completion_ids.shape[1] - 1).astype(np.int32),
        "completion_ids": completion_ids.astype(np.int32),
        "completion_mask": completion_mask.astype(np.int32),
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
    """The update step's batch: every array with a leading ``micro_batches`` axis of equal chunks of whole groups.

    ``rollout`` holds B*G rows, row ``b * G + g`` sample g of prompt b (its prompt repeated per
    sample, as ``RolloutEngine.generate`` returns it); ``advantages`` ``[B*G]``; ``pixel_values`` /
    ``image_grid_thw`` are the B prompts' images as given to ``generate``. A chunk holds B /
    ``micro_batches`` prompts, each once, and their G completions each. Keys: those of
    ``teacher_forced_inputs``, ``pixel_values`` (the images of the chunk's prompts, each once;
    ``None`` without images), ``old_logps`` (the rollout's) and ``advantages``. Chunks must have
    equal shapes to share one compiled step: the prompts must divide evenly and the chunks' images
    must have the same grids (a fixed image resolution per run).
    """
    rows = len(rollout.prompt_ids)
    if group_size < 1 or rows % group_size:
        raise ValueError(f"{rows} rollout rows do not split into groups of {group_size}")
    prompts = rows // group_size
    if micro_batches < 1 or prompts % micro_batches:
        raise ValueError(
            f"{prompts} prompts ({rows} rollout rows in groups of {group_size}) do not split into "
            f"{micro_batches} equal micro-batches of whole groups"
        )
    advantages = np.asarray(advantages, np.float32)
    if advantages.shape != (rows,):
        raise ValueError(f"advantages have shape {advantages.shape}, the rollout needs ({rows},)")
    if (pixel_values is None) != (image_grid_thw is None):
        raise ValueError("pass pixel_values and image_grid_thw together")
    prompt_ids, prompt_mask = np.asarray(rollout.prompt_ids), np.asarray(rollout.prompt_mask)
    for name, x in (("prompt_ids", prompt_ids), ("prompt_mask", prompt_mask)):
        if (x.reshape(prompts, group_size, -1) != x[::group_size, None]).any():
            raise ValueError(
                f"the rollout's {name} differ within a group of {group_size} rows: row b*G+g must be "
                f"sample g of prompt b"
            )
    prompt_ids, prompt_mask = prompt_ids[::group_size], prompt_mask[::group_size]
    if not prompt_mask[:, -1].all():
        raise ValueError(
            "the rollout's prompts must be left-padded: the last prompt position predicts the first completion token"
        )
    prompt_images: list[list[int]] = [[] for _ in range(prompts)]
    if pixel_values is not None:
        grids = np.asarray(image_grid_thw, np.int64).reshape(-1, 3)
        patches = np.split(np.asarray(pixel_values), np.cumsum(grids.prod(axis=1))[:-1])
        prompt_images = _prompt_images(prompt_ids, prompt_mask, grids, model_config)
    completions = [np.asarray(x) for x in (rollout.completion_ids, rollout.completion_mask, rollout.logprobs)]
    chunk = prompts // micro_batches
    chunks = []
    for start in range(0, prompts, chunk):
        part, samples = slice(start, start + chunk), slice(start * group_size, (start + chunk) * group_size)
        images = [i for prompt in prompt_images[part] for i in prompt]
        completion_ids, completion_mask, old_logps = (x[samples] for x in completions)
        chunks.append(
            {
                **teacher_forced_inputs(
                    model_config,
                    prompt_ids[part],
                    prompt_mask[part],
                    completion_ids,
                    completion_mask,
                    grids[images] if images else None,
                ),
                "pixel_values": np.concatenate([patches[i] for i in images]) if images else None,
                "old_logps": old_logps,
                "advantages": advantages[samples],
            }
        )
    shapes = [jax.tree.map(np.shape, c) for c in chunks]
    if any(s != shapes[0] for s in shapes[1:]):
        raise ValueError(
            f"the {micro_batches} micro-batches have inputs of different shapes (their images' grids differ): "
            f"{[None if c['pixel_values'] is None else c['pixel_values'].shape for c in chunks]}"
        )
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
    if aggregation == "dapo":
        return token_weights, token_weights
    if aggregation in ("bnpo", "dr_grpo"):  # chunks of equal rows count equally
        chunks = lengths.shape[0]
        return jnp.full((chunks,), 1.0 / chunks, jnp.float32), token_weights
    rows = (lengths > 0).sum(axis=-1).astype(jnp.float32)
    return rows / jnp.maximum(rows.sum(), 1.0), token_weights


def trains_base_weights(trainable: nnx.State) -> bool:
    """Whether ``trainable`` holds more than LoRA adapters (``train_extra`` paths, full fine-tuning)."""
    return any(not isinstance(var, lora.LoRAParam) for _, var in nnx.to_flat_state(trainable))


def vision_trains(trainable: nnx.State) -> bool:
    """Whether any of ``trainable`` lies in the vision tower (then its features differ between the
    policy and the reference, and carry gradients)."""
    return any(path[0] == "visual" for path, _ in nnx.to_flat_state(trainable))


def reference_weights(trainable: nnx.State) -> nnx.State | None:
    """What the update step needs besides ``frozen`` to run the KL reference, the policy as it is now.

    ``None`` when only adapters train: the reference is then the current ``trainable`` with its
    adapters zeroed, inside the step, with no copy. Where base weights train too, that would drift
    with them, so the reference is ``trainable`` as given (call it before the first update), adapters
    zeroed: the frozen copy of the trained weights, placed as they are (sharded like the policy).
    """
    return lora.without_adapters(trainable) if trains_base_weights(trainable) else None


def make_update_step(
    graphdef: nnx.GraphDef, tx: optax.GradientTransformation, cfg: GrpoStepConfig, mesh: Mesh | None = None
) -> UpdateStep:
    """The jitted ``step(trainable, opt_state, frozen, batch, reference=None) -> (trainable, opt_state, metrics)``.

    ``graphdef``, ``trainable`` and ``frozen`` are ``lora.split_trainable``'s; ``batch`` is
    ``prepare_update_batch``'s with ``cfg.micro_batches`` chunks; ``reference`` is
    ``reference_weights`` of the starting ``trainable`` (needed, when ``cfg.beta`` > 0, where base
    weights train). ``trainable`` and ``opt_state`` are donated: use the returned ones. Metrics:
    ``loss``, ``clip_fraction``, ``ratio_mean``, ``entropy``, ``kl`` (when ``cfg.beta`` > 0),
    ``grad_norm`` and ``skipped`` (1.0 when a non-finite loss or gradient left the state unchanged).
    ``mesh``: the mesh the arrays are placed on, whose activation shardings the model pins
    (``parallel.logical.pin``).
    """

    def step(
        trainable: nnx.State,
        opt_state: optax.OptState,
        frozen: nnx.State,
        batch: dict[str, Any],
        reference: nnx.State | None = None,
    ) -> tuple[nnx.State, optax.OptState, dict[str, jax.Array]]:
        if batch["completion_ids"].shape[0] != cfg.micro_batches:
            raise ValueError(
                f"the batch holds {batch['completion_ids'].shape[0]} micro-batches, the step is "
                f"configured for {cfg.micro_batches} (prepare_update_batch(micro_batches=...))"
            )
        if cfg.beta and reference is None:
            if trains_base_weights(trainable):
                raise ValueError(
                    "base weights train (train_extra): the KL reference needs their frozen copy, "
                    "step(..., reference=reference_weights(trainable)) before the first update"
                )
            reference = lora.without_adapters(trainable)
        loss_weights, token_weights = micro_batch_weights(batch["completion_mask"], cfg.aggregation)
        vision_frozen = not vision_trains(trainable)

        def accumulate(
            grads: nnx.State, xs: tuple[dict[str, Any], jax.Array]
        ) -> tuple[nnx.State, tuple[jax.Array, dict]]:
            mb, weight = xs
            features = None
            if mb["pixel_values"] is not None and vision_frozen:
                features = image_features(
                    graphdef, trainable, frozen, pixel_values=mb["pixel_values"], vision_layout=mb["vision_layout"]
                )

            def logprobs(states: tuple[nnx.State, ...]) -> tuple[jax.Array, jax.Array]:
                return completion_logprobs(
                    graphdef, *states, inputs=mb, image_features=features, temperature=cfg.temperature
                )

            ref_logps = None
            if cfg.beta:
                ref_logps = jax.lax.stop_gradient(logprobs((reference, frozen))[0])

            def loss_fn(params: nnx.State) -> tuple[jax.Array, dict[str, jax.Array]]:
                logps, entropy = logprobs((params, frozen))
                loss, metrics = grpo_loss(
                    logps,
                    mb["old_logps"],
                    ref_logps,
                    mb["advantages"],
                    mb["completion_mask"],
                    clip_eps=cfg.clip_eps,
                    beta=cfg.beta,
                    aggregation=cfg.aggregation,
                    entropy=entropy,
                    entropy_coeff=cfg.entropy_coeff,
                    clip_eps_high=cfg.clip_eps_high or None,
                    ratio_level=cfg.ratio_level,
                )
                return weight * loss, metrics

            (loss, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
            return jax.tree.map(jnp.add, grads, g), (loss, metrics)

        zeros = jax.tree.map(jnp.zeros_like, trainable)
        grads, (losses, metrics) = jax.lax.scan(accumulate, zeros, (batch, loss_weights))
        loss = losses.sum()
        metrics = {name: jnp.sum(token_weights * value) for name, value in metrics.items()}
        trainable, opt_state, guard = guarded_update(tx, trainable, opt_state, grads, loss)
        return trainable, opt_state, {"loss": loss, **metrics, **guard}

    return jax.jit(logical.traced_on(mesh, step), donate_argnums=(0, 1))
