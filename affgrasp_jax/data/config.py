"""The data commands' configs: the synthetic dataset, a subset's batches, box-point prompts and the
IoU convention, and ``affgrasp data inspect`` / ``data prompts``. Model and trainer configs live
beside their code and register their presets the same way (``config.register_preset``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from affgrasp_jax.config import number, register_preset


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """The procedural RGB-D affordance dataset, written in RAGNet's layout.

    Counts are samples (one target part in one scene); ``novel_classes`` appear only in
    ``val_novel``, so that split measures generalisation to unseen object classes. Objects turn
    about the vertical by a yaw drawn in +-``max_yaw_degrees`` (0: every object faces the same way,
    the easy end of a curriculum).
    """

    seed: int = 0
    width: int = number(320, ge=32)
    height: int = number(240, ge=32)
    train: int = 96
    reasoning_train: int = 48
    val_seen: int = 32
    val_novel: int = 24
    reasoning_easy: int = 24
    reasoning_hard: int = 24
    min_objects: int = number(1, ge=1)
    max_objects: int = number(4, ge=1)
    max_yaw_degrees: float = number(180.0, ge=0, le=180)
    novel_classes: tuple[str, ...] = ("scoop", "screwdriver")
    jpeg_quality: int = number(95, le=100)


register_preset(SynthConfig, "tiny")(
    lambda: SynthConfig(
        width=128, height=96, train=8, reasoning_train=4, val_seen=6, val_novel=4, reasoning_easy=4, reasoning_hard=4
    )
)
# The shipped demo models' data: 112 px squares (the models' input, so no resampling), a curriculum
# of one upright object, then full scenes (their instructions, then with the reasoning questions
# pooled); the demo scores them on scenes of a seed neither used.
register_preset(SynthConfig, "demo-stage1")(
    lambda: SynthConfig(
        width=112,
        height=112,
        train=30000,
        reasoning_train=0,
        val_seen=128,
        val_novel=64,
        reasoning_easy=0,
        reasoning_hard=0,
        min_objects=1,
        max_objects=1,
        max_yaw_degrees=0.0,
    )
)
register_preset(SynthConfig, "demo-stage2")(
    lambda: SynthConfig(
        width=112,
        height=112,
        train=30000,
        reasoning_train=3000,
        val_seen=128,
        val_novel=64,
        reasoning_easy=64,
        reasoning_hard=64,
    )
)


def _training_set(seed: int, train: int, reasoning_train: int) -> SynthConfig:
    """Full 112 px scenes for training only: no held-out split."""
    return SynthConfig(
        seed=seed,
        width=112,
        height=112,
        train=train,
        reasoning_train=reasoning_train,
        val_seen=0,
        val_novel=0,
        reasoning_easy=0,
        reasoning_hard=0,
    )


# The ablation's split in miniature, as the paper's (3,313 cold-start samples, 39,087 for RL): a
# cold-start set about 8 % the size of the RL set, instructions and reasoning questions 4 : 1 in
# both, on seeds of their own (the demo scores seed 1).
register_preset(SynthConfig, "ablation-cold")(lambda: _training_set(3, 320, 80))
register_preset(SynthConfig, "ablation-rl")(lambda: _training_set(2, 4096, 1024))
register_preset(SynthConfig, "demo")(
    lambda: SynthConfig(
        seed=1,
        width=112,
        height=112,
        train=256,
        reasoning_train=64,
        val_seen=128,
        val_novel=128,
        reasoning_easy=128,
        reasoning_hard=128,
    )
)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which subset to read and how to batch it."""

    root: str = "runs/synth"
    subset: str = "synth_val_seen"
    image_size: int = number(840, ge=1)
    batch_size: int = number(4, ge=1)
    shuffle: bool = False
    seed: int = 0
    num_epochs: int = number(1, ge=1)
    drop_remainder: bool = False
    strict: bool = False
    worker_count: int = 0


@dataclasses.dataclass(frozen=True)
class BoxPointConfig:
    """Box-point prompt generation and the self-consistency filter."""

    per_component: bool = True
    min_area: int = 16
    model_size: int = number(840, ge=1)
    iou_threshold: float = number(0.6, le=1)


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """gIoU/cIoU scoring: ``ragnet`` counts empty-on-empty as IoU 1, ``visionreasoner`` as 0."""

    convention: Literal["ragnet", "visionreasoner"] = "ragnet"


@dataclasses.dataclass(frozen=True)
class InspectConfig:
    """``affgrasp data inspect``: counts, class histogram and a PNG grid of samples."""

    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    prompts: BoxPointConfig = dataclasses.field(default_factory=BoxPointConfig)
    limit: int = number(16, ge=1)
    cols: int = number(4, ge=1)
    cell: int = number(256, ge=1)


@dataclasses.dataclass(frozen=True)
class BoxPointsConfig:
    """``affgrasp data prompts``: box-point prompts, optionally filtered by self-consistency.

    ``predictor`` names the mask predictor of the filter: ``none`` writes every prompt, ``box``
    uses the filled box as the predicted mask (a geometric baseline, not a segmenter), ``sam2``
    prompts SAM 2 of the checkpoint folder ``sam``, ``data.batch_size`` images a call.
    """

    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    prompts: BoxPointConfig = dataclasses.field(default_factory=BoxPointConfig)
    predictor: Literal["none", "box", "sam2"] = "none"
    sam: str = ""
