"""Qwen2.5-VL in Flax NNX: an exact port of transformers' ``Qwen2_5_VLForConditionalGeneration``."""

from .config import Qwen2_5_VLConfig, TextConfig, VisionConfig, from_hf_config, to_hf_config
from .modeling import TEXT_LORA_TARGET, CausalLMOutput, Qwen2_5_VLForConditionalGeneration, forward, prepare_inputs
from .rope import continuation_position_ids, get_rope_index
from .text import KVCache, SharedPrefix
from .vision import VisionLayout, vision_layout

__all__ = [
    "CausalLMOutput",
    "KVCache",
    "Qwen2_5_VLConfig",
    "Qwen2_5_VLForConditionalGeneration",
    "SharedPrefix",
    "TEXT_LORA_TARGET",
    "TextConfig",
    "VisionConfig",
    "VisionLayout",
    "continuation_position_ids",
    "forward",
    "from_hf_config",
    "get_rope_index",
    "prepare_inputs",
    "to_hf_config",
    "vision_layout",
]
