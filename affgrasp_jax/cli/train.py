"""``affgrasp train sam``: SAM 2 LoRA fine-tuning (``train.sam.train_sam``)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from affgrasp_jax.cli.common import FORMATTER, add_config_args, resolve, start, write_json
from affgrasp_jax.errors import CheckpointError

SAM_EXAMPLES = """examples:
  affgrasp train sam --preset tiny --out /tmp/sam_tiny          # random tiny SAM 2, synthetic data, seconds
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny lora.rank=16 steps=2000
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny data_root=/data/ragnet train_subset=graspnet_train eval_subset=graspnet_seen
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny   # again: resumes from the newest checkpoint
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny batch_size=8 mesh.data=4 mesh.fsdp=2   # 8 devices"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Registers ``train`` and ``train sam``."""
    from affgrasp_jax.train.sam import SamTrainConfig

    train = commands.add_parser("train", help="fine-tune the models (stage 3: SAM 2 LoRA)", formatter_class=FORMATTER)
    train_commands = train.add_subparsers(dest="train_command", metavar="TRAIN_COMMAND", required=True)
    sam = train_commands.add_parser("sam", help="SAM 2 LoRA fine-tuning on box + point prompts, exported as a HF folder",
                                    epilog=SAM_EXAMPLES, formatter_class=FORMATTER)
    sam.add_argument("--out", type=Path, required=True, help="run folder: config, metrics, checkpoints, model")
    add_config_args(sam, SamTrainConfig)
    sam.set_defaults(run=run_sam)


def run_sam(args: argparse.Namespace) -> int:
    """``affgrasp train sam``."""
    from affgrasp_jax.train.sam import SamTrainConfig, train_sam

    cfg = resolve(args, SamTrainConfig, {})
    out = Path(args.out)
    start(cfg, out)
    # the run's own news (mesh, resume, held-out scores, skipped steps) is shown without -v
    logging.getLogger("affgrasp_jax.train").setLevel(logging.INFO)
    try:
        report = train_sam(cfg, out)
    except CheckpointError as err:
        raise CheckpointError(f"{err}; remove {out / 'checkpoints'} to start afresh") from err
    write_json(out / "train_report.json", report)
    before, after = report["eval"]["before"], report["eval"]["after"]
    print(f"held-out {cfg.eval_subset} ({before['count']} samples, box + point prompts): "
          f"gIoU {before['gIoU']:.4f} -> {after['gIoU']:.4f}, cIoU {before['cIoU']:.4f} -> {after['cIoU']:.4f}")
    pace = "" if report["mean_step_s"] is None else f", {report['mean_step_s'] * 1000:.1f} ms/step"
    print(f"{report['steps']} steps{pace}; exported {report['model']}; metrics, curves.png and checkpoints in {out}")
    return 0
