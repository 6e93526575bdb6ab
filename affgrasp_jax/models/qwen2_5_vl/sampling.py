"""One decoding step's draw: a token and its log-probability per row, from the whole vocabulary or
from one shard of it.

On a mesh the LM head's output is split along the vocabulary. Sampling it as one array makes the
compiler gather every row's full-vocabulary logits onto every chip at every token; ``sample_step``
with ``vocab_axes`` runs inside ``shard_map`` on one shard of the columns instead and combines the
shards through per-row figures only (the maximum, the normaliser, each shard's total weight and
its candidate token), as Megatron's vocabulary-parallel cross-entropy does for the loss.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from .rollout import SamplerConfig


def truncate_logits(logits: jax.Array, top_k: int, top_p: float) -> jax.Array:
    """``logits`` (B, V) with tokens outside the top-k, then outside the top-p nucleus, set to -inf."""
    if top_k and top_k < logits.shape[-1]:
        kth = jax.lax.top_k(logits, top_k)[0][:, -1:]
        logits = jnp.where(logits < kth, -jnp.inf, logits)
    if top_p < 1:
        ordered = jnp.sort(logits, axis=-1)[:, ::-1]
        probs = jax.nn.softmax(ordered, axis=-1)
        # keep a token while the mass before it is below top_p (the most likely one is always kept)
        kept = jnp.sum(jnp.cumsum(probs, axis=-1) - probs < top_p, axis=-1, keepdims=True)
        threshold = jnp.take_along_axis(ordered, kept - 1, axis=-1)
        logits = jnp.where(logits < threshold, -jnp.inf, logits)
    return logits


def _last_positive(x: jax.Array) -> jax.Array:
    """Index of the last entry > 0 along the last axis (0 when there is none)."""
    return x.shape[-1] - 1 - jnp.argmax(x[..., ::-1] > 0, axis=-1)


def _uniform(keys: jax.Array) -> jax.Array:
    """One draw in (0, 1) per key."""
    tiny = float(np.finfo(np.float32).tiny)
    return jax.vmap(lambda key: jax.random.uniform(key, (), jnp.float32, minval=tiny))(keys)


def invert_at(weights: jax.Array, fraction: jax.Array) -> jax.Array:
    """Per row of ``weights`` (B, V) >= 0, the token where the cumulative weight first exceeds
    ``fraction`` (B,) of the row's total: the inverse of the cumulative distribution.

    It is inverted in two levels, over the sums of blocks of about sqrt(V) tokens and then within
    the chosen block, because a cumulative sum along a whole 32k-151k vocabulary is several times
    slower than the decode step's matmuls on a CPU. A token of weight 0 is never chosen: its
    cumulative value equals its predecessor's.
    """
    rows, vocab = weights.shape
    block = 128 * max(1, math.ceil(math.sqrt(vocab) / 128))
    blocks = jnp.pad(weights, ((0, 0), (0, -vocab % block))).reshape(rows, -1, block)
    sums = blocks.sum(-1)
    cdf = jnp.cumsum(sums, axis=-1)
    u = fraction * cdf[:, -1]
    chosen = jnp.minimum(jnp.sum(cdf < u[:, None], axis=-1), _last_positive(sums))
    exclusive = jnp.pad(cdf[:, :-1], ((0, 0), (1, 0)))  # exactly the previous block's cdf, below u
    before = jnp.take_along_axis(exclusive, chosen[:, None], axis=-1)
    inside = jnp.take_along_axis(blocks, chosen[:, None, None], axis=1)[:, 0]
    # the last positive weight of the block takes the rounding slack at its end
    within = jnp.minimum(jnp.sum(before + jnp.cumsum(inside, axis=-1) < u[:, None], axis=-1), _last_positive(inside))
    return chosen * block + within


def draw_from(weights: jax.Array, keys: jax.Array) -> jax.Array:
    """One token per row of ``weights`` (B, V) >= 0, drawn with probability proportional to its weight.

    The cumulative distribution is inverted at one uniform draw per row (``invert_at``), not
    ``jax.random.categorical``'s V Gumbel draws: on a CPU the random bits for a 32 x 32k vocabulary
    cost more than the decode step's attention.
    """
    return invert_at(weights, _uniform(keys))


def sample_step(
    logits: jax.Array,
    keys: jax.Array,
    step: jax.Array,
    cfg: SamplerConfig,
    suppressed: tuple[int, ...] = (),
    vocab_axes: tuple[str, ...] = (),
) -> tuple[jax.Array, jax.Array]:
    """(tokens, log-probs) of one step from float32 ``logits`` (B, V); row i draws with ``fold_in(keys[i], step)``.

    Drawing from each row's own key makes a row's samples independent of the batch it sits in
    (prefix-shared vs repeated prompts, sharded vs not). One pass of ``exp`` serves both the draw
    and the log-probability ``scaled[token] - log sum exp(scaled)``. Tokens in ``suppressed`` are
    never drawn (nor picked greedily); the log-probs stay those of the full distribution.

    With ``vocab_axes`` (inside ``shard_map`` over those mesh axes) ``logits`` are shard i's
    columns ``[i * V_local, (i + 1) * V_local)``: the greedy token is the lowest index that holds
    the row's maximum, a sample first picks a shard by its total weight at the row's one uniform
    draw and then the token inside it, and the returned tokens and log-probs are every shard's.
    Top-k / top-p truncation needs the whole row and is refused there.
    """
    if vocab_axes and (cfg.top_k or cfg.top_p < 1):
        raise ValueError("top-k / top-p truncation needs each row's whole vocabulary: sample it unsharded")
    width = logits.shape[-1]
    shard = jax.lax.axis_index(vocab_axes) if vocab_axes else 0
    offset = shard * width

    def gathered(x: jax.Array) -> jax.Array:  # (B,) per shard -> (B, shards)
        return jax.lax.all_gather(x, vocab_axes, axis=1) if vocab_axes else x[:, None]

    def combined(x: jax.Array) -> jax.Array:
        return jax.lax.psum(x, vocab_axes) if vocab_axes else x

    scaled = logits / cfg.logprob_temperature
    top = jnp.max(scaled, axis=-1, keepdims=True)
    if vocab_axes:
        top = jax.lax.pmax(top, vocab_axes)
    weights = jnp.exp(scaled - top)
    log_norm = top[:, 0] + jnp.log(combined(jnp.sum(weights, axis=-1)))
    # this shard's columns of the suppressed ids; the others fall outside and are dropped
    local = jnp.asarray(suppressed, jnp.int32) - offset
    local = jnp.where((local >= 0) & (local < width), local, width)
    if cfg.greedy:
        masked = logits.at[:, local].set(-jnp.inf, mode="drop") if suppressed else logits
        best = jnp.argmax(masked, axis=-1)
        tokens = best
        if vocab_axes:
            # the lowest index holding the row's maximum, as argmax over the whole row picks
            value = jnp.take_along_axis(masked, best[:, None], axis=-1)[:, 0]
            holds = value == jax.lax.pmax(value, vocab_axes)
            tokens = jax.lax.pmin(jnp.where(holds, best + offset, np.iinfo(np.int32).max), vocab_axes)
    else:
        if cfg.top_k or cfg.top_p < 1:
            weights = jnp.exp(truncate_logits(scaled, cfg.top_k, cfg.top_p) - top)
        if suppressed:
            weights = weights.at[:, local].set(0.0, mode="drop")
        fraction = _uniform(jax.vmap(jax.random.fold_in, (0, None))(keys, step))
        if vocab_axes:
            totals = gathered(jnp.sum(weights, axis=-1))
            cdf = jnp.cumsum(totals, axis=-1)
            u = fraction * cdf[:, -1]
            owner = jnp.minimum(jnp.sum(cdf < u[:, None], axis=-1), _last_positive(totals))
            before = jnp.take_along_axis(jnp.pad(cdf[:, :-1], ((0, 0), (1, 0))), owner[:, None], axis=-1)[:, 0]
            mine = jnp.take_along_axis(totals, owner[:, None], axis=-1)[:, 0]
            inside = invert_at(weights, jnp.clip((u - before) / mine, 0.0, 1.0)) + offset
            tokens = combined(jnp.where(owner == shard, inside, 0))
        else:
            tokens = invert_at(weights, fraction)
    tokens = tokens.astype(jnp.int32)
    column = tokens - offset
    here = (column >= 0) & (column < width)
    picked = jnp.take_along_axis(scaled, jnp.clip(column, 0, width - 1)[:, None], axis=-1)[:, 0]
    return tokens, combined(jnp.where(here, picked, 0.0)) - log_norm
