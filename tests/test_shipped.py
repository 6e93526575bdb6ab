"""The shipped checkpoints' folders and the configs that fall back on them."""

from __future__ import annotations

import dataclasses

import pytest

from affgrasp_jax import shipped
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.eval.evaluate import EvalConfig
from affgrasp_jax.grasping import GraspRunConfig
from affgrasp_jax.predict import PredictConfig
from affgrasp_jax.prompting import SegmentConfig


@pytest.fixture
def checkpoints(tmp_path, monkeypatch):
    """A package checkpoints folder holding every shipped name (config.json only)."""
    for name in shipped.SHIPPED:
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text("{}")
    monkeypatch.setattr(shipped, "CHECKPOINTS", tmp_path)
    return tmp_path


def test_a_missing_or_unknown_shipped_checkpoint_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "CHECKPOINTS", tmp_path)
    with pytest.raises(CheckpointError, match="the shipped checkpoint qwen-grpo is missing"):
        shipped.shipped_folder("qwen-grpo")
    with pytest.raises(
        CheckpointError, match="no shipped checkpoint 'qwen'; shipped: qwen-stage1, qwen-stage2, qwen-sft, qwen-cot-sft"
    ):
        shipped.shipped_folder("qwen")


@pytest.mark.parametrize("cls", [EvalConfig, PredictConfig, GraspRunConfig])
def test_empty_folders_fall_back_on_the_shipped_models_and_their_segment_settings(cls, checkpoints):
    cfg = shipped.with_shipped_models(cls())
    assert (cfg.model, cfg.sam) == (str(checkpoints / "qwen-grpo"), str(checkpoints / "sam2"))
    assert cfg.segment == shipped.SHIPPED_SEGMENT
    # named folders and changed segment settings are kept
    mine = dataclasses.replace(cls(), model="/my/qwen", segment=SegmentConfig(max_new_tokens=7))
    assert shipped.with_shipped_models(mine) == dataclasses.replace(mine, sam=str(checkpoints / "sam2"))
    other = dataclasses.replace(cls(), segment=SegmentConfig(input_size=224))
    assert shipped.with_shipped_models(other).segment == SegmentConfig(input_size=224)
    both = dataclasses.replace(cls(), model="/q", sam="/s")
    assert shipped.with_shipped_models(both) == both
