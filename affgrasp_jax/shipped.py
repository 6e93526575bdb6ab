"""The models shipped inside the package: the demo's Qwen2.5-VL and SAM 2, trained by the project's own commands.

``checkpoints/`` beside this module holds one Hugging Face folder per name (safetensors, config
and, for Qwen2.5-VL, the synthetic tokenizer) and ``MODEL_CARD.md``: the commands and configs
that made them (``scripts/train_shipped.sh`` runs them), their training time and their figures.
They are small models trained from scratch on the synthetic data (112 px images), not
substitutes for the released checkpoints: ``affgrasp predict``, ``eval``, ``grasp
--instruction`` and ``demo`` use them when no folder is named.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.prompting import SHORT_TEMPLATE, SegmentConfig

CHECKPOINTS = Path(__file__).with_name("checkpoints")
MODEL_CARD = CHECKPOINTS / "MODEL_CARD.md"

T = TypeVar("T")

SHIPPED: dict[str, str] = {
    "qwen-stage1": "Qwen2.5-VL (demo preset) after stage 1 of the SFT curriculum (one upright object per scene)",
    "qwen-stage2": "qwen-stage1 after stage 2 (full scenes, plain instructions): the stand-in for a pretrained "
    "Qwen2.5-VL, the ablation's base",
    "qwen-sft": "qwen-stage2 after SFT on the cold-start set, answers only (the ablation's SFT row)",
    "qwen-cot-sft": "qwen-stage2 after SFT on the cold-start set with brief CoT (the CoT cold start)",
    "qwen-cot-sft-sft": "qwen-cot-sft after SFT on the RL set's true answers (the SFT control)",
    "qwen-grpo": "qwen-cot-sft after GRPO on the RL set with the paper's rewards",
    "sam2-base": "SAM 2 (demo preset) trained on whole-object masks: the stand-in for a pretrained SAM 2",
    "sam2": "sam2-base after fine-tuning on the affordance part masks (stage 3)",
}

# How the shipped Qwen2.5-VL was asked during its training: a 112 px square and a short user turn;
# a brief reasoning and its answer take up to about 220 tokens.
SHIPPED_SEGMENT = SegmentConfig(input_size=112, max_new_tokens=256, prompt_template=SHORT_TEMPLATE, batch_size=16)


def shipped_folder(name: str) -> Path:
    """The folder of the shipped checkpoint ``name`` (one of ``SHIPPED``).

    ``CheckpointError`` when the name is unknown or the package was installed without it (a
    source checkout before ``scripts/train_shipped.sh`` ran, or a build that left package data out).
    """
    if name not in SHIPPED:
        raise CheckpointError(f"no shipped checkpoint {name!r}; shipped: {', '.join(SHIPPED)}")
    folder = CHECKPOINTS / name
    if not (folder / "config.json").is_file():
        raise CheckpointError(
            f"the shipped checkpoint {name} is missing ({folder} has no config.json): "
            f"name a checkpoint folder, or make the shipped ones with scripts/train_shipped.sh"
        )
    return folder


def or_shipped(folder: str | Path | None, name: str) -> str:
    """``folder`` when one is named, else the shipped checkpoint ``name``'s folder."""
    return str(folder) if folder else str(shipped_folder(name))


def with_shipped_models(cfg: T) -> T:
    """``cfg`` (a config with ``model``, ``sam`` and ``segment`` fields) with the shipped final models
    (``qwen-grpo``, ``sam2``) in place of the folders it leaves empty; with the shipped Qwen2.5-VL
    comes the way it was asked in training (``SHIPPED_SEGMENT``), unless ``cfg.segment`` was changed
    from the default."""
    changes: dict[str, Any] = {}
    if not cfg.model:
        changes["model"] = str(shipped_folder("qwen-grpo"))
        if cfg.segment == SegmentConfig():
            changes["segment"] = SHIPPED_SEGMENT
    if not cfg.sam:
        changes["sam"] = str(shipped_folder("sam2"))
    return dataclasses.replace(cfg, **changes)
