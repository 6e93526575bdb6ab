"""``DemoConfig``: what ``affgrasp demo`` generates, which models it trains afresh, and how it scores them."""

from __future__ import annotations

import dataclasses
from typing import Literal

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.grasp.compare import Judge
from affgrasp_jax.grasp.config import GraspConfig
from affgrasp_jax.parallel.mesh import MeshConfig
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.shipped import SHIPPED_SEGMENT
from affgrasp_jax.train.grpo import GrpoTrainConfig
from affgrasp_jax.train.sam import SamTrainConfig
from affgrasp_jax.train.sft import SftTrainConfig

Stage = Literal["sft", "grpo", "sam"]
STAGES: tuple[Stage, ...] = ("sft", "grpo", "sam")


# the evaluated subsets whose scenes can be grasped, and the synthetic split each one's scenes come from
GRASP_SPLITS = {
    "synth_val_seen": "val_seen",
    "synth_val_novel": "val_novel",
    "synth_easy": "reasoning_easy",
    "synth_hard": "reasoning_hard",
}


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """``affgrasp demo``: synthetic data -> models -> the ablation in miniature -> grasps.

    ``synth`` is the demo's own synthetic dataset (its ``seed`` is one the shipped models never
    trained on). ``sft_model``, ``grpo_model``, ``sam_base`` and ``sam`` are the checkpoint folders
    of the ablation's stages; empty means the shipped ones (``affgrasp_jax.shipped``).
    ``retrain`` names the stages trained afresh in the run on the demo's own training scenes, each
    from the stage before it: ``sft`` (``sft``'s config) from ``sft_start``, the last stage of the
    SFT curriculum, the scenes' instructions and reasoning questions pooled (empty: the shipped
    ``qwen-stage2``; from random weights a model this small needs hours before its boxes use the
    image, ``docs/results/demo.md``), ``grpo`` from the SFT model, ``sam`` (on the part masks) from the
    SAM 2 base; a stage not retrained still runs ``grpo_check_steps`` GRPO steps from the SFT
    model, to show the trainer at work (0: none). The models answer as ``segment`` says.
    ``eval_limit`` > 0 scores only the first samples of each subset. The first ``grasp_scenes``
    scenes of each of ``grasp_subsets`` (evaluated ones: their masks are the last row's) are
    grasped in both candidate orders with ``grasp``'s geometry and judged by
    ``grasp_judge`` (``physics``: executed in MuJoCo; ``geometric``: the jaws' volumes).
    """

    synth: SynthConfig = dataclasses.field(default_factory=lambda: C.preset(SynthConfig, "demo"))
    sft_model: str = ""
    sft_start: str = ""
    grpo_model: str = ""
    sam_base: str = ""
    sam: str = ""
    retrain: tuple[Stage, ...] = ()
    sft: SftTrainConfig = dataclasses.field(default_factory=lambda: C.preset(SftTrainConfig, "demo-stage3"))
    grpo: GrpoTrainConfig = dataclasses.field(default_factory=lambda: C.preset(GrpoTrainConfig, "demo"))
    sam_train: SamTrainConfig = dataclasses.field(
        default_factory=lambda: dataclasses.replace(C.preset(SamTrainConfig, "demo-parts"), steps=300, eval_every=0)
    )  # a tenth of the shipped run
    grpo_check_steps: int = C.number(4, ge=0)
    segment: SegmentConfig = SHIPPED_SEGMENT
    eval_limit: int = C.number(0, ge=0)
    subsets: tuple[str, ...] = ("synth_val_seen", "synth_val_novel", "synth_easy", "synth_hard")
    grasp_scenes: int = C.number(16, ge=0)
    grasp_subsets: tuple[str, ...] = ("synth_val_seen",)
    grasp: GraspConfig = dataclasses.field(default_factory=GraspConfig)
    grasp_judge: Judge = "physics"
    seed: int = 0
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)

    def __post_init__(self) -> None:
        unknown = [s for s in self.grasp_subsets if s not in GRASP_SPLITS or s not in self.subsets]
        if not self.grasp_subsets or unknown:
            raise C.ConfigError(
                f"grasp_subsets {list(self.grasp_subsets)}: name evaluated subsets (subsets) among "
                f"{', '.join(GRASP_SPLITS)}"
            )


C.register_preset(DemoConfig, "quick")(DemoConfig)
C.register_preset(DemoConfig, "default")(lambda: DemoConfig(retrain=("grpo", "sam")))
# SFT on the demo's scenes needs more of them than the evaluation does: 4 096 and 512 reasoning
# questions (about a minute to write)
C.register_preset(DemoConfig, "long")(
    lambda: DemoConfig(
        synth=dataclasses.replace(C.preset(SynthConfig, "demo"), train=4096, reasoning_train=512), retrain=STAGES
    )
)
