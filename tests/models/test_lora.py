"""LoRA adapters: zero-init identity, merge/unmerge, disabled path, gradients only on adapters, export."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from affgrasp_jax.config import ConfigError, preset
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    forward,
    prepare_inputs,
)

PATTERN = r"(self_attn/(q_proj|v_proj)|attn/qkv)$"


def _inputs(cfg):
    grids = [(1, 4, 4)]
    ids = np.asarray([[3, 4, cfg.vision_start_token_id] + [cfg.image_token_id] * 4 + [cfg.vision_end_token_id, 5, 6]])
    pixels = np.random.RandomState(0).randn(16, cfg.vision.patch_dim).astype(np.float32)
    prepared = prepare_inputs(cfg, ids, None, grids)
    return {
        "input_ids": jnp.asarray(ids),
        "attention_mask": jnp.ones(ids.shape, jnp.int32),
        "pixel_values": jnp.asarray(pixels),
        "position_ids": prepared["position_ids"],
        "vision_layout": prepared["vision_layout"],
    }


@pytest.fixture(scope="module")
def setup():
    cfg = preset(Qwen2_5_VLConfig, "tiny")
    model = Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    inputs = _inputs(cfg)
    base = _logits(model, inputs)
    base_tensors = model.checkpoint_tensors()
    wrapped = lora.apply_lora(model, lora.LoraConfig(rank=4, alpha=8.0, target=PATTERN), rngs=nnx.Rngs(1))
    return model, inputs, base, base_tensors, wrapped


def _randomise_b(model, seed):
    for i, (_, layer) in enumerate(lora.lora_layers(model)):
        b = layer.lora_b.get_value()
        layer.lora_b.set_value(0.05 * jax.random.normal(jax.random.key(seed + i), b.shape, b.dtype))


_jitted_logits = jax.jit(lambda state, inputs, graphdef: forward(graphdef, state, **inputs).logits, static_argnums=2)


def _logits(model, inputs):
    """Logits through one jitted pure forward (retraced only when the module graph changes)."""
    graphdef, state = nnx.split(model)
    with jax.default_matmul_precision("highest"):
        return np.asarray(_jitted_logits(state, inputs, graphdef))


def test_pattern_selects_layers(setup):
    model, _, _, _, wrapped = setup
    cfg = model.config
    # the stacked layers' paths, each adapted in every layer
    assert wrapped == ["model/layers/self_attn/q_proj", "model/layers/self_attn/v_proj", "visual/blocks/attn/qkv"]
    per_layer = [name for path, layer in lora.lora_layers(model) for name in lora.layer_names(path, layer)]
    assert len(per_layer) == 2 * cfg.text.num_hidden_layers + cfg.vision.depth
    assert "model/layers/1/self_attn/v_proj" in per_layer and "visual/blocks/0/attn/qkv" in per_layer
    assert len(lora.lora_layers(model)) == len(wrapped)


def test_text_pattern_wraps_every_decoder_projection():
    cfg = preset(Qwen2_5_VLConfig, "tiny")
    model = Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    wrapped = lora.apply_lora(model, lora.LoraConfig(rank=2, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    assert len(wrapped) == 7 and all(p.startswith("model/layers/") for p in wrapped)
    (_, q_proj), *_ = (item for item in lora.lora_layers(model) if item[0].endswith("q_proj"))
    assert q_proj.lora_a.get_value().shape == (cfg.text.num_hidden_layers, cfg.text.hidden_size, 2)


def test_unknown_target_is_an_error_and_rank_zero_wraps_nothing():
    model = nnx.Sequential(nnx.Linear(3, 4, rngs=nnx.Rngs(0)))
    with pytest.raises(ConfigError, match="matches no nnx.Linear"):
        lora.apply_lora(model, lora.LoraConfig(rank=2, target=r"nothing_here"), rngs=nnx.Rngs(0))
    assert lora.apply_lora(model, lora.LoraConfig(rank=0, target=r"layers"), rngs=nnx.Rngs(0)) == []
    assert not lora.lora_layers(model)


def test_lora_config_is_one_description_for_both_models():
    from affgrasp_jax.config import from_dict, to_dict
    from affgrasp_jax.models.sam2 import lora_target

    cfg = lora.LoraConfig(rank=8, alpha=16.0, dropout=0.05, target=lora_target(image_encoder=False))
    assert from_dict(lora.LoraConfig, to_dict(cfg)) == cfg  # saved in a run config, read back the same
    with pytest.raises(ConfigError, match="lora.target is empty"):
        lora.LoraConfig(rank=4)
    with pytest.raises(ConfigError, match="not a regex"):
        lora.LoraConfig(rank=4, target="(")
    with pytest.raises(ConfigError, match="lora.rank"):
        lora.LoraConfig(rank=-1, target="x")


def test_zero_initialised_adapters_leave_logits_unchanged(setup):
    model, inputs, base, _, _ = setup
    np.testing.assert_array_equal(_logits(model, inputs), base)


def test_merged_equals_unmerged_and_unmerge_restores(setup):
    model, inputs, base, _, _ = setup
    _randomise_b(model, 10)
    kernels = {p: np.asarray(layer.kernel.get_value()) for p, layer in lora.lora_layers(model)}
    adapted = _logits(model, inputs)
    assert np.abs(adapted - base).max() > 1e-4
    lora.merge(model)
    merged = _logits(model, inputs)
    np.testing.assert_allclose(merged, adapted, atol=2e-6)
    lora.unmerge(model)
    for path, layer in lora.lora_layers(model):
        np.testing.assert_allclose(np.asarray(layer.kernel.get_value()), kernels[path], atol=1e-7)
    np.testing.assert_allclose(_logits(model, inputs), adapted, atol=1e-6)
    for path, layer in lora.lora_layers(model):  # undo the rounding of merge + unmerge for the next tests
        layer.kernel.set_value(jnp.asarray(kernels[path]))


def test_disabled_adapters_give_the_base_model(setup):
    model, inputs, base, _, _ = setup
    _randomise_b(model, 20)
    graphdef, state = nnx.split(model)
    with jax.default_matmul_precision("highest"):
        run = jax.jit(lambda s: forward(graphdef, s, **inputs).logits)
        # jitted vs eager base: equal up to XLA's fusion order
        np.testing.assert_allclose(np.asarray(run(lora.without_adapters(state))), base, rtol=0, atol=1e-6)
        assert np.abs(np.asarray(run(state)) - base).max() > 1e-4
    lora.set_adapters_enabled(model, False)
    np.testing.assert_array_equal(_logits(model, inputs), base)
    lora.set_adapters_enabled(model, True)


def test_gradients_reach_only_lora_parameters(setup):
    model, inputs, _, _, _ = setup
    _randomise_b(model, 30)
    graphdef, adapters, frozen = nnx.split(model, lora.LoRAParam, ...)

    def loss(adapters):
        logits = forward(graphdef, adapters, frozen, **inputs).logits
        return jnp.mean(jax.nn.log_softmax(logits)[..., 0])

    grads = jax.jit(jax.grad(loss))(adapters)
    flat = nnx.to_flat_state(grads)
    assert flat and all(isinstance(v, lora.LoRAParam) for _, v in flat)
    assert all(float(jnp.abs(v.get_value()).max()) > 0 for _, v in flat)
    assert not any(isinstance(v, lora.LoRAParam) for _, v in nnx.to_flat_state(frozen))


def test_remat_gives_the_same_gradients(setup):
    model, inputs, _, _, _ = setup
    _randomise_b(model, 35)
    graphdef, adapters, frozen = nnx.split(model, lora.LoRAParam, ...)
    remat_model = nnx.merge(graphdef, adapters, frozen)
    remat_model.model.remat = True
    remat_graphdef = nnx.graphdef(remat_model)

    def grads(g):
        def loss(a):
            return jnp.mean(forward(g, a, frozen, **inputs).logits ** 2)

        return jax.jit(jax.grad(loss))(adapters)

    with jax.default_matmul_precision("highest"):
        plain, remat = grads(graphdef), grads(remat_graphdef)
    for (path, a), (_, b) in zip(nnx.to_flat_state(plain), nnx.to_flat_state(remat)):
        np.testing.assert_allclose(
            np.asarray(a.get_value()), np.asarray(b.get_value()), rtol=1e-5, atol=1e-7, err_msg=str(path)
        )


def test_remat_refuses_adapter_dropout():
    cfg = dataclasses.replace(preset(Qwen2_5_VLConfig, "tiny"), remat=True)
    model = Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    lora.apply_lora(model, lora.LoraConfig(rank=2, dropout=0.1, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    with pytest.raises(ValueError, match="remat does not support layers with RNG state"):
        model(input_ids=np.asarray([[3, 4, 5]]))


def test_export_merges_adapters_under_the_base_names(setup):
    model, _, _, base_tensors, _ = setup
    _randomise_b(model, 40)
    tensors = model.checkpoint_tensors()
    assert set(tensors) == set(base_tensors)
    changed = [k for k in tensors if not np.array_equal(np.asarray(tensors[k]), base_tensors[k])]
    assert changed and all(k.endswith(("q_proj.weight", "v_proj.weight", "qkv.weight")) for k in changed)
    path, layer = lora.lora_layers(model)[0]
    assert not layer.merged  # exporting leaves the model unmerged


def test_adapters_alone_are_a_peft_folder_that_adds_up_to_the_merged_export(setup, tmp_path):
    import json

    from safetensors.numpy import load_file

    model, _, _, base_tensors, wrapped = setup
    _randomise_b(model, 41)
    folder = model.save_adapters(tmp_path / "adapters")
    config = json.loads((folder / "adapter_config.json").read_text())
    assert config["peft_type"] == "LORA" and config["r"] == 4 and config["lora_alpha"] == 8.0
    cfg = model.config
    assert len(config["target_modules"]) == 2 * cfg.text.num_hidden_layers + cfg.vision.depth  # one per layer
    adapters = load_file(folder / "adapter_model.safetensors")
    assert len(adapters) == 2 * len(config["target_modules"])
    merged = model.checkpoint_tensors()
    names = model.checkpoint_format.name_map(model.config)
    for module in config["target_modules"]:  # transformers' module names (model.language_model...)
        a = adapters[f"base_model.model.{module}.lora_A.weight"]  # (rank, in), as peft stores it
        b = adapters[f"base_model.model.{module}.lora_B.weight"]  # (out, rank)
        assert module.startswith(("model.language_model.", "model.visual."))
        module = names.canonical(module)  # the checkpoint's flat name of the same tensor
        weight = base_tensors[f"{module}.weight"]
        assert a.shape == (4, weight.shape[1]) and b.shape == (weight.shape[0], 4)
        np.testing.assert_allclose(weight + b @ a * (8.0 / 4), merged[f"{module}.weight"], atol=1e-6)


def test_dropout_only_in_train_mode():
    model = nnx.Sequential(nnx.Linear(8, 8, rngs=nnx.Rngs(0)))
    lora.apply_lora(model, lora.LoraConfig(rank=2, alpha=2.0, dropout=0.5, target=r"layers/0$"), rngs=nnx.Rngs(1))
    _randomise_b(model, 50)
    x = jnp.ones((4, 8))
    eval_a, eval_b = model(x), model(x)
    np.testing.assert_array_equal(np.asarray(eval_a), np.asarray(eval_b))
    model.train()
    assert not np.array_equal(np.asarray(model(x)), np.asarray(model(x)))
    model.eval()


def test_bad_rank_or_dropout():
    base = nnx.Linear(3, 4, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="rank"):
        lora.LoRALinear(base, rank=0, alpha=1.0, dropout=0.0, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="dropout"):
        lora.LoRALinear(base, rank=2, alpha=1.0, dropout=1.0, rngs=nnx.Rngs(0))
