"""One sharding system: every array names its axes, and a layout's rule table maps names to mesh axes.

Both model ports declare a logical axis name per dimension of every variable (metadata
``logical_axes``: an MLP's up-projection kernel is ``("embed", "mlp")``, a KV cache ``("batch",
"kv_heads", "length", "head_dim")``). A layout is a rule table from those names to the mesh axes
``data``, ``fsdp`` and ``tensor``:

- ``TRAINING``: the training step's. Rows over ``data`` x ``fsdp``; every weight is split over
  ``fsdp`` along its largest dimension (XLA gathers a layer's weights where they are used and
  reduce-scatters their gradients), and heads, MLP columns and the vocabulary also over
  ``tensor``. The largest dimension, not the model width, takes ``fsdp``: with the width split
  (MaxText's default) the 7B's GRPO prefill and update no longer fit a v5e-16 chip
  (docs/results/plan.md).
- ``ROLLOUT``: the decode's. No layer's weight is split over ``fsdp``: a decode step reads every
  layer once per token, and a gathered weight would cross the interconnect at every token; a
  rollout mesh's ``fsdp`` axis splits rows. The vocabulary is split over every mesh axis: the
  embedding is a lookup, and the LM head's logits stay split, because the rollout samples each
  vocabulary shard where it lies (``models.qwen2_5_vl.sampling``), so each chip reads its
  1/devices of the two largest weights.

A name a table does not list is replicated (norms, head dims, LoRA ranks, conv windows, the
``layers`` axis of stacked layers). The dimensions take their mesh axes largest first (the first
of equals first); a mesh axis a larger dimension took, or one whose size does not divide the
dimension, is dropped from it (``strict=True`` makes the latter an error), so tiny test models run
on any mesh. The optimizer
state follows its parameter for free: optax keeps the parameters' variables, metadata included, in
its moments.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
from types import MappingProxyType
from typing import Any, Iterator, Mapping, Sequence

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

MeshAxes = str | tuple[str, ...] | None
LogicalRules = Mapping[str, MeshAxes]

# every logical name the ports use: a name outside this set is a typo, not a replicated axis
LOGICAL_AXES = frozenset(
    {
        # rows, and a cache's or a sequence's other axes
        "batch",
        "layers",  # the leading axis of stacked layers (models.stacked): never split
        "length",
        "head_dim",
        # the text decoder
        "vocab",
        "embed",
        "heads",
        "kv_heads",
        "mlp",
        "norm",
        # Qwen2.5-VL's vision tower
        "patch",
        "vision_embed",
        "vision_heads",
        "vision_mlp",
        # SAM 2 (its image encoder is a vision tower too; the rest is the prompt encoder and decoder)
        "sam_embed",
        "sam_heads",
        "sam_mlp",
        "conv_window",
        "conv_in",
        "conv_out",
        "table",
        "one",
        # LoRA adapters: the rank is never split
        "lora_rank",
    }
)


def mesh_axes(axes: MeshAxes) -> tuple[str, ...]:
    """A rule's or a ``PartitionSpec`` entry's mesh axes as a tuple (``None``: none; a name: one)."""
    return () if axes is None else (axes,) if isinstance(axes, str) else tuple(axes)


TRAINING: LogicalRules = MappingProxyType(
    {
        "batch": ("data", "fsdp"),
        "vocab": ("fsdp", "tensor"),
        "embed": "fsdp",
        "heads": ("fsdp", "tensor"),
        "kv_heads": ("fsdp", "tensor"),
        "mlp": ("fsdp", "tensor"),
        "vision_embed": "fsdp",
        "vision_heads": ("fsdp", "tensor"),
        "vision_mlp": ("fsdp", "tensor"),
        "sam_embed": "fsdp",
        "sam_heads": ("fsdp", "tensor"),
        "sam_mlp": ("fsdp", "tensor"),
        "conv_out": "fsdp",
    }
)

ROLLOUT: LogicalRules = MappingProxyType(
    {name: tuple(a for a in mesh_axes(axes) if a != "fsdp") for name, axes in TRAINING.items() if axes != "fsdp"}
    | {"batch": ("data", "fsdp"), "vocab": ("data", "fsdp", "tensor")}
)


# Activations inside a step: rows over data x fsdp (they take fsdp before any other name does),
# heads, MLP columns and the vocabulary over tensor, the model width whole. The weights' rule of
# a largest dimension over fsdp is not theirs: an activation split along its width would make
# every matmul's result a partial sum to all-reduce.
ACTIVATIONS: LogicalRules = MappingProxyType(
    {"batch": ("data", "fsdp")}
    | {name: "tensor" for name in ("vocab", "heads", "kv_heads", "mlp", "vision_heads", "vision_mlp")}
)

_ACTIVATION_MESH: contextvars.ContextVar[Mesh | None] = contextvars.ContextVar("activation_mesh", default=None)


@contextlib.contextmanager
def activations_on(mesh: Mesh | None) -> Iterator[None]:
    """While a step is traced for ``mesh``: ``pin`` constrains the model's activations to it
    (``None``: no constraints, as on one device)."""
    token = _ACTIVATION_MESH.set(mesh)
    try:
        yield
    finally:
        _ACTIVATION_MESH.reset(token)


def pin(x: jax.Array, *names: str | None) -> jax.Array:
    """``x`` constrained to the sharding of an activation with logical axes ``names`` (``ACTIVATIONS``)
    on the mesh of the enclosing ``activations_on``; ``x`` itself outside one, and where a dimension
    is not divisible by its mesh axes.

    Inside a loop over stacked layers the partitioner sees one layer body and propagates less
    across it than across unrolled layers; pinning the body's activations keeps each chip's
    rows its own (MaxText constrains its layers' activations by logical axes alike).
    """
    mesh = _ACTIVATION_MESH.get()
    if mesh is None:
        return x
    spec = logical_spec(names, x.shape, mesh, ACTIVATIONS)
    for name, axes in zip(names, spec):
        wanted = mesh_axes(ACTIVATIONS.get(name) if name else None)
        if axes is None and int(np.prod([mesh.shape[a] for a in wanted])) > 1:
            # a dimension too small for its mesh axes (2 prompts on 16 chips): forcing it whole
            # would make every chip compute all of it, so the partitioner keeps its own choice
            return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def traced_on(mesh: Mesh | None, fn: Any) -> Any:
    """``fn`` traced inside ``activations_on(mesh)``: wrap a step's function before ``jax.jit``."""

    @functools.wraps(fn)  # the program keeps the step's name
    def traced(*args: Any, **kwargs: Any) -> Any:
        with activations_on(mesh):
            return fn(*args, **kwargs)

    return traced


def path_name(path: Sequence[Any]) -> str:
    """``("model", "layers", 0, "q_proj", "kernel")`` -> ``"model/layers/0/q_proj/kernel"``."""
    return "/".join(str(p) for p in path)


def logical_spec(
    names: Sequence[str | None], shape: Sequence[int], mesh: Mesh, rules: LogicalRules, *, strict: bool = False
) -> P:
    """The ``PartitionSpec`` of an array with logical axes ``names`` and ``shape`` on ``mesh`` under ``rules``.

    ``None`` names a replicated dimension. ``ValueError`` for an unknown name, a name count that
    is not the array's rank, or (``strict``) a mesh axis that does not divide its dimension.
    """
    names, shape = tuple(names), tuple(shape)
    if len(names) != len(shape):
        raise ValueError(f"logical axes {names} do not match an array of shape {shape}")
    unknown = [n for n in names if n is not None and n not in LOGICAL_AXES]
    if unknown:
        raise ValueError(f"unknown logical axis name(s) {unknown} (known: {sorted(LOGICAL_AXES)})")
    used: set[str] = set()
    spec: list[MeshAxes] = [None] * len(shape)
    for i in sorted(range(len(shape)), key=lambda i: -shape[i]):  # largest first, the first of equals first
        name, dim = names[i], shape[i]
        axes = tuple(a for a in mesh_axes(rules.get(name) if name else None) if a not in used)
        size = int(np.prod([mesh.shape[a] for a in axes])) if axes else 1
        if dim % size:
            if strict:
                raise ValueError(f"dimension {dim} ({name}) is not divisible by mesh axes {axes} (size {size})")
            axes = ()
        used.update(axes)
        spec[i] = None if not axes else axes[0] if len(axes) == 1 else axes
    return P(*spec)


def variable_axes(var: nnx.Variable, where: str = "") -> tuple[str | None, ...]:
    """The ``logical_axes`` a variable was declared with; ``ValueError`` naming ``where`` if it has none."""
    names = var.get_metadata().get("logical_axes")
    if names is None:
        raise ValueError(f"variable {where or type(var).__name__} declares no logical_axes")
    return tuple(names)


def _is_variable(x: Any) -> bool:
    return isinstance(x, nnx.Variable)


def shardings(tree: Any, mesh: Mesh, rules: LogicalRules = TRAINING, *, strict: bool = False) -> Any:
    """A ``NamedSharding`` per array of ``tree``: a model state, an optimizer state, any tree of them
    (concrete or abstract). A variable gets its logical axes' spec; a bare array (an optimizer's step
    count) is replicated. ``None`` leaves stay ``None``."""

    def one(x: Any) -> Any:
        if x is None:
            return None
        if _is_variable(x):
            value = x.get_value()
            return x.replace(
                NamedSharding(mesh, logical_spec(variable_axes(x), value.shape, mesh, rules, strict=strict))
            )
        return NamedSharding(mesh, P())

    return jax.tree.map(one, tree, is_leaf=lambda x: x is None or _is_variable(x))


def place(tree: Any, mesh: Mesh, rules: LogicalRules = TRAINING) -> Any:
    """``tree`` with every array put onto its sharding (``shardings``)."""
    return jax.device_put(tree, shardings(tree, mesh, rules))


def constrain(tree: Any, mesh: Mesh, rules: LogicalRules = TRAINING) -> Any:
    """Inside ``jit``: pins ``tree``'s arrays to their shardings (a step returns the layout it was given)."""
    return jax.lax.with_sharding_constraint(tree, shardings(tree, mesh, rules))


def named(
    mesh: Mesh, names: Sequence[str | None], shape: Sequence[int], rules: LogicalRules = TRAINING
) -> NamedSharding:
    """The ``NamedSharding`` of an activation, batch or cache array with logical axes ``names``."""
    return NamedSharding(mesh, logical_spec(names, shape, mesh, rules))


def rows(mesh: Mesh, shape: Sequence[int], axis: int = 0, rules: LogicalRules = TRAINING) -> NamedSharding:
    """An input whose ``axis`` holds rows (``batch``), every other axis replicated."""
    names: list[str | None] = [None] * len(shape)
    names[axis] = "batch"
    return named(mesh, names, shape, rules)


def place_rows(batch: dict[str, np.ndarray], mesh: Mesh, rules: LogicalRules = TRAINING) -> dict[str, jax.Array]:
    """Every array of ``batch`` with its first axis split as ``batch`` rows."""
    return {key: jax.device_put(value, rows(mesh, np.shape(value), 0, rules)) for key, value in batch.items()}


def declare(var: nnx.Variable, *names: str | None) -> nnx.Variable:
    """Records ``names`` as ``var``'s logical axes (one per dimension); returns ``var``."""
    unknown = [n for n in names if n is not None and n not in LOGICAL_AXES]
    if unknown:
        raise ValueError(f"unknown logical axis name(s) {unknown}")
    var.set_metadata(logical_axes=tuple(names))
    return var


def declare_layer(layer: nnx.Module, *names: str | None) -> nnx.Module:
    """A Flax layer's ``kernel`` gets ``names``, its ``bias`` (and ``scale``) the last of them; returns ``layer``."""
    declare(layer.kernel, *names)
    for extra in ("bias",):
        var = getattr(layer, extra, None)
        if var is not None:
            declare(var, names[-1])
    return layer
