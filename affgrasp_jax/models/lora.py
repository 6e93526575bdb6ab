"""LoRA adapters for any Flax NNX model built from ``nnx.Linear`` layers.

``apply_lora(model, pattern, rank=8, alpha=16, dropout=0.0, rngs=...)`` replaces, in place, every
``nnx.Linear`` whose path (``/``-joined, e.g. ``model/layers/3/self_attn/q_proj``) matches the regex
``pattern`` (``re.search``) by a ``LoRALinear``: ``y = x W + b + dropout(x) A B * alpha / rank``.
The wrapped layer keeps the same ``kernel``/``bias`` variables under the same names, so checkpoint
name maps and partition rules are unchanged; ``A`` (in, rank, random) and ``B`` (rank, out, zeros)
are ``LoRAParam`` variables, a type of their own (not an ``nnx.Param``), so
``nnx.split(model, LoRAParam, ...)`` separates what trains from the frozen base and zero-initialised
adapters leave the model's outputs unchanged.

- ``merge(model)`` / ``unmerge(model)``: fold the adapters into the kernels and back.
- ``set_adapters_enabled(model, False)``: the base model's path (read when tracing).
- ``without_adapters(state)``: the same state with every adapter zeroed, which gives the base
  model's outputs from the same compiled function (the GRPO reference policy, no weight copy).
- ``merged_state(model)``: the ``nnx.Param`` state with adapters folded in (for export).
Dropout on the adapter input is active only in ``model.train()`` mode.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx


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
        in_features, out_features = base.kernel.get_value().shape
        param_dtype = base.kernel.get_value().dtype
        # A like a Kaiming-uniform init, B zero: the adapter starts as the identity change
        self.lora_a = LoRAParam(nnx.initializers.he_uniform()(rngs.params(), (in_features, rank), param_dtype))
        self.lora_b = LoRAParam(jnp.zeros((rank, out_features), param_dtype))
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


def _path_name(path: tuple) -> str:
    return "/".join(str(p) for p in path)


def _child(parent: Any, key: Any) -> Any:
    return parent[key] if isinstance(key, int) else getattr(parent, key)


def _set_child(parent: Any, key: Any, value: Any) -> None:
    if isinstance(key, int):
        parent[key] = value
    else:
        setattr(parent, key, value)


def lora_layers(model: nnx.Module) -> list[tuple[str, LoRALinear]]:
    """(path, layer) of every ``LoRALinear`` in ``model``."""
    return [(_path_name(p), node) for p, node in nnx.iter_graph(model) if isinstance(node, LoRALinear)]


def apply_lora(
    model: nnx.Module, pattern: str, *, rank: int = 8, alpha: float = 16.0, dropout: float = 0.0, rngs: nnx.Rngs
) -> list[str]:
    """Wraps every ``nnx.Linear`` whose path matches ``pattern``; returns the wrapped paths (error if none)."""
    regex = re.compile(pattern)
    targets = [
        path for path, node in nnx.iter_graph(model)
        if type(node) is nnx.Linear and path and regex.search(_path_name(path))
    ]
    if not targets:
        raise ValueError(f"LoRA pattern {pattern!r} matches no nnx.Linear layer of {type(model).__name__}")
    for path in targets:
        parent = model
        for key in path[:-1]:
            parent = _child(parent, key)
        base = _child(parent, path[-1])
        _set_child(parent, path[-1], LoRALinear(base, rank=rank, alpha=alpha, dropout=dropout, rngs=rngs))
    return [_path_name(p) for p in targets]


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
    """The model's ``nnx.Param`` state with unmerged adapters folded into their kernels (model unchanged)."""
    deltas = {path + "/kernel": layer.delta() for path, layer in lora_layers(model) if not layer.merged}
    flat = [
        (path, var.replace(var.get_value() + deltas[_path_name(path)]) if _path_name(path) in deltas else var)
        for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param))
    ]
    return nnx.from_flat_state(flat)
