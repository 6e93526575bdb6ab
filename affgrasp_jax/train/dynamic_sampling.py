"""DAPO's dynamic sampling for the GRPO trainer: groups without reward spread are dropped and the
batch is refilled from the next prompts.

A group whose G rewards are all equal has advantages 0: it spends a rollout and an update slot on
no signal (with ``beta`` > 0, only on the KL term). With ``dynamic_sampling.enable`` the trainer
keeps the groups with spread (``rl.grpo.groups_with_spread``), draws the next batches of prompts
from the run's data iterator (at most ``max_refills`` more rollouts a step) until it holds
``prompts_per_step`` such groups, and fills any slots still open with placeholder groups that train
nothing (counted in the step's metrics). The refills come from the same iterator as the steps'
batches, so its checkpointed position covers them and a resumed run draws what the uninterrupted
one drew.

``ScoredGroups`` is one or more rollouts' groups with their prompts and rewards; ``take_groups``
and ``join_groups`` select and concatenate them (prompts of different lengths are left-padded to a
common width, as the rollout engine pads them).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from affgrasp_jax import config as C
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout
from affgrasp_jax.rl.grpo import groups_with_spread
from affgrasp_jax.train.chat_batches import ChatBatch


@dataclasses.dataclass(frozen=True)
class DynamicSamplingConfig:
    """``enable`` DAPO's dynamic sampling; ``max_refills`` bounds the extra rollouts of one step."""

    enable: bool = False
    max_refills: int = C.number(4, ge=0)


@dataclasses.dataclass(frozen=True)
class ScoredGroups:
    """Groups of G completions: their ``prompts`` (one row a group), ``rollout`` (G rows a group)
    and per-row ``rewards`` (every component, ``rl.rewards.score``'s dict)."""

    prompts: ChatBatch
    rollout: Rollout
    rewards: dict[str, np.ndarray]

    @property
    def group_size(self) -> int:
        return len(self.rollout.prompt_ids) // len(self.prompts.valid)

    def spread(self) -> np.ndarray:
        """``[groups]`` bool: valid groups whose rewards differ."""
        return np.asarray(groups_with_spread(self.rewards["total"], self.group_size)) & self.prompts.valid


# the Rollout fields with one row per completion
_ROW_FIELDS = ("prompt_ids", "prompt_mask", "completion_ids", "completion_mask", "logprobs", "lengths")


def _left_join(arrays: Sequence[np.ndarray], fill: int) -> np.ndarray:
    """Row blocks ``(rows_i, width_i)`` stacked after left-padding each to the widest with ``fill``."""
    width = max(a.shape[1] for a in arrays)
    return np.concatenate([np.pad(a, ((0, 0), (width - a.shape[1], 0)), constant_values=fill) for a in arrays])


def take_groups(scored: ScoredGroups, groups: np.ndarray, valid: bool = True) -> ScoredGroups:
    """The ``groups`` (indices) of ``scored``; with ``valid`` False they become placeholders."""
    groups = np.asarray(groups, np.int64)
    g, p = scored.group_size, scored.prompts
    rows = (groups[:, None] * g + np.arange(g)).reshape(-1)
    patches = p.pixel_values.reshape(len(p.valid), -1, p.pixel_values.shape[-1])
    prompts = dataclasses.replace(
        p,
        input_ids=p.input_ids[groups],
        attention_mask=p.attention_mask[groups],
        pixel_values=patches[groups].reshape(-1, p.pixel_values.shape[-1]),
        image_grid_thw=p.image_grid_thw[groups],
        targets=[p.targets[i] for i in groups],
        image_sizes=p.image_sizes[groups],
        valid=p.valid[groups] & valid,
        sample_ids=[p.sample_ids[i] for i in groups],
        instructions=[p.instructions[i] for i in groups],
    )
    r = scored.rollout
    rollout = r.replace(
        **{name: np.asarray(getattr(r, name))[rows] for name in _ROW_FIELDS},
        text=None if r.text is None else [r.text[i] for i in rows],
    )
    return ScoredGroups(prompts, rollout, {name: values[rows] for name, values in scored.rewards.items()})


def join_groups(parts: Sequence[ScoredGroups], pad_token_id: int) -> ScoredGroups:
    """``parts`` concatenated in order, their prompts left-padded to one width."""
    ps, rs = [s.prompts for s in parts], [s.rollout for s in parts]
    prompts = ChatBatch(
        input_ids=_left_join([p.input_ids for p in ps], pad_token_id),
        attention_mask=_left_join([p.attention_mask for p in ps], 0),
        pixel_values=np.concatenate([p.pixel_values for p in ps]),
        image_grid_thw=np.concatenate([p.image_grid_thw for p in ps]),
        targets=[t for p in ps for t in p.targets],
        image_sizes=np.concatenate([p.image_sizes for p in ps]),
        valid=np.concatenate([p.valid for p in ps]),
        sample_ids=[i for p in ps for i in p.sample_ids],
        instructions=[i for p in ps for i in p.instructions],
    )
    rollout = rs[0].replace(
        prompt_ids=_left_join([np.asarray(r.prompt_ids) for r in rs], pad_token_id),
        prompt_mask=_left_join([np.asarray(r.prompt_mask) for r in rs], 0),
        **{name: np.concatenate([np.asarray(getattr(r, name)) for r in rs]) for name in _ROW_FIELDS[2:]},
        decode_steps=max(int(np.asarray(r.decode_steps)) for r in rs),
        text=None if any(r.text is None for r in rs) else [t for r in rs for t in r.text],
    )
    rewards = {name: np.concatenate([s.rewards[name] for s in parts]) for name in parts[0].rewards}
    return ScoredGroups(prompts, rollout, rewards)


def fill_with_spread(
    first: ScoredGroups, draw: Callable[[int], ScoredGroups], max_refills: int, pad_token_id: int
) -> tuple[ScoredGroups, dict[str, float]]:
    """As many groups with reward spread as ``first`` holds groups, from ``first`` and then from
    ``draw(1)``, ``draw(2)``, ... (at most ``max_refills`` calls), in the order drawn; open slots are
    filled with ``first``'s groups as placeholders. Returns the groups and the metrics
    ``dynamic/refills`` (draws made) and ``dynamic/placeholder_groups`` (slots left without signal).
    """
    needed = len(first.prompts.valid)
    kept, count, refills, current = [], 0, 0, first
    while True:
        chosen = np.flatnonzero(current.spread())[: needed - count]
        if len(chosen):
            kept.append(take_groups(current, chosen))
            count += len(chosen)
        if count == needed or refills == max_refills:
            break
        refills += 1
        current = draw(refills)
    if count < needed:
        kept.append(take_groups(first, np.arange(needed - count), valid=False))
    joined = kept[0] if len(kept) == 1 else join_groups(kept, pad_token_id)
    return joined, {"dynamic/refills": float(refills), "dynamic/placeholder_groups": float(needed - count)}
