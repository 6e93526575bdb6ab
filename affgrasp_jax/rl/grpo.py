"""GRPO's algorithm as pure functions of arrays: group-relative advantages and the clipped loss.

Nothing here knows a model, a trainer or a dataset, so any JAX trainer can import it.

- ``group_advantages``: each completion's reward relative to the other completions of its prompt,
  ``(r - group mean) / (std + eps)`` (the paper's A_i), with the std of the group (GRPO), of the
  whole batch, or none at all (Dr. GRPO).
- ``grpo_loss``: per token, the PPO clipped ratio objective against the old policy's log-probs
  (the rollout's: the first update on a rollout has ratio 1, later ones, ``num_iterations`` > 1,
  see the drift), plus ``beta`` times the k3 estimator of KL(pi || pi_ref),
  ``exp(ref - logp) - (ref - logp) - 1``, minus an optional entropy bonus. The ratio is clipped to
  ``[1 - clip_eps, 1 + clip_eps_high]`` (DAPO's clip-higher when ``clip_eps_high`` > ``clip_eps``)
  and taken per token, or per sequence (``ratio_level`` ``sequence``: GSPO's ``exp`` of the mean
  token log-ratio, shared by the sequence's tokens). The token losses aggregate as TRL's
  ``loss_type`` does: ``dapo`` and ``bnpo`` average over the unmasked tokens (on one batch they are
  the same; over micro-batches ``dapo`` stays the whole batch's token mean and ``bnpo`` averages the
  chunks' token means), ``grpo`` averages per sequence, then over the sequences that have tokens,
  and ``dr_grpo`` sums and divides by rows x the completion width (Dr. GRPO's constant normaliser).
- ``finished_rows`` / ``truncation_mask``: which completions ended with a stop token, and the
  completion mask with the cut-off ones zeroed (DAPO's masking of truncated completions: they train
  nothing, while their rewards still count in their group's advantages).
- ``groups_with_spread``: the groups whose rewards differ (DAPO's dynamic sampling keeps only those:
  a group of equal rewards has advantages 0 and carries no signal).

Arrays are ``[rows, tokens]`` with rows ordered group by group (row ``b * G + g`` is completion g
of prompt b, as the rollout engine returns them). Both functions are jittable (their string
options are static) and ``grpo_loss`` is differentiable in ``logps``.
"""

from __future__ import annotations

from typing import Literal, get_args

import chex
import jax
import jax.numpy as jnp

Std = Literal["unbiased", "biased", "none"]
Scale = Literal["group", "batch"]
Aggregation = Literal["dapo", "bnpo", "grpo", "dr_grpo"]
RatioLevel = Literal["token", "sequence"]


def group_advantages(
    rewards: jax.Array, group_size: int, eps: float = 1e-6, std: Std = "unbiased", scale: Scale = "group"
) -> jax.Array:
    """Advantages ``(r - mean of r's group) / (std + eps)`` of a flat ``[B * G]`` reward array.

    ``std`` is the estimator ("unbiased": ``ddof=1``, as the GRPO code the paper follows;
    "biased": ``ddof=0``) or "none" to only centre the rewards (Dr. GRPO). ``scale`` says where the
    std is taken: within each ``group`` of ``group_size`` rewards, or over the whole ``batch``
    (the std of every reward, a scale shared by all groups). A group whose rewards are all equal
    gets advantages 0: it carries no signal.
    """
    rewards = jnp.asarray(rewards)
    chex.assert_rank(rewards, 1)
    if group_size < 1 or rewards.shape[0] % group_size:
        raise ValueError(f"{rewards.shape[0]} rewards do not split into groups of {group_size}")
    if std not in ("unbiased", "biased", "none") or scale not in ("group", "batch"):
        raise ValueError(f"std must be unbiased, biased or none and scale group or batch, got {std!r}, {scale!r}")
    grouped = rewards.astype(jnp.float32).reshape(-1, group_size)
    centred = grouped - grouped.mean(axis=1, keepdims=True)
    if std == "none":
        return centred.reshape(-1)
    ddof = 1 if std == "unbiased" else 0
    sample = grouped if scale == "group" else grouped.reshape(1, -1)
    count = sample.shape[1]
    if count - ddof < 1:  # one sample has no spread: it is centred to 0 and stays 0
        spread = jnp.zeros((sample.shape[0], 1), jnp.float32)
    else:
        spread = jnp.std(sample, axis=1, keepdims=True, ddof=ddof)
    return (centred / (spread + eps)).reshape(-1)


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``values`` over the entries where ``mask`` is 1 (0 when there are none)."""
    mask = mask.astype(values.dtype)
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def kl_k3(logps: jax.Array, ref_logps: jax.Array) -> jax.Array:
    """Per-token k3 estimate of KL(pi || pi_ref) from the sampled tokens: ``exp(d) - d - 1``, ``d = ref - logp``.

    Unbiased for samples of pi, never negative, 0 where the two log-probs agree.
    """
    d = ref_logps - logps
    return jnp.exp(d) - d - 1.0


def grpo_loss(
    logps: jax.Array,
    old_logps: jax.Array,
    ref_logps: jax.Array | None,
    advantages: jax.Array,
    mask: jax.Array,
    clip_eps: float = 0.2,
    beta: float = 0.01,
    aggregation: Aggregation = "dapo",
    entropy: jax.Array | None = None,
    entropy_coeff: float = 0.0,
    clip_eps_high: float | None = None,
    ratio_level: RatioLevel = "token",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The GRPO loss of one batch and its metrics (see the module docstring).

    ``logps`` ``[rows, tokens]`` are the policy's log-probs of the sampled tokens (the only input
    differentiated), ``old_logps`` the rollout's, ``ref_logps`` the reference policy's (may be
    ``None`` when ``beta`` is 0), ``advantages`` ``[rows]``, ``mask`` ``[rows, tokens]`` 1 on the
    completion tokens; ``entropy`` ``[rows, tokens]`` (optional) the policy's per-token entropy,
    rewarded with ``entropy_coeff``; ``clip_eps_high`` the upper clip (default ``clip_eps``);
    ``ratio_level`` per ``token`` or per ``sequence`` (GSPO). Metrics (token means): ``kl``,
    ``clip_fraction`` (tokens whose clipped term is the one in force), ``ratio_mean``, and
    ``entropy`` when given.
    """
    chex.assert_rank([logps, old_logps, mask], 2)
    chex.assert_equal_shape([logps, old_logps, mask])
    chex.assert_shape(advantages, (logps.shape[0],))
    if beta and ref_logps is None:
        raise ValueError("beta > 0 needs ref_logps (the reference policy's log-probs)")
    if aggregation not in get_args(Aggregation):
        raise ValueError(f"aggregation must be one of {get_args(Aggregation)}, got {aggregation!r}")
    if ratio_level not in ("token", "sequence"):
        raise ValueError(f"ratio_level must be token or sequence, got {ratio_level!r}")
    high = clip_eps if clip_eps_high is None else clip_eps_high
    logps = logps.astype(jnp.float32)
    mask = mask.astype(jnp.float32)
    old = jax.lax.stop_gradient(old_logps.astype(jnp.float32))
    adv = jax.lax.stop_gradient(advantages.astype(jnp.float32))[:, None]
    log_ratio = logps - old
    if ratio_level == "sequence":  # one ratio per completion, the geometric mean of its tokens'
        log_ratio = jnp.sum(log_ratio * mask, axis=1, keepdims=True) / jnp.maximum(mask.sum(1, keepdims=True), 1.0)
        log_ratio = jnp.broadcast_to(log_ratio, logps.shape)
    ratio = jnp.exp(log_ratio)
    clipped_ratio = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + high)
    per_token = -jnp.minimum(ratio * adv, clipped_ratio * adv)
    metrics = {
        "clip_fraction": masked_mean(
            (((ratio < 1.0 - clip_eps) & (adv < 0)) | ((ratio > 1.0 + high) & (adv > 0))).astype(jnp.float32), mask
        ),
        "ratio_mean": masked_mean(ratio, mask),
    }
    if ref_logps is not None:
        kl = kl_k3(logps, jax.lax.stop_gradient(ref_logps.astype(jnp.float32)))
        metrics["kl"] = masked_mean(kl, mask)
        if beta:
            per_token = per_token + beta * kl
    if entropy is not None:
        chex.assert_equal_shape([entropy, logps])
        metrics["entropy"] = masked_mean(entropy.astype(jnp.float32), mask)
        if entropy_coeff:
            per_token = per_token - entropy_coeff * entropy.astype(jnp.float32)
    if aggregation in ("dapo", "bnpo"):
        loss = masked_mean(per_token, mask)
    elif aggregation == "dr_grpo":
        loss = jnp.sum(per_token * mask) / (mask.shape[0] * mask.shape[1])
    else:
        lengths = mask.sum(axis=1)
        per_row = jnp.sum(per_token * mask, axis=1) / jnp.maximum(lengths, 1.0)
        loss = jnp.sum(per_row) / jnp.maximum(jnp.sum(lengths > 0), 1)
    return loss, metrics


def finished_rows(completion_ids: jax.Array, completion_mask: jax.Array, stop_ids: tuple[int, ...]) -> jax.Array:
    """``[rows]`` bool: the completions whose last unmasked token is one of ``stop_ids`` (an empty
    completion has not finished)."""
    chex.assert_rank([completion_ids, completion_mask], 2)
    chex.assert_equal_shape([completion_ids, completion_mask])
    lengths = jnp.sum(completion_mask.astype(jnp.int32), axis=1)
    last = jnp.take_along_axis(completion_ids, jnp.maximum(lengths - 1, 0)[:, None], axis=1)[:, 0]
    return (lengths > 0) & jnp.isin(last, jnp.asarray(stop_ids, completion_ids.dtype))


def truncation_mask(completion_ids: jax.Array, completion_mask: jax.Array, stop_ids: tuple[int, ...]) -> jax.Array:
    """``completion_mask`` with the rows that did not finish (``finished_rows``: cut off at the token
    budget) zeroed, so the loss sees only completions that ended."""
    keep = finished_rows(completion_ids, completion_mask, stop_ids)
    return completion_mask * keep[:, None].astype(completion_mask.dtype)


def groups_with_spread(rewards: jax.Array, group_size: int) -> jax.Array:
    """``[groups]`` bool of a flat ``[groups * group_size]`` reward array: the groups whose rewards
    are not all equal."""
    rewards = jnp.asarray(rewards)
    chex.assert_rank(rewards, 1)
    if group_size < 1 or rewards.shape[0] % group_size:
        raise ValueError(f"{rewards.shape[0]} rewards do not split into groups of {group_size}")
    grouped = rewards.reshape(-1, group_size)
    return jnp.any(grouped != grouped[:, :1], axis=1)
