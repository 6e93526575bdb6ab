"""Flax NNX ports of Qwen2.5-VL (with its rollout engine) and SAM 2, LoRA adapters, and the
Hugging Face checkpoint I/O both ports share (``hf_checkpoint``)."""
