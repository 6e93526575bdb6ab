"""GRPO's advantages and loss against their definitions, and a toy policy that must learn."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from affgrasp_jax.rl.grpo import (
    finished_rows,
    group_advantages,
    groups_with_spread,
    grpo_loss,
    kl_k3,
    truncation_mask,
)

REWARDS = np.asarray([1.0, 0.0, 3.0, 2.0, 5.0, 5.0, 5.0, 5.0, 0.5, 2.5, 1.0, 0.0], np.float32)


@pytest.mark.parametrize(("std", "ddof"), [("unbiased", 1), ("biased", 0)])
def test_advantages_are_the_reward_minus_its_group_mean_over_the_group_std(std, ddof):
    got = np.asarray(group_advantages(REWARDS, 4, std=std))
    groups = REWARDS.reshape(3, 4)
    want = (groups - groups.mean(1, keepdims=True)) / (groups.std(1, ddof=ddof, keepdims=True) + 1e-6)
    np.testing.assert_allclose(got, want.reshape(-1), rtol=1e-5, atol=1e-6)
    assert np.all(got[4:8] == 0)  # a group of equal rewards carries no signal


def test_advantages_without_std_or_with_the_batch_std():
    groups = REWARDS.reshape(3, 4)
    centred = (groups - groups.mean(1, keepdims=True)).reshape(-1)
    np.testing.assert_allclose(np.asarray(group_advantages(REWARDS, 4, std="none")), centred, atol=1e-6)
    batch = np.asarray(group_advantages(REWARDS, 4, std="unbiased", scale="batch"))
    np.testing.assert_allclose(batch, centred / (REWARDS.std(ddof=1) + 1e-6), rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(group_advantages(REWARDS, 1)) == 0)  # groups of one: nothing to compare with
    jitted = jax.jit(group_advantages, static_argnames=("group_size", "std", "scale"))
    np.testing.assert_allclose(np.asarray(jitted(REWARDS, group_size=4)), np.asarray(group_advantages(REWARDS, 4)))


def test_bad_advantage_arguments_are_named():
    with pytest.raises(ValueError, match="do not split into groups of 5"):
        group_advantages(REWARDS, 5)
    with pytest.raises(ValueError, match="std must be"):
        group_advantages(REWARDS, 4, std="sample")


def _batch(seed=0, rows=6, tokens=5):
    rs = np.random.RandomState(seed)
    logps = jnp.asarray(-rs.rand(rows, tokens).astype(np.float32) * 3)
    old = logps + jnp.asarray(rs.randn(rows, tokens).astype(np.float32) * 0.3)
    ref = logps + jnp.asarray(rs.randn(rows, tokens).astype(np.float32) * 0.2)
    adv = jnp.asarray(rs.randn(rows).astype(np.float32))
    mask = jnp.asarray((np.arange(tokens)[None] < rs.randint(1, tokens + 1, rows)[:, None]).astype(np.float32))
    return logps, old, ref, adv, mask


def test_loss_is_the_clipped_objective_plus_beta_k3_averaged_over_tokens():
    logps, old, ref, adv, mask = _batch()
    loss, metrics = grpo_loss(logps, old, ref, adv, mask, clip_eps=0.2, beta=0.04)
    lp, o, r, a, m = (np.asarray(x, np.float64) for x in (logps, old, ref, adv, mask))
    ratio = np.exp(lp - o)
    objective = np.minimum(ratio * a[:, None], np.clip(ratio, 0.8, 1.2) * a[:, None])
    k3 = np.exp(r - lp) - (r - lp) - 1
    per_token = -objective + 0.04 * k3
    np.testing.assert_allclose(float(loss), (per_token * m).sum() / m.sum(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["kl"]), (k3 * m).sum() / m.sum(), rtol=1e-5)
    clipped = ((ratio < 0.8) & (a[:, None] < 0)) | ((ratio > 1.2) & (a[:, None] > 0))
    np.testing.assert_allclose(float(metrics["clip_fraction"]), (clipped * m).sum() / m.sum(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["ratio_mean"]), (ratio * m).sum() / m.sum(), rtol=1e-5)
    # per sequence, then over sequences
    seq, _ = grpo_loss(logps, old, ref, adv, mask, clip_eps=0.2, beta=0.04, aggregation="grpo")
    np.testing.assert_allclose(float(seq), np.mean((per_token * m).sum(1) / m.sum(1)), rtol=1e-5)
    # on one batch, TRL's bnpo is the same token mean as its dapo (the default)
    bnpo, _ = grpo_loss(logps, old, ref, adv, mask, clip_eps=0.2, beta=0.04, aggregation="bnpo")
    np.testing.assert_allclose(float(bnpo), float(loss), rtol=1e-6)


def _objective(ratio, a, low, high):
    return np.minimum(ratio * a[:, None], np.clip(ratio, 1 - low, 1 + high) * a[:, None])


def test_clip_higher_widens_only_the_upper_side():
    """DAPO's clip-higher: ratios clip to [1 - clip_eps, 1 + clip_eps_high]."""
    logps, old, ref, adv, mask = _batch(3)
    old = logps - 0.3 * jnp.sign(jnp.asarray(np.random.RandomState(3).randn(*logps.shape), jnp.float32))
    loss, metrics = grpo_loss(logps, old, None, adv, mask, clip_eps=0.2, beta=0.0, clip_eps_high=0.28)
    lp, o, a, m = (np.asarray(x, np.float64) for x in (logps, old, adv, mask))
    ratio = np.exp(lp - o)  # e^0.3 = 1.35 and e^-0.3 = 0.74: both outside [0.8, 1.28]
    np.testing.assert_allclose(float(loss), (-_objective(ratio, a, 0.2, 0.28) * m).sum() / m.sum(), rtol=1e-5)
    clipped = ((ratio < 0.8) & (a[:, None] < 0)) | ((ratio > 1.28) & (a[:, None] > 0))
    np.testing.assert_allclose(float(metrics["clip_fraction"]), (clipped * m).sum() / m.sum(), rtol=1e-5)
    symmetric, _ = grpo_loss(logps, old, None, adv, mask, clip_eps=0.2, beta=0.0)
    assert float(symmetric) != pytest.approx(float(loss))


def test_sequence_level_ratio_is_gspos_geometric_mean_per_completion():
    logps, old, ref, adv, mask = _batch(4)
    loss, metrics = grpo_loss(logps, old, None, adv, mask, clip_eps=0.2, beta=0.0, ratio_level="sequence")
    lp, o, a, m = (np.asarray(x, np.float64) for x in (logps, old, adv, mask))
    seq = np.exp(((lp - o) * m).sum(1) / np.maximum(m.sum(1), 1))[:, None] * np.ones_like(lp)
    np.testing.assert_allclose(float(loss), (-_objective(seq, a, 0.2, 0.2) * m).sum() / m.sum(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["ratio_mean"]), (seq * m).sum() / m.sum(), rtol=1e-5)


def test_dr_grpo_divides_the_token_sum_by_rows_times_the_width():
    logps, old, ref, adv, mask = _batch(5)
    loss, _ = grpo_loss(logps, old, ref, adv, mask, clip_eps=0.2, beta=0.04, aggregation="dr_grpo")
    lp, o, r, a, m = (np.asarray(x, np.float64) for x in (logps, old, ref, adv, mask))
    per_token = -_objective(np.exp(lp - o), a, 0.2, 0.2) + 0.04 * (np.exp(r - lp) - (r - lp) - 1)
    np.testing.assert_allclose(float(loss), (per_token * m).sum() / (m.shape[0] * m.shape[1]), rtol=1e-5)


def test_on_policy_gradient_is_the_policy_gradient_and_clipping_stops_it():
    logps, _, ref, adv, mask = _batch(1)
    grad = jax.grad(lambda lp: grpo_loss(lp, lp, ref, adv, mask, beta=0.0)[0])(logps)
    # ratio 1: d/dlogp of -ratio * A is -A per token, over the token count
    np.testing.assert_allclose(
        np.asarray(grad), -np.asarray(adv)[:, None] * np.asarray(mask) / float(mask.sum()), rtol=1e-5, atol=1e-7
    )
    pushed = logps + 1.0  # ratio e > 1 + eps: rows with A > 0 are clipped and get no gradient
    grad = np.asarray(jax.grad(lambda lp: grpo_loss(lp, logps, None, adv, mask, beta=0.0)[0])(pushed))
    positive = np.asarray(adv) > 0
    assert np.all(grad[positive] == 0) and np.any(grad[~positive] != 0)


def test_k3_is_zero_at_the_reference_and_positive_elsewhere():
    logps = jnp.asarray([[-1.0, -2.0, -0.5]])
    assert np.all(np.asarray(kl_k3(logps, logps)) == 0)
    assert np.all(np.asarray(kl_k3(logps, logps + jnp.asarray([[0.3, -0.4, 1.0]]))) > 0)
    _, metrics = grpo_loss(logps, logps, logps, jnp.zeros(1), jnp.ones_like(logps))
    assert float(metrics["kl"]) == 0.0


def test_entropy_bonus_lowers_the_loss_and_is_reported():
    logps, old, ref, adv, mask = _batch(2)
    entropy = jnp.full(logps.shape, 2.0)
    base, _ = grpo_loss(logps, old, ref, adv, mask)
    bonus, metrics = grpo_loss(logps, old, ref, adv, mask, entropy=entropy, entropy_coeff=0.1)
    np.testing.assert_allclose(float(base - bonus), 0.2, rtol=1e-5)
    assert float(metrics["entropy"]) == 2.0


def test_bad_loss_inputs_are_named():
    logps, old, ref, adv, mask = _batch()
    with pytest.raises(ValueError, match="needs ref_logps"):
        grpo_loss(logps, old, None, adv, mask, beta=0.1)
    with pytest.raises(AssertionError):
        grpo_loss(logps, old[:, :3], ref, adv, mask)
    with pytest.raises(ValueError, match="aggregation"):
        grpo_loss(logps, old, ref, adv, mask, aggregation="sum")
    with pytest.raises(ValueError, match="ratio_level"):
        grpo_loss(logps, old, ref, adv, mask, ratio_level="batch")


def test_truncated_completions_are_the_rows_not_ending_in_a_stop_token():
    stops = (7, 9)
    ids = jnp.asarray([[3, 7, 0, 0], [3, 4, 5, 6], [9, 0, 0, 0], [0, 0, 0, 0], [3, 4, 5, 9]])
    lengths = np.asarray([2, 4, 1, 0, 4])
    mask = jnp.asarray(np.arange(4)[None] < lengths[:, None], jnp.float32)
    np.testing.assert_array_equal(np.asarray(finished_rows(ids, mask, stops)), [True, False, True, False, True])
    masked = np.asarray(truncation_mask(ids, mask, stops))
    np.testing.assert_array_equal(masked, np.asarray(mask) * np.asarray([1, 0, 1, 0, 1])[:, None])
    jitted = jax.jit(truncation_mask, static_argnums=2)
    np.testing.assert_array_equal(np.asarray(jitted(ids, mask, stops)), masked)


def test_groups_with_spread_are_those_whose_rewards_differ():
    np.testing.assert_array_equal(np.asarray(groups_with_spread(REWARDS, 4)), [True, False, True])
    np.testing.assert_array_equal(np.asarray(groups_with_spread(REWARDS, 2)), [True, True, False, False, True, True])
    with pytest.raises(ValueError, match="groups of 5"):
        groups_with_spread(REWARDS, 5)


# A toy policy whose expected reward is known in closed form: a softmax over 5 answers of fixed
# rewards, one token per completion. GRPO on it must raise E[r] = sum_k p_k r_k, and must lower it
# when the advantages' sign is flipped.
ANSWER_REWARDS = jnp.asarray([0.0, 1.0, 0.2, 3.0, 0.5])
PROMPTS, GROUP = 8, 8


def _expected_reward(theta):
    return float(jnp.sum(jax.nn.softmax(theta) * ANSWER_REWARDS))


@jax.jit
def _toy_step(theta, key, sign):
    logits = jnp.broadcast_to(theta, (PROMPTS * GROUP, theta.shape[0]))
    answers = jax.random.categorical(key, logits)
    old = jax.nn.log_softmax(theta)[answers][:, None]
    advantages = sign * group_advantages(ANSWER_REWARDS[answers], GROUP)
    mask = jnp.ones((PROMPTS * GROUP, 1))

    def loss(t):
        logps = jax.nn.log_softmax(t)[answers][:, None]
        return grpo_loss(logps, old, old, advantages, mask, beta=0.01)[0]

    return theta - 0.5 * jax.grad(loss)(theta)


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["advantages", "flipped"])
def test_a_toy_policy_learns_and_the_flipped_sign_unlearns(sign):
    theta = jnp.zeros(5)
    start = _expected_reward(theta)
    keys = jax.random.split(jax.random.key(0), 10)
    for key in keys:
        theta = _toy_step(theta, key, sign)
    end = _expected_reward(theta)
    print(f"toy policy, advantage sign {sign:+.0f}: E[r] {start:.3f} -> {end:.3f}")
    if sign > 0:
        assert end > start + 0.5 and int(jnp.argmax(theta)) == 3
    else:
        assert end < start - 0.2
