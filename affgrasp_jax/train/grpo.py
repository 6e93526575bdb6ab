"""Stage 2 of training: GRPO of Qwen2.5-VL's LoRA adapters on affordance data (``affgrasp train grpo``).

One iteration (``GrpoTrainer.iteration``): a batch of prompts (the image and the instruction in
the chat template, ``train.chat_batches``) -> G completions of each from the jitted group rollout
(prompt prefix shared, ``RolloutEngine``) -> decoded and scored by the jitted rewards
(``rl.rewards.score``, the ``paper`` or ``visionreasoner`` preset) -> group advantages
(``rl.grpo.group_advantages``) -> ``update.iterations`` jitted, donated updates (``train.grpo_step``:
the rollout's log-probs are the old policy's, the reference is the same weights with the adapters
off, or the starting weights' frozen copy where base weights train). With
``dynamic_sampling.enable``, groups without reward spread are replaced by groups of the next prompts
before the update (``train.dynamic_sampling``); with ``update.mask_truncated``, completions cut off
at the token budget train nothing. With ``rollout_mesh``, the rollout runs in its own layout: each
iteration the policy is merged (adapters folded in) and resharded onto that mesh
(``train.rollout_layout``), and the update runs on the training mesh.

Every process of a multi-host run (``jax.distributed``) reads the same global batch and runs the
same host-side steps (prompt encoding, decoding, rewards) on identical copies of the rollout, so
the processes never need to exchange anything but what XLA does inside the jitted programs over
the global mesh; the devices split the rows (``data`` x ``fsdp``) and shard the state (``fsdp`` and
``tensor``, ``parallel.logical``).

PRNG: the rollout key of step ``s`` is ``fold_in(key(seed), s)``, so a resumed run draws what
the uninterrupted one drew without storing a generator. The steps, checkpoints (trainable state
and optimizer state, the data iterator's position), resume and the non-finite guard are the
shared run loop's (``train.loop``). A run directory holds ``config.yaml``, ``metrics.jsonl``,
``curves.png``, ``samples.jsonl`` (every ``sample_every`` steps, a few (prompt, response, reward)
records), ``eval.json`` (held-out greedy rewards before, during and after), ``checkpoints/`` and
``model/`` (a Hugging Face folder with the adapters merged, and the tokenizer).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.data.ragnet import open_subset, open_subsets
from affgrasp_jax.durable import append_to
from affgrasp_jax.models.lora import LoraConfig
from affgrasp_jax.models.qwen2_5_vl import TEXT_LORA_TARGET
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout, RolloutEngine, SamplerConfig, for_tokenizer
from affgrasp_jax.parallel.logical import ROLLOUT
from affgrasp_jax.parallel.mesh import MeshConfig
from affgrasp_jax.prompting import SHORT_TEMPLATE, SegmentConfig
from affgrasp_jax.rl.grpo import Scale, Std, group_advantages, truncation_mask
from affgrasp_jax.rl.rewards import score
from affgrasp_jax.shipped import SHIPPED_SEGMENT
from affgrasp_jax.train import policy
from affgrasp_jax.train.chat_batches import ChatBatch
from affgrasp_jax.train.dynamic_sampling import DynamicSamplingConfig, ScoredGroups, fill_with_spread
from affgrasp_jax.train.flops import grpo_iteration_flops, measure_matmul_peak
from affgrasp_jax.train.grpo_step import (
    GrpoStepConfig,
    make_update_step,
    prepare_update_batch,
    reference_weights,
    vision_trains,
)
from affgrasp_jax.train.loop import run_loop
from affgrasp_jax.train.optim import OptimConfig
from affgrasp_jax.train.rollout_layout import RolloutLayout, rollout_mesh
from affgrasp_jax.train.run_config import PolicyRunConfig, check_policy_run
from affgrasp_jax.train.run_lock import holds_run_lock

log = logging.getLogger(__name__)

SAMPLES_FILE = "samples.jsonl"
CURVES = ("reward/total", "reward/accuracy", "reward/answer_format", "kl", "completion_len_mean")


@dataclasses.dataclass(frozen=True)
class AdvantageConfig:
    """``rl.grpo.group_advantages``'s options: the std estimator (``none``: Dr. GRPO) and its scope."""

    std: Std = "unbiased"
    scale: Scale = "group"
    eps: float = 1e-6


@dataclasses.dataclass(frozen=True)
class GrpoTrainConfig(PolicyRunConfig):
    """``affgrasp train grpo``: everything one run needs (the shared fields: ``PolicyRunConfig``).

    Where ``train_extra`` matches any parameter, the KL reference is a frozen copy of the starting
    weights (``grpo_step.reference_weights``) instead of the adapters switched off. ``sampler``
    draws the training groups (``group_size`` is G; its stop and pad ids are the tokenizer's).
    ``prompts_per_step`` prompts x G completions make one step's batch. ``sample_every`` steps a
    few records go to ``samples.jsonl`` (0: never). ``peak_flops`` is the devices' FLOP/s for the
    MFU figure (0: a matmul of the compute dtype is timed at the start). ``dynamic_sampling``
    refills the groups without reward spread from the next prompts (DAPO). ``rollout_mesh`` (over the
    same devices; unset: the training mesh) is the layout the rollout decodes in: the merged policy
    with rows over its ``data`` x ``fsdp`` and heads, MLP columns and vocabulary over its ``tensor``.
    """

    steps: int = C.number(500, ge=1)
    lora: LoraConfig = dataclasses.field(
        default_factory=lambda: LoraConfig(rank=16, alpha=32.0, target=TEXT_LORA_TARGET)
    )
    optim: OptimConfig = dataclasses.field(default_factory=lambda: C.preset(OptimConfig, "grpo"))
    sampler: SamplerConfig = dataclasses.field(default_factory=lambda: C.preset(SamplerConfig, "grpo"))
    advantages: AdvantageConfig = dataclasses.field(default_factory=AdvantageConfig)
    update: GrpoStepConfig = dataclasses.field(default_factory=GrpoStepConfig)
    dynamic_sampling: DynamicSamplingConfig = dataclasses.field(default_factory=DynamicSamplingConfig)
    prompts_per_step: int = C.number(16, ge=1)
    sample_every: int = 10
    peak_flops: float = 0.0
    rollout_mesh: MeshConfig | None = None


C.register_preset(GrpoTrainConfig, "paper")(GrpoTrainConfig)
C.register_preset(GrpoTrainConfig, "tiny")(
    lambda: GrpoTrainConfig(
        model_preset="tiny",
        lora=LoraConfig(rank=8, alpha=16.0, target=TEXT_LORA_TARGET),
        synth=C.preset(SynthConfig, "tiny"),
        segment=SegmentConfig(input_size=112, max_new_tokens=48, prompt_template=SHORT_TEMPLATE, batch_size=4),
        sampler=SamplerConfig(max_new_tokens=48, temperature=1.0, group_size=4, prompt_buckets=(128, 256, 512)),
        prompts_per_step=4,
        steps=8,
        optim=OptimConfig(learning_rate=1e-3, schedule="constant"),
        log_every=1,
        checkpoint_every=4,
        keep_checkpoints=2,
        sample_every=4,
        eval_limit=4,
        eval_batch_size=4,
    )
)
# GRPO of the shipped demo model (``model=`` its CoT cold start) on the ablation's RL set: LoRA r8
# on the text model, 16 prompts x G = 8 at temperature 0.5 (instructions and reasoning questions
# pooled), completions of up to 224 tokens (the brief CoT and its answer), the paper's rewards; the
# rate is the tiny model's, not the paper's 1e-6. The RL set holds no held-out subset.
C.register_preset(GrpoTrainConfig, "demo")(
    lambda: GrpoTrainConfig(
        model_preset="demo",
        lora=LoraConfig(rank=8, alpha=16.0, target=TEXT_LORA_TARGET),
        synth=C.preset(SynthConfig, "ablation-rl"),
        train_subset="synth_train+synth_reasoning_train",
        segment=SHIPPED_SEGMENT,
        sampler=SamplerConfig(max_new_tokens=224, temperature=0.5, group_size=8, prompt_buckets=(64, 128)),
        update=GrpoStepConfig(beta=0.04, temperature=0.5),
        prompts_per_step=16,
        steps=200,
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", min_lr_ratio=0.1, weight_decay=0.0),
        log_every=1,
        checkpoint_every=25,
        keep_checkpoints=2,
        sample_every=25,
        eval_subset="",
        eval_every=0,
        eval_batch_size=64,
    )
)


def check_config(cfg: GrpoTrainConfig) -> None:
    """Raises ``ConfigError`` naming the first field that cannot work."""
    check_policy_run(cfg)
    if cfg.sampler.greedy:
        raise C.ConfigError("sampler.temperature must be > 0: GRPO needs different completions in a group")
    if not math.isclose(cfg.sampler.logprob_temperature, cfg.update.temperature):
        raise C.ConfigError(
            f"update.temperature {cfg.update.temperature} must equal sampler.temperature "
            f"{cfg.sampler.temperature}: the update's policy is the one the rollout sampled"
        )
    if cfg.prompts_per_step % cfg.update.micro_batches:
        raise C.ConfigError(
            f"prompts_per_step {cfg.prompts_per_step} must divide into update.micro_batches "
            f"{cfg.update.micro_batches} (a micro-batch holds whole groups)"
        )


# --------------------------------------------------------------------------------------------
# The trainer


def reward_metrics(rewards: dict[str, np.ndarray], valid: np.ndarray, prefix: str = "reward") -> dict[str, float]:
    """Mean and std of every reward component (the user's ``extra/`` ones too) over the ``valid`` rows."""
    out = {}
    for name in rewards:
        values = rewards[name][valid]
        out[f"{prefix}/{name}"] = float(values.mean()) if values.size else 0.0
        out[f"{prefix}/{name}_std"] = float(values.std()) if values.size else 0.0
    return out


class GrpoTrainer(policy.PolicyTrainer):
    """The policy of a GRPO config on one mesh, with its sampling rollout engine and jitted update."""

    def __init__(self, cfg: GrpoTrainConfig, mesh: Mesh | None = None):
        check_config(cfg)
        super().__init__(
            cfg,
            cfg.prompts_per_step * cfg.sampler.group_size,
            cfg.sampler.prompt_buckets,
            mesh,
            updates_per_step=cfg.update.iterations,
        )
        self.group = cfg.sampler.group_size
        self.sampler = for_tokenizer(cfg.sampler, self.tokenizer)
        if cfg.rollout_mesh is None:
            self.layout = None
            self.engine = RolloutEngine(self.graphdef, self.model_config, self.sampler, self.mesh)
        else:
            mesh = rollout_mesh(cfg.rollout_mesh, cfg.prompts_per_step * self.group, self.mesh)
            self.layout = RolloutLayout(self.graphdef, self.model_config, self._trainable, self.frozen, mesh)
            self.engine = RolloutEngine(self.layout.graphdef, self.model_config, self.sampler, mesh, rules=ROLLOUT)
        self.update = make_update_step(self.graphdef, self.tx, cfg.update, self.mesh)
        # the KL reference's frozen copy where base weights train (None: the adapters switched off)
        self.reference = reference_weights(self._trainable) if cfg.update.beta else None
        self.vision_trains = vision_trains(self._trainable)
        self.last_samples: list[dict[str, Any]] = []  # a few records of the last iteration's first group
        self._peak_flops = cfg.peak_flops

    @property
    def peak_flops(self) -> float:
        """The FLOP/s the MFU figure divides by: ``cfg.peak_flops``, else a timed matmul on every device."""
        if not self._peak_flops:
            self._peak_flops = measure_matmul_peak(str(jnp.dtype(self.model_config.dtype))) * len(
                self.mesh.devices.flat
            )
            log.info("matmul peak %.3g FLOP/s over %d device(s) (for MFU)", self._peak_flops, self.mesh.devices.size)
        return self._peak_flops

    def iteration_flops(self, prompts: ChatBatch, rollout: Rollout) -> float:
        """Matmul FLOPs of one iteration on ``prompts`` (``train.flops``; real tokens, not padding)."""
        real = prompts.valid
        lengths = np.asarray(rollout.lengths).reshape(-1, self.group)[real]
        if not real.any():
            return 0.0
        return grpo_iteration_flops(
            self.model_config,
            prompts=int(real.sum()),
            group=self.group,
            prompt_tokens=int(round(prompts.attention_mask[real].sum(1).mean())),
            image_patches=int(np.prod(self.grid)),
            completion_tokens=float(lengths.mean()),
            lora_rank=self.cfg.lora.rank,
            lora_target=self.cfg.lora.target,
            reference=self.cfg.update.beta > 0,
            vision_trains=self.vision_trains,
        )["total"]

    def policy_states(self, trainable: Any) -> tuple[Any, ...]:
        """What the sampling engine runs for the policy ``trainable``: ``(trainable, frozen)``, or with a
        rollout mesh the merged copy in the rollout layout (one reshard; reuse it within an iteration)."""
        return (trainable, self.frozen) if self.layout is None else (self.layout(trainable, self.frozen),)

    def scored_rollout(
        self, states: tuple[Any, ...], prompts: ChatBatch, key: jax.Array, seconds: dict[str, float] | None = None
    ) -> ScoredGroups:
        """G sampled completions of each of ``prompts`` under the policy ``states`` (``policy_states``),
        scored by the rewards; the time each part took is added to ``seconds`` (keys ``rollout`` and
        ``rewards``)."""
        started = time.perf_counter()
        rollout = self.rollout(self.engine, states, prompts, key)
        rolled = time.perf_counter()
        rewards = score(
            rollout.text,
            [t for t in prompts.targets for _ in range(self.group)],
            np.repeat(prompts.image_sizes, self.group, axis=0),
            self.cfg.rewards,
            prompts=[text for text in prompts.instructions for _ in range(self.group)],
        )
        if seconds is not None:
            seconds["rollout"] = seconds.get("rollout", 0.0) + rolled - started
            seconds["rewards"] = seconds.get("rewards", 0.0) + time.perf_counter() - rolled
        return ScoredGroups(prompts, rollout, rewards)

    def iteration(
        self,
        state: dict[str, Any],
        prompts: ChatBatch,
        step: int,
        refill: Callable[[], ChatBatch] | None = None,
    ) -> tuple[dict[str, Any], dict[str, float]]:
        """One GRPO step from ``prompts``: rollout, rewards, advantages, updates; returns the new state
        and the step's metrics (the update's, the rewards' over ``prompts``, lengths, timings).
        ``refill`` gives the next prompts of the run, for dynamic sampling."""
        cfg, group = self.cfg, self.group
        started, timings = time.perf_counter(), {}
        key = jax.random.fold_in(self.base_key, step)
        states = self.policy_states(state["trainable"])  # one reshard serves every draw of the iteration
        drawn = self.scored_rollout(states, prompts, key, timings)
        extra: dict[str, float] = {}
        batch = drawn
        if cfg.dynamic_sampling.enable:
            if refill is None:
                raise ValueError("dynamic sampling needs refill= (the next prompts of the run)")

            def draw(index: int) -> ScoredGroups:
                return self.scored_rollout(states, refill(), jax.random.fold_in(key, index), timings)

            batch, extra = fill_with_spread(drawn, draw, cfg.dynamic_sampling.max_refills, self.sampler.pad_token_id)
        rollout, rewards, valid = batch.rollout, batch.rewards, np.repeat(batch.prompts.valid, group)
        advantages = np.asarray(
            group_advantages(
                jnp.asarray(rewards["total"]),
                group,
                eps=cfg.advantages.eps,
                std=cfg.advantages.std,
                scale=cfg.advantages.scale,
            )
        )
        # placeholder rows (padding, unreadable samples) train nothing; nor, if asked, cut-off completions
        mask = np.asarray(rollout.completion_mask) * valid[:, None]
        if cfg.update.mask_truncated:
            mask = np.asarray(truncation_mask(rollout.completion_ids, mask, self.sampler.stop_token_ids))
        rollout = rollout.replace(completion_mask=mask.astype(np.asarray(rollout.completion_mask).dtype))
        advantages = np.where(valid, advantages, 0.0).astype(np.float32)
        scored = time.perf_counter()
        update_batch = policy.place_update_batch(
            prepare_update_batch(
                self.model_config,
                rollout,
                advantages,
                batch.prompts.pixel_values,
                batch.prompts.image_grid_thw,
                group_size=group,
                micro_batches=cfg.update.micro_batches,
            ),
            self.mesh,
        )
        trainable, opt_state, history = state["trainable"], state["opt_state"], []
        for _ in range(cfg.update.iterations):
            trainable, opt_state, update_metrics = self.update(
                trainable, opt_state, self.frozen, update_batch, self.reference
            )
            history.append({k: float(policy.to_host(v)) for k, v in update_metrics.items()})
        # the first update's figures (ratio 1: on-policy), the last one's ratio and clipping, any skip
        update_metrics = {
            **history[0],
            "skipped": max(h["skipped"] for h in history),
            **(
                {"ratio_mean_last": history[-1]["ratio_mean"], "clip_fraction_last": history[-1]["clip_fraction"]}
                if len(history) > 1
                else {}
            ),
        }
        finished = time.perf_counter()
        own = np.repeat(drawn.prompts.valid, group)  # the step's own prompts, as without dynamic sampling
        lengths = np.asarray(drawn.rollout.lengths)[own]
        totals = drawn.rewards["total"].reshape(-1, group)[drawn.prompts.valid]
        budget = self.sampler.max_new_tokens
        seconds = finished - started
        flops = self.iteration_flops(batch.prompts, rollout)
        metrics = {
            **update_metrics,
            **reward_metrics(drawn.rewards, own),
            **extra,
            "completion_len_mean": float(lengths.mean()) if lengths.size else 0.0,
            "completion_len_max": float(lengths.max(initial=0)),
            "completion_cut_fraction": float((lengths >= budget).mean()) if lengths.size else 0.0,
            "zero_std_groups": float((totals.std(axis=1) == 0).mean()) if totals.size else 0.0,
            "valid_prompts": float(batch.prompts.valid.sum()),
            "long_prompts": float(self.long_prompts),
            "tokens_per_s": float(np.asarray(rollout.lengths).sum() / seconds),
            "tflop": flops / 1e12,
            "mfu": flops / seconds / self.peak_flops,
            "time/rollout_s": timings["rollout"],
            "time/rewards_s": timings["rewards"],
            "time/update_s": finished - scored,
        }
        self.last_samples = [
            {
                "sample_id": batch.prompts.sample_ids[row // group],
                "instruction": batch.prompts.instructions[row // group],
                "response": rollout.text[row],
                "reward": float(rewards["total"][row]),
                "advantage": float(advantages[row]),
            }
            for row in range(min(group, len(valid)))
            if valid[row]
        ]
        return {"trainable": trainable, "opt_state": opt_state}, metrics


@holds_run_lock
def train_grpo(
    cfg: GrpoTrainConfig, out: str | Path, *, stop_after: int | None = None, trainer: GrpoTrainer | None = None
) -> dict[str, Any]:
    """Runs (or resumes) the GRPO run of ``cfg`` in ``out``; returns the run's report.

    ``stop_after`` ends the run after saving the checkpoint of that step, as an interruption
    would (no final evaluation or export); calling again resumes it. ``trainer`` is a
    ``GrpoTrainer`` of the same config to reuse (its compiled programs).
    """
    check_config(cfg)
    if trainer is not None and trainer.cfg != cfg:
        raise ValueError("the trainer was built for another config")
    out = Path(out)
    started = time.perf_counter()
    resuming, root = policy.open_run(cfg, out)
    train_subset = open_subsets(root, cfg.train_subset)
    trainer = GrpoTrainer(cfg) if trainer is None else trainer
    policy.log_start("GRPO", trainer)
    held_out = (
        policy.HeldOutLog(trainer, open_subset(root, cfg.eval_subset), out, resuming) if cfg.eval_subset else None
    )
    samples_path = out / SAMPLES_FILE
    state = trainer.initial_state()
    if held_out is not None:
        held_out.start(state)

    batches = policy.train_batches(
        train_subset,
        cfg.segment,
        steps=cfg.steps * (1 + cfg.dynamic_sampling.enable * cfg.dynamic_sampling.max_refills),
        batch_size=cfg.prompts_per_step,
        seed=cfg.seed,
    )

    def refill() -> ChatBatch:
        return trainer.chat_batch(next(batches), train_subset)

    def step_fn(state: dict[str, Any], prompts: tuple[ChatBatch, int]) -> tuple[dict[str, Any], dict[str, float]]:
        state, metrics = trainer.iteration(state, *prompts, refill=refill)
        step = prompts[1]
        if jax.process_index() == 0 and cfg.sample_every and step % cfg.sample_every == 0:
            for record in trainer.last_samples:
                append_to(samples_path, {"step": step, **record})
        return state, metrics

    run = run_loop(
        cfg,
        step_fn,
        state,
        batches,
        out,
        prepare=lambda batch, step: (trainer.chat_batch(batch, train_subset), step),
        schedule=trainer.schedule,
        evaluate=held_out and held_out.evaluate,
        stop_after=stop_after,
        desc="train grpo",
        step_logs=(SAMPLES_FILE,),
        bar_keys=("reward/total", "reward/accuracy", "kl", "tokens_per_s"),
        tables=lambda step: (
            {"samples": trainer.last_samples} if cfg.sample_every and step % cfg.sample_every == 0 else {}
        ),
    )
    report = policy.run_report(trainer, run)
    if run.stopped:
        return report
    finished = policy.finish_run(trainer, run, out, CURVES, held_out)
    return report | finished | {"seconds": round(time.perf_counter() - started, 2)}
