"""``affgrasp demo`` end to end on tiny named checkpoints: data, models, the ablation, grasps, the summary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from affgrasp_jax import config as C
from affgrasp_jax import shipped
from affgrasp_jax.cli import main
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.demo import DemoConfig, run_demo
from affgrasp_jax.demo.config import SHIPPED_STAGES, StageFolders
from affgrasp_jax.demo.summary import ABLATION, COMPARISONS, MODEL_ROWS, ablation_table, stage_notes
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
        models=StageFolders(base=sft, sft=sft, cot_sft=sft, control=sft, grpo=grpo, sam_base=sam, sam=sam),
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
    assert {stage: report["models"][stage] for stage in SHIPPED_STAGES} == dataclasses.asdict(cfg.models)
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
    assert "reasoning mean gIoU [95%]" in text and "bootstrap intervals over scenes" in text
    for masks in ("predicted", "true"):
        assert f"| {masks} | paper |" in text and f"| {masks} | affordancenet |" in text
    assert "no gain" in text  # random models: no stage helps, and the summary says so


def test_every_row_and_every_comparison_has_its_bootstrap_interval(tiny_demo):
    _, _, report = tiny_demo
    intervals = report["intervals"]
    assert intervals["groups"] == {"all": list(SUBSETS), "reasoning": ["synth_easy", "synth_hard"]}
    assert list(intervals["rows"]) == [name for name, *_ in ABLATION]
    assert [(d["after"], d["before"]) for d in intervals["differences"]] == list(COMPARISONS)
    figures = [f for row in intervals["rows"].values() for f in row.values()]
    figures += [d[g] for d in intervals["differences"] for g in intervals["groups"]]
    assert all(low <= estimate <= high for estimate, low, high in figures)
    # nothing parses: every model row scores 0 on every scene, and so do their differences
    assert all(intervals["rows"][name]["all"] == [0.0, 0.0, 0.0] for name in MODEL_ROWS)
    floor = intervals["rows"]["object box (floor)"]["all"]
    assert floor[0] == pytest.approx(np.mean([report["ablation"]["object box (floor)"][s]["giou"] for s in SUBSETS]))


def test_the_table_and_the_notes_carry_the_intervals():
    def row(giou, failures):
        return {"s": {"count": 10, "giou": giou, "ciou": giou, "parse_failures": failures}}

    giou = {"Qwen2.5-VL + SAM 2": 0.0, "SFT": 0.3, "CoT-SFT": 0.25, "CoT-SFT + SFT": 0.4, "CoT-SFT + GRPO": 0.4}
    giou["CoT-SFT + GRPO + SAM 2 training"] = 0.45
    failures = {"Qwen2.5-VL + SAM 2": 10, "SFT": 2, "CoT-SFT": 5}
    ablation = {name: row(giou.get(name, 0.2), failures.get(name, 0)) for name, *_ in ABLATION}
    intervals = {
        "level": 0.9,
        "groups": {"all": ["s"], "reasoning": ["s"]},
        "rows": {name: {"all": [0.2, 0.1, 0.3], "reasoning": [0.25, 0.15, 0.35]} for name in ablation},
        "differences": [
            {"after": a, "before": b, "all": [0.087, 0.061, 0.116], "reasoning": [-0.01, -0.02, 0.005]}
            for a, b in COMPARISONS
        ],
    }
    table = ablation_table(ablation, ("s",), intervals)
    assert table[0] == "| row | s gIoU / cIoU | reasoning mean gIoU [90%] | mean gIoU [90%] | answers parsed |"
    assert table[2] == "| mean box (floor) | 0.200 / 0.200 | 0.250 [0.150, 0.350] | 0.200 [0.100, 0.300] | - |"
    assert all(line.count("|") == table[0].count("|") for line in table)
    notes = stage_notes(ablation, intervals)
    assert notes[0] == (
        "- SFT against Qwen2.5-VL + SAM 2: mean gIoU 0.000 -> 0.300 (+0.087 [+0.061, +0.116]), "
        "reasoning subsets -0.010 [-0.020, +0.005], answers parsed 0% -> 80%."
    )
    assert "fewer answers parse" in notes[1]  # CoT-SFT against SFT
    assert notes[4].startswith("- CoT-SFT + GRPO against CoT-SFT + SFT: mean gIoU 0.400 -> 0.400")
    assert "parse as often" in notes[4]
    assert notes[-1] == "- The last row is above the better floor (0.450 against 0.200)."
    assert stage_notes(ablation)[0].startswith("- SFT against Qwen2.5-VL + SAM 2: mean gIoU 0.000 -> 0.300, answers")


def test_retrained_stages_train_from_their_starts_on_their_sets(tmp_path):
    """``retrain`` cot_sft trains from the base on the cold-start set with its brief CoT; the
    control trains from that export on the demo's own scenes with theirs; the rows use the exports."""
    start = write_synthetic_qwen(tmp_path / "stage2", 1, seed=3)
    sam = str(write_tiny_sam(tmp_path / "sam"))
    tiny_sft = dataclasses.replace(
        C.preset(SftTrainConfig, "tiny"),
        steps=3,
        segment=SHIPPED_SEGMENT,
        train_subset=C.preset(SftTrainConfig, "demo-cot").train_subset,
        eval_subset="",  # the cold-start set holds no held-out subset
        eval_every=0,
    )
    cfg = dataclasses.replace(
        C.preset(DemoConfig, "quick"),
        retrain=("control", "cot_sft"),  # run in the stages' order, whatever the order named
        models=StageFolders(base=start, sft=start, grpo=start, sam_base=sam, sam=sam),
        synth=SynthConfig(
            seed=1,
            width=112,
            height=112,
            train=6,
            reasoning_train=2,
            val_seen=1,
            val_novel=0,
            reasoning_easy=0,
            reasoning_hard=0,
        ),
        cold=SynthConfig(
            seed=3,
            width=112,
            height=112,
            train=3,
            reasoning_train=1,
            val_seen=0,
            val_novel=0,
            reasoning_easy=0,
            reasoning_hard=0,
        ),
        cot_sft=tiny_sft,
        control=tiny_sft,
        segment=dataclasses.replace(SHIPPED_SEGMENT, max_new_tokens=4, batch_size=2),
        grpo_check_steps=0,
        eval_limit=1,
        grasp_scenes=0,
        subsets=("synth_val_seen",),
    )
    lines: list[str] = []
    report = run_demo(cfg, tmp_path / "out", log=lines.append)
    models, runs = report["models"], report["models"]["runs"]
    out = tmp_path / "out"
    assert models["cot_sft"] == str(out / "cot_sft" / "model") and models["control"] == str(out / "control" / "model")
    assert runs["cot_sft"]["train_samples"] == 4 and runs["control"]["train_samples"] == 8  # every sample has CoT
    cot = [json.loads(line) for line in (out / "cot" / "cold" / "cot.jsonl").read_text().splitlines()]
    assert len(cot) == 4 and {r["subset"] for r in cot} == {"synth_train", "synth_reasoning_train"}
    assert len((out / "cot" / "data" / "cot.jsonl").read_text().splitlines()) == 8
    # the start's one-layer architecture, not the SFT preset's random model
    exported = json.loads((Path(models["control"]) / "config.json").read_text())
    assert exported == json.loads((Path(start) / "config.json").read_text())
    assert [line.split(":")[0].strip() for line in lines if line.startswith("      ")] == [
        f"cot_sft from {start}",
        f"control from {models['cot_sft']}",
    ]


def test_a_stage_with_no_folder_is_named_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shipped, "CHECKPOINTS", tmp_path / "none")
    assert main(["demo", "--quick", "--out", str(tmp_path / "out"), "models.base=/my/base"]) == 2
    assert "the shipped checkpoint qwen-sft is missing" in capsys.readouterr().err
    assert not (tmp_path / "out" / "data").exists()


def test_cli_flags_and_bad_configs_are_one_line(tmp_path, capsys):
    assert main(["demo", "--quick", "--preset", "long", "--out", str(tmp_path)]) == 2
    assert "--quick is the quick preset" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "retrain=[sft,rl]"]) == 2
    assert "retrain[1]: 'rl' is not one of 'sft', 'cot_sft', 'control', 'grpo', 'sam'" in capsys.readouterr().err
