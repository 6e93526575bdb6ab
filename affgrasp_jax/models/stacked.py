"""Layers of one shape stacked along a leading axis and run by one ``jax.lax.scan``.

A tower of N equal layers kept as N modules puts N copies of the layer into every program, so
compile time and the compiler's host memory grow with depth. ``stack`` builds the N layers as one
module whose every variable has a leading ``layers`` axis (logical axis ``"layers"``, never split),
and ``scan`` runs a layer body over it: the program holds the layer once. A stacked variable's path
has no layer index (``model/layers/self_attn/q_proj/kernel``, shape (layers, in, out)); its
metadata ``layer_depth`` (how many path parts follow the stack) gives back the per-layer paths
(``model/layers/3/self_attn/q_proj/kernel``, ``layer_paths``), which is how checkpoint names, PEFT
module names and LoRA targets keep their per-layer spelling.

``scan(..., unroll=True)`` emits the same computation with the loop unrolled (one layer body per
layer, each reading its layer's arrays), for comparing the two and for backends where a loop costs.
A program that runs unrolled layers inside a loop of its own (the rollout's decode) can ``unstack``
their state once before that loop: each layer then reads an array of its own, where XLA:CPU would
copy a row out of every stacked array at every trip (accelerators read the row in place).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

LAYERS_AXIS = "layers"


def stack(
    make: Callable[[nnx.Rngs], nnx.Module], count: int, rngs: nnx.Rngs, *, first: int | None = None
) -> nnx.Module:
    """``count`` layers ``make(rngs)`` as one module with a leading ``layers`` axis on every variable.

    Each layer is initialised from its own key split from ``rngs.params()``. ``first``: the stack
    is one run of a longer list of layers (``blocks/2`` holding blocks 4 to 9): its layers' paths
    are numbered from ``first`` in place of the stack's own key (``blocks/4/...``, ``blocks/5/...``).
    """
    keys = jax.random.split(rngs.params(), count)
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: make(nnx.Rngs(0))))
    state = jax.vmap(lambda key: nnx.state(make(nnx.Rngs(key))))(keys)
    for path, var in nnx.to_flat_state(state):
        axes = var.get_metadata().get("logical_axes")
        if axes is not None:
            var.set_metadata(logical_axes=(LAYERS_AXIS, *axes))
        var.set_metadata(layer_depth=len(path), first_layer=first)
    return nnx.merge(graphdef, state)


def layer_paths(path: Sequence[Any], var: nnx.Variable) -> list[tuple[Any, ...]] | None:
    """The per-layer paths of the stacked variable ``var`` at ``path`` (layer i's at index i), or
    ``None`` when ``var`` is not stacked."""
    metadata = var.get_metadata()
    if metadata.get("layer_depth") is None:
        return None
    path = tuple(path)
    at = len(path) - metadata["layer_depth"]
    layers = range(var.get_value().shape[0])
    first = metadata.get("first_layer")
    if first is None:
        return [(*path[:at], i, *path[at:]) for i in layers]
    return [(*path[: at - 1], first + i, *path[at:]) for i in layers]


@jax.tree_util.register_pytree_node_class
class Unstacked:
    """A stacked variable's value as its layers' arrays, one each (``unstack``)."""

    def __init__(self, layers: Sequence[Any]) -> None:
        self.layers = tuple(layers)

    @classmethod
    def rows(cls, stacked: jax.Array) -> "Unstacked":
        """The rows of ``stacked`` (one layer's array each)."""
        return cls([stacked[i] for i in range(stacked.shape[0])])

    def __getitem__(self, index: int) -> Any:
        return self.layers[index]

    def __len__(self) -> int:
        return len(self.layers)

    def replace_layer(self, index: int, value: Any) -> "Unstacked":
        """These layers with layer ``index``'s array replaced by ``value``."""
        return Unstacked([value if i == index else layer for i, layer in enumerate(self.layers)])

    def tree_flatten(self) -> tuple[tuple[Any, ...], None]:
        return self.layers, None

    @classmethod
    def tree_unflatten(cls, _: None, layers: Sequence[Any]) -> "Unstacked":
        return cls(layers)


def unstack(state: Any) -> Any:
    """``state`` (of a model, or a tuple of states) with the value of every stacked variable split into
    its layers' arrays (``Unstacked``), which ``scan(..., unroll=True)`` reads; other variables as they are."""

    def split(var: Any) -> Any:
        if not isinstance(var, nnx.Variable) or var.get_metadata().get("layer_depth") is None:
            return var
        return var.replace(Unstacked.rows(var.get_value()))

    return jax.tree.map(split, state, is_leaf=lambda x: isinstance(x, nnx.Variable))


def _layer(tree: Any, index: int) -> Any:
    """Layer ``index`` of stacked arrays and of ``unstack``'s values."""
    return jax.tree.map(lambda value: value[index], tree, is_leaf=lambda x: isinstance(x, Unstacked))


def scan(
    layers: nnx.Module,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any = None,
    *,
    remat: bool = False,
    unroll: bool = False,
) -> tuple[Any, Any]:
    """Runs ``carry, y = body(layer, carry, x)`` over the stacked ``layers`` and the rows of ``xs``.

    Returns the last carry and the stacked ``y``s, as ``jax.lax.scan``. RNG state of the layers
    (LoRA dropout) is shared by all of them and travels in the carry, so every layer draws fresh
    keys. ``remat`` recomputes each layer's activations in the backward pass (the body is a
    ``jax.checkpoint``); layers holding RNG state are then refused, as state changed inside a
    checkpoint cannot be written back.
    """
    graphdef, rng_state, state = nnx.split(layers, nnx.RngState, ...)
    if remat and nnx.to_flat_state(rng_state):
        raise ValueError(
            "remat does not support layers with RNG state (LoRA dropout > 0): set dropout=0 or remat=False"
        )

    def step(outer: tuple[Any, Any], inputs: tuple[Any, Any]) -> tuple[tuple[Any, Any], Any]:
        (inner, rng), (layer_state, x) = outer, inputs
        layer = nnx.merge(graphdef, rng, layer_state)
        inner, y = body(layer, inner, x)
        return (inner, nnx.state(layer, nnx.RngState)), y

    if remat:
        step = jax.checkpoint(step, prevent_cse=False)
    if not unroll:
        (carry, rng_state), ys = jax.lax.scan(step, (carry, rng_state), (state, xs))
    else:
        first = jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, Unstacked))[0]
        outer, outputs = (carry, rng_state), []
        for i in range(len(first)):
            outer, y = step(outer, (_layer(state, i), _layer(xs, i)))
            outputs.append(y)
        (carry, rng_state), ys = outer, jax.tree.map(lambda *rows: jnp.stack(rows), *outputs)
    nnx.update(layers, rng_state)
    return carry, ys


__all__ = ["LAYERS_AXIS", "Unstacked", "stack", "layer_paths", "unstack", "scan"]
