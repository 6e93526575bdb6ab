"""Stage 1 of training: the chain-of-thought cold start, supervised fine-tuning of Qwen2.5-VL (``affgrasp train sft``).

Each training sample is (image, instruction) -> ``<think>reasoning</think><answer>items</answer>``:
the reasoning and answer come from a CoT file of ``affgrasp data cot`` (JSONL, one record per
sample: ``sample_id``, ``think``, ``answer`` in the ``paper`` schema with its coordinates in a
``frame`` square, rescaled here to the run's ``segment.input_size``), or, with no file, from
``sft_step.sft_target``'s short template written from the sample's labels and true answer. Only
the samples of ``train_subset`` (one subset, or several joined by ``+``, pooled) that have a
record train.

One step: a batch of prompts (the image and the instruction in the chat template, the same
``train.chat_batches`` preprocessing as GRPO, evaluation and prediction) and their targets ->
``sft_step.sft_batch`` (prompts and targets padded to power-of-two buckets, exact masks over the
assistant tokens, ``micro_batches`` chunks) -> the jitted step (cross-entropy of the target
tokens, gradient accumulated over the chunks, ``optim.guarded_update``), sharded over the mesh
like the GRPO update. Held-out greedy rewards (format, accuracy: ``rl.rewards.score``) through the
rollout engine every ``eval_every`` steps and at the end. The run folder is GRPO's: ``config.yaml``,
``metrics.jsonl``, ``curves.png``, ``eval.json``, ``checkpoints/`` and ``model/`` (a Hugging Face
folder, adapters merged, with the tokenizer) that ``affgrasp train grpo model=OUT/model`` starts from.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from jax.sharding import Mesh

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.data.ragnet import open_subset, open_subsets
from affgrasp_jax.errors import InputError
from affgrasp_jax.prompting import SHORT_TEMPLATE, SegmentConfig
from affgrasp_jax.rl.parsing import answer_content
from affgrasp_jax.shipped import SHIPPED_SEGMENT
from affgrasp_jax.train import policy
from affgrasp_jax.train.chat_batches import ChatBatch
from affgrasp_jax.train.loop import run_loop
from affgrasp_jax.train.optim import OptimConfig
from affgrasp_jax.train.run_config import PolicyRunConfig, check_policy_run
from affgrasp_jax.train.run_lock import holds_run_lock
from affgrasp_jax.train.sft_step import make_sft_step, sft_batch, sft_target

log = logging.getLogger(__name__)

CURVES = ("loss", "token_accuracy", "lr")


@dataclasses.dataclass(frozen=True)
class SftTrainConfig(PolicyRunConfig):
    """``affgrasp train sft``: everything one run needs (the shared fields: ``PolicyRunConfig``).

    ``lora.rank`` 0 with ``train_extra`` a regex of parameter paths is full fine-tuning of those
    (the default: the text model, the vision tower frozen). ``cot`` is a CoT JSONL of ``affgrasp
    data cot`` (empty: template targets); ``answers_only`` drops the reasoning from every target
    (``<answer>items</answer>``: the plain-SFT row of the paper's ablation). ``batch_size`` samples
    make one optimizer step, their gradient accumulated over ``micro_batches`` chunks; ``steps`` 0
    runs ``epochs`` passes over the training samples. ``max_target_tokens`` bounds a target
    (reasoning, answer, end of turn): a longer one is left out of its batch, counted and logged.
    ``prompt_buckets`` are the prompt lengths the held-out greedy rollout pads to.
    """

    steps: int = 0
    train_extra: str = r"^(model|lm_head)/"
    optim: OptimConfig = dataclasses.field(
        default_factory=lambda: dataclasses.replace(C.preset(OptimConfig, "sft"), warmup_steps=3)
    )
    cot: str = ""
    answers_only: bool = False
    batch_size: int = C.number(32, ge=1)
    micro_batches: int = C.number(1, ge=1)
    epochs: float = 1.0
    max_target_tokens: int = C.number(2048, ge=1)
    prompt_buckets: tuple[int, ...] = C.number((256, 512, 1024, 2048, 4096), ge=1)


C.register_preset(SftTrainConfig, "paper")(SftTrainConfig)
C.register_preset(SftTrainConfig, "tiny")(
    lambda: SftTrainConfig(
        model_preset="tiny",
        train_extra="^",
        synth=C.preset(SynthConfig, "tiny"),
        segment=SegmentConfig(input_size=112, max_new_tokens=128, prompt_template=SHORT_TEMPLATE, batch_size=4),
        batch_size=4,
        steps=8,
        max_target_tokens=256,
        prompt_buckets=(64, 128, 256),
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=2, weight_decay=0.0),
        checkpoint_every=4,
        keep_checkpoints=2,
        eval_limit=4,
        eval_batch_size=4,
    )
)


def _demo_sft(stage: str, steps: int, warmup: int) -> SftTrainConfig:
    """SFT of the shipped demo model on one stage of its curriculum (``data.config.SynthConfig`` presets
    ``demo-stage1``: one upright object, ``demo-stage2``: full scenes, ``model=`` stage 1's export)."""
    return SftTrainConfig(
        model_preset="demo",
        train_extra="^",
        synth=C.preset(SynthConfig, stage),
        segment=SHIPPED_SEGMENT,
        batch_size=32,
        steps=steps,
        max_target_tokens=128,
        prompt_buckets=(64, 128),
        optim=OptimConfig(
            learning_rate=1e-3, schedule="cosine", warmup_steps=warmup, min_lr_ratio=0.1, weight_decay=0.0
        ),
        log_every=25,
        checkpoint_every=250,
        keep_checkpoints=2,
        eval_every=1000,
        eval_batch_size=64,
    )


C.register_preset(SftTrainConfig, "demo-stage1")(lambda: _demo_sft("demo-stage1", 12000, 200))
C.register_preset(SftTrainConfig, "demo-stage2")(lambda: _demo_sft("demo-stage2", 6000, 100))
# Stage 3: the full scenes' instructions pooled with the reasoning questions (a tenth of the pool),
# from stage 2's export, at a lower rate: what is new is the question's words, not the image.
C.register_preset(SftTrainConfig, "demo-stage3")(
    lambda: dataclasses.replace(
        _demo_sft("demo-stage2", 1500, 50),
        train_subset="synth_train+synth_reasoning_train",
        optim=OptimConfig(learning_rate=5e-4, schedule="cosine", warmup_steps=50, min_lr_ratio=0.1, weight_decay=0.0),
        eval_every=500,
    )
)


def _demo_ablation(synth: str, steps: int, learning_rate: float, warmup: int, checkpoint_every: int) -> SftTrainConfig:
    """Stage 3's pooled SFT on one of the ablation's sets (``SynthConfig`` presets ``ablation-cold``,
    ``ablation-rl``), its targets from ``cot=`` (brief CoT: up to 256 tokens); the sets hold no
    held-out subset."""
    return dataclasses.replace(
        C.preset(SftTrainConfig, "demo-stage3"),
        synth=C.preset(SynthConfig, synth),
        steps=steps,
        max_target_tokens=256,
        optim=OptimConfig(
            learning_rate=learning_rate, schedule="cosine", warmup_steps=warmup, min_lr_ratio=0.1, weight_decay=0.0
        ),
        checkpoint_every=checkpoint_every,
        eval_subset="",
        eval_every=0,
    )


# The ablation's cold start from ``qwen-stage2`` (``answers_only=true``: its plain-SFT row): 300
# steps of 32 on its 400 samples; at stage 3's rate in 100 steps a fifth of the answers still parsed
# (docs/results/grpo.md).
C.register_preset(SftTrainConfig, "demo-cot")(lambda: _demo_ablation("ablation-cold", 300, 1e-3, 20, 100))
# The SFT control from the CoT cold start: the RL set's true answers as targets, as many samples
# (100 x 32) as GRPO's prompts (200 x 16).
C.register_preset(SftTrainConfig, "demo-control")(lambda: _demo_ablation("ablation-rl", 100, 5e-4, 10, 50))


def check_config(cfg: SftTrainConfig) -> None:
    """Raises ``ConfigError`` naming the first field that cannot work (``steps`` once resolved)."""
    check_policy_run(cfg)
    if not cfg.steps and not cfg.epochs > 0:
        raise C.ConfigError(f"epochs must be > 0 when steps is 0, got {cfg.epochs}")
    if cfg.batch_size % cfg.micro_batches:
        raise C.ConfigError(f"batch_size {cfg.batch_size} must divide into micro_batches {cfg.micro_batches}")
    if cfg.cot and not Path(cfg.cot).is_file():
        raise C.ConfigError(f"cot {cfg.cot!r} is not a file (a JSONL of `affgrasp data cot`)")


# --------------------------------------------------------------------------------------------
# Targets


def _scaled(value: Any, factor: float) -> Any:
    """Coordinates (nested lists of numbers) scaled by ``factor`` and rounded as the prompts round."""
    if isinstance(value, list):
        return [_scaled(v, factor) for v in value]
    return int(value * factor + 0.5)


def cot_targets(path: str | Path, input_size: int) -> dict[str, str]:
    """``{sample_id: target text}`` of a CoT JSONL, its answers' coordinates rescaled to ``input_size``.

    A line that is not a JSON record with ``sample_id``, ``think``, ``answer`` (a list of items)
    and ``frame`` is an ``InputError`` naming the file and line: a CoT file is written whole by
    ``affgrasp data cot``, so a broken line means the wrong file.
    """
    targets: dict[str, str] = {}
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                sample_id, think, items, (width, height) = (
                    record["sample_id"],
                    record["think"],
                    record["answer"],
                    record["frame"],
                )
                if not isinstance(items, list) or not isinstance(think, str) or width != height:
                    raise ValueError("answer must be a list, think a string and frame a square")
            except (ValueError, KeyError, TypeError, RecursionError) as err:
                raise InputError(
                    f"{path} line {number} is not a CoT record (sample_id, think, answer, frame): {err}"
                ) from err
            factor = input_size / width
            answer = [
                {k: _scaled(v, factor) if k in ("bbox", "point", "bbox_2d", "point_2d") else v for k, v in item.items()}
                for item in items
            ]
            targets[str(sample_id)] = f"<think>{think}</think><answer>{json.dumps(answer)}</answer>"
    return targets


# --------------------------------------------------------------------------------------------
# The trainer


class SftTrainer(policy.PolicyTrainer):
    """The policy of an SFT config on one mesh, with its jitted step; ``steps`` is the run's resolved length."""

    def __init__(self, cfg: SftTrainConfig, steps: int, mesh: Mesh | None = None):
        check_config(cfg)
        resolved = dataclasses.replace(cfg, steps=steps)
        check_config(resolved)
        super().__init__(resolved, cfg.batch_size, cfg.prompt_buckets, mesh)
        self.step = make_sft_step(self.graphdef, self.tx, self.mesh)
        self.long_targets = 0  # targets left out for exceeding max_target_tokens, over the trainer's life

    def batch(self, prompts: ChatBatch, targets: list[str]) -> dict[str, Any]:
        """The step's arrays of ``prompts`` and their ``targets`` on the mesh; too-long targets become placeholders."""
        lengths = [
            len(self.tokenizer(t, add_special_tokens=False)["input_ids"]) + 1 if ok else 0
            for t, ok in zip(targets, prompts.valid)
        ]
        too_long = np.asarray(lengths) > self.cfg.max_target_tokens
        if too_long.any():
            self.long_targets += int(too_long.sum())
            log.warning(
                "%d target(s) longer than max_target_tokens=%d left out (%s); %d so far",
                too_long.sum(),
                self.cfg.max_target_tokens,
                ", ".join(np.asarray(prompts.sample_ids)[too_long]),
                self.long_targets,
            )
            prompts = dataclasses.replace(prompts, valid=prompts.valid & ~too_long)
        batch = sft_batch(self.model_config, self.tokenizer, prompts, targets, micro_batches=self.cfg.micro_batches)
        return policy.place_update_batch(batch, self.mesh)

    def train_step(self, state: dict[str, Any], batch: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
        """One optimizer step on a ``batch``'s arrays; returns the new state and the step's metrics."""
        trainable, opt_state, metrics = self.step(state["trainable"], state["opt_state"], self.frozen, batch)
        metrics = {k: float(policy.to_host(v)) for k, v in metrics.items()}
        return {"trainable": trainable, "opt_state": opt_state}, metrics | {
            "long_targets": float(self.long_targets),
            "long_prompts": float(self.long_prompts),
        }


def resolved_steps(cfg: SftTrainConfig, samples: int) -> int:
    """``cfg.steps``, or the steps of ``cfg.epochs`` passes over ``samples`` in batches of ``cfg.batch_size``."""
    return cfg.steps or max(1, math.ceil(cfg.epochs * samples / cfg.batch_size))


@holds_run_lock
def train_sft(
    cfg: SftTrainConfig, out: str | Path, *, stop_after: int | None = None, trainer: SftTrainer | None = None
) -> dict[str, Any]:
    """Runs (or resumes) the SFT run of ``cfg`` in ``out``; returns the run's report.

    ``stop_after`` ends the run after saving the checkpoint of that step, as an interruption
    would (no final evaluation or export); calling again resumes it. ``trainer`` is an
    ``SftTrainer`` of the same config to reuse (its compiled programs).
    """
    check_config(cfg)
    out = Path(out)
    started = time.perf_counter()
    resuming, root = policy.open_run(cfg, out)
    train_subset = open_subsets(root, cfg.train_subset)
    targets = cot_targets(cfg.cot, cfg.segment.input_size) if cfg.cot else None
    if targets is not None:
        train_subset = train_subset.with_samples([s for s in train_subset.samples if s.sample_id in targets])
        log.info("%d of the %s samples have a CoT record in %s", len(train_subset), cfg.train_subset, cfg.cot)
    if len(train_subset) < cfg.batch_size:
        raise InputError(
            f"{len(train_subset)} training sample(s) in {cfg.train_subset}"
            f"{' with a CoT record' if cfg.cot else ''}, fewer than one batch of {cfg.batch_size}"
        )
    steps = resolved_steps(cfg, len(train_subset))
    if trainer is None:
        trainer = SftTrainer(cfg, steps)
    elif trainer.cfg != dataclasses.replace(
        cfg, steps=steps, cot=trainer.cfg.cot, answers_only=trainer.cfg.answers_only
    ):  # the trainer reads neither: the targets are made here
        raise ValueError("the trainer was built for another config")
    policy.log_start("SFT", trainer)
    held_out = (
        policy.HeldOutLog(trainer, open_subset(root, cfg.eval_subset), out, resuming) if cfg.eval_subset else None
    )
    state = trainer.initial_state()
    if held_out is not None:
        held_out.start(state)

    def prepare(batch: dict[str, Any], _: int) -> dict[str, Any]:
        prompts = trainer.chat_batch(batch, train_subset, rollout=False)  # teacher forcing takes any length
        texts = [
            (
                ""
                if not ok
                else targets[sid]
                if targets is not None
                else sft_target(train_subset.samples[int(index)], items)
            )
            for index, sid, items, ok in zip(batch["index"], prompts.sample_ids, prompts.targets, prompts.valid)
        ]
        if cfg.answers_only:
            texts = [text and f"<answer>{answer_content(text)}</answer>" for text in texts]
        return trainer.batch(prompts, texts)

    batches = policy.train_batches(train_subset, cfg.segment, steps=steps, batch_size=cfg.batch_size, seed=cfg.seed)
    run = run_loop(
        dataclasses.replace(cfg, steps=steps),
        trainer.train_step,
        state,
        batches,
        out,
        prepare=prepare,
        schedule=trainer.schedule,
        evaluate=held_out and held_out.evaluate,
        stop_after=stop_after,
        desc="train sft",
        bar_keys=("loss", "token_accuracy"),
    )
    report = policy.run_report(trainer, run) | {
        "train_samples": len(train_subset),
        "long_targets": trainer.long_targets,
    }
    if run.stopped:
        return report
    return (
        report
        | policy.finish_run(trainer, run, out, CURVES, held_out)
        | {"seconds": round(time.perf_counter() - started, 2)}
    )
