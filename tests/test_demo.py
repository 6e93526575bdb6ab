"""``affgrasp demo`` end to end on tiny named checkpoints: data, models, the ablation, grasps, the summary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from affgrasp_jax import config as C
from affgrasp_jax import shipped
from affgrasp_jax.cli import main
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.demo import DemoConfig, run_demo
from affgrasp_jax.demo.summary import ABLATION, MODEL_ROWS, stage_notes
from affgrasp_jax.shipped import SHIPPED_SEGMENT
from affgrasp_jax.train.grpo import GrpoTrainConfig
from affgrasp_jax.train.sft import SftTrainConfig
from tests.helpers.tiny_segmenter import write_tiny_sam

SUBSETS = ("synth_val_seen", "synth_val_novel", "synth_easy", "synth_hard")


def write_synthetic_qwen(folder: Path, text_layers: int, seed: int) -> str:
    """A random ``tiny``-preset Qwen2.5-VL with ``text_layers`` decoder layers and the synthetic tokenizer."""
    from flax import nnx

    from affgrasp_jax.data.synthetic.tokenizer import write_tokenizer
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    tiny = C.preset(Qwen2_5_VLConfig, "tiny")
    config = dataclasses.replace(tiny, text=dataclasses.replace(tiny.text, num_hidden_layers=text_layers))
    Qwen2_5_VLForConditionalGeneration(config, rngs=nnx.Rngs(seed)).save_pretrained(folder)
    write_tokenizer(folder)
    return str(folder)


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory) -> tuple[DemoConfig, Path, dict]:
    root = tmp_path_factory.mktemp("demo")
    # the "GRPO model" has another architecture than the "SFT model" (and the base made from it):
    # the ablation compiles one model per architecture
    sft, grpo = write_synthetic_qwen(root / "sft", 2, seed=1), write_synthetic_qwen(root / "grpo", 1, seed=2)
    sam = str(write_tiny_sam(root / "sam"))
    cfg = dataclasses.replace(
        C.preset(DemoConfig, "quick"),
        sft_model=sft,
        grpo_model=grpo,
        sam_base=sam,
        sam=sam,
        synth=SynthConfig(
            seed=1,
            width=112,
            height=112,
            train=8,
            reasoning_train=0,
            val_seen=4,
            val_novel=2,
            reasoning_easy=2,
            reasoning_hard=2,
        ),
        grpo=dataclasses.replace(C.preset(GrpoTrainConfig, "tiny"), segment=SHIPPED_SEGMENT),
        segment=dataclasses.replace(SHIPPED_SEGMENT, max_new_tokens=8, batch_size=4),
        grpo_check_steps=1,
        eval_limit=2,
        grasp_scenes=1,
        grasp_subsets=("synth_val_seen", "synth_hard"),
    )
    lines: list[str] = []
    report = run_demo(cfg, root / "out", log=lines.append)
    return cfg, root / "out", report | {"lines": lines}


def test_every_stage_reports_and_the_folder_holds_its_outputs(tiny_demo):
    cfg, out, report = tiny_demo
    assert [line[:5] for line in report["lines"] if line.startswith("[")] == [f"[{i}/5]" for i in range(1, 6)]
    assert set(report["seconds"]) == {"data", "models", "ablation", "grasp", "summary"}
    assert report["models"]["sft"] == cfg.sft_model and report["models"]["sam"] == cfg.sam
    base = json.loads((out / "models" / "base" / "config.json").read_text())
    assert base == json.loads((Path(cfg.sft_model) / "config.json").read_text())  # the SFT model's architecture
    check = report["models"]["runs"]["grpo_check"]
    assert check["step"] == 1 and not check["stopped"]
    assert (out / "grpo_check" / "metrics.jsonl").is_file()
    assert json.loads((out / "report.json").read_text())["ablation"] == report["ablation"]
    assert C.from_dict(DemoConfig, C.to_dict(cfg)) == cfg


def test_the_ablation_scores_every_row_on_every_subset(tiny_demo):
    _, out, report = tiny_demo
    assert list(report["ablation"]) == [name for name, *_ in ABLATION]
    for name, rows in report["ablation"].items():
        assert list(rows) == list(SUBSETS)
        for subset, row in rows.items():
            assert row["count"] == 2, (name, subset)
            assert row["giou"] is not None and 0.0 <= row["giou"] <= 1.0
    # random tiny models in 8 tokens never finish an answer: every model row fails to parse
    for name in MODEL_ROWS:
        assert all(row["parse_failures"] == row["count"] for row in report["ablation"][name].values())
        assert report["ablation"][name]["synth_val_seen"]["giou"] == 0.0
    # the floors answer every sample with a box
    assert report["ablation"]["object box (floor)"]["synth_val_seen"]["giou"] > 0.0


def test_grasps_compare_both_orders_on_the_predicted_and_the_true_masks(tiny_demo):
    _, out, report = tiny_demo
    grasp = report["grasp"]
    assert grasp["scenes"] == 2 and set(grasp["orders"]) == set(grasp["true_masks"]) == {"paper", "affordancenet"}
    assert grasp["judge"] == "physics" and "dropped" in grasp["true_masks"]["paper"]["outcomes"]
    for orders in (grasp["orders"], grasp["true_masks"]):
        for row in orders.values():
            assert sum(row["outcomes"].values()) == 2 and row["successes"] == row["outcomes"]["success"]
    # one scene of each grasped subset, its figures apart too
    assert [row["subset"] for row in grasp["per_scene"]] == ["synth_val_seen", "synth_hard"]
    for name, part in grasp["subsets"].items():
        assert part["scenes"] == 1 and sum(part["true_masks"]["paper"]["outcomes"].values()) == 1, name
    # the models' masks are empty (nothing parsed): no order finds a grasp on them
    assert all(row["outcomes"]["no_grasp"] == 2 for row in grasp["orders"].values())
    assert len(grasp["views"]) == 1 and all(Path(p).stat().st_size > 0 for p in grasp["views"])
    # the paper order's grasp on the true mask, executed: one strip of the phases per scene drawn
    assert len(grasp["executions"]) == 1 and all(Path(p).stat().st_size > 0 for p in grasp["executions"])


def test_the_summary_is_the_table_the_report_holds(tiny_demo):
    _, out, report = tiny_demo
    text = (out / "summary.md").read_text()
    for name in report["ablation"]:
        assert f"| {name} |" in text
    for masks in ("predicted", "true"):
        assert f"| {masks} | paper |" in text and f"| {masks} | affordancenet |" in text
    assert "no gain" in text  # random models: no stage helps, and the summary says so


def test_stage_notes_say_why_a_stage_did_not_help():
    def row(giou, failures):
        return {"s": {"count": 10, "giou": giou, "ciou": giou, "parse_failures": failures}}

    ablation = {name: row(0.2, 0) for name, *_ in ABLATION}
    ablation |= {
        MODEL_ROWS[0]: row(0.0, 10),
        MODEL_ROWS[1]: row(0.3, 2),
        MODEL_ROWS[2]: row(0.25, 5),
        MODEL_ROWS[3]: row(0.25, 5),
    }
    notes = stage_notes(ablation)
    assert notes[0].startswith(f"- {MODEL_ROWS[1]}: mean gIoU 0.000 -> 0.300") and "no gain" not in notes[0]
    assert "fewer answers parse" in notes[1]
    assert "parse as often" in notes[2]
    assert notes[-1] == "- The last row is above the better floor (0.250 against 0.200)."


def test_a_retrained_sft_is_the_curriculum_s_last_stage_on_the_demo_scenes(tmp_path):
    """``retrain`` sft starts from ``sft_start`` (the shipped stage-2 model when empty) and trains on
    the demo's own scenes and reasoning questions; the ablation's SFT row is that run's export."""
    start = write_synthetic_qwen(tmp_path / "stage2", 1, seed=3)
    sam = str(write_tiny_sam(tmp_path / "sam"))
    cfg = dataclasses.replace(
        C.preset(DemoConfig, "quick"),
        retrain=("sft",),
        sft_start=start,
        grpo_model=start,
        sam_base=sam,
        sam=sam,
        synth=SynthConfig(
            seed=1,
            width=112,
            height=112,
            train=8,
            reasoning_train=2,
            val_seen=2,
            val_novel=1,
            reasoning_easy=1,
            reasoning_hard=1,
        ),
        sft=dataclasses.replace(
            C.preset(SftTrainConfig, "tiny"),
            steps=3,
            segment=SHIPPED_SEGMENT,
            train_subset=C.preset(SftTrainConfig, "demo-stage3").train_subset,
        ),
        segment=dataclasses.replace(SHIPPED_SEGMENT, max_new_tokens=4, batch_size=2),
        grpo_check_steps=0,
        eval_limit=1,
        grasp_scenes=0,
        subsets=("synth_val_seen",),
    )
    lines: list[str] = []
    report = run_demo(cfg, tmp_path / "out", log=lines.append)
    run, sft = report["models"]["runs"]["sft"], report["models"]["sft"]
    assert run["step"] == 3 and run["train_samples"] == cfg.synth.train + cfg.synth.reasoning_train  # the demo's
    assert sft == str(tmp_path / "out" / "sft" / "model")
    # the start's one-layer architecture, not the SFT preset's random model
    assert json.loads((Path(sft) / "config.json").read_text()) == json.loads((Path(start) / "config.json").read_text())
    assert any(line.strip().startswith(f"SFT from {start}") for line in lines)


def test_a_stage_with_no_folder_is_named_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shipped, "CHECKPOINTS", tmp_path / "none")
    assert main(["demo", "--quick", "--out", str(tmp_path / "out"), "sft_model=/my/sft"]) == 2
    assert "the shipped checkpoint qwen-grpo is missing" in capsys.readouterr().err
    assert not (tmp_path / "out" / "data").exists()


def test_cli_flags_and_bad_configs_are_one_line(tmp_path, capsys):
    assert main(["demo", "--quick", "--preset", "long", "--out", str(tmp_path)]) == 2
    assert "--quick is the quick preset" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "retrain=[sft,rl]"]) == 2
    assert "retrain[1]: 'rl' is not one of 'sft', 'grpo', 'sam'" in capsys.readouterr().err
