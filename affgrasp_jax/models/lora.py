"""LoRA adapters for any Flax NNX model built from ``nnx.Linear`` layers, described by one ``LoraConfig``.

``LoraConfig(rank, alpha, dropout, target)`` describes the adapters of either model (and is what a
run config records): ``apply_lora(model, cfg, rngs=...)`` replaces, in place, every ``nnx.Linear``
whose path (``/``-joined, e.g. ``model/layers/3/self_attn/q_proj``) matches the regex ``target``
(``re.search``) by a ``LoRALinear``: ``y = x W + b + dropout(x) A B * alpha / rank``. Each model
names its usual targets (``qwen2_5_vl.TEXT_LORA_TARGET``, ``sam2.lora_target(...)``). The wrapped
layer keeps the same ``kernel``/``bias`` variables under the same names, so checkpoint name maps
and logical axes are unchanged (the adapters take the kernel's); ``A`` (in, rank, random) and
``B`` (rank, out, zeros) are ``LoRAParam`` variables, a type of their own (not an ``nnx.Param``), so
``nnx.split(model, LoRAParam, ...)`` separates what trains from the frozen base and zero-initialised
adapters leave the model's outputs unchanged.

- ``trainable_filter`` / ``split_trainable``: what a trainer updates (the adapters, plus any
  ``nnx.Param`` whose path matches a regex) and the frozen rest.
- ``merge(model)`` / ``unmerge(model)``: fold the adapters into the kernels and back.
- ``set_adapters_enabled(model, False)``: the base model's path (read when tracing).
- ``without_adapters(state)``: the same state with every adapter zeroed, which gives the base
  model's outputs from the same compiled function (the GRPO reference policy, no weight copy).
- ``merged_state(model)``: every variable but the adapters, adapters folded in (for export).
Dropout on the adapter input is active only in ``model.train()`` mode.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from affgrasp_jax.config import ConfigError, check_ranges, number
from affgrasp_jax.models import stacked
from affgrasp_jax.parallel.logical import declare, path_name


@dataclasses.dataclass(frozen=True)
class LoraConfig:
    """Adapters on every ``nnx.Linear`` whose path matches ``target``; ``rank`` 0 means none.

    ``alpha / rank`` scales the adapter's output; ``dropout`` drops adapter inputs in training.
    """

    rank: int = 0
    alpha: float = 16.0
    dropout: float = number(0.0, lt=1)
    target: str = ""

    def __post_init__(self) -> None:
        check_ranges(self, "lora")
        if self.rank and not self.target:
            raise ConfigError("lora.target is empty: name the layers to adapt with a regex of their paths")
        try:
            re.compile(self.target)
        except re.error as err:
            raise ConfigError(f"lora.target {self.target!r} is not a regex: {err}") from err


class LoRAParam(nnx.Variable):
    """A LoRA adapter matrix: trained while the base ``nnx.Param`` weights stay frozen."""


class LoRALinear(nnx.Module):
    """An ``nnx.Linear`` with a low-rank adapter; see the module docstring."""

    def __init__(self, base: nnx.Linear, *, rank: int, alpha: float, dropout: float, rngs: nnx.Rngs) -> None:
        if rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {rank}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"LoRA dropout must be in [0, 1), got {dropout}")
        self.kernel = base.kernel
        self.bias = base.bias
        self.dtype = base.dtype
        self.precision = base.precision
        self.dot_general = base.dot_general
        # stacked layers (models.stacked) have kernels (layers, in, out): one adapter per layer
        *lead, in_features, out_features = base.kernel.get_value().shape
        param_dtype = base.kernel.get_value().dtype
        # A like a Kaiming-uniform init, B zero: the adapter starts as the identity change
        # the adapters shard like the kernel they change, the rank never split
        *axes_lead, axes_in, axes_out = base.kernel.get_metadata().get("logical_axes", (None,) * (len(lead) + 2))
        init = nnx.initializers.he_uniform(batch_axis=tuple(range(len(lead))))
        self.lora_a = declare(
            LoRAParam(init(rngs.params(), (*lead, in_features, rank), param_dtype)), *axes_lead, axes_in, "lora_rank"
        )
        self.lora_b = declare(
            LoRAParam(jnp.zeros((*lead, rank, out_features), param_dtype)), *axes_lead, "lora_rank", axes_out
        )
        kernel = base.kernel.get_metadata()
        if kernel.get("layer_depth") is not None:  # siblings of the kernel in a stacked layer (models.stacked)
            for var in (self.lora_a, self.lora_b):
                var.set_metadata(layer_depth=kernel["layer_depth"], first_layer=kernel.get("first_layer"))
        self.scaling = alpha / rank
        self.dropout = nnx.Dropout(dropout, deterministic=True, rngs=rngs) if dropout > 0 else None
        self.merged = False
        self.adapters_enabled = True

    def delta(self) -> jax.Array:
        """The adapter's change of the kernel, ``A B * alpha / rank``, in the kernel's dtype."""
        a, b = self.lora_a.get_value(), self.lora_b.get_value()
        return (jnp.matmul(a, b, precision=self.precision) * self.scaling).astype(self.kernel.get_value().dtype)

    def _dot(self, x: jax.Array, w: jax.Array) -> jax.Array:
        # the wrapped layer's own dot (same dimension numbers as nnx.Linear), so outputs match it exactly
        return self.dot_general(x, w.astype(x.dtype), (((x.ndim - 1,), (0,)), ((), ())), precision=self.precision)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x.astype(self.dtype or jnp.result_type(x, self.kernel.get_value()))
        y = self._dot(x, self.kernel.get_value())
        if self.bias is not None:
            y = y + self.bias.get_value().astype(y.dtype)
        if self.merged or not self.adapters_enabled:
            return y
        h = x if self.dropout is None else self.dropout(x)
        return y + self._dot(self._dot(h, self.lora_a.get_value()), self.lora_b.get_value()) * self.scaling


def _child(parent: Any, key: Any) -> Any:
    return parent[key] if isinstance(key, int) else getattr(parent, key)


def _set_child(parent: Any, key: Any, value: Any) -> None:
    if isinstance(key, int):
        parent[key] = value
    else:
        setattr(parent, key, value)


def lora_layers(model: nnx.Module) -> list[tuple[str, LoRALinear]]:
    """(path, layer) of every ``LoRALinear`` in ``model``."""
    return [(path_name(p), node) for p, node in nnx.iter_graph(model) if isinstance(node, LoRALinear)]


def _linears(model: nnx.Module) -> list[tuple[tuple, nnx.Linear]]:
    return [(path, node) for path, node in nnx.iter_graph(model) if type(node) is nnx.Linear and path]


def linear_layers(model: nnx.Module) -> list[tuple[str, nnx.Linear]]:
    """(path, layer) of every plain ``nnx.Linear`` of ``model`` (no adapter yet): what ``apply_lora`` can wrap."""
    return [(path_name(path), node) for path, node in _linears(model)]


def layer_names(path: str, layer: nnx.Module) -> list[str]:
    """The per-layer paths of the linear ``layer`` at ``path``: ``[path]``, or one per layer of a
    stacked layer (``model/layers/3/self_attn/q_proj``, ``models.stacked``)."""
    parts = tuple(path.split("/")) + ("kernel",)
    per_layer = stacked.layer_paths(parts, layer.kernel)
    return [path] if per_layer is None else [path_name(p[:-1]) for p in per_layer]


def _targeted(regex: re.Pattern, path: tuple, layer: nnx.Linear) -> bool:
    names = layer_names(path_name(path), layer)
    hits = [bool(regex.search(name)) for name in names]
    if len(names) > 1 and regex.search(path_name(path)):
        return True
    if any(hits) and not all(hits):
        picked = [name for name, hit in zip(names, hits) if hit]
        raise ConfigError(
            f"lora.target {regex.pattern!r} picks {len(picked)} of the {len(names)} stacked layers of "
            f"{path_name(path)} ({picked[0]}, ...): stacked layers take adapters in all of their layers"
        )
    return all(hits)


def apply_lora(model: nnx.Module, cfg: LoraConfig, *, rngs: nnx.Rngs) -> list[str]:
    """Wraps every ``nnx.Linear`` whose path matches ``cfg.target``; returns the wrapped paths.

    A stacked linear (``models.stacked``) is matched by its own path (``model/layers/mlp/up_proj``)
    or by all of its per-layer paths (``model/layers/3/mlp/up_proj``); a target picking only some
    of its layers is a ``ConfigError``. ``cfg.rank`` 0 wraps nothing; a target that matches no
    layer is a ``ConfigError``.
    """
    if not cfg.rank:
        return []
    regex = re.compile(cfg.target)
    targets = [path for path, layer in _linears(model) if _targeted(regex, path, layer)]
    if not targets:
        raise ConfigError(f"lora.target {cfg.target!r} matches no nnx.Linear layer of {type(model).__name__}")
    for path in targets:
        parent = model
        for key in path[:-1]:
            parent = _child(parent, key)
        base = _child(parent, path[-1])
        _set_child(parent, path[-1], LoRALinear(base, rank=cfg.rank, alpha=cfg.alpha, dropout=cfg.dropout, rngs=rngs))
    return [path_name(p) for p in targets]


def trainable_filter(train_extra: str = "") -> Any:
    """The nnx filter of what trains: every ``LoRAParam``, plus ``nnx.Param`` paths matching ``train_extra``."""
    if not train_extra:
        return LoRAParam
    regex = re.compile(train_extra)

    def extra(path: tuple, value: Any) -> bool:
        return isinstance(value, nnx.Param) and bool(regex.search(path_name(path)))

    return nnx.Any(LoRAParam, extra)


def split_trainable(model: nnx.Module, train_extra: str = "") -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """``(graphdef, trainable, frozen)`` of ``model``; ``ConfigError`` when nothing (or no extra) would train."""
    graphdef, trainable, frozen = nnx.split(model, trainable_filter(train_extra), ...)
    count = len(nnx.to_flat_state(trainable))
    adapters = 2 * len(lora_layers(model))
    if not count:
        raise ConfigError(
            f"no parameter is trainable (the model has no LoRA adapters and train_extra "
            f"{train_extra!r} matches nothing)"
        )
    if train_extra and count == adapters:
        raise ConfigError(f"train_extra {train_extra!r} matches no parameter path")
    return graphdef, trainable, frozen


def merge(model: nnx.Module) -> None:
    """Folds every adapter into its kernel (forward then skips the adapter); ``unmerge`` undoes it."""
    for _, layer in lora_layers(model):
        if not layer.merged:
            layer.kernel.set_value(layer.kernel.get_value() + layer.delta())
            layer.merged = True


def unmerge(model: nnx.Module) -> None:
    """Subtracts every merged adapter from its kernel again."""
    for _, layer in lora_layers(model):
        if layer.merged:
            layer.kernel.set_value(layer.kernel.get_value() - layer.delta())
            layer.merged = False


def set_adapters_enabled(model: nnx.Module, enabled: bool) -> None:
    """Switches every adapter on or off (a trace-time setting: jitted callers retrace)."""
    for _, layer in lora_layers(model):
        layer.adapters_enabled = enabled


def without_adapters(state: nnx.State) -> nnx.State:
    """``state`` with every ``LoRAParam`` zeroed: the base model's outputs, same graph, same compiled code."""
    flat = [
        (path, var.replace(jnp.zeros_like(var.get_value())) if isinstance(var, LoRAParam) else var)
        for path, var in nnx.to_flat_state(state)
    ]
    return nnx.from_flat_state(flat)


def merged_state(model: nnx.Module) -> nnx.State:
    """Every variable of ``model`` except the adapters, unmerged adapters folded into their kernels
    (the model is unchanged): the tensors of an exported checkpoint."""
    deltas = {path + "/kernel": layer.delta() for path, layer in lora_layers(model) if not layer.merged}
    flat = [
        (path, var.replace(var.get_value() + deltas[path_name(path)]) if path_name(path) in deltas else var)
        for path, var in nnx.to_flat_state(nnx.state(model, nnx.Not(LoRAParam)))
    ]
    return nnx.from_flat_state(flat)
