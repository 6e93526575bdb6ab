"""Stage 3 of training: SAM 2 LoRA fine-tuning on box + point prompts (``affgrasp train sam``).

Each training sample's ground-truth mask gives one prompt per connected part (its box and
inscribed point, as at inference), jittered by a few pixels so the model does not learn to rely
on exact corners; the target of a prompt is its part's mask. The loss is SAM 2's (focal + dice +
IoU prediction + object score) on the mask logits upscaled to the input size. Only the LoRA
adapters train (plus any ``nnx.Param`` matched by ``train_extra``); the frozen base is never
updated. The batch is split over the run's device mesh (``mesh``: data x fsdp) and the trained
state is sharded over its ``fsdp`` axis (``train.sharding``). Held-out mask IoU (gIoU/cIoU of the
OR-ed best masks, box + point prompts) is measured on ``eval_subset`` before and after; the
trained model is exported as a Hugging Face folder with the adapters merged.

A run directory holds ``config.yaml``, ``metrics.jsonl``, ``curves.png``, ``eval.json``,
``checkpoints/`` (with the config the checkpoints belong to) and ``model/``. Calling
``train_sam`` again on the same directory with the same config resumes from the newest
checkpoint and reaches the same numbers as an uninterrupted run (on another mesh: the same up to
float rounding).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import time
from pathlib import Path
from typing import Any, Literal

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from affgrasp_jax import config as C
from affgrasp_jax.config import DataConfig, SynthConfig
from affgrasp_jax.data.pipeline import make_dataset
from affgrasp_jax.data.prompts import prompt_arrays, prompts_from_mask
from affgrasp_jax.data.ragnet import Subset, open_subset
from affgrasp_jax.eval.metrics import IoUAccumulator
from affgrasp_jax.models import lora
from affgrasp_jax.models.sam2 import Sam2Config, Sam2Model
from affgrasp_jax.models.sam2.config import LoraConfig, for_image_size, read_hf_config
from affgrasp_jax.models.sam2.losses import LossConfig, mask_iou, sam2_loss, upscale_logits
from affgrasp_jax.models.sam2.predictor import Sam2Predictor
from affgrasp_jax.models.sam2.processing import IMAGENET_MEAN, IMAGENET_STD
from affgrasp_jax.models.sam2.prompt_encoder import NOT_A_POINT_LABEL
from affgrasp_jax.train.checkpoint import Checkpointer
from affgrasp_jax.train.loop import MetricsLog, StepTimer, plot_curves, progress, read_metrics
from affgrasp_jax.train.sharding import MeshConfig, build_mesh, constrain_state, place_batch, place_state


@dataclasses.dataclass(frozen=True)
class JitterConfig:
    """Uniform prompt noise in input pixels: each box coordinate moves up to ``box``, the point up to ``point``."""

    box: float = 4.0
    point: float = 2.0


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW on the trainable parameters, linear warm-up then cosine decay to ``min_lr_ratio * learning_rate``."""

    learning_rate: float = 1e-4
    weight_decay: float = 0.01
    warmup_steps: int = 0
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0


@dataclasses.dataclass(frozen=True)
class SamTrainConfig:
    """``affgrasp train sam``: everything one fine-tuning run needs.

    ``model`` is a Hugging Face SAM 2 folder; empty builds ``model_preset`` from random weights
    (seeded by ``seed``). ``data_root`` is a data root in RAGNet's layout; empty generates the
    synthetic dataset ``synth`` under the run directory. ``train_extra`` is a regex of parameter
    paths (``mask_decoder/iou_prediction_head/...``) trained fully besides the LoRA adapters;
    ``lora.rank=0`` with ``train_extra='^'`` trains every parameter (a full training, e.g. of a
    base model to adapt later). ``mesh`` splits the batch over ``data`` x ``fsdp`` (``batch_size``
    must divide by it) and shards the trained state over ``fsdp``; it may change on resume.
    """

    model: str = ""
    model_preset: str = "tiny"
    image_size: int = 1024
    lora: LoraConfig = dataclasses.field(
        default_factory=lambda: LoraConfig(rank=8, alpha=16.0, image_encoder=True, mask_decoder=True))
    train_extra: str = ""
    data_root: str = ""
    synth: SynthConfig = dataclasses.field(default_factory=SynthConfig)
    train_subset: str = "synth_train"
    eval_subset: str = "synth_val_seen"
    batch_size: int = 4
    max_objects: int = 4
    per_component: bool = True
    min_area: int = 16
    jitter: JitterConfig = dataclasses.field(default_factory=JitterConfig)
    steps: int = 1000
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    eval_batch_size: int = 4
    convention: Literal["ragnet", "visionreasoner"] = "ragnet"
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)


C.register_preset(SamTrainConfig, "hiera-tiny")(SamTrainConfig)
C.register_preset(SamTrainConfig, "tiny")(lambda: SamTrainConfig(
    model_preset="tiny-test", image_size=128, lora=LoraConfig(rank=4, alpha=8.0, image_encoder=False, mask_decoder=True),
    synth=C.preset(SynthConfig, "tiny"), batch_size=2, max_objects=2, steps=16,
    optim=OptimConfig(learning_rate=1e-3), log_every=2, checkpoint_every=8, keep_checkpoints=2,
))


def check_config(cfg: SamTrainConfig) -> None:
    """Raises ``ConfigError`` naming the first field that cannot work."""
    positive = ("image_size", "batch_size", "max_objects", "steps", "log_every", "checkpoint_every",
                "keep_checkpoints", "eval_batch_size")
    for name in positive:
        if getattr(cfg, name) < 1:
            raise C.ConfigError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if cfg.lora.rank == 0 and not cfg.train_extra:
        raise C.ConfigError("nothing to train: set lora.rank > 0 or train_extra")
    if cfg.jitter.box < 0 or cfg.jitter.point < 0:
        raise C.ConfigError("jitter.box and jitter.point must be >= 0")
    if cfg.optim.learning_rate <= 0:
        raise C.ConfigError(f"optim.learning_rate must be positive, got {cfg.optim.learning_rate}")
    if not 0 <= cfg.optim.warmup_steps < cfg.steps:
        raise C.ConfigError(f"optim.warmup_steps must be in [0, steps={cfg.steps}), got {cfg.optim.warmup_steps}")
    if cfg.mesh.tensor != 1:
        raise C.ConfigError(f"mesh.tensor must be 1 (SAM 2 training splits the batch over data and fsdp), "
                            f"got {cfg.mesh.tensor}")
    if cfg.train_extra:
        try:
            re.compile(cfg.train_extra)
        except re.error as err:
            raise C.ConfigError(f"train_extra is not a regex: {err}") from err


# --------------------------------------------------------------------------------------------
# Model, trainable split and optimizer


def build_model(cfg: SamTrainConfig) -> Sam2Model:
    """The SAM 2 to fine-tune, with ``cfg.lora`` adapters, at ``cfg.image_size``."""
    if cfg.model:
        base = read_hf_config(cfg.model)
        model_cfg = dataclasses.replace(base, lora=cfg.lora)
        if cfg.image_size != base.vision.backbone.image_size:
            model_cfg = for_image_size(model_cfg, cfg.image_size)
        return Sam2Model.from_pretrained(cfg.model, config=model_cfg)
    model_cfg = dataclasses.replace(for_image_size(C.preset(Sam2Config, cfg.model_preset), cfg.image_size),
                                    lora=cfg.lora)
    return Sam2Model(model_cfg, rngs=nnx.Rngs(cfg.seed))


def trainable_filter(train_extra: str = "") -> Any:
    """The nnx filter of what trains: every ``LoRAParam``, plus ``nnx.Param`` paths matching ``train_extra``."""
    if not train_extra:
        return lora.LoRAParam
    regex = re.compile(train_extra)

    def extra(path: tuple, value: Any) -> bool:
        return isinstance(value, nnx.Param) and bool(regex.search("/".join(str(p) for p in path)))

    return nnx.Any(lora.LoRAParam, extra)


def split_trainable(model: Sam2Model, train_extra: str = "") -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """``(graphdef, trainable, frozen)`` of ``model``; ``ConfigError`` when nothing (or no extra) would train."""
    graphdef, trainable, frozen = nnx.split(model, trainable_filter(train_extra), ...)
    if not nnx.to_flat_state(trainable):
        raise C.ConfigError(f"no parameter is trainable (lora.rank {model.config.lora.rank}, "
                            f"train_extra {train_extra!r} matches nothing)")
    if train_extra and len(nnx.to_flat_state(trainable)) == 2 * len(lora.lora_layers(model)):
        raise C.ConfigError(f"train_extra {train_extra!r} matches no parameter path")
    return graphdef, trainable, frozen


def make_optimizer(optim: OptimConfig, steps: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Clipped AdamW and its learning-rate schedule."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if optim.warmup_steps else optim.learning_rate, peak_value=optim.learning_rate,
        warmup_steps=optim.warmup_steps, decay_steps=steps, end_value=optim.learning_rate * optim.min_lr_ratio)
    tx = optax.chain(optax.clip_by_global_norm(optim.grad_clip),
                     optax.adamw(schedule, weight_decay=optim.weight_decay))
    return tx, schedule


def init_state(model: Sam2Model, cfg: SamTrainConfig,
               mesh: jax.sharding.Mesh) -> tuple[nnx.GraphDef, nnx.State, nnx.State, optax.OptState]:
    """``(graphdef, trainable, frozen, opt_state)`` of a fresh run of ``cfg``, placed on ``mesh``.

    Also the restore target of a checkpoint: restored arrays take these shardings.
    """
    graphdef, trainable, frozen = split_trainable(model, cfg.train_extra)
    tx, _ = make_optimizer(cfg.optim, cfg.steps)
    trainable, frozen = place_state(trainable, mesh), place_state(frozen, mesh)
    return graphdef, trainable, frozen, place_state(tx.init(trainable), mesh)


# --------------------------------------------------------------------------------------------
# The pure train step


def train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation, loss_cfg: LossConfig,
               trainable: nnx.State, frozen: nnx.State, opt_state: optax.OptState,
               batch: dict[str, jax.Array]) -> tuple[nnx.State, optax.OptState, dict[str, jax.Array]]:
    """One AdamW update of ``trainable`` on ``batch``; returns the new state and the step's metrics.

    ``batch`` holds ``pixel_values`` (b, 3, S, S), ``input_boxes`` (b, p, 4), ``input_points``
    (b, p, 1, 2), ``input_labels`` (b, p, 1), ``target_masks`` (b, p, S, S) and ``valid`` (b, p).
    """

    def loss_fn(params: nnx.State) -> tuple[jax.Array, dict[str, jax.Array]]:
        model = nnx.merge(graphdef, params, frozen)
        out = model(pixel_values=batch["pixel_values"], input_boxes=batch["input_boxes"],
                    input_points=batch["input_points"], input_labels=batch["input_labels"],
                    multimask_output=True, training=True)
        size = batch["target_masks"].shape[-2:]
        logits = upscale_logits(out.pred_masks, *size)
        total, parts = sam2_loss(logits, out.iou_scores, out.object_score_logits, batch["target_masks"],
                                 batch["valid"], loss_cfg)
        # IoU of the mask the predictor would keep (highest predicted IoU), over real objects
        best = jnp.argmax(out.iou_scores, axis=-1)[..., None, None, None]
        chosen = jnp.take_along_axis(logits, best, axis=2)[:, :, 0]
        ious = mask_iou(chosen, batch["target_masks"])
        parts["train_iou"] = jnp.sum(ious * batch["valid"]) / jnp.maximum(batch["valid"].sum(), 1.0)
        return total, parts

    (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
    updates, opt_state = tx.update(grads, opt_state, trainable)
    trainable = optax.apply_updates(trainable, updates)
    return trainable, opt_state, {"loss": loss, **parts, "grad_norm": optax.tree.norm(grads)}


@functools.lru_cache(maxsize=4)
def compiled_train_step(graphdef: nnx.GraphDef, optim: OptimConfig, steps: int, loss_cfg: LossConfig,
                        mesh: jax.sharding.Mesh) -> Any:
    """``train_step`` jitted for one model structure, optimizer and mesh (cached: one compile per process).

    The inputs arrive placed (``place_state``, ``place_batch``); the new state is pinned to the
    same layout, so every step, and a checkpoint restored onto that layout, reuses one executable.
    """
    tx, _ = make_optimizer(optim, steps)

    def step(trainable: nnx.State, frozen: nnx.State, opt_state: optax.OptState,
             batch: dict[str, jax.Array]) -> tuple[nnx.State, optax.OptState, dict[str, jax.Array]]:
        trainable, opt_state, metrics = train_step(graphdef, tx, loss_cfg, trainable, frozen, opt_state, batch)
        return constrain_state(trainable, mesh), constrain_state(opt_state, mesh), metrics

    return jax.jit(step)


# --------------------------------------------------------------------------------------------
# Batches: prompts from the masks, jittered


def normalise(images: np.ndarray) -> np.ndarray:
    """``(b, S, S, 3)`` uint8 images already at the model size -> ``(b, 3, S, S)`` float32 pixel values."""
    mean = np.asarray(IMAGENET_MEAN, np.float32)
    std = np.asarray(IMAGENET_STD, np.float32)
    return ((images.astype(np.float32) / 255.0 - mean) / std).transpose(0, 3, 1, 2)


def prompt_targets(mask: np.ndarray, cfg: SamTrainConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (k, 4), points (k, 2) and target masks (k, H, W) of at most ``max_objects`` parts of ``mask``."""
    prompts = prompts_from_mask(mask, cfg.per_component, cfg.min_area)[: cfg.max_objects]
    boxes, points = prompt_arrays(prompts)
    if not cfg.per_component:
        return boxes, points, np.repeat(mask[None], len(prompts), axis=0)
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    # a part's inscribed point lies on the part, so its label names the part's component
    targets = np.stack([labels == labels[y, x] for x, y in points]) if len(points) else np.zeros((0, *mask.shape), bool)
    return boxes, points, targets


def jitter(boxes: np.ndarray, points: np.ndarray, cfg: JitterConfig, size: int,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Boxes and points moved by uniform noise, kept inside the image and with x1 <= x2, y1 <= y2."""
    boxes = boxes + rng.uniform(-cfg.box, cfg.box, boxes.shape)
    points = points + rng.uniform(-cfg.point, cfg.point, points.shape)
    boxes = np.clip(boxes, 0, size - 1)
    corners = boxes.reshape(-1, 2, 2)
    boxes = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=-1)
    return boxes.astype(np.float32), np.clip(points, 0, size - 1).astype(np.float32)


def prepare_batch(batch: dict[str, np.ndarray], cfg: SamTrainConfig, step: int) -> dict[str, np.ndarray]:
    """A pipeline batch -> the model inputs of ``train_step``, jittered by a generator of ``(seed, step)``."""
    rng = np.random.default_rng([cfg.seed, step])
    b, size, p = len(batch["image"]), cfg.image_size, cfg.max_objects
    out = {
        "pixel_values": normalise(batch["image"]),
        "input_boxes": np.zeros((b, p, 4), np.float32),
        "input_points": np.zeros((b, p, 1, 2), np.float32),
        "input_labels": np.full((b, p, 1), NOT_A_POINT_LABEL, np.int32),
        "target_masks": np.zeros((b, p, size, size), np.float32),
        "valid": np.zeros((b, p), np.float32),
    }
    for i in range(b):
        if not batch["valid"][i]:
            continue
        boxes, points, targets = prompt_targets(batch["mask"][i], cfg)
        k = len(boxes)
        if k == 0:
            continue
        boxes, points = jitter(boxes, points, cfg.jitter, size, rng)
        out["input_boxes"][i, :k] = boxes
        out["input_points"][i, :k, 0] = points
        out["input_labels"][i, :k] = 1
        out["target_masks"][i, :k] = targets
        out["valid"][i, :k] = 1.0
    return out


# --------------------------------------------------------------------------------------------
# Evaluation: held-out mask IoU from box + point prompts

_PREDICTORS: dict[nnx.GraphDef, Sam2Predictor] = {}


def predictor_for(model: Sam2Model) -> Sam2Predictor:
    """A predictor of ``model``'s weights, reusing the compiled one of an equal model structure."""
    graphdef = nnx.graphdef(model)
    predictor = _PREDICTORS.get(graphdef)
    if predictor is None:
        _PREDICTORS.clear()  # keep one: a predictor holds a reference to a full set of weights
        predictor = _PREDICTORS[graphdef] = Sam2Predictor(model)
    else:
        predictor.update(model)
    return predictor


def evaluate(model: Sam2Model, subset: Subset, cfg: SamTrainConfig) -> dict[str, Any]:
    """gIoU/cIoU on ``subset`` of each sample's OR-ed best masks, prompted by its parts' box + point."""
    predictor = predictor_for(model)
    accumulator = IoUAccumulator(cfg.convention)

    def score(chunk: list[Any]) -> None:
        prompts = [prompt_arrays(prompts_from_mask(s.mask, cfg.per_component, cfg.min_area)) for s in chunk]
        results = predictor.predict([s.image for s in chunk], [b for b, _ in prompts], [p for _, p in prompts],
                                    union=True)
        for sample, result in zip(chunk, results):
            accumulator.add(sample.sample.sample_id, result.union, sample.mask, subset=subset.name)

    chunk: list[Any] = []
    for sample in subset.iter_loaded():
        chunk.append(sample)
        if len(chunk) == cfg.eval_batch_size:
            score(chunk)
            chunk = []
    if chunk:
        score(chunk)
    summary = accumulator.summary()
    if subset.name not in summary:
        raise C.ConfigError(f"{subset.name}: no sample could be loaded for evaluation")
    return summary[subset.name]


# --------------------------------------------------------------------------------------------
# The run


def _has_checkpoints(ckpt_dir: Path) -> bool:
    return ckpt_dir.is_dir() and any(p.is_dir() and p.name.isdigit() for p in ckpt_dir.iterdir())


def _data_root(cfg: SamTrainConfig, out: Path, resuming: bool) -> Path:
    if cfg.data_root:
        return Path(cfg.data_root)
    from affgrasp_jax.data.synthetic import generate

    root = out / "data"
    # generation is deterministic in cfg.synth, and a resumed run has the same config: reuse it
    if not (resuming and (root / "synth_meta.json").exists()):
        generate(cfg.synth, root)
    return root


def _check_resumable(cfg: SamTrainConfig, ckpt_dir: Path) -> None:
    """Writes the run's config beside its checkpoints, or checks a resumed run has the same one."""
    saved = ckpt_dir / "config.yaml"
    if saved.exists() and _has_checkpoints(ckpt_dir):
        # the mesh may change (another machine): checkpoints restore onto any layout
        previous = dataclasses.replace(C.from_dict(SamTrainConfig, C.load_file(saved)), mesh=cfg.mesh)
        if previous != cfg:
            changed = sorted(k for k, v in C.to_dict(cfg).items() if C.to_dict(previous)[k] != v)
            raise C.ConfigError(f"{ckpt_dir} holds checkpoints of another config (differs in {', '.join(changed)}); "
                                "resume with the same config or choose a new output folder")
    else:
        C.save(cfg, saved)


def train_sam(cfg: SamTrainConfig, out: str | Path, *, stop_after: int | None = None) -> dict[str, Any]:
    """Runs (or resumes) the fine-tuning of ``cfg`` in ``out``; returns the run's report.

    ``stop_after`` ends the run after saving the checkpoint of that step, as an interruption
    would (no final evaluation or export); calling again resumes it.
    """
    check_config(cfg)
    mesh = build_mesh(cfg.mesh, cfg.batch_size)
    out = Path(out)
    started = time.perf_counter()
    ckpt_dir = out / "checkpoints"
    _check_resumable(cfg, ckpt_dir)
    root = _data_root(cfg, out, resuming=_has_checkpoints(ckpt_dir))
    train_subset, eval_subset = open_subset(root, cfg.train_subset), open_subset(root, cfg.eval_subset)

    model = build_model(cfg)
    graphdef, trainable, frozen, opt_state = init_state(model, cfg, mesh)
    print(f"mesh data={mesh.shape['data']} fsdp={mesh.shape['fsdp']} over {mesh.devices.size} device(s)")
    _, schedule = make_optimizer(cfg.optim, cfg.steps)
    epochs = math.ceil(cfg.steps * cfg.batch_size / max(len(train_subset), 1)) + 1
    data_cfg = DataConfig(root=str(root), subset=cfg.train_subset, image_size=cfg.image_size,
                          batch_size=cfg.batch_size, shuffle=True, seed=cfg.seed, num_epochs=epochs,
                          drop_remainder=True)
    batches = iter(make_dataset(train_subset, data_cfg))

    log = MetricsLog(out / "metrics.jsonl")
    eval_path = out / "eval.json"
    evals = json.loads(eval_path.read_text()) if eval_path.exists() else {}
    with Checkpointer(ckpt_dir, keep=cfg.keep_checkpoints) as ckpt:
        start = 0
        if ckpt.latest_step() is not None:
            start, state, data_state = ckpt.restore({"trainable": trainable, "opt_state": opt_state})
            trainable, opt_state = state["trainable"], state["opt_state"]
            batches.set_state(data_state)
            print(f"resumed from the checkpoint of step {start} in {ckpt_dir}")
        if start == 0 or "before" not in evals:
            evals = {"subset": cfg.eval_subset, "before": evaluate(model, eval_subset, cfg)}
            eval_path.write_text(json.dumps(evals, indent=2) + "\n")
        print(f"held-out {cfg.eval_subset} before: gIoU {evals['before']['gIoU']:.4f}, cIoU {evals['before']['cIoU']:.4f}")
        log.truncate_after(start)

        step_fn = compiled_train_step(graphdef, cfg.optim, cfg.steps, cfg.loss, mesh)
        timer = StepTimer()
        timer.tick()
        bar = progress(cfg.steps, start, desc="train sam")
        step = start
        for step in range(start + 1, cfg.steps + 1):
            inputs = place_batch(prepare_batch(next(batches), cfg, step), mesh)
            trainable, opt_state, metrics = step_fn(trainable, frozen, opt_state, inputs)
            jax.block_until_ready(metrics)
            seconds = timer.tick()
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                record = {"step": step, **{k: float(v) for k, v in metrics.items()},
                          "lr": float(schedule(step - 1)), "step_s": seconds}
                log.write(record)
                bar.set_postfix(loss=f"{record['loss']:.4f}", iou=f"{record['train_iou']:.3f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps or step == stop_after:
                ckpt.save(step, {"trainable": trainable, "opt_state": opt_state}, batches.get_state())
            if step == stop_after:
                break
        bar.close()

    mean_step = timer.mean()
    report: dict[str, Any] = {"step": step, "steps": cfg.steps, "mesh": dict(mesh.shape),
                              "mean_step_s": None if math.isnan(mean_step) else mean_step,
                              "trainable_parameters": sum(v.get_value().size for _, v in nnx.to_flat_state(trainable))}
    if step < cfg.steps:
        return report | {"stopped": True}
    # evaluation and export run on one device, as the "before" evaluation did (no recompile)
    nnx.update(model, jax.device_put(trainable, jax.devices()[0]))
    evals["after"] = evaluate(model, eval_subset, cfg)
    eval_path.write_text(json.dumps(evals, indent=2) + "\n")
    records = read_metrics(log.path)
    before, after = evals["before"], evals["after"]
    plot_curves(records, out / "curves.png", ["loss", "loss_mask", "loss_dice", "loss_iou", "train_iou"],
                title=f"held-out {cfg.eval_subset} gIoU {before['gIoU']:.3f} -> {after['gIoU']:.3f}")
    exported = model.save_pretrained(out / "model")
    return report | {"eval": evals, "model": str(exported),
                     "seconds": round(time.perf_counter() - started, 2)}
