"""The shipped checkpoints on scenes of a seed no training used: they must beat the floors.

Each check is skipped, and says so, while the package lacks a checkpoint it needs
(``scripts/train_shipped.sh`` makes them).
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from affgrasp_jax import config as C
from affgrasp_jax import shipped
from affgrasp_jax.cli import main
from affgrasp_jax.data.config import BoxPointConfig, SynthConfig
from affgrasp_jax.data.ragnet import open_subset
from affgrasp_jax.data.scoring import score_subset
from affgrasp_jax.data.synthetic import generate
from affgrasp_jax.demo.config import SHIPPED_STAGES
from affgrasp_jax.demo.summary import MODEL_ROWS, mean_giou, parse_rate
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.eval.evaluate import EvalConfig, run_eval
from affgrasp_jax.eval.quickstart import box_baseline

SUBSET = "synth_val_seen"
UNSEEN_SEED = 4  # the shipped models trained on seeds 0, 2 and 3; the demo scores seed 1


def needs(*names: str) -> pytest.MarkDecorator:
    """Skips a test while the package lacks any of the shipped checkpoints ``names``."""
    missing = []
    for name in names:
        try:
            shipped.shipped_folder(name)
        except CheckpointError:
            missing.append(name)
    return pytest.mark.skipif(bool(missing), reason=f"the package holds no shipped {', '.join(missing)} yet")


def _scenes(root, synth: SynthConfig):
    generate(
        dataclasses.replace(
            synth,
            seed=UNSEEN_SEED,
            width=112,
            height=112,
            train=64,
            reasoning_train=0,
            val_seen=64,
            val_novel=0,
            reasoning_easy=0,
            reasoning_hard=0,
        ),
        root,
    )
    return root


@pytest.fixture(scope="module")
def unseen_root(tmp_path_factory):
    """Full demo-size scenes (1-4 objects, any yaw) of the unused seed."""
    return _scenes(tmp_path_factory.mktemp("unseen"), SynthConfig())


@needs("qwen-stage1")
def test_the_stage_1_model_localises_one_upright_object_better_than_the_mean_box(tmp_path_factory, tmp_path):
    """Stage 1 of the curriculum on its own task: its boxes, filled as the masks, beat the mean box's."""
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration
    from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer
    from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
    from affgrasp_jax.parallel.mesh import MeshConfig, local_mesh
    from affgrasp_jax.segmentation import BoxFillPredictor, Segmenter

    root = _scenes(tmp_path_factory.mktemp("one_object"), C.preset(SynthConfig, "demo-stage1"))
    folder = shipped.shipped_folder("qwen-stage1")
    segment = shipped.SHIPPED_SEGMENT
    responder = QwenResponder(
        Qwen2_5_VLForConditionalGeneration.from_pretrained(folder),
        load_tokenizer(folder),
        segment,
        local_mesh(MeshConfig()),
    )
    cfg = EvalConfig(data_root=str(root), subsets=(SUBSET,), segment=segment, batch_size=16, progress=False)
    model = run_eval(cfg, tmp_path / "model", segmenter=Segmenter(responder, BoxFillPredictor(), segment))
    model = model["subsets"][SUBSET]
    floor = run_eval(dataclasses.replace(cfg, mode="mean_box"), tmp_path / "mean_box")["subsets"][SUBSET]
    assert model["parse_failures"] <= 0.05 * model["count"]
    assert model["giou"] > 2 * floor["giou"], (model, floor)


@needs("qwen-grpo", "sam2")
def test_the_shipped_models_beat_both_floors_and_answer_in_the_format(unseen_root, tmp_path):
    base = shipped.with_shipped_models(EvalConfig(data_root=str(unseen_root), subsets=(SUBSET,), batch_size=16))
    model = run_eval(base, tmp_path / "model")["subsets"][SUBSET]
    assert model["parse_failures"] <= 0.05 * model["count"]
    for mode in ("mean_box", "object_box"):
        floor = run_eval(dataclasses.replace(base, mode=mode), tmp_path / mode)["subsets"][SUBSET]
        assert model["giou"] > floor["giou"], (mode, model, floor)


@needs("sam2")
def test_the_shipped_sam2_beats_filling_the_prompt_box(unseen_root):
    from affgrasp_jax.models.sam2 import Sam2Model
    from affgrasp_jax.models.sam2.predictor import Sam2Predictor
    from affgrasp_jax.train.sam import SamTrainConfig, evaluate

    subset = open_subset(unseen_root, SUBSET)
    predictor = Sam2Predictor(Sam2Model.from_pretrained(shipped.shipped_folder("sam2")))
    sam = evaluate(predictor, subset, SamTrainConfig(eval_batch_size=16))
    filled = score_subset(
        open_subset(unseen_root, SUBSET), box_baseline(BoxPointConfig()), convention="ragnet", subset_name=SUBSET
    ).summary()[SUBSET]
    assert sam["gIoU"] > filled["gIoU"], (sam, filled)


@needs(*SHIPPED_STAGES.values())
def test_the_quick_demo_runs_end_to_end_on_the_shipped_models(tmp_path, capsys):
    """``affgrasp demo --quick`` as a new user runs it, on fewer samples and GRPO steps: the shipped
    stages fill the rows, every model row beats the mean box, the RL stage's rows answer in the
    format and beat the object box, GRPO beats its CoT-SFT start, GRPO steps run and the summary is
    printed. (On these 64 scenes the rows before the RL stage are within 0.02 of the object box.)"""
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "eval_limit=16", "grasp_scenes=2", "grpo_check_steps=2"]) == 0
    report = json.loads((out / "report.json").read_text())
    for stage, name in SHIPPED_STAGES.items():
        assert report["models"][stage] == str(shipped.shipped_folder(name))
    check = report["models"]["runs"]["grpo_check"]
    assert check["step"] == 2 and not check["stopped"]
    ablation = report["ablation"]
    for row in MODEL_ROWS:
        assert mean_giou(ablation[row]) > mean_giou(ablation["mean box (floor)"]), (row, ablation[row])
    for row in MODEL_ROWS[3:]:  # the control, GRPO, GRPO + SAM 2 training
        assert parse_rate(ablation[row]) >= 0.9, (row, ablation[row])  # every subset, the reasoning ones too
        assert mean_giou(ablation[row]) > mean_giou(ablation["object box (floor)"]), (row, ablation[row])
    assert mean_giou(ablation["CoT-SFT + GRPO"]) > mean_giou(ablation["CoT-SFT"])
    assert set(report["intervals"]["rows"]) == set(ablation)
    assert report["grasp"]["scenes"] == 2
    printed = capsys.readouterr().out
    assert "[5/5] summary" in printed and f"| {MODEL_ROWS[-1]} |" in printed
