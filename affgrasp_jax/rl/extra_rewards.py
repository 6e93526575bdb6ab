"""A user's own reward functions beside the built-in components (``RewardConfig.extra``).

A function is named as ``module:function`` (an importable module) or ``path/to/file.py:function``
(a file, loaded once) and follows TRL's reward-function convention, so one written for TRL's
``GRPOTrainer`` works here unchanged: it is called with keyword arguments ``prompts`` (the
instructions), ``completions`` (the responses' texts) and the sample columns ``targets`` (each
sample's true items) and ``image_size`` ((width, height) each), and returns one float per
completion (``None``: no opinion, scored 0). ``RewardConfig.extra_weights`` weigh them into the
total (TRL's ``reward_weights``; empty: 1 each); each is also returned under ``extra/<function>``
so the trainers log it beside the built-in components.

A function is called once per batch, on the host, outside any jitted program; in a multi-process
run every process calls it on the same batch, so it must be deterministic.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from affgrasp_jax.config import ConfigError

ExtraReward = Callable[..., Sequence[Any]]
PREFIX = "extra/"


def check_spec(spec: str) -> None:
    """Raises ``ConfigError`` when ``spec`` is not of the form ``module:function`` or ``file.py:function``."""
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name.isidentifier():
        raise ConfigError(f"rewards.extra {spec!r}: expected module:function or path/to/file.py:function")


@functools.lru_cache(maxsize=None)
def load_reward(spec: str) -> ExtraReward:
    """The function ``spec`` names; ``ConfigError`` naming what is missing."""
    check_spec(spec)
    target, _, name = spec.rpartition(":")
    if target.endswith(".py"):
        path = Path(target).expanduser().resolve()
        if not path.is_file():
            raise ConfigError(f"rewards.extra {spec!r}: no file {path}")
        module_name = f"affgrasp_extra_rewards.{path.stem}_{abs(hash(str(path)))}"
        loader = importlib.util.spec_from_file_location(module_name, path)
        if loader is None or loader.loader is None:
            raise ConfigError(f"rewards.extra {spec!r}: {path} cannot be loaded as Python")
        module = importlib.util.module_from_spec(loader)
        sys.modules[module_name] = module
        try:
            loader.loader.exec_module(module)
        except Exception as err:
            del sys.modules[module_name]
            raise ConfigError(f"rewards.extra {spec!r}: {path} raised {type(err).__name__}: {err}") from err
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as err:
            raise ConfigError(f"rewards.extra {spec!r}: cannot import {target!r} ({err})") from err
    function = getattr(module, name, None)
    if not callable(function):
        raise ConfigError(f"rewards.extra {spec!r}: {target} has no function {name!r}")
    return function


def component_names(specs: Sequence[str]) -> list[str]:
    """``extra/<function>`` per spec, numbered where two functions share a name."""
    names: list[str] = []
    for spec in specs:
        base = PREFIX + spec.rpartition(":")[2]
        name, n = base, 2
        while name in names:
            name, n = f"{base}_{n}", n + 1
        names.append(name)
    return names


def extra_scores(
    specs: Sequence[str],
    prompts: Sequence[str] | None,
    completions: Sequence[str],
    targets: Sequence[Sequence[dict[str, Any]]],
    image_sizes: np.ndarray,
) -> dict[str, np.ndarray]:
    """``{extra/<function>: [B] float32}``: each function of ``specs`` called once on the batch."""
    n = len(completions)
    columns = {
        "prompts": None if prompts is None else list(prompts),
        "completions": list(completions),
        "targets": [list(t) for t in targets],
        "image_size": [tuple(float(v) for v in size) for size in image_sizes],
    }
    out = {}
    for spec, name in zip(specs, component_names(specs)):
        values = load_reward(spec)(**columns)
        try:
            values = [0.0 if v is None else float(v) for v in values]
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"rewards.extra {spec!r} must return floats (or None), one per completion: {err}"
            ) from None
        if len(values) != n:
            raise ValueError(f"rewards.extra {spec!r} returned {len(values)} values for {n} completions")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"rewards.extra {spec!r} returned a non-finite value")
        out[name] = np.asarray(values, np.float32)
    return out
