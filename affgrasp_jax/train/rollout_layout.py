"""The rollout in its own layout: each iteration the policy is merged and resharded for decoding.

Training wants the weights split over ``fsdp`` (each chip holds a slice, XLA gathers a layer where
it is used); decoding reads every weight once per token, so in that layout each decode step
gathers the whole model over the interconnect. ``RolloutLayout`` is the hybrid engine of veRL and
the reshard of tunix: one jitted program folds the LoRA adapters into the weights (``W + scale *
A B``), casts them to the compute dtype (every layer casts its weights to it anyway, so the decode
reads half the bytes of float32 weights and converts nothing) and writes the result onto the
rollout mesh in ``parallel.logical.ROLLOUT`` (rows over
``data``, heads, MLP columns and the vocabulary over ``tensor``, no weight over ``fsdp``). The
decode then runs a plain model with no adapter and no gathered weight; the update stays in the
training layout on the rollout's tokens. Full fine-tuning (no adapters) takes the same path: the
trained and frozen weights are joined and resharded.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax.sharding import Mesh

from affgrasp_jax.models.lora import merged_state
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.parallel.logical import ROLLOUT, shardings
from affgrasp_jax.parallel.mesh import MeshConfig, build_mesh


def rollout_mesh(layout: MeshConfig, rows: int, training: Mesh) -> Mesh:
    """The mesh of ``layout`` over the ``training`` mesh's devices, holding the rollout's ``rows``."""
    return build_mesh(layout, rows, list(training.devices.flat), field="rollout_mesh")


def merged_weights(graphdef: nnx.GraphDef, trainable: nnx.State, frozen: nnx.State, dtype: Any) -> nnx.State:
    """The parameters of the policy ``(graphdef, trainable, frozen)`` with every adapter folded into its
    kernel, in ``dtype``: the state of the plain model (``RolloutLayout.graphdef``)."""
    merged = nnx.filter_state(merged_state(nnx.merge(graphdef, trainable, frozen)), nnx.Param)
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, merged)


class RolloutLayout:
    """The merged policy on ``mesh`` in the rollout layout, made by one jitted program per call.

    ``graphdef`` is the plain model's (what the rollout engine runs), ``shapes`` its weights (abstract)
    and ``shardings`` where each lives; ``__call__(trainable, frozen)`` returns the merged, resharded
    weights (a copy: the trained state is untouched), ``lower`` the program for abstract inputs
    (``affgrasp plan``).
    """

    def __init__(
        self,
        policy_graphdef: nnx.GraphDef,
        model_config: Qwen2_5_VLConfig,
        trainable: Any,
        frozen: Any,
        mesh: Mesh,
    ) -> None:
        self.mesh = mesh
        self.graphdef = nnx.graphdef(
            nnx.eval_shape(lambda: Qwen2_5_VLForConditionalGeneration(model_config, rngs=nnx.Rngs(0)))
        )
        merge = functools.partial(merged_weights, policy_graphdef, dtype=jnp.dtype(model_config.dtype))
        self.shapes = jax.eval_shape(merge, trainable, frozen)
        self.shardings = shardings(self.shapes, mesh, ROLLOUT)
        self._reshard = jax.jit(merge, out_shardings=self.shardings)

    def __call__(self, trainable: nnx.State, frozen: nnx.State) -> nnx.State:
        return self._reshard(trainable, frozen)

    def lower(self, trainable: Any, frozen: Any) -> jax.stages.Lowered:
        """The reshard program for these (possibly abstract) inputs, lowered without running it."""
        return self._reshard.lower(trainable, frozen)
