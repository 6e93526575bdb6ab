"""Qwen2.5-VL model configs: frozen dataclasses, named presets and Hugging Face ``config.json`` reading.

Two ``config.json`` layouts exist: the checkpoints on the Hub (``Qwen/Qwen2.5-VL-7B-Instruct``) keep
the text fields at the top level with ``rope_scaling``; transformers 5 writes them under
``text_config`` with ``rope_parameters``. ``from_hf_config`` reads both.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from affgrasp_jax.config import ConfigError, check_ranges, number, register_preset
from affgrasp_jax.models.dtypes import normalize_dtype_fields

IM_END, END_OF_TEXT = 151645, 151643  # Qwen2.5's <|im_end|> and <|endoftext|>


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """The vision tower (``Qwen2_5_VisionTransformerPretrainedModel``)."""

    depth: int = number(32, ge=1)
    hidden_size: int = number(1280, ge=1)
    intermediate_size: int = number(3420, ge=1)
    num_heads: int = number(16, ge=1)
    in_channels: int = number(3, ge=1)
    patch_size: int = number(14, ge=1)
    temporal_patch_size: int = number(2, ge=1)
    spatial_merge_size: int = number(2, ge=1)
    window_size: int = number(112, ge=1)
    fullatt_block_indexes: tuple[int, ...] = (7, 15, 23, 31)
    out_hidden_size: int = number(3584, ge=1)
    tokens_per_second: int = 2
    rope_theta: float = number(10000.0, gt=0)
    rms_norm_eps: float = 1e-6

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Length of one flattened ``pixel_values`` row: channels x temporal patch x patch x patch."""
        return self.in_channels * self.temporal_patch_size * self.patch_size**2


@dataclasses.dataclass(frozen=True)
class TextConfig:
    """The Qwen2 text decoder."""

    vocab_size: int = number(152064, ge=1)
    hidden_size: int = number(3584, ge=1)
    intermediate_size: int = number(18944, ge=1)
    num_hidden_layers: int = number(28, ge=1)
    num_attention_heads: int = number(28, ge=1)
    num_key_value_heads: int = number(4, ge=1)
    rms_norm_eps: float = 1e-6
    rope_theta: float = number(1000000.0, gt=0)
    mrope_section: tuple[int, int, int] = (16, 24, 24)

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads


@dataclasses.dataclass(frozen=True)
class Qwen2_5_VLConfig:
    """The whole model; ``dtype`` is the compute dtype, ``param_dtype`` the stored weights' dtype
    (any spelling of a dtype is normalised to its name, e.g. ``jnp.bfloat16`` -> ``"bfloat16"``).

    ``remat`` recomputes each decoder layer's and vision block's activations in the backward pass
    (gradient checkpointing) instead of keeping them: less memory for training, same numbers.
    ``scan_layers`` runs the stacked decoder layers and vision blocks as one loop each (one layer
    in the compiled program); off, the loop is unrolled (the same parameters and numbers, a layer
    body per layer: longer compiles).
    """

    vision: VisionConfig = VisionConfig()
    text: TextConfig = TextConfig()
    tie_word_embeddings: bool = False
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: bool = False
    scan_layers: bool = True

    def __post_init__(self) -> None:
        normalize_dtype_fields(self)
        validate(self)


def validate(cfg: Qwen2_5_VLConfig) -> None:
    """Raises ``ConfigError`` naming the first field whose value the model cannot run with."""
    check_ranges(cfg)  # first: the checks below divide by sizes
    t, v = cfg.text, cfg.vision
    if t.hidden_size % t.num_attention_heads:
        raise ConfigError(
            f"text.hidden_size {t.hidden_size} is not divisible by num_attention_heads {t.num_attention_heads}"
        )
    if t.num_attention_heads % t.num_key_value_heads:
        raise ConfigError(
            f"text.num_attention_heads {t.num_attention_heads} is not a multiple of "
            f"num_key_value_heads {t.num_key_value_heads}"
        )
    if len(t.mrope_section) != 3 or sum(t.mrope_section) * 2 != t.head_dim:
        raise ConfigError(
            f"text.mrope_section {t.mrope_section} must be 3 values summing to head_dim/2 = {t.head_dim // 2}"
        )
    if v.hidden_size % v.num_heads or v.head_dim % 4:
        raise ConfigError(
            f"vision.hidden_size {v.hidden_size} / num_heads {v.num_heads} must give a head_dim divisible by 4"
        )
    if v.window_size % (v.patch_size * v.spatial_merge_size):
        raise ConfigError(
            f"vision.window_size {v.window_size} is not a multiple of patch_size x spatial_merge_size"
            f" = {v.patch_size * v.spatial_merge_size}"
        )
    bad = [i for i in v.fullatt_block_indexes if not 0 <= i < v.depth]
    if bad:
        raise ConfigError(f"vision.fullatt_block_indexes {bad} are outside depth {v.depth}")


def _rope(section: dict[str, Any]) -> dict[str, Any]:
    return section.get("rope_parameters") or section.get("rope_scaling") or {}


def from_hf_config(data: dict[str, Any], **overrides: Any) -> Qwen2_5_VLConfig:
    """Builds the config from a Hugging Face ``config.json`` dict (either layout); ``overrides`` set fields."""
    if data.get("model_type") not in (None, "qwen2_5_vl"):
        raise ConfigError(f"config.json model_type {data.get('model_type')!r} is not 'qwen2_5_vl'")
    text = dict(data.get("text_config") or {})
    for key, value in data.items():  # Hub layout: text fields at the top level
        text.setdefault(key, value)
    rope = {**_rope(data), **_rope(text)}
    if rope.get("rope_type", rope.get("type", "default")) not in ("default", "mrope"):
        raise ConfigError(
            f"rope type {rope.get('rope_type', rope.get('type'))!r} is not supported (only default/mrope)"
        )
    if text.get("use_sliding_window"):
        raise ConfigError("use_sliding_window=true is not supported")
    vision = data.get("vision_config") or {}
    vision_rope = vision.get("rope_parameters") or {}
    try:
        text_cfg = TextConfig(
            vocab_size=text["vocab_size"],
            hidden_size=text["hidden_size"],
            intermediate_size=text["intermediate_size"],
            num_hidden_layers=text["num_hidden_layers"],
            num_attention_heads=text["num_attention_heads"],
            num_key_value_heads=text.get("num_key_value_heads") or text["num_attention_heads"],
            rms_norm_eps=text.get("rms_norm_eps", 1e-6),
            rope_theta=float(rope.get("rope_theta", text.get("rope_theta", 1000000.0))),
            mrope_section=tuple(rope.get("mrope_section", (16, 24, 24))),
        )
        vision_cfg = VisionConfig(
            depth=vision["depth"],
            hidden_size=vision["hidden_size"],
            intermediate_size=vision["intermediate_size"],
            num_heads=vision["num_heads"],
            in_channels=vision.get("in_channels", vision.get("in_chans", 3)),
            patch_size=vision.get("patch_size", vision.get("spatial_patch_size", 14)),
            temporal_patch_size=vision.get("temporal_patch_size", 2),
            spatial_merge_size=vision.get("spatial_merge_size", 2),
            window_size=vision.get("window_size", 112),
            fullatt_block_indexes=tuple(vision.get("fullatt_block_indexes", (7, 15, 23, 31))),
            out_hidden_size=vision.get("out_hidden_size", text["hidden_size"]),
            tokens_per_second=vision.get("tokens_per_second", 2),
            rope_theta=float(vision_rope.get("rope_theta", 10000.0)),
        )
    except KeyError as err:
        raise ConfigError(f"config.json lacks the field {err.args[0]!r}") from None
    if vision.get("hidden_act", "silu") != "silu" or text.get("hidden_act", "silu") != "silu":
        raise ConfigError("only hidden_act 'silu' is supported")
    fields = dict(
        vision=vision_cfg,
        text=text_cfg,
        tie_word_embeddings=bool(data.get("tie_word_embeddings", text.get("tie_word_embeddings", False))),
        image_token_id=data.get("image_token_id", 151655),
        video_token_id=data.get("video_token_id", 151656),
        vision_start_token_id=data.get("vision_start_token_id", 151652),
        vision_end_token_id=data.get("vision_end_token_id", 151653),
    )
    fields.update(overrides)
    return Qwen2_5_VLConfig(**fields)


def to_hf_config(cfg: Qwen2_5_VLConfig) -> dict[str, Any]:
    """The transformers 5 ``config.json`` dict that ``transformers`` reads back into the same model."""
    t, v = cfg.text, cfg.vision
    return {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        "dtype": cfg.param_dtype,
        "image_token_id": cfg.image_token_id,
        "video_token_id": cfg.video_token_id,
        "vision_start_token_id": cfg.vision_start_token_id,
        "vision_end_token_id": cfg.vision_end_token_id,
        "tie_word_embeddings": cfg.tie_word_embeddings,
        "text_config": {
            "model_type": "qwen2_5_vl_text",
            "vocab_size": t.vocab_size,
            "hidden_size": t.hidden_size,
            "intermediate_size": t.intermediate_size,
            "num_hidden_layers": t.num_hidden_layers,
            "num_attention_heads": t.num_attention_heads,
            "num_key_value_heads": t.num_key_value_heads,
            "hidden_act": "silu",
            "rms_norm_eps": t.rms_norm_eps,
            "tie_word_embeddings": cfg.tie_word_embeddings,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": t.rope_theta,
                "mrope_section": list(t.mrope_section),
            },
            # transformers' defaults are Qwen's ids (151643, 151645): a smaller vocabulary (the synthetic
            # tokenizer's) has none of them, and its stop ids come from its tokenizer
            **({} if t.vocab_size > max(IM_END, END_OF_TEXT) else {"bos_token_id": None, "eos_token_id": None}),
        },
        "vision_config": {
            "model_type": "qwen2_5_vl_vision",
            "depth": v.depth,
            "hidden_size": v.hidden_size,
            "intermediate_size": v.intermediate_size,
            "num_heads": v.num_heads,
            "in_channels": v.in_channels,
            "patch_size": v.patch_size,
            "temporal_patch_size": v.temporal_patch_size,
            "spatial_merge_size": v.spatial_merge_size,
            "window_size": v.window_size,
            "fullatt_block_indexes": list(v.fullatt_block_indexes),
            "out_hidden_size": v.out_hidden_size,
            "tokens_per_second": v.tokens_per_second,
            "hidden_act": "silu",
            "rope_parameters": {"rope_type": "axial", "rope_theta": v.rope_theta},
        },
    }


@register_preset(Qwen2_5_VLConfig, "qwen2p5_vl_7b")
def qwen2p5_vl_7b() -> Qwen2_5_VLConfig:
    """The shape of ``Qwen/Qwen2.5-VL-7B-Instruct`` (8.29 B parameters with the vision tower)."""
    return Qwen2_5_VLConfig(param_dtype="bfloat16", dtype="bfloat16")


@register_preset(Qwen2_5_VLConfig, "qwen2p5_vl_7b_2layer")
def qwen2p5_vl_7b_2layer() -> Qwen2_5_VLConfig:
    """The 7B's widths with 2 decoder layers and 2 vision blocks (the second full attention): its
    per-layer programs and collectives, compiled for a slice in minutes (``affgrasp plan``)."""
    cfg = qwen2p5_vl_7b()
    return dataclasses.replace(
        cfg,
        text=dataclasses.replace(cfg.text, num_hidden_layers=2),
        vision=dataclasses.replace(cfg.vision, depth=2, fullatt_block_indexes=(1,)),
    )


@register_preset(Qwen2_5_VLConfig, "qwen2p5_vl_3b")
def qwen2p5_vl_3b() -> Qwen2_5_VLConfig:
    """The shape of ``Qwen/Qwen2.5-VL-3B-Instruct`` (its ``config.json``: a 36-layer 2048-wide text decoder with
    tied embeddings, the 7B's vision tower projecting to 2048)."""
    return Qwen2_5_VLConfig(
        vision=VisionConfig(out_hidden_size=2048),
        text=TextConfig(
            vocab_size=151936,
            hidden_size=2048,
            intermediate_size=11008,
            num_hidden_layers=36,
            num_attention_heads=16,
            num_key_value_heads=2,
        ),
        tie_word_embeddings=True,
        param_dtype="bfloat16",
        dtype="bfloat16",
    )


@register_preset(Qwen2_5_VLConfig, "tiny")
def tiny() -> Qwen2_5_VLConfig:
    """A few-kilobyte model for unit tests; ids of the special tokens fit its vocabulary."""
    return Qwen2_5_VLConfig(
        vision=VisionConfig(
            depth=2,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            window_size=56,
            fullatt_block_indexes=(1,),
            out_hidden_size=32,
        ),
        text=TextConfig(
            vocab_size=256,
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            rope_theta=10000.0,
            mrope_section=(1, 1, 2),
        ),
        image_token_id=100,
        video_token_id=101,
        vision_start_token_id=98,
        vision_end_token_id=99,
    )


@register_preset(Qwen2_5_VLConfig, "demo")
def demo() -> Qwen2_5_VLConfig:
    """The shipped demo model: trained from scratch on the synthetic data (112 px images, 16 visual tokens,
    the synthetic tokenizer's 256 ids), small enough to train on a laptop's CPU in about an hour."""
    return Qwen2_5_VLConfig(
        vision=VisionConfig(
            depth=2,
            hidden_size=64,
            intermediate_size=128,
            num_heads=2,
            window_size=56,
            fullatt_block_indexes=(1,),
            out_hidden_size=128,
        ),
        text=TextConfig(
            vocab_size=256,
            hidden_size=128,
            intermediate_size=256,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            rope_theta=10000.0,
            mrope_section=(4, 6, 6),
        ),
        image_token_id=100,
        video_token_id=101,
        vision_start_token_id=98,
        vision_end_token_id=99,
    )


@register_preset(Qwen2_5_VLConfig, "bench-small")
def bench_small() -> Qwen2_5_VLConfig:
    """The model timed by ``bench/forward.py``."""
    return Qwen2_5_VLConfig(
        vision=VisionConfig(
            depth=8,
            hidden_size=256,
            intermediate_size=1024,
            num_heads=4,
            window_size=112,
            fullatt_block_indexes=(3, 7),
            out_hidden_size=512,
        ),
        text=TextConfig(
            vocab_size=32768,
            hidden_size=512,
            intermediate_size=1536,
            num_hidden_layers=8,
            num_attention_heads=8,
            num_key_value_heads=2,
            rope_theta=1000000.0,
            mrope_section=(8, 12, 12),
        ),
        image_token_id=32000,
        video_token_id=32001,
        vision_start_token_id=32002,
        vision_end_token_id=32003,
    )
