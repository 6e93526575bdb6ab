"""The rewards in the calling conventions of the field's RL trainers: TRL, tunix, veRL and EasyR1.

Every adapter returns exactly what ``rewards.score`` gives for the same responses, and scores a
batch in one ``score`` call (one run of the jitted core), never one sample at a time. A sample's
ground truth is its true items, ``targets`` (a list of ``{"bbox": [x1, y1, x2, y2], "point": [x,
y], "aff_methods": [...], "aff_parts": [...]}`` dicts, or that list as a JSON string), and the
``image_size`` (width, height) their coordinates refer to.

- TRL's ``GRPOTrainer`` and tunix's GRPO learner call a reward function with keyword arguments,
  ``f(prompts=..., completions=..., **columns) -> list[float]``, the dataset's other columns
  passed by name: ``trl_reward_func`` and ``tunix_reward_fn`` read ``targets`` and ``image_size``.
  A completion is its text, or (TRL's conversational datasets) a list of messages whose last one
  holds the answer.
- veRL's reward managers call ``compute_score(data_source, solution_str, ground_truth,
  extra_info)`` per sample (``verl_compute_score``), or the batch reward manager
  ``compute_score(data_sources=..., solution_strs=..., ground_truths=..., extra_infos=...)``
  (``verl_batch_compute_score``); a score is a dict whose ``score`` is the reward and whose other
  keys are logged.
- EasyR1 calls ``compute_score(reward_inputs)``: with ``reward_type=batch`` a list of dicts with
  ``response``, ``response_length`` and ``ground_truth``, answered by a list of dicts whose
  ``overall`` is the reward; with ``sequential``, one dict for one dict.

For veRL and EasyR1 the ground truth is one value per sample, the JSON string (or dict)
``{"targets": [...], "image_size": [w, h]}``. JAX runs where it finds a device: in a PyTorch
trainer on a GPU, set ``JAX_PLATFORMS=cpu`` before the first import so that the rewards take no
GPU memory (they are small integer and float arrays; the CPU scores thousands a second).
"""

from __future__ import annotations

import json
from typing import Any, Callable, Sequence

import numpy as np

from affgrasp_jax.rl.rewards import COMPONENTS, RewardConfig, score

ColumnsReward = Callable[..., list[float]]


def trl_reward_func(cfg: RewardConfig | None = None, component: str = "total") -> ColumnsReward:
    """A reward function for TRL's ``GRPOTrainer(reward_funcs=...)``: ``component`` of ``score``
    (``total``, or one of ``rewards.COMPONENTS`` to log or weigh it apart), named
    ``affgrasp_<component>`` as TRL names its logged reward by the function's name."""
    return _columns_reward(cfg, component)


def tunix_reward_fn(cfg: RewardConfig | None = None, component: str = "total") -> ColumnsReward:
    """A reward function for tunix's ``GrpoLearner(reward_fns=...)``: the same convention as TRL's
    (``prompts``, ``completions`` as texts, the other columns by name)."""
    return _columns_reward(cfg, component)


def verl_compute_score(
    data_source: Any, solution_str: str, ground_truth: Any, extra_info: Any = None, cfg: RewardConfig | None = None
) -> dict[str, float]:
    """veRL's per-sample ``compute_score``: ``{"score": total, <component>: value, ...}``."""
    return _scored([solution_str], [ground_truth], cfg, "score")[0]


def verl_batch_compute_score(
    data_sources: Sequence[Any],
    solution_strs: Sequence[str],
    ground_truths: Sequence[Any],
    extra_infos: Sequence[Any] | None = None,
    cfg: RewardConfig | None = None,
) -> list[dict[str, float]]:
    """veRL's batch ``compute_score`` (``reward_model.reward_manager=batch``): one dict per sample."""
    return _scored(list(solution_strs), list(ground_truths), cfg, "score")


def easyr1_reward_function(
    reward_inputs: list[dict[str, Any]] | dict[str, Any], cfg: RewardConfig | None = None
) -> list[dict[str, float]] | dict[str, float]:
    """EasyR1's ``compute_score``: ``{"overall": total, <component>: value, ...}`` per input; a
    list for ``reward_type=batch``, one dict for ``sequential``."""
    batch = isinstance(reward_inputs, list)
    inputs = reward_inputs if batch else [reward_inputs]
    scored = _scored([r["response"] for r in inputs], [r["ground_truth"] for r in inputs], cfg, "overall")
    return scored if batch else scored[0]


def _columns_reward(cfg: RewardConfig | None, component: str) -> ColumnsReward:
    if component not in (*COMPONENTS, "total"):
        raise ValueError(f"component must be 'total' or one of {', '.join(COMPONENTS)}, got {component!r}")

    def reward(
        prompts: Sequence[Any] | None = None,
        completions: Sequence[Any] = (),
        targets: Sequence[Any] = (),
        image_size: Sequence[Sequence[float]] = (),
        **_: Any,
    ) -> list[float]:
        texts = [_text(completion, f"completions[{i}]") for i, completion in enumerate(completions)]
        items = [_items(value, f"targets[{i}]") for i, value in enumerate(targets)]
        asked = None if prompts is None else [_text(prompt, f"prompts[{i}]") for i, prompt in enumerate(prompts)]
        rewards = score(texts, items, [tuple(size) for size in image_size], cfg, asked)
        return rewards[component].astype(float).tolist()

    reward.__name__ = reward.__qualname__ = f"affgrasp_{component}"
    return reward


def _scored(texts: list[str], truths: list[Any], cfg: RewardConfig | None, total: str) -> list[dict[str, float]]:
    """One ``score`` call over the batch, as one dict per sample (``total`` names the weighted sum)."""
    parsed = [_ground_truth(truth, f"ground_truth[{i}]") for i, truth in enumerate(truths)]
    rewards = score(texts, [items for items, _ in parsed], [size for _, size in parsed], cfg)
    return [
        {total: float(rewards["total"][i]), **{name: float(v[i]) for name, v in rewards.items() if name != "total"}}
        for i in range(len(texts))
    ]


def _text(completion: Any, where: str) -> str:
    """A completion's text: the string itself, or the content of the last of its chat messages."""
    if isinstance(completion, str):
        return completion
    if isinstance(completion, (list, tuple)) and completion and isinstance(completion[-1], dict):
        content = completion[-1].get("content")
        if isinstance(content, str):
            return content
        if isinstance(content, list):  # multimodal message parts: the text ones, in order
            return "".join(part.get("text", "") for part in content if isinstance(part, dict))
    raise ValueError(f"{where}: expected a string or a list of chat messages, got {type(completion).__name__}")


def _items(value: Any, where: str) -> list[dict[str, Any]]:
    """A sample's true items from a list of dicts or its JSON string. A dataset library stores
    items of unequal keys as structs with ``None`` in the missing fields: those keys are dropped."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except (ValueError, RecursionError) as err:
            raise ValueError(f"{where}: not a JSON list of target items ({err})") from None
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or not all(isinstance(item, dict) for item in value):
        raise ValueError(f"{where}: expected a list of target items (dicts with bbox and point)")
    return [{key: field for key, field in item.items() if field is not None} for item in value]


def _ground_truth(value: Any, where: str) -> tuple[list[dict[str, Any]], tuple[float, float]]:
    """``(items, image_size)`` of ``{"targets": [...], "image_size": [w, h]}`` or its JSON string."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except (ValueError, RecursionError) as err:
            raise ValueError(f"{where}: not JSON ({err})") from None
    if not isinstance(value, dict) or "targets" not in value or "image_size" not in value:
        raise ValueError(f'{where}: expected {{"targets": [...], "image_size": [w, h]}}')
    size = value["image_size"]
    if not isinstance(size, (list, tuple, np.ndarray)) or len(size) != 2:
        raise ValueError(f"{where}: image_size must be [width, height], got {size!r}")
    return _items(value["targets"], f"{where}.targets"), (size[0], size[1])
