"""``run_demo``: the whole system on a laptop, instruction -> reasoning -> box and point -> mask -> grasp.

Five stages, each a call into the same library the commands use:

1. data: the demo's synthetic dataset (``DemoConfig.synth``, a seed the shipped models never saw);
2. models: the shipped checkpoints of the paper's ablation in miniature, or the stages of
   ``retrain`` trained afresh (``train_sft``, ``train_grpo``, ``train_sam``), plus a few GRPO steps
   from the CoT-SFT model when GRPO is not retrained;
3. the ablation: ``run_eval`` of every row (two floors, then the model after each training stage)
   on the synthetic evaluation subsets, one compiled model per architecture for all rows, and
   bootstrap intervals over scenes of each row's mean gIoU and of the differences the paper reads;
4. grasps: the last row's masks on scenes of ``grasp_subsets``, grasped in the paper's order
   (full-scene candidates, then the mask's 3D IoU) and in AffordanceNet's (the cloud cropped by the
   mask first), judged against the scenes' true geometry (``grasp_judge``: executed in MuJoCo);
5. the summary: ``summary.md``, ``report.json`` and PNG views of masks, boxes, points and grasps.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

from affgrasp_jax.data.ragnet import POOL_SEPARATOR
from affgrasp_jax.data.synthetic import generate
from affgrasp_jax.data.synthetic.writer import META
from affgrasp_jax.demo.config import SHIPPED_STAGES, STAGES, STARTS, DemoConfig, StageFolders
from affgrasp_jax.demo.grasps import grasp_rows
from affgrasp_jax.demo.summary import ABLATION, COMPARISONS, REASONING_SUBSETS, summary_markdown
from affgrasp_jax.durable import write_atomic, write_json
from affgrasp_jax.eval.bootstrap import difference_interval, mean_interval, scene_ious
from affgrasp_jax.eval.evaluate import EvalConfig, run_eval
from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
from affgrasp_jax.parallel.mesh import local_mesh
from affgrasp_jax.segmentation import Segmenter
from affgrasp_jax.shipped import or_shipped

REPORT, SUMMARY = "report.json", "summary.md"
Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class DemoModels(StageFolders):
    """The checkpoint folder of every stage of the ablation, and the reports of the runs that made any."""

    runs: dict[str, Any] = dataclasses.field(default_factory=dict)


def run_demo(cfg: DemoConfig, out: str | Path, log: Log = print) -> dict[str, Any]:
    """Runs the demo into ``out``; returns its report (also ``out/report.json``; ``out/summary.md``).

    ``log`` gets one line per stage. The report holds the dataset summary, the models and their
    training runs, ``ablation`` {row: {subset: count, giou, ciou, parse_failures}}, ``intervals``
    (``ablation_intervals``), ``grasp`` (the success of each candidate order, with the failure
    reasons) and the seconds of each stage.
    """
    out = Path(out)
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> float:
        nonlocal clock
        now = time.perf_counter()
        seconds[stage] = round(now - clock, 2)
        clock = now
        return seconds[stage]

    check_named_or_shipped(cfg)
    data = out / "data"
    synth = generate(cfg.synth, data)
    log(f"[1/5] data: {synth['total']} synthetic samples (seed {cfg.synth.seed}) under {data} ({lap('data'):.0f} s)")
    models = demo_models(cfg, out, data, log)
    log(f"[2/5] models: {', '.join(models.runs) or 'the shipped ones'} trained in this run ({lap('models'):.0f} s)")
    ablation = run_ablation(cfg, out, data, models)
    intervals = ablation_intervals(out / "eval", cfg.subsets, cfg.intervals)
    log(f"[3/5] ablation: {len(ablation)} rows on {', '.join(cfg.subsets)} ({lap('ablation'):.0f} s)")
    last = ABLATION[-1][0]
    grasp = grasp_rows(cfg, data, out / "eval" / _slug(last), out / "views") if cfg.grasp_scenes else {}
    log(f"[4/5] grasps: {grasp.get('scenes', 0)} scenes, both candidate orders ({lap('grasp'):.0f} s)")
    report = {
        "synthetic": synth,
        "models": dataclasses.asdict(models),
        "ablation": ablation,
        "intervals": intervals,
        "grasp": grasp,
        "seconds": seconds,
    }
    write_atomic(out / SUMMARY, summary_markdown(report, cfg))
    log(f"[5/5] summary: {out / SUMMARY} ({lap('summary'):.0f} s)")
    write_json(out / REPORT, report)  # with the summary's seconds too
    return report


# --------------------------------------------------------------------------------------------
# Models


def check_named_or_shipped(cfg: DemoConfig) -> None:
    """``CheckpointError`` before any work when a stage the run does not retrain has no folder:
    neither named nor shipped (a retrained stage's start is one of those, or retrained before it)."""
    for stage, name in SHIPPED_STAGES.items():
        if stage not in cfg.retrain:
            or_shipped(getattr(cfg.models, stage), name)


def demo_models(cfg: DemoConfig, out: Path, data: Path, log: Log = print) -> DemoModels:
    """The folders of every stage: retrained into ``out/<stage>`` where ``cfg.retrain`` says, each
    from its start (``STARTS``), else named or shipped."""
    folders = {
        stage: or_shipped(getattr(cfg.models, stage), name)
        for stage, name in SHIPPED_STAGES.items()
        if stage not in cfg.retrain
    }
    runs: dict[str, Any] = {}
    for stage in STAGES:  # each stage's start comes before it
        if stage in cfg.retrain:
            start = folders[STARTS[stage]]
            runs[stage] = _train_stage(cfg, stage, start, out, data)
            folders[stage] = str(out / stage / "model")
            log(f"      {stage} from {start}: {_held_out(runs[stage])}")
    if "grpo" not in cfg.retrain and cfg.grpo_check_steps:
        from affgrasp_jax.train.grpo import train_grpo

        check = dataclasses.replace(
            cfg.grpo,
            model=folders["cot_sft"],
            data_root=str(data),
            mesh=cfg.mesh,
            steps=cfg.grpo_check_steps,
            eval_subset="",
            export="none",
            checkpoint_every=cfg.grpo_check_steps,
            eval_every=0,
            sample_every=0,
            optim=dataclasses.replace(cfg.grpo.optim, warmup_steps=0),
        )
        runs["grpo_check"] = train_grpo(check, out / "grpo_check")
        log(
            f"      {cfg.grpo_check_steps} GRPO steps from the CoT-SFT model: "
            f"{runs['grpo_check']['mean_step_s']:.1f} s a step"
        )
    return DemoModels(**{stage: folders[stage] for stage in SHIPPED_STAGES}, runs=runs)


def _train_stage(cfg: DemoConfig, stage: str, start: str, out: Path, data: Path) -> dict[str, Any]:
    """Trains ``stage`` from the folder ``start`` into ``out/<stage>``; returns the trainer's report.

    The SFT stages' targets are brief template CoT (``brief_cot``): the cold start's of ``cfg.cold``
    (its scenes written into ``out/cold`` once), the control's of the demo's training scenes.
    """
    from affgrasp_jax.train.grpo import train_grpo
    from affgrasp_jax.train.sam import train_sam
    from affgrasp_jax.train.sft import train_sft

    if stage == "sam":
        return train_sam(
            dataclasses.replace(cfg.sam_train, model=start, data_root=str(data), mesh=cfg.mesh), out / stage
        )
    if stage == "grpo":
        return train_grpo(dataclasses.replace(cfg.grpo, model=start, data_root=str(data), mesh=cfg.mesh), out / stage)
    sft = getattr(cfg, stage)
    root = data
    if stage in ("sft", "cot_sft"):
        root = out / "cold"
        if not (root / META).is_file():
            generate(cfg.cold, root)
    cot = brief_cot(root, sft.train_subset, cfg.segment.input_size, out / "cot" / root.name)
    return train_sft(dataclasses.replace(sft, model=start, data_root=str(root), cot=cot, mesh=cfg.mesh), out / stage)


def brief_cot(root: Path, subsets: str, size: int, out: Path) -> str:
    """``affgrasp data cot template_style=brief`` of every sample of ``subsets`` (``+``-joined) under
    ``root``, the answers in a ``size`` px square; returns the path of the one JSONL of all
    (``out/cot.jsonl``, written once)."""
    from affgrasp_jax.data.config import DataConfig
    from affgrasp_jax.data.cot.config import CotConfig
    from affgrasp_jax.data.cot.pipeline import run_cot
    from affgrasp_jax.data.cot.records import RECORDS

    path = out / RECORDS
    if not path.is_file():
        parts = []
        for subset in subsets.split(POOL_SEPARATOR):
            cot = CotConfig(data=DataConfig(root=str(root), subset=subset, image_size=size), template_style="brief")
            run_cot(cot, out / subset)
            parts.append((out / subset / RECORDS).read_text())
        write_atomic(path, "".join(parts))
    return str(path)


def _held_out(report: dict[str, Any]) -> str:
    """A trainer report's held-out figures before -> after, as one phrase."""
    record = report.get("eval") or {}
    if "before" not in record or "after" not in record:
        return "no held-out evaluation"
    before, after = record["before"], record["after"]
    if "gIoU" in before:  # SAM 2's
        return f"held-out gIoU {before['gIoU']:.3f} -> {after['gIoU']:.3f}"
    phrase = f"held-out accuracy reward {before['accuracy']:.3f} -> {after['accuracy']:.3f}"
    if before.get("box_iou") is not None and after.get("box_iou") is not None:
        phrase += f", box IoU {before['box_iou']:.3f} -> {after['box_iou']:.3f}"
    return phrase


# --------------------------------------------------------------------------------------------
# The ablation


def run_ablation(cfg: DemoConfig, out: Path, data: Path, models: DemoModels) -> dict[str, dict[str, Any]]:
    """``run_eval`` of every row of ``summary.ABLATION`` into ``out/eval/<row>``; returns {row: subsets}.

    Rows whose models share an architecture share one compiled model: each row swaps its weights in.
    """
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration
    from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer
    from affgrasp_jax.models.sam2 import Sam2Model
    from affgrasp_jax.models.sam2.predictor import Sam2Predictor

    base_cfg = EvalConfig(
        data_root=str(data),
        subsets=cfg.subsets,
        segment=cfg.segment,
        limit=cfg.eval_limit,
        batch_size=cfg.segment.batch_size,
        mesh=cfg.mesh,
        progress=False,
    )  # a line per stage
    responders: dict[Any, QwenResponder] = {}  # one compiled model per architecture
    predictors: dict[Any, Sam2Predictor] = {}
    rows: dict[str, dict[str, Any]] = {}
    for name, qwen_stage, sam_stage, mode in ABLATION:
        row_cfg = dataclasses.replace(base_cfg, mode=mode)
        segmenter = None
        if mode == "model":
            qwen_folder, sam_folder = getattr(models, qwen_stage), getattr(models, sam_stage)
            row_cfg = dataclasses.replace(row_cfg, model=qwen_folder, sam=sam_folder)
            qwen = Qwen2_5_VLForConditionalGeneration.from_pretrained(qwen_folder, dtype=cfg.segment.dtype)
            sam = Sam2Model.from_pretrained(sam_folder)
            if qwen.config in responders:
                responders[qwen.config].update(qwen)
            else:
                responders[qwen.config] = QwenResponder(
                    qwen, load_tokenizer(qwen_folder), cfg.segment, local_mesh(cfg.mesh)
                )
            if sam.config in predictors:
                predictors[sam.config].update(sam)
            else:
                predictors[sam.config] = Sam2Predictor(sam, image_batch=cfg.segment.batch_size)
            segmenter = Segmenter(responders[qwen.config], predictors[sam.config], cfg.segment)
        report = run_eval(row_cfg, out / "eval" / _slug(name), segmenter=segmenter)
        rows[name] = report["subsets"]
    return rows


def _slug(name: str) -> str:
    """A row name as a folder name."""
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_").replace("__", "_")


def ablation_intervals(eval_dir: Path, subsets: tuple[str, ...], level: float) -> dict[str, Any]:
    """Bootstrap intervals over scenes (``eval.bootstrap``) of the rows scored into ``eval_dir``.

    ``groups`` names the subsets each figure averages: ``all`` of them and, when any were scored,
    the ``reasoning`` ones. ``rows`` {row: {group: [mean gIoU, low, high]}}; ``differences`` a
    record per pair of ``COMPARISONS`` (paired: the same scenes resampled for both rows).
    """
    groups = {"all": list(subsets)}
    reasoning = [s for s in subsets if s in REASONING_SUBSETS]
    if reasoning:
        groups["reasoning"] = reasoning
    scores = {name: scene_ious(eval_dir / _slug(name), subsets) for name, *_ in ABLATION}

    def part(row: dict[str, Any], group: list[str]) -> dict[str, Any]:
        return {s: row[s] for s in group}

    rows = {
        name: {g: list(mean_interval(part(row, group), level)) for g, group in groups.items()}
        for name, row in scores.items()
    }
    differences = [
        {"after": after, "before": before}
        | {
            g: list(difference_interval(part(scores[after], group), part(scores[before], group), level))
            for g, group in groups.items()
        }
        for after, before in COMPARISONS
    ]
    return {"level": level, "groups": groups, "rows": rows, "differences": differences}
