"""What the Qwen2.5-VL policy trainers (SFT and GRPO) share: the model, its placement, held-out greedy rewards, export.

A policy run's config (``SftTrainConfig``, ``GrpoTrainConfig``) names the model (a Hugging Face
folder, or a preset built from random weights with the synthetic tokenizer), its adapters and
which parameters train, the data, how the model is asked (``segment``), the rewards that score
its answers, the optimizer and the mesh. ``PolicyTrainer`` holds that policy on the mesh: its
trainable split, optimizer, greedy rollout engine for held-out evaluation, and the export.
``open_run`` / ``HeldOutLog`` / ``finish_run`` are a run folder's start, held-out record and end,
the same for both trainers; every process of a multi-process run calls them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from affgrasp_jax import config as C
from affgrasp_jax.data.config import DataConfig
from affgrasp_jax.data.pipeline import make_dataset
from affgrasp_jax.data.ragnet import Subset
from affgrasp_jax.models.hf_checkpoint import add_adapters, read_config
from affgrasp_jax.models.lora import split_trainable
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.models.qwen2_5_vl.config import from_hf_config
from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer, process_images
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout, RolloutEngine, SamplerConfig, for_tokenizer
from affgrasp_jax.parallel.logical import place, rows
from affgrasp_jax.parallel.mesh import build_mesh
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.rl.parsing import encode_targets, parse_responses
from affgrasp_jax.rl.rewards import RewardConfig, score
from affgrasp_jax.train.chat_batches import ChatBatch, chat_batch, image_config, patch_transform
from affgrasp_jax.train.checkpoint import has_checkpoints
from affgrasp_jax.train.loop import CHECKPOINT_DIR, METRICS_FILE, LoopResult
from affgrasp_jax.train.metrics import plot_curves, read_metrics, read_record, write_record
from affgrasp_jax.train.optim import make_optimizer
from affgrasp_jax.train.run_config import PolicyRunConfig
from affgrasp_jax.train.rundir import check_resumable, data_root

log = logging.getLogger(__name__)

EVAL_FILE = "eval.json"


def model_config(cfg: PolicyRunConfig) -> Qwen2_5_VLConfig:
    """The policy's model config: ``cfg.model``'s ``config.json`` (no weights read) or ``cfg.model_preset``,
    with the run's ``remat``, ``scan_layers`` and ``dtype``."""
    overrides = {"remat": cfg.remat, "scan_layers": cfg.scan_layers} | (
        {} if cfg.dtype is None else {"dtype": cfg.dtype}
    )
    base = read_config(cfg.model, from_hf_config) if cfg.model else C.preset(Qwen2_5_VLConfig, cfg.model_preset)
    return dataclasses.replace(base, **overrides)


def build_model(cfg: PolicyRunConfig) -> tuple[Qwen2_5_VLForConditionalGeneration, Any]:
    """The policy (the ``cfg.adapters`` folder's adapters on, else ``cfg.lora``'s, none at rank 0) and its tokenizer."""
    model_cfg = model_config(cfg)
    if cfg.model:
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(cfg.model, config=model_cfg)
        tokenizer = load_tokenizer(cfg.tokenizer or cfg.model)
    else:
        from affgrasp_jax.data.synthetic.tokenizer import synthetic_tokenizer

        model = Qwen2_5_VLForConditionalGeneration(model_cfg, rngs=nnx.Rngs(cfg.seed))
        tokenizer = load_tokenizer(cfg.tokenizer) if cfg.tokenizer else synthetic_tokenizer()
    if len(tokenizer) > model.config.text.vocab_size:
        raise C.ConfigError(
            f"the tokenizer has {len(tokenizer)} tokens, the model's vocabulary only {model.config.text.vocab_size}"
        )
    add_adapters(model, cfg.lora, cfg.adapters, rngs=nnx.Rngs(cfg.seed + 1))
    return model, tokenizer


# --------------------------------------------------------------------------------------------
# Placement on the (possibly multi-process) mesh


def to_host(x: Any) -> np.ndarray:
    """A (possibly multi-process) array as a NumPy array of its global value."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def place_update_batch(batch: dict[str, Any], mesh: Mesh) -> dict[str, Any]:
    """A teacher-forced step's arrays (``grpo_step.prepare_update_batch``, ``sft_step.sft_batch``) on the mesh.

    The rows of prompts and of completions split over ``data`` x ``fsdp`` where they divide (M-RoPE
    ids hold them on axis 2, the rest on axis 1, after the micro-batch axis), images and vision
    layout replicated. Every process passes the same values.
    """
    shardings = update_batch_shardings(batch, mesh)
    return jax.tree.map(
        lambda x, s: None if x is None else jax.device_put(np.asarray(x), s),
        batch,
        shardings,
        is_leaf=lambda x: x is None,
    )


def update_batch_shardings(batch: dict[str, Any], mesh: Mesh) -> dict[str, Any]:
    """The ``NamedSharding`` of each array of a teacher-forced step's batch (concrete or abstract), as
    ``place_update_batch`` places it; ``None`` stays ``None``."""

    def sharding(path: tuple, x: Any) -> NamedSharding | None:
        if x is None:
            return None
        key = getattr(path[0], "key", "") if path else ""
        if key in ("pixel_values", "vision_layout") or len(np.shape(x)) < 2:
            return NamedSharding(mesh, P())
        return rows(mesh, np.shape(x), 2 if key.endswith("position_ids") else 1)

    return jax.tree_util.tree_map_with_path(sharding, batch, is_leaf=lambda x: x is None)


# --------------------------------------------------------------------------------------------
# The trainer


def answered_box_iou(
    responses: Sequence[str], targets: Sequence[Sequence[dict[str, Any]]], cfg: RewardConfig
) -> np.ndarray:
    """Per response, the mean over its true boxes of the best IoU with a box of its answer (0 for an
    answer without a usable box), coordinates as the rewards read them; ``[B]`` float64."""
    parsed = parse_responses(responses, schema=cfg.schema, max_items=cfg.max_items, single_object=False)
    truth = encode_targets(targets, max_items=cfg.max_items)
    answered, true = parsed.boxes[:, :, None, :], truth.boxes[:, None, :, :]  # [B, K, 1, 4], [B, 1, K, 4]
    low, high = np.maximum(answered[..., :2], true[..., :2]), np.minimum(answered[..., 2:], true[..., 2:])
    inter = np.prod(np.clip(high - low, 0, None), axis=-1)

    def area(box):
        return np.prod(np.clip(box[..., 2:] - box[..., :2], 0, None), axis=-1)

    union = area(answered) + area(true) - inter
    usable = parsed.coords_ok[:, :, None] & truth.valid[:, None, :] & (union > 0)
    iou = np.where(usable, inter / np.maximum(union, 1e-12), 0.0)
    best = iou.max(axis=1)  # [B, K]: each true box's best answered box
    return (best * truth.valid).sum(-1) / np.maximum(truth.valid.sum(-1), 1)


class PolicyTrainer:
    """The policy of one config on one mesh: its trainable split, optimizer, greedy engine and export.

    It holds no run in progress: ``initial_state()`` is a run's fresh state, and ``evaluate`` and
    ``export`` take the state to use, so one trainer (one set of compiled programs) serves every
    run of its config. ``rows`` is the number of sequences a step's batch holds (the mesh's data
    axes must divide it); ``prompt_buckets`` the prompt lengths the held-out greedy rollout pads to
    (and the sampling one, for GRPO): a longer prompt is left out of a rollout's batch, counted in
    ``long_prompts`` and logged. ``updates_per_step`` optimizer updates make one step (GRPO's
    ``update.iterations``): the optimizer's schedule runs over ``steps`` x that many updates, its
    warm-up likewise, and ``schedule`` gives the rate of a step's first update.
    """

    def __init__(
        self,
        cfg: PolicyRunConfig,
        rows: int,
        prompt_buckets: Sequence[int],
        mesh: Mesh | None = None,
        updates_per_step: int = 1,
    ):
        self.cfg = cfg
        self.mesh = build_mesh(cfg.mesh, rows) if mesh is None else mesh
        model, self.tokenizer = build_model(cfg)
        self.model_config: Qwen2_5_VLConfig = model.config
        self.graphdef, trainable, frozen = split_trainable(model, cfg.train_extra)
        optim = dataclasses.replace(cfg.optim, warmup_steps=cfg.optim.warmup_steps * updates_per_step)
        self.tx, update_schedule = make_optimizer(optim, cfg.steps * updates_per_step)
        self.schedule = lambda step: update_schedule(step * updates_per_step)
        self._trainable = place(trainable, self.mesh)
        self.frozen = place(frozen, self.mesh)
        greedy = for_tokenizer(
            SamplerConfig(
                temperature=0.0,
                group_size=1,
                max_new_tokens=cfg.segment.max_new_tokens,
                prompt_buckets=tuple(prompt_buckets),
            ),
            self.tokenizer,
        )
        self.greedy_engine = RolloutEngine(self.graphdef, self.model_config, greedy, self.mesh)
        size = cfg.segment.input_size
        self.grid = tuple(
            int(v)
            for v in process_images([np.zeros((size, size, 3), np.uint8)], image_config(cfg.segment))["image_grid_thw"][
                0
            ]
        )
        self.base_key = jax.random.key(cfg.seed)
        self.max_prompt_tokens = max(prompt_buckets)
        self.long_prompts = 0  # prompts left out for exceeding the largest bucket, over the trainer's life

    @property
    def trainable_parameters(self) -> int:
        """How many numbers train."""
        return sum(v.get_value().size for _, v in nnx.to_flat_state(self._trainable))

    def initial_state(self) -> dict[str, Any]:
        """``{"trainable", "opt_state"}`` of a fresh run, placed on the mesh."""
        trainable = jax.tree.map(jnp.copy, self._trainable)  # the steps donate their input
        return {"trainable": trainable, "opt_state": place(self.tx.init(trainable), self.mesh)}

    def chat_batch(self, batch: dict[str, np.ndarray], subset: Subset, rollout: bool = True) -> ChatBatch:
        """A pipeline batch of ``subset`` as prompts and targets. For a ``rollout`` (whose buckets bound
        the prompt length), a prompt longer than the largest prompt bucket becomes a placeholder row
        (counted in ``long_prompts``, logged)."""

        def encode(batch):
            return chat_batch(
                batch, subset, self.tokenizer, self.cfg.segment, self.grid, self.model_config.vision.spatial_merge_size
            )

        prompts = encode(batch)
        too_long = prompts.valid & (prompts.attention_mask.sum(axis=1) > self.max_prompt_tokens)
        if not rollout or not too_long.any():
            return prompts
        self.long_prompts += int(too_long.sum())
        log.warning(
            "%d prompt(s) longer than the largest prompt bucket (%d tokens) left out (%s); %d so far",
            too_long.sum(),
            self.max_prompt_tokens,
            ", ".join(np.asarray(prompts.sample_ids)[too_long]),
            self.long_prompts,
        )
        return encode(dict(batch, valid=np.asarray(batch["valid"], bool) & ~too_long))

    def rollout(self, engine: RolloutEngine, states: tuple[Any, ...], prompts: ChatBatch, key: jax.Array) -> Rollout:
        """``engine``'s completions of ``prompts`` under the policy ``states`` (what ``engine`` runs:
        ``(trainable, frozen)``, or a merged copy), on host copies."""
        keys = engine.row_keys(key, len(prompts.valid))
        rollout = engine.generate(
            states,
            prompts.input_ids,
            prompts.attention_mask,
            prompts.pixel_values,
            prompts.image_grid_thw,
            keys=keys,
        )
        host = jax.tree.map(to_host, rollout)
        lengths = np.asarray(host.lengths)
        text = self.tokenizer.batch_decode(
            [row[:n] for row, n in zip(np.asarray(host.completion_ids), lengths)], skip_special_tokens=True
        )
        return host.replace(text=text)

    def evaluate(self, trainable: Any, subset: Subset) -> dict[str, Any]:
        """Held-out greedy rewards of the policy ``trainable`` on ``subset`` (its first ``eval_limit``), and
        ``box_iou`` (``answered_box_iou``: how close the answered boxes are, which the thresholded
        accuracy reward only counts past its cut-offs)."""
        cfg = self.cfg
        count = len(subset) if not cfg.eval_limit else min(cfg.eval_limit, len(subset))
        data_cfg = DataConfig(
            root=str(subset.root),
            subset=subset.name,
            image_size=cfg.segment.input_size,
            batch_size=cfg.eval_batch_size,
            shuffle=False,
            num_epochs=1,
        )
        totals: dict[str, list[np.ndarray]] = {}
        seen = 0
        for batch in make_dataset(subset, data_cfg, image_transform=patch_transform(cfg.segment)):
            if seen >= count:
                break
            prompts = self.chat_batch(batch, subset)
            keep = prompts.valid & (np.arange(len(prompts.valid)) + seen < count)
            seen += len(prompts.valid)
            rollout = self.rollout(self.greedy_engine, (trainable, self.frozen), prompts, self.base_key)
            rewards = score(rollout.text, prompts.targets, prompts.image_sizes, cfg.rewards, prompts.instructions)
            rewards["box_iou"] = answered_box_iou(rollout.text, prompts.targets, cfg.rewards)
            for name, values in rewards.items():
                totals.setdefault(name, []).append(values[keep])
        scores = {name: float(np.concatenate(v).mean()) for name, v in totals.items()}
        return {"count": int(sum(len(v) for v in totals["total"])), **scores}

    def model_with(self, trainable: Any) -> Qwen2_5_VLForConditionalGeneration:
        """The policy with ``trainable`` weights on the first local device (every process of a
        multi-process run must call it: gathering sharded weights is collective)."""

        def fetch(tree):
            return jax.tree.map(lambda x: jax.device_put(to_host(x), jax.local_devices()[0]), tree)

        return nnx.merge(self.graphdef, fetch(trainable), fetch(self.frozen))

    def export(self, trainable: Any, merged: str | Path | None, adapters: str | Path | None = None) -> None:
        """The policy with ``trainable`` weights as a Hugging Face folder ``merged`` (adapters merged,
        with the tokenizer) and/or its adapters alone as a PEFT folder ``adapters``; written by the
        first process (every process calls it)."""
        model = self.model_with(trainable)
        if jax.process_index() != 0:
            return
        if merged is not None:
            model.save_pretrained(merged)
            self.tokenizer.save_pretrained(str(merged))
        if adapters is not None:
            model.save_adapters(adapters, base_model=self.cfg.model)


# --------------------------------------------------------------------------------------------
# A run folder: start, held-out record, end


def open_run(cfg: PolicyRunConfig, out: Path) -> tuple[bool, Path]:
    """``(resuming, data root)`` of the run of ``cfg`` in ``out``.

    The first process checks the folder's config (``rundir.check_resumable``) and generates the
    synthetic data when no root is given; the others wait for it, then read the same.
    """
    primary = jax.process_index() == 0
    if primary:
        resuming = check_resumable(cfg, out / CHECKPOINT_DIR)
        root = data_root(cfg.data_root, cfg.synth, out, resuming)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(f"run folder {out}")
    if not primary:
        resuming = has_checkpoints(out / CHECKPOINT_DIR)
        root = data_root(cfg.data_root, cfg.synth, out, resuming=True)
    return resuming, root


def train_batches(subset: Subset, segment: SegmentConfig, *, steps: int, batch_size: int, seed: int) -> Any:
    """The resumable iterator of a run's prompt batches: shuffled, enough epochs for ``steps``."""
    epochs = math.ceil(steps * batch_size / max(len(subset), 1)) + 1
    data_cfg = DataConfig(
        root=str(subset.root),
        subset=subset.name,
        image_size=segment.input_size,
        batch_size=batch_size,
        shuffle=True,
        seed=seed,
        num_epochs=epochs,
        drop_remainder=True,
    )
    return iter(make_dataset(subset, data_cfg, image_transform=patch_transform(segment)))


class HeldOutLog:
    """The held-out greedy rewards of a run in ``eval.json``: ``before`` (step 0), ``during`` and ``after``.

    ``evaluate(step, state)`` is the run loop's evaluation callback; a resumed run keeps the
    record it finds.
    """

    def __init__(self, trainer: PolicyTrainer, subset: Subset, out: Path, resuming: bool):
        self.trainer, self.subset, self.path = trainer, subset, out / EVAL_FILE
        self.record: dict[str, Any] = read_record(self.path) if resuming else {}

    def evaluate(self, step: int, state: dict[str, Any]) -> None:
        result = self.trainer.evaluate(state["trainable"], self.subset)
        if step == 0:
            self.record.update(subset=self.subset.name, before=result)
        elif step == self.trainer.cfg.steps:
            self.record["after"] = result
        else:
            self.record.setdefault("during", {})[str(step)] = result
        if jax.process_index() == 0:
            write_record(self.path, self.record)
        log.info(
            "held-out %s at step %d: accuracy %.4f, box IoU %.4f, answer format %.4f, total %.4f",
            self.subset.name,
            step,
            result["accuracy"],
            result["box_iou"],
            result["answer_format"],
            result["total"],
        )

    def start(self, state: dict[str, Any]) -> None:
        """The ``before`` evaluation, unless the record has it."""
        if "before" not in self.record:
            self.evaluate(0, state)

    def title(self) -> str:
        """``held-out SUBSET accuracy before -> after`` for a run's curves."""
        if "after" not in self.record:
            return ""
        return (
            f"held-out {self.subset.name} accuracy {self.record['before']['accuracy']:.3f} -> "
            f"{self.record['after']['accuracy']:.3f}"
        )


def log_start(stage: str, trainer: PolicyTrainer) -> None:
    """One log line: what trains, over which mesh and processes."""
    mesh = trainer.mesh
    log.info(
        "%s: %d trainable parameters, mesh data=%d fsdp=%d over %d device(s) in %d process(es)",
        stage,
        trainer.trainable_parameters,
        mesh.shape["data"],
        mesh.shape["fsdp"],
        mesh.devices.size,
        jax.process_count(),
    )


def run_report(trainer: PolicyTrainer, run: LoopResult) -> dict[str, Any]:
    """The report of a run, finished or stopped: where it stands, the mesh, the step time, skips."""
    return {
        "step": run.step,
        "steps": trainer.cfg.steps,
        "mesh": dict(trainer.mesh.shape),
        "processes": jax.process_count(),
        "mean_step_s": run.mean_step_s,
        "trainable_parameters": trainer.trainable_parameters,
        "skipped_steps": run.skipped_steps,
        "long_prompts": trainer.long_prompts,
        "stopped": run.stopped,
    }


def finish_run(
    trainer: PolicyTrainer, run: LoopResult, out: Path, curves: Sequence[str], held_out: HeldOutLog | None
) -> dict[str, Any]:
    """A finished run's export (``cfg.export``: ``model/`` merged, ``adapters/`` PEFT) and ``curves.png``.

    Returns ``{"model", "adapters", "eval"}`` (folders written, or None, and the held-out record).
    """
    export = trainer.cfg.export
    merged = out / "model" if export in ("merged", "both") else None
    adapters = out / "adapters" if export in ("adapters", "both") else None
    if merged or adapters:
        trainer.export(run.state["trainable"], merged, adapters)
    if jax.process_index() == 0:
        plot_curves(
            read_metrics(out / METRICS_FILE),
            out / "curves.png",
            list(curves),
            title=held_out.title() if held_out else "",
        )
    return {
        "eval": held_out.record if held_out else {},
        "model": merged and str(merged),
        "adapters": adapters and str(adapters),
    }
