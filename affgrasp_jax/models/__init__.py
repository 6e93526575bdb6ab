"""Flax NNX ports of Qwen2.5-VL and SAM 2, with LoRA adapters."""
