"""``affgrasp demo``: the whole system end to end on synthetic data (``demo.run_demo``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from affgrasp_jax import config as C
from affgrasp_jax.cli.common import FORMATTER, add_config_args, resolve

EXAMPLES = """examples:
  affgrasp demo --quick                 # the shipped models, a few GRPO steps
  affgrasp demo                         # the SFT control, GRPO and SAM 2's part stage retrained
  affgrasp demo --long                  # every stage retrained from the shipped base, the cold start too
  affgrasp demo --quick --out /tmp/demo grasp_scenes=4 eval_limit=8 models.grpo=runs/grpo/model"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Registers ``demo``."""
    from affgrasp_jax.demo.config import DemoConfig

    demo = commands.add_parser(
        "demo",
        help="the whole system on synthetic data: models, the ablation, grasps",
        epilog=EXAMPLES,
        formatter_class=FORMATTER,
    )
    length = demo.add_mutually_exclusive_group()
    length.add_argument(
        "--quick",
        action="store_const",
        const="quick",
        dest="length",
        help="the shipped models only, plus a few GRPO steps (the quick preset)",
    )
    length.add_argument(
        "--long",
        action="store_const",
        const="long",
        dest="length",
        help="retrain every stage from the shipped base, the cold start too (the long preset)",
    )
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default: %(default)s)")
    add_config_args(demo, DemoConfig)
    demo.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """``affgrasp demo``."""
    from affgrasp_jax.demo import DemoConfig, run_demo

    if args.length and args.preset != "default":
        raise C.ConfigError(f"--{args.length} is the {args.length} preset: give it or --preset {args.preset}, not both")
    base = C.preset(DemoConfig, args.length) if args.length else None
    cfg = resolve(args, DemoConfig, {}, base=base)
    C.save(cfg, Path(args.out) / "config.yaml")
    print(f"affgrasp demo ({args.length or args.preset}): config in {Path(args.out) / 'config.yaml'}")
    report = run_demo(cfg, args.out, log=print)
    print((Path(args.out) / "summary.md").read_text())
    print(f"done in {sum(report['seconds'].values()):.0f} s; wrote {args.out}")
    return 0
