"""Any checkpoint of a training run, finished or not, as a Hugging Face folder (``affgrasp train export``).

A run exports ``model/`` only when it finishes; a curriculum moves on when the held-out figures say
so, which may be before the last step. The run's ``checkpoints/config.yaml`` (the config its
checkpoints belong to) says which trainer wrote it; that trainer restores the checkpoint and
exports it exactly as the run's end would (adapters merged; a policy with its tokenizer).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from affgrasp_jax import config as C
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.train.checkpoint import Checkpointer
from affgrasp_jax.train.loop import CHECKPOINT_DIR


def run_config(run: str | Path) -> tuple[str, Any]:
    """``(kind, config)`` of the run folder ``run``: ``sft``, ``grpo`` or ``sam`` and the config its
    checkpoints were written under; ``CheckpointError`` when it is none of them."""
    from affgrasp_jax.train.grpo import GrpoTrainConfig
    from affgrasp_jax.train.sam import SamTrainConfig
    from affgrasp_jax.train.sft import SftTrainConfig

    saved = Path(run) / CHECKPOINT_DIR / "config.yaml"
    if not saved.is_file():
        raise CheckpointError(f"{run} is not a training run folder: it has no {CHECKPOINT_DIR}/config.yaml")
    data = C.load_file(saved)
    for kind, cls in (("sft", SftTrainConfig), ("grpo", GrpoTrainConfig), ("sam", SamTrainConfig)):
        try:
            return kind, C.from_dict(cls, data)
        except C.ConfigError:
            continue
    raise CheckpointError(f"{saved} is not the config of an SFT, GRPO or SAM 2 run")


def export_checkpoint(run: str | Path, out: str | Path, step: int | None = None) -> dict[str, Any]:
    """Exports checkpoint ``step`` (default: the newest) of the run folder ``run`` to the folder ``out``;
    returns ``{"kind", "step", "model"}``."""
    from affgrasp_jax.train.grpo import GrpoTrainer
    from affgrasp_jax.train.sam import SamTrainer
    from affgrasp_jax.train.sft import SftTrainer

    kind, cfg = run_config(run)
    if kind == "sam":
        trainer: Any = SamTrainer(cfg)
    elif kind == "grpo":
        trainer = GrpoTrainer(cfg)
    else:  # the schedule's length shapes nothing that is saved
        trainer = SftTrainer(cfg, cfg.steps or cfg.optim.warmup_steps + 1)
    with Checkpointer(Path(run) / CHECKPOINT_DIR, create=False) as checkpoints:
        restored_step, state, _ = checkpoints.restore(trainer.initial_state(), step)
    if kind == "sam":
        trainer.export(state["trainable"], out)
    else:
        trainer.export(state["trainable"], merged=out)
    return {"kind": kind, "step": restored_step, "model": str(out)}
