"""The GRPO trainer's own programs for a config's real shapes, built from abstract inputs and compiled.

Nothing is allocated at the model's size: the policy comes from ``nnx.eval_shape`` (the same
``build_model`` path without weights), its trainable split and optimizer state are abstract arrays
placed as the trainer places them (``parallel.logical``'s training layout), and the batches are the
shapes the trainer's host code makes from one iteration's prompts: the rollout engine's
``prepare`` of B prompts (image tokens + ``text_tokens``, left-padded to their bucket) and
``grpo_step.prepare_update_batch`` of a full-length rollout (every completion ``max_new_tokens``
long, the worst case the compiled shapes are built for). Three programs are compiled, four with a
rollout mesh:

- ``reshard`` (with ``grpo.rollout_mesh``): the policy merged and moved into the rollout layout
  (``train.rollout_layout``), once per iteration,
- ``prefill``: ``RolloutEngine``'s prompt prefill (vision tower + text decoder, once per prompt),
- ``decode``: its ``while_loop`` decoding B*G rows (one iteration per new token),
- ``update``: ``grpo_step.make_update_step`` (policy forward and backward, the reference
  forward, the optimizer update) scanned over ``update.micro_batches``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from affgrasp_jax.models.lora import apply_lora, split_trainable
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer, process_images
from affgrasp_jax.models.qwen2_5_vl.rollout import Rollout, RolloutEngine, bucket_length, for_tokenizer
from affgrasp_jax.parallel.logical import ROLLOUT, shardings
from affgrasp_jax.parallel.mesh import MeshConfig, build_mesh
from affgrasp_jax.train.chat_batches import image_config
from affgrasp_jax.train.grpo import GrpoTrainConfig, check_config
from affgrasp_jax.train.grpo_step import make_update_step, prepare_update_batch, trains_base_weights
from affgrasp_jax.train.optim import make_optimizer
from affgrasp_jax.train.policy import model_config, update_batch_shardings
from affgrasp_jax.train.rollout_layout import RolloutLayout, rollout_mesh


@dataclasses.dataclass
class Compiled:
    """One compiled program: its name, XLA's executable, ``repeats`` (how many times one iteration runs
    its loop body: XLA's cost analysis counts a loop body once), and the compile's wall and CPU seconds.

    The TPU compiler refuses a program that cannot fit the chip's HBM: ``executable`` is then
    ``None`` and ``refused`` holds the compiler's message (how much memory the program needs).
    """

    name: str
    executable: jax.stages.Compiled | None
    repeats: int
    compile_s: float
    compile_cpu_s: float
    refused: str = ""

    @functools.cached_property
    def hlo(self) -> str:
        """The optimised HLO text of ``executable`` (printed once: the report counts it, the plan saves it)."""
        return self.executable.as_text()


@dataclasses.dataclass
class Policy:
    """The abstract policy of a config on a mesh: graph, trainable / frozen / optimizer state (abstract
    arrays), the KL reference's frozen copy of the trained weights where the update needs one, and
    the rollout's own mesh where the config names one."""

    model_config: Qwen2_5_VLConfig
    graphdef: nnx.GraphDef
    trainable: nnx.State
    frozen: nnx.State
    opt_state: Any
    tx: Any
    reference: nnx.State | None = None
    rollout_mesh: Mesh | None = None


def abstract(tree: Any, shardings: Any) -> Any:
    """``tree``'s arrays (concrete or abstract) as ``jax.ShapeDtypeStruct`` with ``shardings``; ``None`` stays."""
    return jax.tree.map(
        lambda x, s: None if x is None else jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s),
        tree,
        shardings,
        is_leaf=lambda x: x is None,
    )


def replicated(tree: Any, mesh: Mesh) -> Any:
    """``tree``'s arrays as abstract arrays replicated over ``mesh`` (small host-made inputs)."""
    return abstract(tree, jax.tree.map(lambda _: NamedSharding(mesh, P()), tree))


def abstract_policy(cfg: GrpoTrainConfig, mesh: Mesh, rollout_mesh: Mesh | None = None) -> Policy:
    """The policy of ``cfg`` (adapters applied, trainable split, optimizer state) with no array allocated."""
    config = model_config(cfg)

    def build() -> Qwen2_5_VLForConditionalGeneration:
        model = Qwen2_5_VLForConditionalGeneration(config, rngs=nnx.Rngs(cfg.seed))
        apply_lora(model, cfg.lora, rngs=nnx.Rngs(cfg.seed + 1))
        return model

    graphdef, trainable, frozen = split_trainable(nnx.eval_shape(build), cfg.train_extra)
    tx, _ = make_optimizer(cfg.optim, cfg.steps)
    opt_state = jax.eval_shape(tx.init, trainable)

    def place(tree):
        return abstract(tree, shardings(tree, mesh))

    trainable = place(trainable)
    # the copy has the trained weights' shapes and shardings (``grpo_step.reference_weights``)
    reference = trainable if cfg.update.beta and trains_base_weights(trainable) else None
    return Policy(config, graphdef, trainable, place(frozen), place(opt_state), tx, reference, rollout_mesh)


def image_grid(cfg: GrpoTrainConfig) -> tuple[int, int, int]:
    """``image_grid_thw`` of one image at the run's square (840 x 840: 1 x 60 x 60 patches, 900 tokens)."""
    size = cfg.segment.input_size
    grid = process_images([np.zeros((size, size, 3), np.uint8)], image_config(cfg.segment))["image_grid_thw"][0]
    return tuple(int(v) for v in grid)


def example_prompts(config: Qwen2_5_VLConfig, prompts: int, grid: Sequence[int], text_tokens: int) -> np.ndarray:
    """``prompts`` token rows of one image each (vision start, its image-pad tokens, vision end) and ``text_tokens``."""
    merge = config.vision.spatial_merge_size
    image = [
        config.vision_start_token_id,
        *[config.image_token_id] * (int(np.prod(grid)) // merge**2),
        config.vision_end_token_id,
    ]
    row = image + [0] * text_tokens  # 0: any text token; only the shapes matter
    return np.tile(np.asarray(row, np.int32), (prompts, 1))


def prompt_length(cfg: GrpoTrainConfig, text_tokens: int) -> tuple[int, int]:
    """``(tokens, bucket)``: a prompt's tokens (its image's and ``text_tokens``) and the bucket it is padded to."""
    config = model_config(cfg)
    tokens = int(np.prod(image_grid(cfg))) // config.vision.spatial_merge_size**2 + 2 + text_tokens
    return tokens, bucket_length(tokens, cfg.sampler.prompt_buckets)


def _sampler(cfg: GrpoTrainConfig):
    """The rollout's sampler as the trainer configures it (stop and pad ids of its tokenizer)."""
    if cfg.model or cfg.tokenizer:
        return for_tokenizer(cfg.sampler, load_tokenizer(cfg.tokenizer or cfg.model))
    from affgrasp_jax.data.synthetic.tokenizer import synthetic_tokenizer

    return for_tokenizer(cfg.sampler, synthetic_tokenizer())


def _timed_compile(name: str, lowered: jax.stages.Lowered, repeats: int) -> Compiled:
    """``lowered`` compiled, with its wall seconds and the process's CPU seconds (all threads: a
    load-independent figure); a program the compiler refuses for want of memory is kept as refused."""
    started, cpu = time.perf_counter(), time.process_time()
    try:
        compiled, refused = lowered.compile(), ""
    except jax.errors.JaxRuntimeError as err:
        if "RESOURCE_EXHAUSTED" not in str(err):
            raise
        compiled, refused = None, " ".join(str(err).split())
    return Compiled(name, compiled, repeats, time.perf_counter() - started, time.process_time() - cpu, refused)


def plan_mesh(cfg: GrpoTrainConfig, devices: Sequence[Any]) -> Mesh:
    """The trainer's mesh of ``cfg.mesh`` over ``devices`` (it must hold the B*G rollout rows)."""
    check_config(cfg)
    return build_mesh(cfg.mesh, cfg.prompts_per_step * cfg.sampler.group_size, devices)


def plan_rollout_mesh(cfg: GrpoTrainConfig, mesh: Mesh, layout: MeshConfig | None) -> Mesh | None:
    """The rollout's own mesh of ``layout`` over the training ``mesh``'s devices, as the trainer builds it
    (``None``: the rollout runs on the training mesh)."""
    return None if layout is None else rollout_mesh(layout, cfg.prompts_per_step * cfg.sampler.group_size, mesh)


def rollout_programs(cfg: GrpoTrainConfig, mesh: Mesh, policy: Policy, text_tokens: int) -> list[Compiled]:
    """The rollout's ``prefill`` and ``decode`` programs, compiled for ``mesh`` or, with
    ``policy.rollout_mesh``, the ``reshard`` into it and both programs on it."""
    grid = image_grid(cfg)
    states = (policy.trainable, policy.frozen)
    reshard = []
    if policy.rollout_mesh is None:
        engine = RolloutEngine(policy.graphdef, policy.model_config, _sampler(cfg), mesh)
    else:
        mesh = policy.rollout_mesh
        layout = RolloutLayout(policy.graphdef, policy.model_config, *states, mesh)
        reshard = [_timed_compile("reshard", layout.lower(*states), 1)]
        states = (abstract(layout.shapes, layout.shardings),)
        engine = RolloutEngine(layout.graphdef, policy.model_config, _sampler(cfg), mesh, rules=ROLLOUT)
    prompts = cfg.prompts_per_step
    ids = example_prompts(policy.model_config, prompts, grid, text_tokens)
    prepared = replicated(engine.prepare(ids, np.ones_like(ids), np.tile(grid, (prompts, 1))), mesh)
    patch_dim = policy.model_config.vision.patch_dim
    pixels = jax.ShapeDtypeStruct(
        (prompts * int(np.prod(grid)), patch_dim),
        jnp.dtype(policy.model_config.dtype),
        sharding=NamedSharding(mesh, P()),
    )
    keys = replicated(jax.eval_shape(lambda key: engine.row_keys(key, prompts), jax.random.key(0)), mesh)
    lowered = engine.lower_prefill(states, prepared, pixels)
    prefill = _timed_compile("prefill", lowered, 1)
    repeats = max(cfg.sampler.max_new_tokens - 1, 1)
    if prefill.executable is None:  # the decode's inputs are the prefill's outputs, placed as it places them
        return [
            *reshard,
            prefill,
            Compiled("decode", None, repeats, 0.0, 0.0, "not compiled: the prefill does not fit"),
        ]
    logits, prompt_cache = abstract(lowered.out_info, prefill.executable.output_shardings)
    return [
        *reshard,
        prefill,
        _timed_compile("decode", engine.lower_decode(states, prepared, logits, prompt_cache, keys), repeats),
    ]


def update_batch(cfg: GrpoTrainConfig, config: Qwen2_5_VLConfig, text_tokens: int) -> dict[str, Any]:
    """The host-side batch of ``prepare_update_batch`` for one full-length rollout of the config's prompts."""
    grid, group, prompts = image_grid(cfg), cfg.sampler.group_size, cfg.prompts_per_step
    _, width = prompt_length(cfg, text_tokens)
    row = example_prompts(config, 1, grid, text_tokens)[0]
    prompt_ids = np.zeros((prompts * group, width), np.int32)
    prompt_ids[:, width - len(row) :] = row
    prompt_mask = (np.arange(width) >= width - len(row)).astype(np.int32)[None].repeat(len(prompt_ids), 0)
    n, rows = cfg.sampler.max_new_tokens, prompts * group
    rollout = Rollout(
        prompt_ids=prompt_ids,
        prompt_mask=prompt_mask,
        completion_ids=np.zeros((rows, n), np.int32),
        completion_mask=np.ones((rows, n), np.int32),
        logprobs=np.zeros((rows, n), np.float32),
        lengths=np.full(rows, n, np.int32),
        decode_steps=np.asarray(n),
    )
    # uint8 zeros: the batch casts them to the compute dtype, a quarter of float32's host memory
    pixels = np.zeros((prompts * int(np.prod(grid)), config.vision.patch_dim), np.uint8)
    return prepare_update_batch(
        config,
        rollout,
        np.zeros(rows, np.float32),
        pixels,
        np.tile(grid, (prompts, 1)),
        group_size=group,
        micro_batches=cfg.update.micro_batches,
    )


def update_program(cfg: GrpoTrainConfig, mesh: Mesh, policy: Policy, text_tokens: int) -> Compiled:
    """The GRPO update step (``make_update_step``), compiled for ``mesh`` on the batch ``update_batch`` shapes."""
    batch = update_batch(cfg, policy.model_config, text_tokens)
    batch = abstract(batch, update_batch_shardings(batch, mesh))
    step = make_update_step(policy.graphdef, policy.tx, cfg.update, mesh)
    return _timed_compile(
        "update",
        step.lower(policy.trainable, policy.opt_state, policy.frozen, batch, policy.reference),
        cfg.update.micro_batches,
    )


def compile_iteration(
    cfg: GrpoTrainConfig, devices: Sequence[Any], text_tokens: int, rollout: bool = True
) -> tuple[Policy, list[Compiled]]:
    """The policy and the compiled ``prefill``, ``decode`` (unless not ``rollout``) and ``update`` of one GRPO
    iteration."""
    mesh = plan_mesh(cfg, devices)
    policy = abstract_policy(cfg, mesh, plan_rollout_mesh(cfg, mesh, cfg.rollout_mesh))
    programs = rollout_programs(cfg, mesh, policy, text_tokens) if rollout else []
    return policy, [*programs, update_program(cfg, mesh, policy, text_tokens)]
