"""Jitted group rollout of Qwen2.5-VL: KV-cache prefill once per prompt, then per-sample decoding.

GRPO draws G completions of every prompt. The vision tower and the prompt prefill run once per
prompt (B rows), and their KV cache stays one copy per prompt: the B*G decoding rows attend to
their prompt's keys as a shared prefix (``KVCache.prefix``) and write their own tokens into a
preallocated, donated cache of ``max_new_tokens`` slots per row. One ``lax.while_loop`` decodes
every sample until all rows have stopped or the budget is spent. Prompts are left-padded to a few
bucket lengths, so a run compiles one prefill and one decode program per bucket (counted and
logged), not one per batch.

Log-probabilities. ``Rollout.logprobs`` holds, for each sampled token, ``log softmax(logits / T)``
of the full vocabulary at the sampler's temperature ``T`` (``T = 1`` for greedy decoding): the
policy GRPO trains at that temperature, *before* top-k / top-p truncation. They equal a
teacher-forced forward pass over prompt + completion with the logits divided by ``T``, and serve
as the old policy's log-probs.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import logging
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from affgrasp_jax.config import ConfigError, register_preset
from affgrasp_jax.models import stacked
from affgrasp_jax.parallel.logical import TRAINING, LogicalRules, logical_spec, mesh_axes, named, rows

from .config import END_OF_TEXT, IM_END, Qwen2_5_VLConfig
from .modeling import forward, prepare_inputs
from .rope import continuation_position_ids
from .sampling import sample_step
from .text import KVCache, SharedPrefix

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How completions are drawn.

    ``temperature`` 0 means greedy. ``top_k`` 0 and ``top_p`` 1 switch truncation off. Decoding
    stops for a row at any of ``stop_token_ids`` (the stop token itself is part of the completion
    and its mask); an empty tuple decodes exactly ``max_new_tokens``. ``group_size`` is G, the
    samples per prompt. Prompts are left-padded to the smallest ``prompt_buckets`` length that holds them.
    ``suppress_vision_tokens`` keeps the model's image/video pad and vision start/end tokens out of
    completions (a sampled image-pad token would claim image features in a teacher-forced pass);
    like top-k / top-p it shapes what is drawn, not the log-probs. On a mesh, untruncated sampling
    and greedy decoding draw per vocabulary shard (``sampling.sample_step``); top-k / top-p gather
    each row's logits.
    """

    max_new_tokens: int = 256
    temperature: float = 1.0
    top_k: int = 0
    top_p: float = 1.0
    group_size: int = 1
    stop_token_ids: tuple[int, ...] = (IM_END, END_OF_TEXT)
    pad_token_id: int = END_OF_TEXT
    prompt_buckets: tuple[int, ...] = (256, 512, 1024, 2048, 4096)
    suppress_vision_tokens: bool = True

    def __post_init__(self) -> None:
        if self.max_new_tokens < 1:
            raise ConfigError(f"max_new_tokens must be >= 1, got {self.max_new_tokens}")
        if self.temperature < 0:
            raise ConfigError(f"temperature must be >= 0, got {self.temperature}")
        if self.top_k < 0:
            raise ConfigError(f"top_k must be >= 0 (0 = off), got {self.top_k}")
        if not 0 < self.top_p <= 1:
            raise ConfigError(f"top_p must be in (0, 1], got {self.top_p}")
        if self.group_size < 1:
            raise ConfigError(f"group_size must be >= 1, got {self.group_size}")
        if (
            not self.prompt_buckets
            or any(b < 1 for b in self.prompt_buckets)
            or list(self.prompt_buckets) != sorted(set(self.prompt_buckets))
        ):
            raise ConfigError(f"prompt_buckets must be increasing positive lengths, got {self.prompt_buckets}")

    @property
    def greedy(self) -> bool:
        return self.temperature == 0

    @property
    def logprob_temperature(self) -> float:
        """The temperature the returned log-probs refer to (1 for greedy decoding)."""
        return 1.0 if self.greedy else self.temperature


def for_tokenizer(config: SamplerConfig, tokenizer: Any) -> SamplerConfig:
    """``config`` with a Qwen chat tokenizer's end-of-turn stop ids and pad id (``chat_stop_tokens``)."""
    from .processing import chat_stop_tokens

    stops, pad = chat_stop_tokens(tokenizer)
    return dataclasses.replace(config, stop_token_ids=stops, pad_token_id=pad)


@register_preset(SamplerConfig, "greedy")
def greedy() -> SamplerConfig:
    """Deterministic argmax decoding, one sample per prompt (evaluation)."""
    return SamplerConfig(temperature=0.0, group_size=1)


@register_preset(SamplerConfig, "grpo")
def grpo() -> SamplerConfig:
    """GRPO rollouts: G = 8 samples per prompt from the untruncated policy at temperature 1."""
    return SamplerConfig(temperature=1.0, top_p=1.0, top_k=0, group_size=8, max_new_tokens=1024)


@struct.dataclass
class Rollout:
    """Prompts (B*G rows, each prompt repeated G times, left-padded) and their completions.

    ``completion_ids`` (B*G, max_new_tokens) hold the sampled tokens up to and including the stop
    token, then ``pad_token_id``; ``completion_mask`` is 1 on those tokens; ``logprobs`` are the
    module docstring's (0 where masked); ``lengths`` = ``completion_mask.sum(1)``; ``text`` the
    decoded completions when a tokenizer was given; ``decode_steps`` how many tokens the loop drew
    (fewer than ``max_new_tokens`` when every row stopped early). Row ``b * G + g`` is sample g of prompt b.
    """

    prompt_ids: jax.Array
    prompt_mask: jax.Array
    completion_ids: jax.Array
    completion_mask: jax.Array
    logprobs: jax.Array
    lengths: jax.Array
    decode_steps: jax.Array
    text: list[str] | None = struct.field(pytree_node=False, default=None)


def bucket_length(length: int, buckets: Sequence[int]) -> int:
    """The smallest bucket holding ``length`` tokens; an error naming both when none does."""
    i = bisect.bisect_left(list(buckets), length)
    if i == len(buckets):
        raise ValueError(f"prompt length {length} exceeds the largest prompt bucket {buckets[-1]}")
    return int(buckets[i])


def left_pad(
    input_ids: np.ndarray, attention_mask: np.ndarray, length: int, pad_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """Left-padded ``input_ids`` / ``attention_mask`` widened on the left to ``length`` columns."""
    ids, mask = np.asarray(input_ids), np.asarray(attention_mask).astype(np.int32)
    if ids.ndim != 2 or mask.shape != ids.shape:
        raise ValueError(f"input_ids {ids.shape} and attention_mask {mask.shape} must be the same (batch, length)")
    if (np.diff(mask, axis=1) < 0).any() or not (mask[:, -1] == 1).all():
        bad = int(np.flatnonzero((np.diff(mask, axis=1) < 0).any(1) | (mask[:, -1] != 1))[0])
        raise ValueError(
            f"prompt row {bad} is not left-padded (its attention_mask must be zeros, then ones to the end)"
        )
    extra = length - ids.shape[1]
    return (
        np.pad(ids, ((0, 0), (extra, 0)), constant_values=pad_id).astype(np.int32),
        np.pad(mask, ((0, 0), (extra, 0))),
    )


# the KV cache: (layers, rows, kv heads, slots, head dim)
CACHE_AXES = ("layers", "batch", "kv_heads", "length", "head_dim")


class RolloutEngine:
    """Prefill + decode programs of one model graph and sampler config, compiled per prompt bucket.

    ``states`` passed to ``generate`` are the model's ``nnx.split`` states (one, or the parts of a
    split such as ``(lora, rest)``), so the same engine samples from the updated policy every step.
    With a ``mesh``, rows and the KV cache are placed by their logical axes under the layout
    ``rules`` (``parallel.logical``: rows over ``data`` x ``fsdp``, the cache's heads over
    ``tensor``); the parameters keep the shardings they were placed with.
    """

    def __init__(
        self,
        graphdef: nnx.GraphDef,
        model_config: Qwen2_5_VLConfig,
        config: SamplerConfig,
        mesh: Mesh | None = None,
        rules: LogicalRules = TRAINING,
    ) -> None:
        self.graphdef, self.model_config, self.config, self.mesh = graphdef, model_config, config, mesh
        self.rules = rules
        vocab = model_config.text.vocab_size
        outside = [t for t in (config.pad_token_id, *config.stop_token_ids) if not 0 <= t < vocab]
        if outside:
            raise ValueError(f"pad/stop token ids {outside} are outside the model's vocabulary of {vocab}")
        vision = (
            model_config.image_token_id,
            model_config.video_token_id,
            model_config.vision_start_token_id,
            model_config.vision_end_token_id,
        )
        self.suppressed = tuple(sorted({t for t in vision if 0 <= t < vocab})) if config.suppress_vision_tokens else ()
        self.num_compilations = 0
        self._buffers: dict[tuple[int, int], KVCache] = {}
        # no activation pins (parallel.logical.pin): in the training layout a decode step's few rows
        # are cheaper to move than the weights the pins would gather at every token
        self.prefill = jax.jit(self._prefill)
        self.decode = jax.jit(self._decode, donate_argnums=(1,))

    def _traced(self, name: str, shape: tuple[int, ...]) -> None:
        # runs only while jax traces, i.e. once per compiled program
        self.num_compilations += 1
        log.info("compiling rollout %s for shape %s (%d programs so far)", name, shape, self.num_compilations)

    def _constrain(self, x: jax.Array, batch_axis: int = 0) -> jax.Array:
        if self.mesh is None:
            return x
        return jax.lax.with_sharding_constraint(x, rows(self.mesh, x.shape, batch_axis, self.rules))

    def _constrain_cache(self, cache: KVCache) -> KVCache:
        if self.mesh is None:
            return cache

        def pin(a: jax.Array) -> jax.Array:
            axes = CACHE_AXES[-a.ndim :]  # one layer's array of an unstacked cache lacks the layers axis
            return jax.lax.with_sharding_constraint(a, named(self.mesh, axes, a.shape, self.rules))

        return cache.replace(keys=jax.tree.map(pin, cache.keys), values=jax.tree.map(pin, cache.values))

    def _sample(self, logits: jax.Array, keys: jax.Array, step: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``sample_step`` on the rows' logits, per vocabulary shard where the layout splits the vocabulary."""
        cfg = self.config
        draw = functools.partial(sample_step, cfg=cfg, suppressed=self.suppressed)
        if self.mesh is None or cfg.top_k or cfg.top_p < 1:
            return draw(logits, keys, step)
        spec = logical_spec(("batch", "vocab"), logits.shape, self.mesh, self.rules)
        vocab_axes = mesh_axes(spec[1])
        if int(np.prod([self.mesh.shape[a] for a in vocab_axes])) == 1:
            return draw(logits, keys, step)
        per_row = P(spec[0])
        return jax.shard_map(
            functools.partial(draw, vocab_axes=vocab_axes),
            mesh=self.mesh,
            in_specs=(spec, per_row, P()),
            out_specs=(per_row, per_row),
        )(logits, keys, step)

    def _prefill(self, states, input_ids, attention_mask, position_ids, pixel_values, vision_layout):
        """Last-position float32 logits (B, V) and the prompt's KV cache (B rows, prompt-length slots)."""
        self._traced("prefill", input_ids.shape)
        b, s = input_ids.shape
        cache = self._constrain_cache(KVCache.init(self.model_config.text, b, s, jnp.dtype(self.model_config.dtype)))
        out = forward(
            self.graphdef,
            *states,
            input_ids=self._constrain(input_ids),
            attention_mask=self._constrain(attention_mask),
            position_ids=self._constrain(position_ids, 1),
            pixel_values=pixel_values,
            vision_layout=vision_layout,
            cache=cache,
            logits_to_keep=1,
        )
        return out.logits[:, -1].astype(jnp.float32), self._constrain_cache(out.cache)

    def _decode(self, states, buffer, logits, prompt_cache, prompt_mask, next_position, keys):
        """Decodes ``max_new_tokens`` for B*G rows into the donated ``buffer`` cache; returns outputs and the buffer.

        ``logits`` (B, V), ``prompt_cache`` and ``prompt_mask`` (B, S) are per prompt;
        ``next_position`` (B*G,) is the M-RoPE position of the first new token; ``keys`` (B*G,).
        """
        self._traced("decode", buffer.keys.shape)
        cfg, group = self.config, self.config.group_size
        rows, n = keys.shape[0], cfg.max_new_tokens
        stop = jnp.asarray(cfg.stop_token_ids or (-1,), jnp.int32)
        # prefix sharing: each row attends to its prompt's keys/values, kept once per prompt
        prefix = SharedPrefix(keys=prompt_cache.keys, values=prompt_cache.values, mask=prompt_mask, group=group)
        cache = buffer.replace(index=jnp.zeros((), jnp.int32), prefix=prefix)
        unrolled = not self.model_config.scan_layers
        if unrolled:  # each layer's weights and cache split out once, not at every token (models.stacked)
            states, cache = stacked.unstack(states), cache.unstack()
        cache = self._constrain_cache(cache)
        # the own slots are all visible: the causal mask hides those not written yet
        mask = self._constrain(jnp.ones((rows, n), prompt_mask.dtype))
        token, logprob = self._sample(jnp.repeat(logits, group, axis=0), keys, jnp.asarray(0, jnp.int32))
        tokens = jnp.full((rows, n), cfg.pad_token_id, jnp.int32).at[:, 0].set(token)
        logprobs = jnp.zeros((rows, n), jnp.float32).at[:, 0].set(logprob)
        valid = jnp.zeros((rows, n), jnp.int32).at[:, 0].set(1)
        finished = jnp.isin(token, stop)

        def keep_going(carry):
            step, _, finished, *_ = carry
            return (step < n) & ~jnp.all(finished)

        def body(carry):
            step, token, finished, cache, tokens, logprobs, valid = carry
            position = jnp.broadcast_to((next_position + step - 1)[None, :, None], (3, rows, 1))
            out = forward(
                self.graphdef,
                *states,
                input_ids=token[:, None],
                attention_mask=mask,
                position_ids=position,
                cache=cache,
            )
            new, logprob = self._sample(out.logits[:, -1].astype(jnp.float32), keys, step)
            new = jnp.where(finished, cfg.pad_token_id, new)
            tokens = jax.lax.dynamic_update_slice_in_dim(tokens, new[:, None], step, axis=1)
            logprobs = jax.lax.dynamic_update_slice_in_dim(
                logprobs, jnp.where(finished, 0.0, logprob)[:, None], step, axis=1
            )
            valid = jax.lax.dynamic_update_slice_in_dim(valid, (~finished).astype(jnp.int32)[:, None], step, axis=1)
            finished = finished | jnp.isin(new, stop)
            return step + 1, new, finished, self._constrain_cache(out.cache), tokens, logprobs, valid

        carry = (jnp.asarray(1, jnp.int32), token, finished, cache, tokens, logprobs, valid)
        steps, _, _, cache, tokens, logprobs, valid = jax.lax.while_loop(keep_going, body, carry)
        return {
            "completion_ids": tokens,
            "completion_mask": valid,
            "logprobs": logprobs,
            "steps": steps,
        }, cache.restack() if unrolled else cache.replace(prefix=None)

    def _buffer_shardings(self, cache: KVCache) -> KVCache:
        """Where the decode cache ``cache`` (concrete or abstract) lives on the mesh."""
        sharding = named(self.mesh, CACHE_AXES, cache.keys.shape, self.rules)
        return KVCache(keys=sharding, values=sharding, index=NamedSharding(self.mesh, P()))

    def _buffer(self, rows: int, slots: int) -> KVCache:
        """The decode cache of this shape: reused across calls (each decode donates and returns it)."""
        key = (rows, slots)
        if key not in self._buffers:
            cache = KVCache.init(self.model_config.text, rows, slots, jnp.dtype(self.model_config.dtype))
            if self.mesh is not None:
                cache = jax.device_put(cache, self._buffer_shardings(cache))
            self._buffers[key] = cache
        return self._buffers.pop(key)

    def prepare(self, input_ids: Any, attention_mask: Any = None, image_grid_thw: Any = None) -> dict[str, Any]:
        """Host-side inputs of a batch: prompts left-padded to their bucket, M-RoPE ids and vision layout."""
        ids = np.asarray(input_ids)
        mask = np.ones_like(ids) if attention_mask is None else np.asarray(attention_mask)
        ids, mask = left_pad(
            ids, mask, bucket_length(ids.shape[1], self.config.prompt_buckets), self.config.pad_token_id
        )
        prepared = prepare_inputs(self.model_config, ids, mask, image_grid_thw)
        deltas = np.asarray(prepared["rope_deltas"])
        first_new = continuation_position_ids(mask.sum(1), deltas, 1)[0, :, 0]
        return {
            "input_ids": jnp.asarray(ids),
            "attention_mask": jnp.asarray(mask),
            "position_ids": prepared["position_ids"],
            "vision_layout": prepared["vision_layout"],
            "next_position": jnp.asarray(np.repeat(first_new, self.config.group_size), jnp.int32),
        }

    def run_prefill(
        self, states: tuple[nnx.State, ...], prepared: dict[str, Any], pixel_values: jax.Array | None
    ) -> tuple[jax.Array, KVCache]:
        """The jitted prefill of ``prepare``'s batch: last-position logits (B, V) and the prompts' KV cache."""
        return self.prefill(states, *self._prefill_args(prepared, pixel_values))

    @staticmethod
    def _prefill_args(prepared: dict[str, Any], pixel_values: Any) -> tuple[Any, ...]:
        return (
            prepared["input_ids"],
            prepared["attention_mask"],
            prepared["position_ids"],
            pixel_values,
            prepared["vision_layout"],
        )

    def run_decode(
        self,
        states: tuple[nnx.State, ...],
        prepared: dict[str, Any],
        logits: jax.Array,
        prompt_cache: KVCache,
        keys: jax.Array,
    ) -> dict[str, jax.Array]:
        """The jitted decode loop of B*G rows on the engine's reused cache buffer for this shape."""
        shape = (keys.shape[0], self.config.max_new_tokens)
        buffer = self._buffer(*shape)
        out, self._buffers[shape] = self.decode(
            states, buffer, logits, prompt_cache, prepared["attention_mask"], prepared["next_position"], keys
        )
        return out

    def lower_prefill(self, states: tuple[Any, ...], prepared: dict[str, Any], pixel_values: Any) -> jax.stages.Lowered:
        """``run_prefill``'s program for these inputs, lowered without running it.

        Any input may be abstract (``jax.ShapeDtypeStruct``, with a sharding on the mesh), so a
        program for a real model and a device topology can be compiled and analysed without weights
        or devices.
        """
        return self.prefill.lower(states, *self._prefill_args(prepared, pixel_values))

    def lower_decode(
        self, states: tuple[Any, ...], prepared: dict[str, Any], logits: Any, prompt_cache: Any, keys: Any
    ) -> jax.stages.Lowered:
        """``run_decode``'s program for these (possibly abstract) inputs on its cache buffer,
        lowered without running it."""
        rows = keys.shape[0]
        buffer = jax.eval_shape(
            lambda: KVCache.init(
                self.model_config.text, rows, self.config.max_new_tokens, jnp.dtype(self.model_config.dtype)
            )
        )
        if self.mesh is not None:
            buffer = jax.tree.map(
                lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), buffer, self._buffer_shardings(buffer)
            )
        return self.decode.lower(
            states, buffer, logits, prompt_cache, prepared["attention_mask"], prepared["next_position"], keys
        )

    def row_keys(self, key: jax.Array, num_prompts: int) -> jax.Array:
        """One PRNG key per sample row (B*G) from ``key``."""
        return jax.random.split(key, num_prompts * self.config.group_size)

    def generate(
        self,
        states: nnx.State | Sequence[nnx.State],
        input_ids: Any,
        attention_mask: Any = None,
        pixel_values: Any = None,
        image_grid_thw: Any = None,
        *,
        key: jax.Array | None = None,
        keys: jax.Array | None = None,
        tokenizer: Any = None,
    ) -> Rollout:
        """G completions of each of the B (left-padded or unpadded) prompts; ``key`` or per-row ``keys`` (B*G,).

        Images follow ``prepare_inputs``: ``pixel_values`` of every image in order, ``image_grid_thw``
        one row per image. A greedy config needs no key; sampling without one is an error.
        """
        states = (states,) if isinstance(states, nnx.State) else tuple(states)
        prepared = self.prepare(input_ids, attention_mask, image_grid_thw)
        b, s = prepared["input_ids"].shape
        rows = b * self.config.group_size
        if keys is None:
            if key is None:
                if not self.config.greedy:
                    # a fixed fallback key would draw the same samples at every training step
                    raise ValueError(
                        f"sampling at temperature {self.config.temperature} needs a PRNG key: pass key= or keys="
                    )
                key = jax.random.key(0)  # greedy decoding draws nothing from it
            keys = self.row_keys(key, b)
        if keys.shape[0] != rows:
            raise ValueError(
                f"keys hold {keys.shape[0]} rows, the rollout needs B*G = {b} * {self.config.group_size} = {rows}"
            )
        pixels = None if pixel_values is None else jnp.asarray(pixel_values, jnp.dtype(self.model_config.dtype))
        logits, prompt_cache = self.run_prefill(states, prepared, pixels)
        out = self.run_decode(states, prepared, logits, prompt_cache, keys)
        group = self.config.group_size
        lengths = out["completion_mask"].sum(1)
        text = None
        if tokenizer is not None:
            ids, lens = np.asarray(out["completion_ids"]), np.asarray(lengths)
            text = tokenizer.batch_decode([row[:n] for row, n in zip(ids, lens)], skip_special_tokens=True)
        return Rollout(
            prompt_ids=jnp.repeat(prepared["input_ids"], group, axis=0),
            prompt_mask=jnp.repeat(prepared["attention_mask"], group, axis=0),
            completion_ids=out["completion_ids"],
            completion_mask=out["completion_mask"],
            logprobs=out["logprobs"],
            lengths=lengths,
            decode_steps=out["steps"],
            text=text,
        )
