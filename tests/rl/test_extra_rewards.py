"""The user's own rewards (``rewards.extra``): loaded by name, called in TRL's convention, weighted
into the total, reported per component, and every mistake named."""

from __future__ import annotations

import dataclasses
import textwrap

import numpy as np
import pytest

from affgrasp_jax.config import ConfigError
from affgrasp_jax.rl.adapters import trl_reward_func
from affgrasp_jax.rl.extra_rewards import load_reward
from affgrasp_jax.rl.rewards import RewardConfig, score
from affgrasp_jax.train.grpo import reward_metrics

RESPONSES = ["<think>a</think><answer>[]</answer>", "no answer at all", "<think>b b</think><answer>x</answer>"]
TARGETS = [[{"bbox": [1, 1, 5, 5], "point": [3, 3]}]] * 3
SIZES = [(10.0, 10.0)] * 3
PROMPTS = ["open the drawer", "pour the tea", "cut it"]

USER_REWARDS = '''
def length_bonus(prompts, completions, targets, image_size, **kwargs):
    """TRL's convention: one float per completion."""
    assert len(prompts) == len(completions) == len(targets) == len(image_size)
    return [len(c) / 100 for c in completions]


def mentions_prompt(prompts, completions, **kwargs):
    return [None if not p else float(p.split()[0] in c) for p, c in zip(prompts, completions)]


def wrong_length(completions, **kwargs):
    return [1.0]


def not_finite(completions, **kwargs):
    return [float("nan")] * len(completions)
'''


@pytest.fixture()
def user_file(tmp_path):
    path = tmp_path / "my_rewards.py"
    path.write_text(textwrap.dedent(USER_REWARDS))
    return path


def test_extra_rewards_are_weighted_into_the_total_and_reported(user_file):
    base = score(RESPONSES, TARGETS, SIZES, prompts=PROMPTS)
    cfg = RewardConfig(extra=(f"{user_file}:length_bonus", f"{user_file}:mentions_prompt"), extra_weights=(2.0, 0.5))
    got = score(RESPONSES, TARGETS, SIZES, cfg, prompts=PROMPTS)
    bonus = np.asarray([len(r) / 100 for r in RESPONSES], np.float32)
    mentions = np.asarray([0.0, 0.0, 0.0], np.float32)
    np.testing.assert_allclose(got["extra/length_bonus"], bonus, rtol=1e-6)
    np.testing.assert_allclose(got["extra/mentions_prompt"], mentions)
    np.testing.assert_allclose(got["total"], base["total"] + 2.0 * bonus + 0.5 * mentions, rtol=1e-6)
    for name in ("accuracy", "answer_format", "thinking_format"):
        np.testing.assert_array_equal(got[name], base[name])
    metrics = reward_metrics(got, np.ones(3, bool))
    assert metrics["reward/extra/length_bonus"] == pytest.approx(float(bonus.mean()))
    # the TRL adapter passes its prompts through, and its total holds the extras
    trl = trl_reward_func(cfg)(prompts=PROMPTS, completions=RESPONSES, targets=TARGETS, image_size=SIZES)
    np.testing.assert_allclose(trl, got["total"], rtol=1e-6)


def test_an_importable_module_and_default_weights(user_file, monkeypatch):
    monkeypatch.syspath_prepend(str(user_file.parent))
    cfg = RewardConfig(extra=("my_rewards:length_bonus", f"{user_file}:length_bonus"))
    got = score(RESPONSES, TARGETS, SIZES, cfg, prompts=PROMPTS)
    assert set(got) >= {"extra/length_bonus", "extra/length_bonus_2"}
    np.testing.assert_allclose(got["extra/length_bonus"], got["extra/length_bonus_2"])
    base = score(RESPONSES, TARGETS, SIZES)["total"]
    np.testing.assert_allclose(got["total"], base + 2 * got["extra/length_bonus"], rtol=1e-6)


def test_mistakes_are_named(user_file):
    with pytest.raises(ConfigError, match="expected module:function"):
        RewardConfig(extra=("no_colon",))
    with pytest.raises(ConfigError, match="2 weights for 1"):
        RewardConfig(extra=(f"{user_file}:length_bonus",), extra_weights=(1.0, 2.0))
    with pytest.raises(ConfigError, match="cannot import 'no_such_module_xyz'"):
        load_reward("no_such_module_xyz:f")
    with pytest.raises(ConfigError, match="has no function 'missing'"):
        load_reward(f"{user_file}:missing")
    with pytest.raises(ConfigError, match="no file"):
        load_reward(f"{user_file.parent / 'absent.py'}:f")
    for name, message in (("wrong_length", "returned 1 values for 3"), ("not_finite", "non-finite")):
        cfg = dataclasses.replace(RewardConfig(), extra=(f"{user_file}:{name}",))
        with pytest.raises(ValueError, match=message):
            score(RESPONSES, TARGETS, SIZES, cfg)
