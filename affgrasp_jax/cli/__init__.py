"""The ``affgrasp`` command: composes data, evaluation, grasping and training into runs.

Every command resolves one config dataclass (``--preset``, then ``--config FILE``, then trailing
``key=value`` overrides, then the command's flags), prints it and saves it beside its outputs, so
a run can be repeated. Each command group is one module that parses its arguments and calls the
library.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Callable

from affgrasp_jax import __version__
from affgrasp_jax.cli import data, demo, grasp, metrics, plan, predict, quickstart, train
from affgrasp_jax.cli import eval as eval_cli
from affgrasp_jax.cli.common import FORMATTER
from affgrasp_jax.errors import INTERRUPTED_STATUS, InputError, Interrupted, MissingDependency, disk_failure

__all__ = ["build_parser", "main", "parse"]


def build_parser() -> argparse.ArgumentParser:
    """The ``affgrasp`` argument parser with every command and its examples."""
    parser = argparse.ArgumentParser(
        prog="affgrasp",
        formatter_class=FORMATTER,
        description="AffordanceGrasp-R1 in JAX: reasoning affordance segmentation and grasping.",
        epilog="Run 'affgrasp COMMAND --help' for a command's options and examples.",
    )
    parser.add_argument("--version", action="version", version=f"affgrasp-jax {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every skipped sample")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in (demo, data, metrics, eval_cli, predict, grasp, train, plan, quickstart):
        group.add_parser(commands)
    return parser


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """``argv`` parsed; ``key=value`` overrides may stand before and after the flags
    (``train grpo --preset demo steps=5 --out runs/x seed=1``), kept in their order."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # argparse takes one run of positional overrides; the ones after a flag come back unparsed
    if extra and hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
        args.overrides = [*args.overrides, *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


# Library banners a JAX user of the command has no use for: transformers' advice that PyTorch is
# missing (only its tokenizers and configs are used here). Library users keep theirs.
QUIET_ENVIRONMENT = {"TRANSFORMERS_NO_ADVISORY_WARNINGS": "1"}


def quiet_libraries() -> None:
    """Silences the libraries' import-time banners (``QUIET_ENVIRONMENT``) unless the user set them."""
    for name, value in QUIET_ENVIRONMENT.items():
        os.environ.setdefault(name, value)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``affgrasp``; returns the process exit status."""
    quiet_libraries()
    args = parse(argv)
    # force: an imported library may have configured the root logger already
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        force=True,
    )
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except (InputError, FileNotFoundError, MissingDependency) as err:
        print(f"affgrasp: error: {err}", file=sys.stderr)
        return 2
    except PermissionError as err:
        print(f"affgrasp: error: {err.filename or 'a file'}: {err.strerror or err}", file=sys.stderr)
        return 2
    except Interrupted as stop:
        print(f"affgrasp: {stop}", file=sys.stderr)
        return INTERRUPTED_STATUS
    except Exception as err:  # a full or failing disk, wherever the write was
        failure = disk_failure(err)
        if failure is None:
            raise
        print(
            f"affgrasp: error: {failure.filename or 'a write'}: {failure.strerror}; free space and run again",
            file=sys.stderr,
        )
        return 2
