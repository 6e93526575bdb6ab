"""Shared training-loop pieces, cold-start SFT and SAM 2 LoRA fine-tuning."""
