"""Meshes and the logical-axis layouts (on the suite's single CPU device; the 8-device runs live
beside the trainers and the rollout)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from affgrasp_jax import config as C
from affgrasp_jax.config import ConfigError
from affgrasp_jax.models.lora import LoraConfig, apply_lora, split_trainable
from affgrasp_jax.models.qwen2_5_vl import TEXT_LORA_TARGET, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.models.sam2 import Sam2Config, Sam2Model
from affgrasp_jax.parallel.logical import (
    ACTIVATIONS,
    ROLLOUT,
    TRAINING,
    activations_on,
    logical_spec,
    path_name,
    pin,
    place,
    place_rows,
    shardings,
    variable_axes,
)
from affgrasp_jax.parallel.mesh import AXES, MeshConfig, build_mesh, data_parallel_size, make_mesh
from affgrasp_jax.train.optim import OptimConfig, make_optimizer


class FakeMesh:
    """Just the axis sizes ``logical_spec`` reads, to test the tables without 8 devices."""

    def __init__(self, **shape):
        self.shape = shape


MESH = FakeMesh(data=2, fsdp=2, tensor=4)


def _qwen_with_adapters() -> Qwen2_5_VLForConditionalGeneration:
    model = Qwen2_5_VLForConditionalGeneration(C.preset(Qwen2_5_VLConfig, "tiny"), rngs=nnx.Rngs(0))
    apply_lora(model, LoraConfig(rank=4, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    return model


def _sam() -> Sam2Model:
    return Sam2Model(C.preset(Sam2Config, "tiny"), rngs=nnx.Rngs(0))


@pytest.mark.parametrize("build", [_qwen_with_adapters, _sam])
def test_every_variable_of_both_ports_names_its_axes(build):
    flat = nnx.to_flat_state(nnx.state(nnx.eval_shape(build)))
    assert len(flat) > 20
    for path, var in flat:
        names = variable_axes(var, path_name(path))
        assert len(names) == var.get_value().ndim, (path_name(path), names)
        logical_spec(names, var.get_value().shape, MESH, TRAINING)  # every name is a known one


@pytest.mark.parametrize(
    ("path", "training", "rollout"),
    [
        # stacked layers: the leading layers axis is never split
        ("model/layers/self_attn/q_proj/kernel", P(None, "fsdp", "tensor"), P(None, None, "tensor")),
        ("model/layers/self_attn/q_proj/bias", P(None, ("fsdp", "tensor")), P(None, "tensor")),
        ("model/layers/self_attn/o_proj/kernel", P(None, ("fsdp", "tensor"), None), P(None, "tensor", None)),
        ("model/layers/mlp/down_proj/kernel", P(None, ("fsdp", "tensor"), None), P(None, "tensor", None)),
        ("model/layers/self_attn/q_proj/lora_a", P(None, "fsdp", None), P(None, None, None)),
        ("model/layers/self_attn/q_proj/lora_b", P(None, None, ("fsdp", "tensor")), P(None, None, "tensor")),
        ("visual/blocks/attn/qkv/kernel", P(None, None, ("fsdp", "tensor")), P(None, None, "tensor")),
        ("visual/merger/fc2/kernel", P(("fsdp", "tensor"), None), P("tensor", None)),
        ("model/embed_tokens/weight", P(("fsdp", "tensor"), None), P(("data", "fsdp", "tensor"), None)),
        ("lm_head/weight", P(("fsdp", "tensor"), None), P(("data", "fsdp", "tensor"), None)),
        ("model/norm/weight", P(None), P(None)),
    ],
)
def test_the_two_layouts_place_the_text_model(path, training, rollout):
    """Training splits each weight's largest dimension over fsdp (the first of equals), heads, MLP columns
    and the vocabulary over tensor too; the rollout splits no layer's weight over fsdp, and the vocabulary
    over every axis (it is sampled per shard)."""
    flat = {path_name(p): v for p, v in nnx.to_flat_state(nnx.state(nnx.eval_shape(_qwen_with_adapters)))}
    names = variable_axes(flat[path])
    shape = tuple(4 * d for d in flat[path].get_value().shape)  # every split divides
    mesh = FakeMesh(data=1, fsdp=2, tensor=2)
    assert logical_spec(names, shape, mesh, TRAINING) == training
    assert logical_spec(names, shape, mesh, ROLLOUT) == rollout


def test_indivisible_or_reused_axes_are_dropped_or_strict_errors():
    assert logical_spec(("embed", "kv_heads"), (64, 6), MESH, TRAINING) == P("fsdp", None)
    with pytest.raises(ValueError, match="not divisible"):
        logical_spec(("embed", "kv_heads"), (64, 6), MESH, TRAINING, strict=True)
    # a mesh axis serves one dimension, the largest (the first of equals): the other stays whole
    assert logical_spec(("sam_embed", "sam_embed"), (8, 8), MESH, TRAINING) == P("fsdp", None)
    assert logical_spec(("embed", "mlp"), (8, 32), MESH, TRAINING) == P(None, ("fsdp", "tensor"))
    with pytest.raises(ValueError, match="unknown logical axis"):
        logical_spec(("embd",), (8,), MESH, TRAINING)
    with pytest.raises(ValueError, match="do not match"):
        logical_spec(("embed",), (8, 8), MESH, TRAINING)


def test_activations_keep_their_rows_on_data_x_fsdp_and_their_width_whole():
    # an attention activation: rows take fsdp before its 16 heads can, heads take tensor
    assert logical_spec(("batch", "length", "heads", "head_dim"), (4, 64, 16, 8), MESH, ACTIVATIONS) == P(
        ("data", "fsdp"), None, "tensor", None
    )
    # the width a weight would split over fsdp stays whole in an activation
    assert logical_spec(("batch", "length", "embed"), (4, 64, 512), MESH, ACTIVATIONS) == P(
        ("data", "fsdp"), None, None
    )


def test_pin_constrains_only_inside_activations_on():
    def jaxpr(x):
        return str(jax.make_jaxpr(lambda x: pin(x, "batch", "embed") * 2)(x))

    x = jax.numpy.ones((4, 8))
    assert "sharding_constraint" not in jaxpr(x)
    with activations_on(make_mesh()):
        inside = jaxpr(x)
    assert "sharding_constraint" in inside and "P(('data', 'fsdp'), None)" in inside
    assert "sharding_constraint" not in jaxpr(x)  # reset on leaving
    # 3 rows cannot split over data x fsdp = 4: left to the partitioner, not forced whole
    rows = jax.numpy.ones((3, 8))
    with activations_on(MESH):
        assert pin(rows, "batch", "embed") is rows


def test_the_optimizer_state_follows_its_parameter():
    """optax keeps the parameters' variables (metadata included) in its moments, so they shard alike."""
    _, trainable, _ = split_trainable(_qwen_with_adapters())
    tx, _ = make_optimizer(OptimConfig(), 10)
    mesh = make_mesh()
    params = {path_name(p): v.get_value() for p, v in nnx.to_flat_state(shardings(trainable, mesh))}
    opt = shardings(tx.init(trainable), mesh)
    leaves = jax.tree.leaves(opt, is_leaf=lambda x: isinstance(x, nnx.Variable))
    moments = [x for x in leaves if isinstance(x, nnx.Variable)]
    assert len(moments) == 2 * len(params)  # Adam's mu and nu, one per trained array
    assert {m.get_value() for m in moments} == set(params.values())
    counts = [x for x in leaves if isinstance(x, NamedSharding)]
    assert counts and all(s.spec == P() for s in counts)


def test_make_mesh_axes_and_sizes():
    mesh = make_mesh()
    assert mesh.axis_names == AXES and mesh.devices.size == len(jax.devices())
    with pytest.raises(ValueError, match="needs 8 devices"):
        make_mesh(data=2, fsdp=2, tensor=2)
    with pytest.raises(ValueError, match="at most one"):
        make_mesh(data=-1, fsdp=-1)


def test_the_default_mesh_puts_every_device_on_data():
    mesh = build_mesh(MeshConfig(), batch_size=3)
    assert dict(mesh.shape) == {"data": len(jax.devices()), "fsdp": 1, "tensor": 1}
    assert data_parallel_size(mesh) == len(jax.devices())


@pytest.mark.parametrize(
    ("cfg", "message"),
    [
        (MeshConfig(data=2), "needs 2 devices"),
        (MeshConfig(data=0), "positive or -1"),
        (MeshConfig(data=-1, fsdp=-1), "at most one"),
    ],
)
def test_impossible_meshes_are_config_errors(cfg, message):
    with pytest.raises(ConfigError, match=message):
        build_mesh(cfg, batch_size=4)


def test_a_rollout_mesh_error_names_its_field():
    from affgrasp_jax.train.rollout_layout import rollout_mesh

    training = build_mesh(MeshConfig(data=1), batch_size=2)
    with pytest.raises(ConfigError, match=r"^rollout_mesh data=2 fsdp=1 tensor=4 needs 8 devices"):
        rollout_mesh(MeshConfig(data=2, tensor=4), 8, training)


def test_placement_keeps_values_and_splits_the_batch_axis():
    mesh = build_mesh(MeshConfig(data=1), batch_size=2)
    model = _qwen_with_adapters()
    state = nnx.state(model)
    placed = place(state, mesh)
    for (_, a), (_, b) in zip(nnx.to_flat_state(state), nnx.to_flat_state(placed)):
        np.testing.assert_array_equal(np.asarray(a.get_value()), np.asarray(b.get_value()))
        assert b.get_value().sharding.mesh == mesh
    batch = place_rows({"x": np.ones((2, 5), np.float32)}, mesh)
    assert batch["x"].sharding.spec == P(("data", "fsdp"), None)
