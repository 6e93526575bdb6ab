"""``affgrasp eval``: a Qwen2.5-VL + SAM 2 segmenter (or a floor from the labels) scored on RAGNet or synthetic subsets.

Every flag sets a field of ``EvalConfig`` (``--data-root`` sets ``data_root``, ``--subsets a,b``
sets ``subsets``, ``--segment-preset`` picks the preset the ``segment`` fields start from), so the
saved ``config.yaml`` repeats the run. Running again into the same ``--out`` resumes it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from affgrasp_jax.cli.common import (
    FORMATTER,
    add_config_args,
    add_host_args,
    add_sam_prompt,
    add_segment_preset,
    resolve,
    segment_base,
    start,
    start_hosts,
)

EXAMPLES = (
    "examples:\n"
    "  affgrasp eval --model ckpt/qwen --sam ckpt/sam2                       # the synthetic validation subsets\n"
    "  affgrasp eval --preset ragnet --data-root /data/ragnet --model ckpt/qwen --sam ckpt/sam2 --out runs/eval\n"
    "  affgrasp eval --data-root /data/ragnet --subsets handal_easy,handal_hard "
    "--model ckpt/qwen --sam ckpt/sam2 \\\n"
    "                --segment-preset visionreasoner --convention visionreasoner limit=100\n"
    "  affgrasp eval --model ckpt/qwen --adapters runs/sft/adapters --sam ckpt/sam2 --out runs/eval_sft\n"
    "  affgrasp eval --model ckpt/qwen --sam ckpt/sam2 --sam-prompt point --out runs/eval_point   "
    "# point-only ablation\n"
    "  affgrasp eval --mode mean_box --out runs/floor_mean          # the training split's mean box, filled\n"
    "  affgrasp eval --mode object_box --floor-mask sam2 --sam ckpt/sam2 --out runs/floor_object\n"
    "  affgrasp eval --config runs/eval/config.yaml --out runs/eval        # repeat, or resume a killed run\n"
    "  affgrasp eval --distributed --config runs/eval/config.yaml --out /shared/eval    "
    "# on every host: each scores a share"
)

# flag destination -> the config field it sets
FIELDS = {
    "model": "model",
    "sam": "sam",
    "adapters": "adapters",
    "data_root": "data_root",
    "subsets": "subsets",
    "convention": "convention",
    "batch_size": "batch_size",
    "limit": "limit",
    "mode": "mode",
    "floor_mask": "floor_mask",
    "sam_prompt": "segment.sam_prompt",
}


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Registers ``eval``; flag defaults are the config's, so a ``--config`` file is not overridden."""
    from affgrasp_jax.eval.evaluate import EvalConfig

    evaluate = commands.add_parser(
        "eval",
        help="gIoU/cIoU of the reasoning segmenter on RAGNet or synthetic subsets",
        epilog=EXAMPLES,
        formatter_class=FORMATTER,
    )
    evaluate.add_argument("--model", help="Qwen2.5-VL checkpoint folder (with tokenizer files); sets model")
    evaluate.add_argument("--sam", help="SAM 2 checkpoint folder; sets sam")
    evaluate.add_argument(
        "--adapters", help="PEFT folder of LoRA adapters loaded onto --model and merged; sets adapters"
    )
    evaluate.add_argument("--data-root", help="folder holding the subsets' pickles; sets data_root")
    evaluate.add_argument("--subsets", type=_names, help="comma-separated subset names; sets subsets")
    add_segment_preset(evaluate)
    add_sam_prompt(evaluate)
    evaluate.add_argument(
        "--mode",
        choices=["model", "mean_box", "object_box"],
        help="what answers: the model, or a floor from the labels; sets mode",
    )
    evaluate.add_argument(
        "--floor-mask",
        choices=["filled", "sam2"],
        help="a floor's box filled as the mask, or given to SAM 2; sets floor_mask",
    )
    evaluate.add_argument("--convention", choices=["ragnet", "visionreasoner"], help="IoU convention; sets convention")
    evaluate.add_argument("--batch-size", type=int, help="samples per segmenter call; sets batch_size")
    evaluate.add_argument("--limit", type=int, help="score the first N entries of each subset (0: all); sets limit")
    evaluate.add_argument("--out", type=Path, default=Path("runs/eval"), help="output folder (default: %(default)s)")
    add_config_args(evaluate, EvalConfig)
    add_host_args(evaluate)
    evaluate.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """``affgrasp eval``."""
    from affgrasp_jax.eval.evaluate import (
        CASES_DIR,
        MASKS_DIR,
        REPORT_JSON,
        REPORT_MD,
        SAMPLES_DIR,
        EvalConfig,
        report_markdown,
        run_eval,
    )
    from affgrasp_jax.eval.hosts import Hosts
    from affgrasp_jax.shipped import with_shipped_models

    start_hosts(args)
    hosts = Hosts.of_jax()
    base = segment_base(EvalConfig, args)
    cfg = resolve(args, EvalConfig, {field: getattr(args, flag) for flag, field in FIELDS.items()}, base=base)
    if cfg.mode == "model":
        cfg = with_shipped_models(cfg)
    out = Path(args.out)
    if hosts.primary:
        start(cfg, out)
    report = run_eval(cfg, out, hosts=hosts)
    if not hosts.primary:
        return 0
    print(report_markdown(report), end="")
    if report.get("mesh"):
        mesh = report["mesh"]
        print(f"answers split over {mesh['devices']} local device(s): mesh data={mesh['data']} fsdp={mesh['fsdp']}")
    for name, row in report["subsets"].items():
        if row["skips"]:
            print(f"{name}: skipped " + ", ".join(f"{reason} {n}" for reason, n in row["skips"].items()))
    print(
        f"wrote {out / REPORT_JSON}, {out / REPORT_MD}, per-sample records in {out / SAMPLES_DIR}/, masks in "
        f"{out / MASKS_DIR}/ and the best and worst cases in {out / CASES_DIR}/"
    )
    return 0
