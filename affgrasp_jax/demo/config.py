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

Stage = Literal["sft", "cot_sft", "control", "grpo", "sam"]
STAGES: tuple[Stage, ...] = ("sft", "cot_sft", "control", "grpo", "sam")
# Each stage's shipped checkpoint, and the stage it trains from (``base``: the shipped stand-in for a
# pretrained Qwen2.5-VL, ``sam_base``: for a pretrained SAM 2).
SHIPPED_STAGES = {
    "base": "qwen-stage2",
    "sft": "qwen-sft",
    "cot_sft": "qwen-cot-sft",
    "control": "qwen-cot-sft-sft",
    "grpo": "qwen-grpo",
    "sam_base": "sam2-base",
    "sam": "sam2",
}
STARTS = {"sft": "base", "cot_sft": "base", "control": "cot_sft", "grpo": "cot_sft", "sam": "sam_base"}


@dataclasses.dataclass(frozen=True)
class StageFolders:
    """A checkpoint folder per stage of the ablation; empty: the shipped one (``SHIPPED_STAGES``)."""

    base: str = ""
    sft: str = ""
    cot_sft: str = ""
    control: str = ""
    grpo: str = ""
    sam_base: str = ""
    sam: str = ""


# the evaluated subsets whose scenes can be grasped, and the synthetic split each one's scenes come from
GRASP_SPLITS = {
    "synth_val_seen": "val_seen",
    "synth_val_novel": "val_novel",
    "synth_easy": "reasoning_easy",
    "synth_hard": "reasoning_hard",
}


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """``affgrasp demo``: synthetic data -> models -> the paper's ablation in miniature -> grasps.

    ``synth`` is the demo's own synthetic dataset (its ``seed`` is one the shipped models never
    trained on): its evaluation subsets score every row, its training scenes are the RL set of the
    stages retrained in the run. ``models`` names each stage's checkpoint folder; one left empty is
    the shipped one (``affgrasp_jax.shipped``). ``retrain`` names the stages trained
    afresh, each from its start (``STARTS``): ``sft`` (``sft``'s config, answers only) and
    ``cot_sft`` (``cot_sft``'s) on the cold-start set ``cold`` (written in the run), ``control``
    (``control``'s) and ``grpo`` (``grpo``'s) on the demo's training scenes, ``sam`` (on the part
    masks). The SFT stages' targets are brief template CoT (``affgrasp data cot
    template_style=brief``). A run that does not retrain GRPO still runs ``grpo_check_steps`` of it
    from the CoT-SFT model, to show the trainer at work (0: none). The models answer as ``segment``
    says. ``eval_limit`` > 0 scores only the first samples of each subset; ``intervals`` is the
    level of the bootstrap intervals over scenes (``eval.bootstrap``). The first ``grasp_scenes``
    scenes of each of ``grasp_subsets`` (evaluated ones: their masks are the last row's) are
    grasped in both candidate orders with ``grasp``'s geometry and judged by ``grasp_judge``
    (``physics``: executed in MuJoCo; ``geometric``: the jaws' volumes).
    """

    synth: SynthConfig = dataclasses.field(default_factory=lambda: C.preset(SynthConfig, "demo"))
    cold: SynthConfig = dataclasses.field(default_factory=lambda: C.preset(SynthConfig, "ablation-cold"))
    models: StageFolders = dataclasses.field(default_factory=StageFolders)
    retrain: tuple[Stage, ...] = ()
    sft: SftTrainConfig = dataclasses.field(
        default_factory=lambda: dataclasses.replace(C.preset(SftTrainConfig, "demo-cot"), answers_only=True)
    )
    cot_sft: SftTrainConfig = dataclasses.field(default_factory=lambda: C.preset(SftTrainConfig, "demo-cot"))
    control: SftTrainConfig = dataclasses.field(default_factory=lambda: C.preset(SftTrainConfig, "demo-control"))
    grpo: GrpoTrainConfig = dataclasses.field(default_factory=lambda: C.preset(GrpoTrainConfig, "demo"))
    sam_train: SamTrainConfig = dataclasses.field(
        default_factory=lambda: dataclasses.replace(C.preset(SamTrainConfig, "demo-parts"), steps=300, eval_every=0)
    )  # a tenth of the shipped run
    grpo_check_steps: int = C.number(4, ge=0)
    segment: SegmentConfig = SHIPPED_SEGMENT
    eval_limit: int = C.number(0, ge=0)
    subsets: tuple[str, ...] = ("synth_val_seen", "synth_val_novel", "synth_easy", "synth_hard")
    intervals: float = C.number(0.95, gt=0.0, lt=1.0)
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
# The RL stage's rows made afresh from the shipped CoT cold start, on the demo's training scenes.
C.register_preset(DemoConfig, "default")(lambda: DemoConfig(retrain=("control", "grpo", "sam")))
# Every stage from the shipped base: the cold start too, and an RL set of 4 096 instructions and
# 1 024 reasoning questions (about a minute to write).
C.register_preset(DemoConfig, "long")(
    lambda: DemoConfig(
        synth=dataclasses.replace(C.preset(SynthConfig, "demo"), train=4096, reasoning_train=1024), retrain=STAGES
    )
)
