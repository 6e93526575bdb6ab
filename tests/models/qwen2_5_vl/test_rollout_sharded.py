"""A rollout sharded over 8 fake CPU devices (rows over data/fsdp, heads over tensor) equals the single-device one,
in the training layout and in the rollout layout (a LoRA policy merged and resharded onto data 2 x tensor 4,
greedy and sampled per vocabulary shard).

Runs in a subprocess: XLA_FLAGS must be set before jax starts, and the rest of the suite keeps one device.
"""

from __future__ import annotations

import textwrap

SCRIPT = textwrap.dedent(
    """
    import re
    import jax, numpy as np
    from flax import nnx
    from affgrasp_jax.config import preset
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
    from affgrasp_jax.parallel.mesh import make_mesh
    from affgrasp_jax.parallel.logical import place

    assert len(jax.devices()) == 8, jax.devices()
    jax.config.update("jax_default_matmul_precision", "highest")
    cfg = preset(Qwen2_5_VLConfig, "tiny")
    graphdef, state = nnx.split(Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))
    sampler = SamplerConfig(max_new_tokens=6, temperature=0.9, top_k=50, group_size=4, stop_token_ids=(120, 121),
                            pad_token_id=0, prompt_buckets=(16,))
    ids = np.asarray([[0, 0, 3, 98] + [100] * 4 + [99, 6], [3, 4, 98] + [100] * 4 + [99, 7, 8]])
    mask = (ids != 0).astype(np.int64)
    pixels = np.random.RandomState(0).randn(32, cfg.vision.patch_dim).astype(np.float32)
    grids = [(1, 4, 4), (1, 4, 4)]

    single = RolloutEngine(graphdef, cfg, sampler)
    keys = single.row_keys(jax.random.key(3), 2)
    ref = single.generate(state, ids, mask, pixels, grids, keys=keys)

    mesh = make_mesh(data=2, fsdp=2, tensor=2)
    sharded = RolloutEngine(graphdef, cfg, sampler, mesh=mesh)
    out = sharded.generate(place(state, mesh), ids, mask, pixels, grids, keys=keys)
    assert len(out.completion_ids.sharding.device_set) == 8, out.completion_ids.sharding
    buffer = next(iter(sharded._buffers.values()))
    assert buffer.keys.sharding.spec == jax.sharding.PartitionSpec(None, ("data", "fsdp"), "tensor"), buffer.keys
    np.testing.assert_array_equal(np.asarray(out.completion_ids), np.asarray(ref.completion_ids))
    np.testing.assert_array_equal(np.asarray(out.completion_mask), np.asarray(ref.completion_mask))
    diff = float(np.abs(np.asarray(out.logprobs) - np.asarray(ref.logprobs)).max())
    print(f"LOGPROB_DIFF {diff:.3e}")
    assert diff <= 1e-5

    # the rollout layout: a LoRA policy placed for training (fsdp 8), merged and resharded onto
    # data 2 x tensor 4, decodes greedily as the unmerged policy does on one device
    import dataclasses
    from jax.sharding import PartitionSpec as P
    from affgrasp_jax.models.lora import LoraConfig, apply_lora, lora_layers, split_trainable
    from affgrasp_jax.models.qwen2_5_vl import TEXT_LORA_TARGET
    from affgrasp_jax.parallel.logical import ROLLOUT
    from affgrasp_jax.train.rollout_layout import RolloutLayout

    policy = Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    apply_lora(policy, LoraConfig(rank=4, alpha=8.0, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    for i, (_, layer) in enumerate(lora_layers(policy)):  # non-zero adapters: the merge changes the answers
        b = layer.lora_b.get_value()
        layer.lora_b.set_value(0.2 * jax.random.normal(jax.random.key(i), b.shape, b.dtype))
    pgraph, trainable, frozen = split_trainable(policy)
    greedy = dataclasses.replace(sampler, temperature=0.0, group_size=1, max_new_tokens=8)
    ref = RolloutEngine(pgraph, cfg, greedy).generate((trainable, frozen), ids, mask, pixels, grids)
    untruncated = dataclasses.replace(sampler, top_k=0)
    ref_sampled = RolloutEngine(pgraph, cfg, untruncated).generate((trainable, frozen), ids, mask, pixels, grids,
                                                                    keys=keys)
    plain = RolloutEngine(graphdef, cfg, greedy).generate(state, ids, mask, pixels, grids)
    assert not np.array_equal(np.asarray(plain.logprobs), np.asarray(ref.logprobs))

    train_mesh = make_mesh(data=1, fsdp=8)
    trainable, frozen = place(trainable, train_mesh), place(frozen, train_mesh)
    roll_mesh = make_mesh(data=2, fsdp=1, tensor=4)
    layout = RolloutLayout(pgraph, cfg, trainable, frozen, roll_mesh)
    merged = layout(trainable, frozen)
    q = merged["model"]["layers"]["self_attn"]["q_proj"]["kernel"].get_value()  # (layers, in, out)
    assert q.sharding.mesh.shape == roll_mesh.shape and q.sharding.spec == P(None, None, "tensor"), q.sharding
    assert "lora_a" not in str(jax.tree_util.tree_structure(merged))
    engine = RolloutEngine(layout.graphdef, cfg, greedy, roll_mesh, rules=ROLLOUT)
    out = engine.generate((merged,), ids, mask, pixels, grids)
    np.testing.assert_array_equal(np.asarray(out.completion_ids), np.asarray(ref.completion_ids))
    np.testing.assert_array_equal(np.asarray(out.completion_mask), np.asarray(ref.completion_mask))
    merged_diff = float(np.abs(np.asarray(out.logprobs) - np.asarray(ref.logprobs)).max())

    # the vocabulary lies over all 8 chips, and sampling draws each shard where it lies
    embedding = merged["model"]["embed_tokens"]["weight"].get_value()
    assert embedding.sharding.spec == P(("data", "fsdp", "tensor"), None), embedding.sharding
    engine = RolloutEngine(layout.graphdef, cfg, untruncated, roll_mesh, rules=ROLLOUT)
    out = engine.generate((merged,), ids, mask, pixels, grids, keys=keys)
    np.testing.assert_array_equal(np.asarray(out.completion_ids), np.asarray(ref_sampled.completion_ids))
    np.testing.assert_array_equal(np.asarray(out.completion_mask), np.asarray(ref_sampled.completion_mask))
    sampled_diff = float(np.abs(np.asarray(out.logprobs) - np.asarray(ref_sampled.logprobs)).max())
    assert merged_diff <= 1e-5 and sampled_diff <= 1e-5

    # the decode gathers per-row figures of each shard, never a row's logits; top-k needs whole rows
    def gathered_widths(engine):
        prepared = engine.prepare(ids, mask, grids)
        logits, prompt_cache = engine.run_prefill((merged,), prepared, jax.numpy.asarray(pixels))
        hlo = engine.lower_decode((merged,), prepared, logits, prompt_cache, keys).compile().as_text()
        shapes = [line.split("=")[1] for line in hlo.splitlines() if re.search(r" all-gather(-start)?[(]", line)]
        return {int(d) for shape in shapes for d in shape.split("[")[1].split("]")[0].split(",") if d}

    assert cfg.text.vocab_size not in gathered_widths(engine)
    truncated = RolloutEngine(layout.graphdef, cfg, sampler, roll_mesh, rules=ROLLOUT)
    assert cfg.text.vocab_size in gathered_widths(truncated)
    print(f"MERGED_LOGPROB_DIFF greedy {merged_diff:.3e} sampled {sampled_diff:.3e}")
    """
)


def test_sharded_rollout_equals_single_device(on_fake_devices):
    on_fake_devices(SCRIPT, "MERGED_LOGPROB_DIFF")
