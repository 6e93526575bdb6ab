"""One GRPO iteration of Qwen2.5-VL ``bench-small`` with Qwen's vocabulary: ours vs TRL's ``GRPOTrainer``.

The workload, the same for both on the same random weights: the ``bench-small`` shape with Qwen's
real vocabulary (151,936) and tokenizer; 4 prompts of one 224 x 224 image (64 image tokens) and
about 96 text tokens; G = 8 samples each of exactly 128 new tokens (no stop token) at temperature
1; LoRA rank 16 (alpha 32) on every text-decoder projection, the reference policy being the model
with its adapters off; beta = 0.04, so the reference pass runs; one optimizer step per rollout;
the ``paper`` reward preset (``rl.rewards.score``) on both sides.

An iteration is rollout, rewards and update. Each side runs ``WARMUP`` untimed iterations
(compilation for ours), then ours ``REPEATS`` and TRL ``TRL_REPEATS`` timed ones (TRL takes
minutes an iteration on two cores); a side's figure is the median of its timed iterations. Our
split is timed with ``block_until_ready`` between the parts; TRL's from its generation and reward
calls (its update is the rest: reference and policy passes, backward, optimizer step). FLOPs
are ``train.flops.grpo_iteration_flops`` of our iteration (matmuls only, backward = 2x forward),
and MFU is them over our time against the jitted matmul rate of the same dtype measured in the
same run. The LAST line printed is one JSON object with the figures.

TRL needs three workarounds on a CPU-only torch: the processor is built by hand with
``Qwen2VLImageProcessorPil`` (the default image processor needs torchvision), its class check of
the video processor is skipped (every video processor needs torchvision), and generation is held
to exactly 128 tokens with ``min_new_tokens``. Gradient checkpointing, on by default in
``GRPOConfig``, is switched off: ours keeps the activations too.

``--dtypes float32`` (or ``bfloat16``) runs one dtype, to fit a slower machine's time budget;
``--ours-only`` times ours alone (with the first iteration's compile seconds), ``--unrolled`` with
the stacked layers' loop unrolled (``scan_layers=false``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import datasets
import jax
import jax.numpy as jnp
import numpy as np
import peft
import torch
import transformers
import trl
from benchlib import cpu_model
from flax import nnx
from PIL import Image
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from trl.data_utils import prepare_multimodal_messages

from affgrasp_jax.config import preset
from affgrasp_jax.models.lora import LoraConfig, apply_lora, split_trainable
from affgrasp_jax.models.qwen2_5_vl import (
    TEXT_LORA_TARGET,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    to_hf_config,
)
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
from affgrasp_jax.rl.adapters import trl_reward_func
from affgrasp_jax.rl.grpo import group_advantages
from affgrasp_jax.rl.rewards import RewardConfig, score
from affgrasp_jax.train.flops import grpo_iteration_flops, measure_matmul_peak
from affgrasp_jax.train.grpo_step import GrpoStepConfig, make_update_step, prepare_update_batch
from affgrasp_jax.train.optim import OptimConfig, make_optimizer
from tests.helpers.tiny_segmenter import write_tokenizer

PROMPTS, GROUP, NEW_TOKENS, IMAGE_SIDE = 4, 8, 128, 224
LORA_RANK, LORA_ALPHA, BETA = 16, 32.0, 0.04
WARMUP, REPEATS, TRL_REPEATS = 1, 2, 1
# Our update accumulates the gradient over two chunks of 2 prompts (the same FLOPs): in one chunk its
# float32 logits, 2.5 GB a copy at (32 rows, 127 tokens, 151,936), took the process to a 16 GB peak.
MICRO_BATCHES = 2
DTYPES = {"float32": ("f32", torch.float32), "bfloat16": ("bf16", torch.bfloat16)}
# Qwen2.5's special tokens (REFERENCE.md section 5), so that the real tokenizer's ids fit the model
QWEN_IDS = dict(image_token_id=151655, video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653)
INSTRUCTIONS = (
    "pick up the mug by its handle",
    "open the drawer of the cabinet",
    "hand me the scissors safely",
    "pour water from the kettle",
)
# about 96 text tokens with the chat template around it
PROMPT = (
    "{instruction}. Find the object part a robot hand should act on. Reason step by step inside <think> </think>, "
    'then answer inside <answer> </answer> with a JSON list of {{"bbox": [x1, y1, x2, y2], "point": [x, y]}} '
    "in pixels of the 224 x 224 image. Use whole numbers."
)


def bench_config() -> Qwen2_5_VLConfig:
    """``bench-small`` with Qwen's vocabulary and special-token ids."""
    cfg = preset(Qwen2_5_VLConfig, "bench-small")
    return dataclasses.replace(cfg, text=dataclasses.replace(cfg.text, vocab_size=151936), **QWEN_IDS)


class ImageProcessorOnly(transformers.Qwen2_5_VLProcessor):
    """Qwen2.5-VL's processor without a video processor: transformers' video processors need torchvision,
    which cannot be installed beside the CPU build of torch."""

    def check_argument_for_proper_class(self, argument_name: str, argument: Any) -> Any:
        if argument_name == "video_processor":
            return None
        return super().check_argument_for_proper_class(argument_name, argument)


@dataclasses.dataclass
class Workload:
    """The prompts of both sides: chat messages with images for TRL, their processed arrays for ours."""

    messages: list[list[dict[str, Any]]]
    images: list[Image.Image]
    targets: list[list[dict[str, Any]]]
    input_ids: np.ndarray
    attention_mask: np.ndarray
    pixel_values: np.ndarray
    image_grid_thw: np.ndarray

    @property
    def prompt_tokens(self) -> float:
        """Mean real (unpadded) prompt length, image tokens included."""
        return float(self.attention_mask.sum(1).mean())


def make_workload(processor: transformers.ProcessorMixin) -> Workload:
    """4 random 224 x 224 images, each with an instruction, one true box and point, processed as TRL processes them."""
    rng = np.random.RandomState(0)
    images = [Image.fromarray(rng.randint(0, 256, (IMAGE_SIDE, IMAGE_SIDE, 3), np.uint8)) for _ in range(PROMPTS)]
    messages = [[{"role": "user", "content": PROMPT.format(instruction=text)}] for text in INSTRUCTIONS]
    targets = []
    for _ in range(PROMPTS):
        x1, y1 = rng.randint(0, 112, 2)
        x2, y2 = x1 + rng.randint(20, 112), y1 + rng.randint(20, 112)
        targets.append(
            [{"bbox": [int(x1), int(y1), int(x2), int(y2)], "point": [int(x1 + x2) // 2, int(y1 + y2) // 2]}]
        )
    conversations = [prepare_multimodal_messages(m, images=[image]) for m, image in zip(messages, images)]
    out = processor.apply_chat_template(
        conversations,
        add_generation_prompt=True,
        tokenize=True,
        return_dict=True,
        return_tensors="np",
        processor_kwargs={"padding": True},
    )
    return Workload(
        messages=messages,
        images=images,
        targets=targets,
        input_ids=out["input_ids"],
        attention_mask=out["attention_mask"],
        pixel_values=out["pixel_values"].astype(np.float32),
        image_grid_thw=out["image_grid_thw"],
    )


def rewards_of(texts: list[str], targets: list[list[dict[str, Any]]]) -> np.ndarray:
    """The ``paper`` preset's total reward of each completion (the same call on both sides)."""
    return score(texts, targets, [(IMAGE_SIDE, IMAGE_SIDE)] * len(texts), RewardConfig.preset("paper"))["total"]


@dataclasses.dataclass
class OurTrainer:
    """Our side's state and compiled programs (until ``train.grpo`` exposes an iteration)."""

    config: Qwen2_5_VLConfig
    engine: RolloutEngine
    update: Any
    trainable: nnx.State
    frozen: nnx.State
    opt_state: Any


def our_trainer(
    folder: Path, dtype: str, steps: int, prompt_bucket: int, pad_id: int, scan_layers: bool = True
) -> OurTrainer:
    """The checkpoint in ``dtype`` with rank-16 adapters on every decoder projection, the GRPO optimizer and step."""
    config = dataclasses.replace(bench_config(), scan_layers=scan_layers)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, dtype=dtype, config=config)
    apply_lora(model, LoraConfig(rank=LORA_RANK, alpha=LORA_ALPHA, target=TEXT_LORA_TARGET), rngs=nnx.Rngs(0))
    graphdef, trainable, frozen = split_trainable(model)
    tx, _ = make_optimizer(preset(OptimConfig, "grpo"), steps)
    sampler = SamplerConfig(
        max_new_tokens=NEW_TOKENS,
        temperature=1.0,
        group_size=GROUP,
        stop_token_ids=(),
        pad_token_id=pad_id,
        prompt_buckets=(prompt_bucket,),
    )
    return OurTrainer(
        config=model.config,
        engine=RolloutEngine(graphdef, model.config, sampler),
        update=make_update_step(graphdef, tx, GrpoStepConfig(beta=BETA, micro_batches=MICRO_BATCHES)),
        trainable=trainable,
        frozen=frozen,
        opt_state=tx.init(trainable),
    )


def our_iteration(ours: OurTrainer, work: Workload, tokenizer: Any, key: jax.Array) -> dict[str, float]:
    """One GRPO iteration of our library pieces; returns the seconds of its ``rollout``, ``rewards`` and ``update``."""
    start = time.perf_counter()
    rollout = ours.engine.generate(
        (ours.trainable, ours.frozen),
        work.input_ids,
        work.attention_mask,
        work.pixel_values,
        work.image_grid_thw,
        key=key,
        tokenizer=tokenizer,
    )
    jax.block_until_ready(rollout)
    if int(rollout.completion_mask.sum()) != PROMPTS * GROUP * NEW_TOKENS:
        raise RuntimeError("our rollout did not decode exactly NEW_TOKENS tokens per sample")
    rolled = time.perf_counter()
    rewards = rewards_of(rollout.text, [t for t in work.targets for _ in range(GROUP)])
    advantages = jax.block_until_ready(group_advantages(jnp.asarray(rewards), GROUP))
    scored = time.perf_counter()
    batch = prepare_update_batch(
        ours.config,
        rollout,
        advantages,
        work.pixel_values,
        work.image_grid_thw,
        group_size=GROUP,
        micro_batches=MICRO_BATCHES,
    )
    ours.trainable, ours.opt_state, metrics = ours.update(ours.trainable, ours.opt_state, ours.frozen, batch)
    jax.block_until_ready((ours.trainable, metrics))
    end = time.perf_counter()
    return {"rollout": rolled - start, "rewards": scored - rolled, "update": end - scored, "total": end - start}


def time_ours(
    folder: Path, dtype: str, work: Workload, tokenizer: Any, scan_layers: bool = True
) -> list[dict[str, float]]:
    """The iterations' splits, the first (compiling) one first."""
    bucket = -(-work.input_ids.shape[1] // 32) * 32  # the prompts' one bucket: their length rounded up to 32
    ours = our_trainer(folder, dtype, WARMUP + REPEATS, bucket, tokenizer.pad_token_id, scan_layers)
    runs = [our_iteration(ours, work, tokenizer, jax.random.key(i)) for i in range(WARMUP + REPEATS)]
    print(f"ours {dtype}: first iteration (with compilation) {runs[0]['total']:.1f} s", file=sys.stderr)
    return runs


class IterationTimer(transformers.TrainerCallback):
    """Seconds of each optimizer step of a ``Trainer`` (a GRPO iteration) and of its generation and reward calls."""

    def __init__(self, trainer: trl.GRPOTrainer) -> None:
        self.runs: list[dict[str, float]] = []
        self.lengths: list[int] = []
        self._parts = {"rollout": 0.0, "rewards": 0.0}
        generate, calculate = trainer._generate, trainer._calculate_rewards

        def timed_generate(*args, **kwargs):
            start = time.perf_counter()
            out = generate(*args, **kwargs)
            self._parts["rollout"] += time.perf_counter() - start
            self.lengths.extend(len(ids) for ids in out[1])  # the completion ids of every row
            return out

        def timed_rewards(*args, **kwargs):
            start = time.perf_counter()
            out = calculate(*args, **kwargs)
            self._parts["rewards"] += time.perf_counter() - start
            return out

        trainer._generate, trainer._calculate_rewards = timed_generate, timed_rewards

    def on_step_begin(self, args, state, control, **kwargs):
        self._parts = {"rollout": 0.0, "rewards": 0.0}
        self._start = time.perf_counter()

    def on_step_end(self, args, state, control, **kwargs):
        total = time.perf_counter() - self._start
        self.runs.append({**self._parts, "update": total - sum(self._parts.values()), "total": total})


def time_trl(
    folder: Path, torch_dtype: torch.dtype, work: Workload, processor: Any, output_dir: str
) -> list[dict[str, float]]:
    model = transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, dtype=torch_dtype)
    # every projection of the text decoder (the vision tower's MLP shares the names: the regex keeps it out)
    lora = peft.LoraConfig(
        r=LORA_RANK,
        lora_alpha=LORA_ALPHA,
        lora_dropout=0.0,
        target_modules=r".*language_model\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)",
    )
    data = datasets.Dataset.from_dict(
        {
            "prompt": work.messages,
            "image": work.images,
            "targets": [json.dumps(t) for t in work.targets],
            "image_size": [[IMAGE_SIDE, IMAGE_SIDE]] * len(work.targets),
        }
    )
    args = trl.GRPOConfig(
        output_dir=output_dir,
        use_cpu=True,
        bf16=torch_dtype == torch.bfloat16,
        per_device_train_batch_size=PROMPTS * GROUP,
        num_generations=GROUP,
        max_completion_length=NEW_TOKENS,
        generation_kwargs={"min_new_tokens": NEW_TOKENS},
        temperature=1.0,
        top_p=1.0,
        top_k=0,
        beta=BETA,
        learning_rate=1e-6,
        max_steps=WARMUP + TRL_REPEATS,
        gradient_checkpointing=False,
        report_to="none",
        save_strategy="no",
        logging_steps=1,
        disable_tqdm=True,
        seed=0,
    )
    trainer = trl.GRPOTrainer(
        model=model,
        reward_funcs=trl_reward_func(RewardConfig.preset("paper")),  # the adapter users import
        args=args,
        train_dataset=data,
        processing_class=processor,
        peft_config=lora,
    )
    timer = IterationTimer(trainer)
    trainer.add_callback(timer)
    trainer.train()
    if set(timer.lengths) != {NEW_TOKENS}:
        raise RuntimeError(f"TRL decoded completions of lengths {sorted(set(timer.lengths))}, not {NEW_TOKENS}")
    print(f"trl {torch_dtype}: first iteration {timer.runs[0]['total']:.1f} s", file=sys.stderr)
    return timer.runs[WARMUP:]


def median_split(runs: list[dict[str, float]]) -> dict[str, float]:
    return {part: statistics.median(run[part] for run in runs) for part in runs[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dtypes", default="float32,bfloat16", help="comma-separated: float32, bfloat16")
    parser.add_argument("--ours-only", action="store_true", help="time ours alone (no ratio): compile seconds")
    parser.add_argument("--unrolled", action="store_true", help="our layers unrolled (scan_layers=false)")
    args = parser.parse_args()
    dtypes = args.dtypes.split(",")
    cfg = bench_config()
    torch.manual_seed(0)
    reference = transformers.Qwen2_5_VLForConditionalGeneration(
        transformers.Qwen2_5_VLConfig(**to_hf_config(cfg))
    ).eval()
    figures: dict[str, Any] = {"bench": "grpo", "scan_layers": not args.unrolled}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "model"
        reference.save_pretrained(folder)
        del reference
        write_tokenizer(folder)
        tokenizer = transformers.AutoTokenizer.from_pretrained(folder, padding_side="left")
        processor = ImageProcessorOnly(
            image_processor=Qwen2VLImageProcessorPil(), tokenizer=tokenizer, chat_template=tokenizer.chat_template
        )
        work = make_workload(processor)
        flops = grpo_iteration_flops(
            cfg,
            prompts=PROMPTS,
            group=GROUP,
            prompt_tokens=work.prompt_tokens,
            image_patches=int(work.image_grid_thw[0].prod()),
            completion_tokens=NEW_TOKENS,
            lora_rank=LORA_RANK,
        )
        for dtype in dtypes:
            name, torch_dtype = DTYPES[dtype]
            runs = time_ours(folder, dtype, work, tokenizer, scan_layers=not args.unrolled)
            ours = median_split(runs[WARMUP:])
            # the first iteration's extra seconds: tracing and compiling each part's programs
            figures[f"compile_s_{name}"] = {k: round(runs[0][k] - ours[k], 2) for k in ("rollout", "update")}
            if args.ours_only:
                figures[f"ours_s_{name}"] = round(ours["total"], 2)
                figures[f"ours_split_{name}"] = {k: round(v, 3) for k, v in ours.items() if k != "total"}
                print(f"{name}: ours {ours['total']:.1f} s, compile {figures[f'compile_s_{name}']}", file=sys.stderr)
                continue
            ref = median_split(time_trl(folder, torch_dtype, work, processor, str(Path(tmp) / f"trl-{name}")))
            peak = measure_matmul_peak(dtype)
            print(
                f"{name}: ours {ours['total']:.1f} s (rollout {ours['rollout']:.1f}, rewards {ours['rewards']:.2f},"
                f" update {ours['update']:.1f}), TRL {ref['total']:.1f} s (rollout {ref['rollout']:.1f},"
                f" rewards {ref['rewards']:.2f}, update {ref['update']:.1f}), ratio {ref['total'] / ours['total']:.2f},"
                f" {flops['total'] / ours['total'] / 1e9:.0f} GFLOP/s of a {peak / 1e9:.0f} GFLOP/s matmul peak",
                file=sys.stderr,
            )
            figures.update(
                {
                    f"ours_s_{name}": round(ours["total"], 2),
                    f"trl_s_{name}": round(ref["total"], 2),
                    f"ratio_vs_trl_{name}": round(ref["total"] / ours["total"], 2),
                    f"ours_split_{name}": {k: round(v, 3) for k, v in ours.items() if k != "total"},
                    f"trl_split_{name}": {k: round(v, 3) for k, v in ref.items() if k != "total"},
                    f"ours_tok_s_{name}": round(PROMPTS * GROUP * NEW_TOKENS / ours["total"], 1),
                    f"matmul_peak_gflop_s_{name}": round(peak / 1e9, 1),
                    f"mfu_{name}": round(flops["total"] / ours["total"] / peak, 4),
                }
            )
    figures.update(
        ours_flops=flops["total"],
        ours_flops_rollout=flops["rollout"],
        ours_flops_update=flops["update"],
        prompt_tokens=work.prompt_tokens,
        rows=PROMPTS * GROUP,
        new_tokens=NEW_TOKENS,
        repeats=REPEATS,
        trl_repeats=TRL_REPEATS,
        micro_batches=MICRO_BATCHES,
        peak_rss_gb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 1),
        cpu=cpu_model(),
        torch_threads=torch.get_num_threads(),
        jax=jax.__version__,
        torch=torch.__version__,
        transformers=transformers.__version__,
        trl=trl.__version__,
        peft=peft.__version__,
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
