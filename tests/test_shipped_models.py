"""The shipped checkpoints on scenes of a seed no training used: they must beat the floors.

Skipped, and said so, while the package holds no shipped checkpoints (``scripts/train_shipped.sh``
makes them).
"""

from __future__ import annotations

import dataclasses

import pytest

from affgrasp_jax import shipped
from affgrasp_jax.config import PromptConfig, SynthConfig
from affgrasp_jax.data.ragnet import open_subset
from affgrasp_jax.data.synthetic import generate
from affgrasp_jax.eval.evaluate import EvalConfig, run_eval
from affgrasp_jax.eval.quickstart import box_baseline
from affgrasp_jax.eval.runner import score_subset
from affgrasp_jax.errors import CheckpointError

SUBSET = "synth_val_seen"


def _all_shipped() -> bool:
    try:
        for name in shipped.SHIPPED:
            shipped.shipped_folder(name)
    except CheckpointError:
        return False
    return True


pytestmark = pytest.mark.skipif(not _all_shipped(), reason="the package holds no shipped checkpoints yet")


@pytest.fixture(scope="module")
def unseen_root(tmp_path_factory):
    """Demo-size scenes of seed 2 (the shipped models trained on seed 0; the demo scores seed 1)."""
    root = tmp_path_factory.mktemp("unseen")
    generate(dataclasses.replace(SynthConfig(), seed=2, width=112, height=112, train=64, reasoning_train=0,
                                 val_seen=64, val_novel=0, reasoning_easy=0, reasoning_hard=0), root)
    return root


def test_the_shipped_models_beat_both_floors_and_answer_in_the_format(unseen_root, tmp_path):
    base = shipped.with_shipped_models(EvalConfig(data_root=str(unseen_root), subsets=(SUBSET,),
                                                  batch_size=16))
    model = run_eval(base, tmp_path / "model")["subsets"][SUBSET]
    assert model["parse_failures"] <= 0.05 * model["count"]
    for mode in ("mean_box", "object_box"):
        floor = run_eval(dataclasses.replace(base, mode=mode), tmp_path / mode)["subsets"][SUBSET]
        assert model["giou"] > floor["giou"], (mode, model, floor)


def test_the_shipped_sam2_beats_filling_the_prompt_box(unseen_root):
    from affgrasp_jax.models.sam2 import Sam2Model
    from affgrasp_jax.models.sam2.predictor import Sam2Predictor
    from affgrasp_jax.train.sam import SamTrainConfig, evaluate

    subset = open_subset(unseen_root, SUBSET)
    predictor = Sam2Predictor(Sam2Model.from_pretrained(shipped.shipped_folder("sam2")))
    sam = evaluate(predictor, subset, SamTrainConfig(eval_batch_size=16))
    filled = score_subset(open_subset(unseen_root, SUBSET), box_baseline(PromptConfig()), convention="ragnet",
                          subset_name=SUBSET).summary()[SUBSET]
    assert sam["gIoU"] > filled["gIoU"], (sam, filled)
