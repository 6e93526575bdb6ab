"""Mesh construction and partition rules (on the suite's single CPU device)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P

from affgrasp_jax.parallel.mesh import AXES, make_mesh
from affgrasp_jax.parallel.partition import QWEN2_5_VL_RULES, path_name, shard_state, spec_for


class FakeMesh:
    """Just the axis sizes ``spec_for`` reads, to test divisibility without 8 devices."""

    def __init__(self, **shape):
        self.shape = shape


MESH = FakeMesh(data=2, fsdp=2, tensor=4)


def test_make_mesh_axes_and_sizes():
    mesh = make_mesh()
    assert mesh.axis_names == AXES and mesh.devices.size == len(jax.devices())
    with pytest.raises(ValueError, match="needs 8 devices"):
        make_mesh(data=2, fsdp=2, tensor=2)
    with pytest.raises(ValueError, match="at most one"):
        make_mesh(data=-1, fsdp=-1)


@pytest.mark.parametrize(
    ("name", "shape", "spec"),
    [
        ("model/layers/0/self_attn/q_proj/kernel", (64, 64), P("fsdp", "tensor")),
        ("model/layers/0/self_attn/q_proj/bias", (64,), P("tensor")),
        ("model/layers/0/self_attn/o_proj/kernel", (64, 64), P("tensor", "fsdp")),
        ("model/layers/0/mlp/down_proj/kernel", (128, 64), P("tensor", "fsdp")),
        ("visual/blocks/0/attn/qkv/kernel", (32, 96), P("fsdp", "tensor")),
        ("visual/merger/fc2/kernel", (128, 32), P("tensor", "fsdp")),
        ("model/embed_tokens/weight", (128, 32), P("tensor", "fsdp")),
        ("lm_head/weight", (128, 32), P("tensor", "fsdp")),
        ("model/norm/weight", (32,), P()),
        ("model/layers/0/self_attn/q_proj/lora_a", (64, 8), P("fsdp", None)),
    ],
)
def test_rules_give_specs(name, shape, spec):
    assert spec_for(name, shape, QWEN2_5_VL_RULES, MESH) == spec


def test_indivisible_dimension_is_replicated_or_strict_error():
    name = "model/layers/0/self_attn/k_proj/kernel"
    assert spec_for(name, (64, 6), QWEN2_5_VL_RULES, MESH) == P("fsdp", None)
    with pytest.raises(ValueError, match="not divisible"):
        spec_for(name, (64, 6), QWEN2_5_VL_RULES, MESH, strict=True)


def test_shard_state_keeps_values():
    model = nnx.Sequential(nnx.Linear(4, 6, rngs=nnx.Rngs(0)))
    state = nnx.state(model)
    sharded = shard_state(state, make_mesh(), QWEN2_5_VL_RULES)
    for (path, a), (_, b) in zip(nnx.to_flat_state(state), nnx.to_flat_state(sharded)):
        assert path_name(path) in ("layers/0/kernel", "layers/0/bias")
        np.testing.assert_array_equal(np.asarray(a.get_value()), np.asarray(b.get_value()))
