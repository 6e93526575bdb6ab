"""The fields every trainer's config shares, declared once, and their checks.

``RunConfig`` is what any run has (the model to start from and what of it trains, the data, the
optimizer, the seed, the mesh) on top of the run loop's own ``LoopConfig``, so the loop reads its
settings from the trainer's config itself. ``PolicyRunConfig`` adds what the two Qwen2.5-VL
trainers (SFT and GRPO) share: the tokenizer, compute dtype, how the model is asked, the rewards of
the held-out answers and the export. A trainer's config subclasses one of them and redeclares a
field only to change its default.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Literal

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.models.hf_checkpoint import read_adapter_config
from affgrasp_jax.models.lora import LoraConfig
from affgrasp_jax.parallel.mesh import MeshConfig
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.rl.extra_rewards import load_reward
from affgrasp_jax.rl.rewards import RewardConfig
from affgrasp_jax.train.loop import LoopConfig
from affgrasp_jax.train.optim import OptimConfig, check_optim


@dataclasses.dataclass(frozen=True)
class RunConfig(LoopConfig):
    """The fields of every trainer's config (``steps``, ``log_every``, ... are ``LoopConfig``'s).

    ``model`` is a Hugging Face checkpoint folder to start from; empty builds ``model_preset`` from
    random weights (seeded by ``seed``). ``lora`` adapters train, and so does every parameter whose
    path matches the regex ``train_extra`` (``lora.rank=0`` with ``train_extra='^'``: every
    parameter). ``data_root`` is a data root in RAGNet's layout; empty generates the synthetic
    dataset ``synth`` under the run folder. ``train_subset`` is one subset or several joined by
    ``+``, pooled; ``eval_subset`` is held out, ``eval_batch_size`` samples a call. ``mesh`` splits
    the batch over ``data`` x ``fsdp`` and shards the trained state over ``fsdp``; it may change on
    resume.

    ``adapters`` is a PEFT adapter folder (``adapter_config.json`` + ``adapter_model.safetensors``:
    an ``adapters/`` export, or peft's / TRL's ``save_pretrained``) whose LoRA adapters are put on
    ``model`` and trained further. The folder then sets the adapters: its ``r``, ``lora_alpha``
    (with ``use_rslora``), ``lora_dropout`` and adapted modules replace ``lora``, which must either
    be off (``lora.rank=0``) or name the folder's rank and alpha (``lora.target`` and
    ``lora.dropout`` are not read); another rank or alpha is a ``ConfigError``, and so is a folder
    whose settings our LoRA layers cannot hold (DoRA, trained biases, ``modules_to_save``, ...).
    GRPO's KL reference, the adapters switched off, is then ``model`` without the folder's adapters.
    """

    steps: int = C.number(1000, ge=1)
    model: str = ""
    model_preset: str = "tiny"
    lora: LoraConfig = dataclasses.field(default_factory=LoraConfig)
    adapters: str = ""
    train_extra: str = ""
    data_root: str = ""
    synth: SynthConfig = dataclasses.field(default_factory=SynthConfig)
    train_subset: str = "synth_train"
    eval_subset: str = "synth_val_seen"
    eval_batch_size: int = C.number(8, ge=1)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    seed: int = 0
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)


@dataclasses.dataclass(frozen=True)
class PolicyRunConfig(RunConfig):
    """The fields the Qwen2.5-VL trainers share besides ``RunConfig``'s.

    ``model`` comes with its tokenizer (or ``tokenizer``, a folder); without a ``model``, the
    synthetic data's own tokenizer (``data.synthetic.tokenizer``). ``dtype`` sets the compute dtype
    (``bfloat16``: mixed precision over float32 parameters), ``remat`` rematerialises each decoder
    layer in the backward pass, ``scan_layers`` runs the stacked layers as one loop (false: unrolled,
    the same numbers at a longer compile). ``segment`` is how the model is asked (image square, user-turn
    template, answer schema) and, with its ``max_new_tokens``, how the held-out greedy answers are
    drawn; ``rewards`` score them; ``eval_limit`` > 0 evaluates only the first samples of
    ``eval_subset`` (empty ``eval_subset``: no held-out evaluation). ``export``: ``merged`` writes
    ``model/`` (a Hugging Face folder, adapters merged, with the tokenizer), ``adapters`` writes
    ``adapters/`` (the adapters alone, a PEFT folder), ``both`` both.
    """

    log_every: int = C.number(1, ge=1)
    checkpoint_every: int = C.number(50, ge=1)
    tokenizer: str = ""
    dtype: str | None = None
    remat: bool = False
    scan_layers: bool = True
    eval_limit: int = 0
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    rewards: RewardConfig = dataclasses.field(default_factory=RewardConfig)
    export: Literal["merged", "adapters", "both", "none"] = "merged"


def check_adapters(cfg: RunConfig) -> None:
    """Raises ``ConfigError`` when the ``adapters`` folder is not one our LoRA layers hold, or
    ``cfg.lora`` asks for other adapters than the folder's (see ``RunConfig``)."""
    if not cfg.adapters:
        return
    try:
        folder = read_adapter_config(cfg.adapters)
    except CheckpointError as err:
        raise C.ConfigError(f"adapters: {err}") from err
    if cfg.lora.rank and (cfg.lora.rank != folder.rank or not math.isclose(cfg.lora.alpha, folder.alpha)):
        raise C.ConfigError(
            f"lora.rank={cfg.lora.rank} lora.alpha={cfg.lora.alpha:g} contradict the adapters of {cfg.adapters} "
            f"(rank {folder.rank}, alpha {folder.alpha:g}), which set the LoRA: set lora.rank=0 or those values"
        )


def check_run(cfg: RunConfig) -> None:
    """Raises ``ConfigError`` naming the first shared field that cannot work: a number out of range,
    a schedule longer than ``steps`` (unchecked while ``steps`` is 0, which a trainer resolves
    later), nothing to train, a ``train_extra`` that is not a regex, an ``adapters`` folder that
    does not fit (``check_adapters``)."""
    C.check_ranges(cfg)
    if cfg.steps:
        check_optim(cfg.optim, cfg.steps)
    if not cfg.lora.rank and not cfg.train_extra and not cfg.adapters:
        raise C.ConfigError(
            "nothing would train: set lora.rank > 0, adapters (a PEFT folder) or train_extra (a regex of "
            "parameter paths; full fine-tuning: lora.rank=0 'train_extra=^')"
        )
    try:
        re.compile(cfg.train_extra)
    except re.error as err:
        raise C.ConfigError(f"train_extra is not a regex: {err}") from err
    check_adapters(cfg)


def check_policy_run(cfg: PolicyRunConfig) -> None:
    """``check_run``, then what the policy trainers add: the rewards read the answer keys the
    prompt asks for, ``rewards.extra`` names functions that load, and ``export=adapters`` is
    refused where other weights train too (they would be missing from the PEFT folder)."""
    check_run(cfg)
    for spec in cfg.rewards.extra:  # a missing module or function fails before the run starts
        load_reward(spec)
    if cfg.rewards.schema != cfg.segment.schema:
        raise C.ConfigError(
            f"rewards.schema {cfg.rewards.schema!r} must match segment.schema {cfg.segment.schema!r} "
            "(the prompt asks for the answer keys the rewards read)"
        )
    if cfg.export in ("adapters", "both") and cfg.train_extra:
        raise C.ConfigError(
            f"export={cfg.export} writes the LoRA adapters alone, but train_extra "
            f"{cfg.train_extra!r} trains other weights too: use export=merged"
        )
