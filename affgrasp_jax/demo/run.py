"""``run_demo``: the whole system on a laptop, instruction -> reasoning -> box and point -> mask -> grasp.

Five stages, each a call into the same library the commands use:

1. data: the demo's synthetic dataset (``DemoConfig.synth``, a seed the shipped models never saw);
2. models: the shipped checkpoints, or the stages of ``retrain`` trained afresh (``train_sft``,
   ``train_grpo``, ``train_sam``), plus a few GRPO steps from the SFT model when GRPO is not retrained;
3. the ablation: ``run_eval`` of every row (two floors, then the model after each training stage)
   on the synthetic evaluation subsets, one compiled model per architecture for all rows;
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

from affgrasp_jax.data.synthetic import generate
from affgrasp_jax.demo.config import DemoConfig
from affgrasp_jax.demo.grasps import grasp_rows
from affgrasp_jax.demo.summary import ABLATION, summary_markdown
from affgrasp_jax.durable import write_atomic, write_json
from affgrasp_jax.eval.evaluate import EvalConfig, run_eval
from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
from affgrasp_jax.parallel.mesh import local_mesh
from affgrasp_jax.segmentation import Segmenter
from affgrasp_jax.shipped import or_shipped

REPORT, SUMMARY = "report.json", "summary.md"
Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class DemoModels:
    """The checkpoint folders of the ablation's stages, and the reports of the runs that made any."""

    base: str
    sft: str
    grpo: str
    sam_base: str
    sam: str
    runs: dict[str, Any]


def run_demo(cfg: DemoConfig, out: str | Path, log: Log = print) -> dict[str, Any]:
    """Runs the demo into ``out``; returns its report (also ``out/report.json``; ``out/summary.md``).

    ``log`` gets one line per stage. The report holds the dataset summary, the models and their
    training runs, ``ablation`` {row: {subset: count, giou, ciou, parse_failures}}, ``grasp`` (the
    success of each candidate order, with the failure reasons) and the seconds of each stage.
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
    log(f"[3/5] ablation: {len(ablation)} rows on {', '.join(cfg.subsets)} ({lap('ablation'):.0f} s)")
    last = ABLATION[-1][0]
    grasp = grasp_rows(cfg, data, out / "eval" / _slug(last), out / "views") if cfg.grasp_scenes else {}
    log(f"[4/5] grasps: {grasp.get('scenes', 0)} scenes, both candidate orders ({lap('grasp'):.0f} s)")
    report = {
        "synthetic": synth,
        "models": dataclasses.asdict(models),
        "ablation": ablation,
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
    neither named nor shipped."""
    needed = {"sft": (cfg.sft_model, "qwen-sft"), "grpo": (cfg.grpo_model, "qwen-grpo"), "sam": (cfg.sam, "sam2")}
    for stage, (folder, name) in needed.items():
        if stage not in cfg.retrain:
            or_shipped(folder, name)
    if "sft" in cfg.retrain:
        or_shipped(cfg.sft_start, "qwen-stage2")
    or_shipped(cfg.sam_base, "sam2-base")  # the SAM 2 rows before stage 3, and stage 3's start


def demo_models(cfg: DemoConfig, out: Path, data: Path, log: Log = print) -> DemoModels:
    """The folders of every stage: retrained into ``out`` where ``cfg.retrain`` says, else named or shipped."""
    from affgrasp_jax.train.grpo import train_grpo
    from affgrasp_jax.train.sam import train_sam
    from affgrasp_jax.train.sft import train_sft

    runs: dict[str, Any] = {}
    if "sft" in cfg.retrain:
        start = or_shipped(cfg.sft_start, "qwen-stage2")
        runs["sft"] = train_sft(
            dataclasses.replace(cfg.sft, model=start, data_root=str(data), mesh=cfg.mesh), out / "sft"
        )
        sft = str(out / "sft" / "model")
        log(f"      SFT from {start}: {_held_out(runs['sft'])}")
    else:
        sft = or_shipped(cfg.sft_model, "qwen-sft")
    base = write_base_model(sft, out / "models" / "base", cfg.seed)
    grpo_cfg = dataclasses.replace(cfg.grpo, model=sft, data_root=str(data), mesh=cfg.mesh)
    if "grpo" in cfg.retrain:
        runs["grpo"] = train_grpo(grpo_cfg, out / "grpo")
        grpo = str(out / "grpo" / "model")
        log(f"      GRPO from the SFT model: {_held_out(runs['grpo'])}")
    else:
        grpo = or_shipped(cfg.grpo_model, "qwen-grpo")
        if cfg.grpo_check_steps:
            check = dataclasses.replace(
                grpo_cfg,
                steps=cfg.grpo_check_steps,
                eval_subset="",
                export="none",
                checkpoint_every=cfg.grpo_check_steps,
                eval_every=0,
                sample_every=0,
                optim=dataclasses.replace(grpo_cfg.optim, warmup_steps=0),
            )
            runs["grpo_check"] = train_grpo(check, out / "grpo_check")
            log(
                f"      {cfg.grpo_check_steps} GRPO steps from the SFT model: "
                f"{runs['grpo_check']['mean_step_s']:.1f} s a step"
            )
    sam_base = or_shipped(cfg.sam_base, "sam2-base")
    if "sam" in cfg.retrain:
        runs["sam"] = train_sam(
            dataclasses.replace(cfg.sam_train, model=sam_base, data_root=str(data), mesh=cfg.mesh), out / "sam"
        )
        sam = str(out / "sam" / "model")
        before, after = runs["sam"]["eval"]["before"], runs["sam"]["eval"]["after"]
        log(f"      SAM 2 on the part masks: held-out gIoU {before['gIoU']:.3f} -> {after['gIoU']:.3f}")
    else:
        sam = or_shipped(cfg.sam, "sam2")
    return DemoModels(base=base, sft=sft, grpo=grpo, sam_base=sam_base, sam=sam, runs=runs)


def write_base_model(sft: str | Path, folder: Path, seed: int = 0) -> str:
    """The ablation's first row: the SFT model's architecture (its ``config.json``) with random
    weights (``seed``), saved with the SFT model's tokenizer as any checkpoint is."""
    from flax import nnx

    from affgrasp_jax.models.hf_checkpoint import read_config
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration, from_hf_config
    from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer

    model = Qwen2_5_VLForConditionalGeneration(read_config(sft, from_hf_config), rngs=nnx.Rngs(seed))
    model.save_pretrained(folder)
    load_tokenizer(sft).save_pretrained(str(folder))
    return str(folder)


def _held_out(report: dict[str, Any]) -> str:
    """A trainer report's held-out accuracy before -> after, as one phrase."""
    record = report.get("eval") or {}
    if "before" not in record or "after" not in record:
        return "no held-out evaluation"
    before, after = record["before"], record["after"]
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
