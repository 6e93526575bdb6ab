"""Sharded logits on 8 fake CPU devices (data 2 x fsdp 2 x tensor 2) equal single-device logits, and
SAM 2's masks likewise; both ports load onto a mesh (run in a subprocess: XLA_FLAGS must be set
before jax starts, and the rest of the suite keeps one device)."""

from __future__ import annotations

import textwrap

SCRIPT = textwrap.dedent(
    """
    import sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from flax import nnx
    from affgrasp_jax.config import preset
    from affgrasp_jax.models.qwen2_5_vl import (
        Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, forward, prepare_inputs
    )
    from affgrasp_jax.parallel.mesh import make_mesh
    from affgrasp_jax.parallel.logical import ROLLOUT, place, rows as row_sharding

    assert len(jax.devices()) == 8, jax.devices()
    jax.config.update("jax_default_matmul_precision", "highest")
    cfg = preset(Qwen2_5_VLConfig, "tiny")
    model = Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    grids = [(1, 4, 4), (1, 4, 8), (1, 2, 4), (1, 4, 4)]
    rows = [[3, 98] + [100] * (h * w // 4) + [99, 5, 6] for _, h, w in grids]
    width = max(map(len, rows))
    ids = np.zeros((4, width), np.int64); mask = np.zeros_like(ids)
    for i, r in enumerate(rows):
        ids[i, width - len(r):] = r; mask[i, width - len(r):] = 1
    pixels = np.random.RandomState(0).randn(sum(h * w for _, h, w in grids), cfg.vision.patch_dim).astype(np.float32)
    prep = prepare_inputs(cfg, ids, mask, grids)
    inputs = dict(input_ids=ids, attention_mask=mask, pixel_values=pixels,
                  position_ids=prep["position_ids"], vision_layout=prep["vision_layout"])
    graphdef, state = nnx.split(model)
    run = jax.jit(lambda s, x: forward(graphdef, s, **x).logits)
    single = np.asarray(run(state, jax.tree.map(jnp.asarray, inputs)))

    mesh = make_mesh(data=2, fsdp=2, tensor=2)
    sharded_state = place(state, mesh)
    specs = {str(v.get_value().sharding.spec) for _, v in nnx.to_flat_state(sharded_state)}
    assert len(specs) > 2, specs
    x = dict(inputs)
    x["input_ids"] = jax.device_put(ids, row_sharding(mesh, ids.shape))
    x["attention_mask"] = jax.device_put(mask, row_sharding(mesh, mask.shape))
    x["position_ids"] = jax.device_put(prep["position_ids"], row_sharding(mesh, prep["position_ids"].shape, 1))
    x = jax.tree.map(jnp.asarray, x)
    sharded = run(sharded_state, x)
    assert len(sharded.sharding.device_set) == 8
    d1 = float(np.abs(np.asarray(sharded) - single).max())

    folder = tempfile.mkdtemp()
    model.save_pretrained(folder)
    loaded = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, mesh=mesh)
    g2, s2 = nnx.split(loaded)
    q = nnx.to_flat_state(s2)
    kernel = [v for p, v in q if p[-2:] == ("q_proj", "kernel")][0].get_value()
    assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor"), kernel.sharding
    d2 = float(np.abs(np.asarray(run(s2, x)) - single).max())

    # the rollout layout: the same loader, no weight split over fsdp
    rolled = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, mesh=mesh, rules=ROLLOUT)
    kernel = rolled.model.layers.self_attn.q_proj.kernel.get_value()  # stacked: (layers, in, out)
    assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, None, "tensor"), kernel.sharding

    # SAM 2 loads onto the same mesh through the same loader and its own logical axes
    from affgrasp_jax.models.sam2 import Sam2Config, Sam2Model
    sam = Sam2Model(preset(Sam2Config, "tiny"), rngs=nnx.Rngs(0))
    sam_folder = sam.save_pretrained(tempfile.mkdtemp())
    P = jax.sharding.PartitionSpec
    placed = Sam2Model.from_pretrained(sam_folder, mesh=mesh)
    qkv = placed.vision_encoder.backbone.blocks[0].attn.qkv.kernel.get_value()  # a run of one block, stacked
    assert qkv.sharding.spec == P(None, None, ("fsdp", "tensor")) and len(qkv.sharding.device_set) == 8, qkv.sharding
    px = jnp.asarray(np.random.RandomState(1).randn(2, 3, 128, 128).astype(np.float32))
    boxes = jnp.asarray([[[10.0, 12.0, 90.0, 100.0]], [[30.0, 5.0, 120.0, 60.0]]])
    def masks(m):
        run = lambda s, p, b: nnx.merge(nnx.graphdef(m), s)(pixel_values=p, input_boxes=b).pred_masks
        return np.asarray(jax.jit(run)(nnx.state(m), px, boxes))
    d3 = float(np.abs(masks(placed) - masks(sam)).max())
    print(f"DIFFS {d1:.3e} {d2:.3e} {d3:.3e}")
    assert d1 <= 2e-5 and d2 <= 2e-5 and d3 <= 2e-5
    """
)


def test_sharded_logits_equal_single_device(on_fake_devices):
    on_fake_devices(SCRIPT, "DIFFS")
