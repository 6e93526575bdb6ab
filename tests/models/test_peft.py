"""PEFT adapter folders both ways: ``peft`` loads our exported adapters onto transformers' model (the
logits of our merged export), and our model loads a folder ``peft`` wrote (the logits of peft's merged
model), refusing what our LoRA layers cannot hold; the trainers, ``eval`` and ``predict`` take one."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import jax
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file

from affgrasp_jax import config as C
from affgrasp_jax.cli import main
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLForConditionalGeneration,
    forward,
    prepare_inputs,
)
from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.train.policy import build_model
from affgrasp_jax.train.sam import SamTrainConfig
from affgrasp_jax.train.sam import build_model as build_sam
from affgrasp_jax.train.sft import SftTrainConfig, SftTrainer, check_config
from tests.helpers.tiny_qwen import tiny_qwen_config

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
peft = pytest.importorskip("peft")

IMAGE, VISION_START, VISION_END = 100, 98, 99  # tiny_qwen_config's ids
GRID = (1, 4, 4)  # one image of 16 patches: 4 image tokens
IDS = np.asarray([[5, 7, VISION_START, IMAGE, IMAGE, IMAGE, IMAGE, VISION_END, 9, 11, 13, 2, 3]])
PIXELS = np.random.RandomState(0).randn(16, 3 * 2 * 14 * 14).astype(np.float32)


def with_random_adapters(model) -> None:
    """B is zero at init: random B gives adapters that change the outputs."""
    for i, (_, layer) in enumerate(lora.lora_layers(model)):
        layer.lora_b.set_value(0.1 * jax.random.normal(jax.random.key(i), layer.lora_b.get_value().shape))


def assert_same_adapters(model, expected) -> None:
    """``model`` has adapters on the layers ``expected`` has, with the same scaling and matrices."""
    layers, wanted = lora.lora_layers(model), dict(lora.lora_layers(expected))
    assert layers and [path for path, _ in layers] == list(wanted)
    for path, layer in layers:
        assert layer.scaling == wanted[path].scaling
        for name in ("lora_a", "lora_b"):
            np.testing.assert_array_equal(
                np.asarray(getattr(layer, name).get_value()), np.asarray(getattr(wanted[path], name).get_value())
            )


def test_peft_loads_the_exported_adapters_and_gives_the_merged_exports_logits(tmp_path):
    torch.manual_seed(0)
    transformers.Qwen2_5_VLForConditionalGeneration(tiny_qwen_config(tie=False)).save_pretrained(tmp_path / "base")
    ours = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "base")
    lora.apply_lora(ours, lora.LoraConfig(rank=4, alpha=8.0, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(1))
    with_random_adapters(ours)
    adapters = ours.save_adapters(tmp_path / "adapters", base_model=tmp_path / "base")
    config = json.loads((adapters / "adapter_config.json").read_text())
    assert config["base_model_name_or_path"] == str(tmp_path / "base") and config["task_type"] == "CAUSAL_LM"
    ours.save_pretrained(tmp_path / "merged")

    def logits(model):
        with torch.no_grad():
            return model.eval()(input_ids=torch.tensor([[5, 7, 9, 11, 13, 2, 3]])).logits.numpy()

    base = transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "base")
    with_adapters = logits(peft.PeftModel.from_pretrained(base, str(adapters)))
    merged = logits(transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "merged"))
    np.testing.assert_allclose(with_adapters, merged, atol=1e-5, rtol=0)
    plain = logits(transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "base"))
    assert np.abs(with_adapters - plain).max() > 1e-2  # the adapters were applied, not dropped


# --------------------------------------------------------------------------------------------
# A folder peft wrote, onto our model


def torch_logits(model) -> np.ndarray:
    with torch.no_grad():
        return model.eval()(
            input_ids=torch.tensor(IDS),
            pixel_values=torch.tensor(PIXELS),
            image_grid_thw=torch.tensor([GRID]),
            mm_token_type_ids=torch.tensor((IDS == IMAGE).astype(np.int64)),
        ).logits.numpy()


def our_logits(model) -> np.ndarray:
    """The logits of ``model`` on the text-and-image input, jitted (eagerly the ops dispatch one by one)."""
    graphdef, state = nnx.split(model)
    prepared = prepare_inputs(model.config, IDS, None, np.asarray([GRID]))
    inputs = dict(input_ids=IDS, position_ids=prepared["position_ids"], vision_layout=prepared["vision_layout"])
    with jax.default_matmul_precision("highest"):
        logits = jax.jit(lambda state: forward(graphdef, state, pixel_values=PIXELS, **inputs).logits)(state)
    return np.asarray(logits)


@pytest.fixture(scope="module")
def peft_folder(tmp_path_factory):
    """(base folder, peft adapter folder, peft's merged logits, the base's logits): random non-zero
    rsLoRA adapters on text and vision layers, written by peft's ``save_pretrained``."""
    root = tmp_path_factory.mktemp("peft")
    torch.manual_seed(0)
    base = transformers.Qwen2_5_VLForConditionalGeneration(tiny_qwen_config(tie=False))
    base.save_pretrained(root / "base")
    plain = torch_logits(base)
    config = peft.LoraConfig(
        r=4,
        lora_alpha=8,
        lora_dropout=0.1,
        use_rslora=True,
        target_modules=["q_proj", "v_proj", "o_proj", "down_proj", "qkv"],
        init_lora_weights=False,
    )
    adapted = peft.get_peft_model(base, config)
    adapted.save_pretrained(root / "adapters")
    return root / "base", root / "adapters", torch_logits(adapted.merge_and_unload()), plain


def test_a_peft_folder_loads_onto_our_model_with_peft_merged_logits(peft_folder):
    base, adapters, merged, plain = peft_folder
    ours = Qwen2_5_VLForConditionalGeneration.from_pretrained(base)
    loaded = ours.load_adapters(adapters)
    # rsLoRA scales by alpha / sqrt(r) = 4: alpha 16 at rank 4 in our convention; dropout kept for training
    assert (loaded.rank, loaded.alpha, loaded.dropout) == (4, 16.0, pytest.approx(0.1))
    paths = [name for path, layer in lora.lora_layers(ours) for name in lora.layer_names(path, layer)]
    assert len(paths) == 2 * 4 + 2 * 2  # q, v, o, down of 2 decoder layers; qkv, down of 2 vision blocks
    assert "visual/blocks/1/attn/qkv" in paths and "model/layers/0/self_attn/k_proj" not in paths
    assert np.abs(merged - plain).max() > 1e-2  # the adapters change the logits
    np.testing.assert_allclose(our_logits(ours), merged, atol=1e-5, rtol=0)  # unmerged
    lora.merge(ours)
    np.testing.assert_allclose(our_logits(ours), merged, atol=1e-5, rtol=0)


def test_our_export_loads_back_to_the_same_adapters(peft_folder, tmp_path):
    base, adapters, _, _ = peft_folder
    first = Qwen2_5_VLForConditionalGeneration.from_pretrained(base)
    first.load_adapters(adapters)
    again = Qwen2_5_VLForConditionalGeneration.from_pretrained(base)
    again.load_adapters(first.save_adapters(tmp_path / "ours"))
    assert_same_adapters(again, first)


def _edit_config(folder, **changes):
    path = folder / "adapter_config.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def _edit_tensors(folder, edit):
    path = folder / "adapter_model.safetensors"
    tensors = load_file(path)
    edit(tensors)
    save_file(tensors, path)


A_KEY = "base_model.model.model.language_model.layers.0.self_attn.q_proj.lora_A.weight"
REFUSED = {
    "use_dora": (lambda f: _edit_config(f, use_dora=True), "use_dora=True asks for DoRA"),
    "bias": (lambda f: _edit_config(f, bias="lora_only"), "bias='lora_only'"),
    "modules_to_save": (lambda f: _edit_config(f, modules_to_save=["lm_head"]), "modules_to_save"),
    "a target we cannot adapt": (
        lambda f: _edit_config(f, target_modules=["q_proj", "embed_tokens"]),
        "no linear layer of Qwen2_5_VLForConditionalGeneration for target_modules embed_tokens",
    ),
    "a wrong shape": (
        lambda f: _edit_tensors(f, lambda t: t.update({A_KEY: t[A_KEY][:2]})),
        rf"{A_KEY} has shape \(2, 32\), the layer needs \(4, 32\)",
    ),
    "a missing tensor": (
        lambda f: _edit_tensors(f, lambda t: t.pop(A_KEY.replace("lora_A", "lora_B"))),
        "missing tensor " + A_KEY.replace("lora_A", "lora_B"),
    ),
    "a pickle": (
        lambda f: (f / "adapter_model.safetensors").rename(f / "adapter_model.bin"),
        "adapter_model.bin .a pickle., which is not read",
    ),
}


@pytest.fixture(scope="module")
def bare_model(peft_folder):
    """One model for every refusal: a refused folder changes nothing of it."""
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(peft_folder[0])


@pytest.mark.parametrize("case", list(REFUSED))
def test_what_our_lora_layers_cannot_hold_is_refused_by_name(case, peft_folder, bare_model, tmp_path):
    folder = shutil.copytree(peft_folder[1], tmp_path / "adapters")
    edit, message = REFUSED[case]
    edit(folder)
    with pytest.raises(CheckpointError, match=message):
        bare_model.load_adapters(folder)
    assert not lora.lora_layers(bare_model)


# --------------------------------------------------------------------------------------------
# The trainers' `adapters`, and `--adapters` of eval and predict


@pytest.fixture(scope="module")
def policy_adapters(tmp_path_factory):
    """(SFT config of the tiny random policy, the folder of random adapters for it, their model)."""
    cfg = dataclasses.replace(
        C.preset(SftTrainConfig, "tiny"),
        train_extra="",
        lora=lora.LoraConfig(rank=4, alpha=8.0, target=TEXT_LORA_TARGET),
    )
    model, _ = build_model(cfg)
    with_random_adapters(model)
    return cfg, model.save_adapters(tmp_path_factory.mktemp("policy") / "adapters"), model


def test_a_trainer_with_adapters_starts_from_the_folders(policy_adapters, synth_root, tmp_path):
    cfg, folder, source = policy_adapters
    cfg = dataclasses.replace(cfg, data_root=str(synth_root), adapters=str(folder), lora=lora.LoraConfig(rank=0))
    trainer = SftTrainer(cfg, cfg.steps)
    assert_same_adapters(trainer.model_with(trainer.initial_state()["trainable"]), source)
    # lora naming the folder's rank and alpha agrees; other values contradict the folder
    check_config(dataclasses.replace(cfg, lora=lora.LoraConfig(rank=4, alpha=8.0, target="x")))
    with pytest.raises(C.ConfigError, match="lora.rank=8 lora.alpha=16 contradict the adapters"):
        check_config(dataclasses.replace(cfg, lora=lora.LoraConfig(rank=8, alpha=16.0, target="x")))
    dora = shutil.copytree(folder, tmp_path / "dora")
    _edit_config(dora, use_dora=True)
    with pytest.raises(C.ConfigError, match="adapters: .*use_dora"):
        check_config(dataclasses.replace(cfg, adapters=str(dora)))


def test_the_sam_trainer_with_adapters_starts_from_the_folders(tmp_path):
    cfg = C.preset(SamTrainConfig, "tiny")
    source = build_sam(cfg)
    with_random_adapters(source)
    folder = source.save_adapters(tmp_path / "adapters")
    assert_same_adapters(
        build_sam(dataclasses.replace(cfg, adapters=str(folder), lora=lora.LoraConfig(rank=0))), source
    )


def test_the_responder_merges_the_adapters_it_loads(tiny_segmenter_folders, tmp_path):
    qwen, _ = tiny_segmenter_folders
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(qwen)
    lora.apply_lora(model, lora.LoraConfig(rank=2, alpha=4.0, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(0))
    with_random_adapters(model)
    responder = QwenResponder.from_pretrained(qwen, SegmentConfig(), adapters=model.save_adapters(tmp_path / "a"))
    layers = dict(lora.lora_layers(nnx.merge(responder.engine.graphdef, responder.state)))
    assert layers and all(layer.merged for layer in layers.values())
    for path, layer in lora.lora_layers(model):
        np.testing.assert_allclose(
            np.asarray(layers[path].kernel.get_value()),
            np.asarray(layer.kernel.get_value() + layer.delta()),
            atol=1e-6,
        )


def test_eval_and_predict_take_adapters_and_name_a_bad_folder(policy_adapters, synth_root, tmp_path, capsys):
    _, folder, _ = policy_adapters
    bad = shutil.copytree(folder, tmp_path / "dora")
    _edit_config(bad, use_dora=True)
    checkpoints = []
    for flag in ("model", "sam"):  # the folders are checked before any weights are read
        (tmp_path / flag).mkdir()
        (tmp_path / flag / "config.json").write_text("{}")
        checkpoints += [f"--{flag}", str(tmp_path / flag)]
    image = tmp_path / "image.png"
    cv2.imwrite(str(image), np.zeros((16, 16, 3), np.uint8))
    runs = {
        "predict": ["predict", str(image), "pour tea", *checkpoints],
        "eval": ["eval", *checkpoints, "--data-root", str(synth_root), "--subsets", "synth_val_seen", "limit=1"],
    }
    for command, argv in runs.items():
        out = tmp_path / command
        assert main([*argv, "--adapters", str(bad), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("affgrasp: error: ") and "use_dora" in err and err.count("\n") == 1, err
        assert C.load_file(out / "config.yaml")["adapters"] == str(bad)
    assert main([*runs["eval"], "--mode", "mean_box", "--adapters", str(folder), "--out", str(tmp_path / "f")]) == 2
    assert "adapters load onto the model, which mode=mean_box does not run" in capsys.readouterr().err


def test_a_peft_folder_with_adapters_in_some_layers_loads_onto_the_stacked_layers(tmp_path):
    """``layers_to_transform`` leaves layer 1 without adapters: ours holds a zero adapter there (zero A and B,
    so it changes nothing and gets no gradient) and gives peft's merged logits."""
    torch.manual_seed(1)
    base = transformers.Qwen2_5_VLForConditionalGeneration(tiny_qwen_config(tie=False))
    base.save_pretrained(tmp_path / "base")
    config = peft.LoraConfig(
        r=2, lora_alpha=4, target_modules=["q_proj", "down_proj"], layers_to_transform=[0], init_lora_weights=False
    )
    adapted = peft.get_peft_model(base, config)
    adapted.save_pretrained(tmp_path / "adapters")
    merged = torch_logits(adapted.merge_and_unload())
    ours = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "base")
    ours.load_adapters(tmp_path / "adapters")
    layers = dict(lora.lora_layers(ours))
    q = layers["model/layers/self_attn/q_proj"]
    assert np.abs(np.asarray(q.lora_b.get_value()[0])).max() > 0
    assert not np.asarray(q.lora_a.get_value()[1]).any() and not np.asarray(q.lora_b.get_value()[1]).any()
    np.testing.assert_allclose(our_logits(ours), merged, atol=1e-5, rtol=0)
