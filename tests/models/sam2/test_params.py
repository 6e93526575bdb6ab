"""Checkpoint loading and export, and the config presets against transformers' shapes."""

from __future__ import annotations

import dataclasses
import shutil

import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers
from flax import nnx
from safetensors.numpy import load_file, save_file

from affgrasp_jax.config import ConfigError, preset
from affgrasp_jax.models.hf_checkpoint import checkpoint_names
from affgrasp_jax.models.sam2 import Sam2Config, Sam2Model
from affgrasp_jax.models.sam2.config import HieraConfig, read_hf_config
from affgrasp_jax.models.sam2.params import Sam2NameMap
from tests.helpers.sam2_reference import transformers_model


def _rewrite(checkpoint, tmp_path, change):
    folder = tmp_path / "ckpt"
    shutil.copytree(checkpoint, folder)
    tensors = load_file(folder / "model.safetensors")
    change(tensors)
    save_file(tensors, folder / "model.safetensors")
    return folder


def test_config_json_reads_back_as_the_preset(checkpoint, tiny_cfg):
    assert read_hf_config(checkpoint) == tiny_cfg


def test_sharded_checkpoints_load(reference, ours, tmp_path):
    reference.save_pretrained(tmp_path, max_shard_size="100KB")
    assert (tmp_path / "model.safetensors.index.json").exists()
    loaded = Sam2Model.from_pretrained(tmp_path)
    for (path, a), (_, b) in zip(nnx.to_flat_state(nnx.state(loaded)), nnx.to_flat_state(nnx.state(ours))):
        np.testing.assert_array_equal(np.asarray(a.get_value()), np.asarray(b.get_value()), err_msg=str(path))


def test_video_only_tensors_are_skipped(checkpoint, tmp_path, ours):
    folder = _rewrite(checkpoint, tmp_path, lambda t: t.update({"memory_encoder.x.weight": np.ones(2, np.float32)}))
    loaded = Sam2Model.from_pretrained(folder)
    np.testing.assert_array_equal(
        np.asarray(loaded.mask_decoder.iou_token.weight[...]), np.asarray(ours.mask_decoder.iou_token.weight[...])
    )


def test_save_pretrained_loads_in_transformers_unchanged(ours, reference, tmp_path):
    ours.save_pretrained(tmp_path)
    again = transformers.Sam2Model.from_pretrained(tmp_path).eval()
    want = reference.state_dict()
    got = again.state_dict()
    assert set(got) == set(want)
    for name, tensor in want.items():
        assert torch.equal(got[name], tensor), name


def test_dtype_cast_on_load(checkpoint):
    model = Sam2Model.from_pretrained(checkpoint, dtype=jnp.bfloat16)
    dtypes = {v.get_value().dtype for _, v in nnx.to_flat_state(nnx.state(model))}
    assert dtypes == {jnp.dtype(jnp.bfloat16)}


@pytest.mark.parametrize("name", ["tiny", "demo", "hiera-tiny", "hiera-small", "hiera-base-plus", "hiera-large"])
def test_presets_have_the_transformers_tensor_shapes(name):
    cfg = preset(Sam2Config, name)
    with torch.device("meta"):
        reference = transformers_model(cfg)
    want = {k: tuple(v.shape) for k, v in reference.state_dict().items()}
    abstract = nnx.eval_shape(lambda: Sam2Model(cfg, rngs=nnx.Rngs(0)))
    names = Sam2NameMap(cfg)
    got = {}
    for path, var in nnx.to_flat_state(nnx.state(abstract)):
        for name, layout, layer in checkpoint_names(names, path, var):  # a stacked run of blocks: one per block
            got[name] = layout.checkpoint_shape(var.get_value().shape[0 if layer is None else 1 :])
    assert got == want


def test_real_presets_shapes():
    large = preset(Sam2Config, "hiera-large").vision.backbone
    assert (large.hidden_size, large.blocks_per_stage, large.window_size_per_stage) == (
        144,
        (2, 6, 36, 4),
        (8, 4, 16, 8),
    )
    assert preset(Sam2Config, "hiera-base-plus").vision.backbone.window_positional_embedding_background_size == (14, 14)


def test_demo_preset_is_tiny_at_256_px_and_a_few_megabytes(tmp_path):
    from affgrasp_jax.models.sam2.config import for_image_size

    cfg = preset(Sam2Config, "demo")
    assert cfg == for_image_size(preset(Sam2Config, "tiny"), 256)
    assert cfg.vision.backbone_feature_sizes == ((64, 64), (32, 32), (16, 16))
    folder = Sam2Model(cfg, rngs=nnx.Rngs(0)).save_pretrained(tmp_path / "demo")
    assert read_hf_config(folder) == cfg
    assert (folder / "model.safetensors").stat().st_size < 2_000_000


def test_global_attention_at_a_pooling_stage_start_is_rejected():
    cfg = preset(Sam2Config, "hiera-tiny")
    with pytest.raises(ConfigError, match="first block of a pooling stage"):
        dataclasses.replace(
            cfg,
            vision=dataclasses.replace(
                cfg.vision, backbone=dataclasses.replace(cfg.vision.backbone, global_attention_blocks=(3, 7))
            ),
        )


def test_hiera_defaults_match_transformers():
    ref = transformers.Sam2HieraDetConfig()
    ours = HieraConfig()
    assert list(ours.blocks_per_stage) == ref.blocks_per_stage
    assert list(ours.window_size_per_stage) == ref.window_size_per_stage
    assert list(ours.global_attention_blocks) == ref.global_attention_blocks
    assert list(ours.embed_dim_per_stage) == ref.embed_dim_per_stage


def test_inconsistent_configs_are_rejected_by_name(tiny_cfg):
    from affgrasp_jax.models.sam2.config import from_hf_config

    with pytest.raises(ConfigError, match="prompt_encoder.image_size"):
        dataclasses.replace(tiny_cfg, prompt_encoder=dataclasses.replace(tiny_cfg.prompt_encoder, image_size=256))
    with pytest.raises(ConfigError, match="model_type 'sam'"):
        from_hf_config({"model_type": "sam"})


def test_every_video_model_tensor_is_known_as_video_only():
    """A released checkpoint holds the video model's tensors too; the loader must skip all of them."""
    from affgrasp_jax.models.sam2.params import VIDEO_ONLY

    cfg = preset(Sam2Config, "tiny")
    with torch.device("meta"):
        image_model = transformers_model(cfg)
        video_config = transformers.Sam2VideoConfig(
            vision_config=image_model.config.vision_config,
            prompt_encoder_config=image_model.config.prompt_encoder_config,
            mask_decoder_config=image_model.config.mask_decoder_config,
        )
        video_model = transformers.Sam2VideoModel(video_config)
    image_names, video_names = set(image_model.state_dict()), set(video_model.state_dict())
    assert image_names < video_names
    assert [n for n in sorted(video_names - image_names) if not VIDEO_ONLY.match(n)] == []
