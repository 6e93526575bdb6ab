"""``affgrasp data synth|inspect|prompts|cot|convert``: write the synthetic dataset, look at a subset, prompts,
CoT data, a subset as a manifest."""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

from affgrasp_jax import config as C
from affgrasp_jax.cli.common import (
    FORMATTER,
    add_config_args,
    add_data_flags,
    open_data,
    report_skips,
    resolve,
    start,
    write_json,
)
from affgrasp_jax.data.config import BoxPointsConfig, InspectConfig, SynthConfig
from affgrasp_jax.data.cot.config import CotConfig
from affgrasp_jax.data.manifest import SUFFIXES, ConvertConfig, subset_label

SYNTH_EXAMPLES = """examples:
  affgrasp data synth --out runs/synth
  affgrasp data synth --preset tiny --out /tmp/synth seed=3 novel_classes=[mug]"""
INSPECT_EXAMPLES = """examples:
  affgrasp data inspect --root runs/synth --subset synth_val_seen
  affgrasp data inspect --root /data/ragnet --subset handal_mini limit=32 cols=8"""
PROMPTS_EXAMPLES = """examples:
  affgrasp data prompts --root runs/synth --subset synth_train
  affgrasp data prompts --root runs/synth --subset synth_train --predictor box prompts.iou_threshold=0.7
  affgrasp data prompts --root /data/ragnet --subset handal_mini --sam ckpt/sam2 data.batch_size=16"""

COT_EXAMPLES = (
    "examples:\n"
    "  affgrasp data cot --root runs/synth --subset synth_reasoning_train          "
    "# template backend: no model needed\n"
    "  affgrasp data cot --root /data/ragnet --subset handal_hard_reasoning_train --backend endpoint \\\n"
    "      endpoint.base_url=http://localhost:8000/v1 endpoint.model=Qwen/Qwen2.5-VL-72B-Instruct\n"
    "  affgrasp data cot --root /data/ragnet --subset egoobjects_easy_reasoning_train --backend qwen "
    "qwen.checkpoint=ckpt/qwen\n"
    "  affgrasp data cot --root runs/synth --subset synth_reasoning_train          # again: resumes, "
    "done samples are skipped"
)


CONVERT_EXAMPLES = """examples:
  affgrasp data convert --root runs/synth --subset synth_val_seen        # runs/manifests/synth_val_seen.jsonl
  affgrasp data convert --root /data/ragnet --subset handal_mini --format parquet --out /data/ragnet/handal_mini.parquet
  affgrasp data inspect --root /data/ragnet --subset handal_mini.parquet  # open it as a subset"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Registers ``data`` and its five commands."""
    data = commands.add_parser("data", help="build, inspect and prepare datasets", formatter_class=FORMATTER)
    data_commands = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    synth = data_commands.add_parser(
        "synth",
        help="write the synthetic RGB-D affordance dataset in RAGNet's layout",
        epilog=SYNTH_EXAMPLES,
        formatter_class=FORMATTER,
    )
    synth.add_argument(
        "--out", type=Path, default=Path("runs/synth"), help="dataset root to write (default: %(default)s)"
    )
    add_config_args(synth, SynthConfig)
    synth.set_defaults(run=run_synth)

    inspect = data_commands.add_parser(
        "inspect",
        help="counts, class histogram and a PNG grid of samples",
        epilog=INSPECT_EXAMPLES,
        formatter_class=FORMATTER,
    )
    add_data_flags(inspect)
    inspect.add_argument("--out", type=Path, help="output folder (default: runs/inspect/SUBSET)")
    add_config_args(inspect, InspectConfig)
    inspect.set_defaults(run=run_inspect)

    prompts = data_commands.add_parser(
        "prompts",
        help="box-point prompts per sample, optionally self-consistency filtered",
        epilog=PROMPTS_EXAMPLES,
        formatter_class=FORMATTER,
    )
    add_data_flags(prompts)
    prompts.add_argument(
        "--predictor",
        choices=["none", "box", "sam2"],
        help="mask predictor of the self-consistency filter; sets predictor",
    )
    prompts.add_argument(
        "--sam",
        help="SAM 2 checkpoint folder (Hugging Face layout) of the filter; sets sam and, "
        "unless --predictor is given, predictor sam2",
    )
    prompts.add_argument("--out", type=Path, help="output folder (default: runs/prompts/SUBSET)")
    add_config_args(prompts, BoxPointsConfig)
    prompts.set_defaults(run=run_prompts)

    cot = data_commands.add_parser(
        "cot",
        help="chain-of-thought targets for the SFT cold start, written and verified",
        epilog=COT_EXAMPLES,
        formatter_class=FORMATTER,
    )
    add_data_flags(cot)
    cot.add_argument(
        "--backend", choices=["template", "endpoint", "qwen"], help="the generator of the reasoning; sets backend"
    )
    cot.add_argument(
        "--out", type=Path, help="output folder (default: runs/cot/SUBSET); a folder with records is resumed"
    )
    add_config_args(cot, CotConfig)
    cot.set_defaults(run=run_cot)

    convert = data_commands.add_parser(
        "convert",
        help="write a subset as a manifest (JSON lines or Parquet) that reads back as the same samples",
        epilog=CONVERT_EXAMPLES,
        formatter_class=FORMATTER,
    )
    add_data_flags(convert)
    convert.add_argument("--format", choices=["jsonl", "parquet"], help="manifest format; sets format")
    convert.add_argument("--out", type=Path, help="manifest file to write (default: runs/manifests/SUBSET.FORMAT)")
    add_config_args(convert, ConvertConfig)
    convert.set_defaults(run=run_convert)


def run_synth(args: argparse.Namespace) -> int:
    """``affgrasp data synth``."""
    from affgrasp_jax.data.synthetic import generate

    cfg = resolve(args, SynthConfig, {})
    start(cfg, args.out)
    summary = generate(cfg, args.out)
    write_json(Path(args.out) / "summary.json", summary)
    print(json.dumps(summary, indent=2))
    print(f"wrote the synthetic dataset to {args.out}")
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    """``affgrasp data inspect``."""
    from affgrasp_jax.data.inspect import class_histogram, render_grid

    cfg = resolve(args, InspectConfig, {"data.root": args.root, "data.subset": args.subset})
    out = Path(args.out) if args.out else Path("runs/inspect") / subset_label(cfg.data.subset)
    start(cfg, out)
    subset = open_data(cfg.data)
    histogram = class_histogram(subset.samples)
    shown = list(itertools.islice(subset.iter_loaded(), cfg.limit))
    if not shown:
        raise subset.no_sample_error()
    grid = render_grid(shown, out / "samples.png", cols=cfg.cols, cell=cfg.cell)
    report = {
        "subset": cfg.data.subset,
        "entries": len(subset),
        "classes": histogram,
        "skipped": report_skips(subset),
        "grid": str(grid),
    }
    write_json(out / "inspect.json", report)
    width = max((len(name) for name in histogram), default=5)
    print(f"{'class':<{width}}  count")
    for name, count in histogram.items():
        print(f"{name:<{width}}  {count}")
    print(f"wrote {grid} ({len(shown)} samples)")
    return 0


def run_prompts(args: argparse.Namespace) -> int:
    """``affgrasp data prompts``."""
    from affgrasp_jax.data.box_points import box_fill_predictor, prompt_records, self_consistency_filter

    predictor_flag = args.predictor or ("sam2" if args.sam else None)
    cfg = resolve(
        args,
        BoxPointsConfig,
        {"data.root": args.root, "data.subset": args.subset, "predictor": predictor_flag, "sam": args.sam},
    )
    if cfg.predictor == "sam2" and not cfg.sam:
        raise C.ConfigError("predictor sam2 needs sam (--sam), a SAM 2 checkpoint folder")
    if cfg.sam and cfg.predictor != "sam2":
        raise C.ConfigError(f"sam (--sam) is used only with predictor sam2, not {cfg.predictor}")
    if cfg.data.batch_size < 1:
        raise C.ConfigError(f"data.batch_size must be >= 1, got {cfg.data.batch_size}")
    out = Path(args.out) if args.out else Path("runs/prompts") / subset_label(cfg.data.subset)
    start(cfg, out)
    subset = open_data(cfg.data)
    samples: Any = subset.iter_loaded()
    report: dict[str, Any] = {}
    if cfg.predictor != "none":
        if cfg.predictor == "sam2":
            from affgrasp_jax.sam_filter import Sam2MaskPredictor

            predictor: Any = Sam2MaskPredictor.from_pretrained(cfg.sam, cfg.data.batch_size)
        else:
            predictor = box_fill_predictor
        kept, filter_report = self_consistency_filter(
            samples,
            predictor,
            threshold=cfg.prompts.iou_threshold,
            per_component=cfg.prompts.per_component,
            min_area=cfg.prompts.min_area,
        )
        samples = kept
        report["self_consistency"] = filter_report.counts
        with (out / "self_consistency.jsonl").open("w") as f:
            f.writelines(json.dumps(record) + "\n" for record in filter_report.records)
    path = out / "prompts.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    written = 0
    with path.open("w") as f:
        for record in prompt_records(samples, cfg.prompts):
            f.write(json.dumps(record) + "\n")
            written += 1
    report.update(subset=cfg.data.subset, written=written, skipped=report_skips(subset))
    write_json(out / "prompts_report.json", report)
    print(json.dumps(report, indent=2))
    print(f"wrote {written} prompt records to {path}")
    return 0


def run_cot(args: argparse.Namespace) -> int:
    """``affgrasp data cot``."""
    from affgrasp_jax.data.cot.pipeline import run_cot as write_cot
    from affgrasp_jax.data.cot.records import RECORDS

    cfg = resolve(args, CotConfig, {"data.root": args.root, "data.subset": args.subset, "backend": args.backend})
    out = Path(args.out) if args.out else Path("runs/cot") / subset_label(cfg.data.subset)
    start(cfg, out)
    summary = write_cot(cfg, out)
    print(
        json.dumps(
            {key: summary[key] for key in ("backend", "prompt_version", "counts", "dropped_by_reason")}, indent=2
        )
    )
    kept = summary["counts"]["valid"] + summary["counts"]["corrected"]
    print(f"wrote {kept} CoT records to {out / RECORDS}")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    """``affgrasp data convert``."""
    from affgrasp_jax.data.manifest import check_manifest_path, write_manifest

    # --out names the format by its suffix unless --format is given
    implied = SUFFIXES.get(args.out.suffix) if args.out else None
    flags = {"data.root": args.root, "data.subset": args.subset, "format": args.format or implied}
    cfg = resolve(args, ConvertConfig, flags)
    out = Path(args.out) if args.out else Path("runs/manifests") / f"{subset_label(cfg.data.subset)}.{cfg.format}"
    check_manifest_path(out, cfg.format)
    subset = open_data(cfg.data)
    start(cfg, out.parent, f"{out.name}.config.yaml")
    path = write_manifest(subset.samples, out, cfg.format)
    report_skips(subset)
    print(f"wrote {len(subset)} records to {path}")
    return 0
