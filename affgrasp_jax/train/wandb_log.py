"""The Weights & Biases run beside a trainer's metrics log (``wandb=true``; the ``wandb`` extra).

One run folder is one wandb run: its id is kept in the folder (``wandb_run_id``), so a resumed
training run continues the same wandb run (``resume="allow"``), and wandb writes its own files
under the folder's ``wandb/``. Each metrics record is logged at its ``step``. A resumed run logs
again the steps between its checkpoint and the stop; wandb keeps the values it already holds for
them (the same figures: resuming is exact) and drops the repeats with a warning.
"""

from __future__ import annotations

import re
import secrets
from pathlib import Path
from typing import Any

from affgrasp_jax.durable import write_atomic
from affgrasp_jax.errors import InputError, MissingDependency

RUN_ID_FILE = "wandb_run_id"

# what wandb accepts as a run id (it refuses / \ # ? % : and ids over 64 characters)
_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _import_wandb() -> Any:
    try:
        import wandb
    except ImportError as err:
        raise MissingDependency(
            "Weights & Biases logging needs wandb: pip install 'affgrasp-jax[wandb]' (or turn wandb off)"
        ) from err
    return wandb


def run_id(run_dir: str | Path) -> str:
    """The wandb run id of the run folder ``run_dir``: the one it keeps, else a new one, kept there now.

    ``InputError`` when the kept one is not a wandb run id."""
    path = Path(run_dir) / RUN_ID_FILE
    if not path.exists():
        new_id = secrets.token_hex(6)
        write_atomic(path, new_id + "\n")
        return new_id
    kept = path.read_text(encoding="utf-8", errors="replace").strip()
    if not _RUN_ID.fullmatch(kept):
        raise InputError(
            f"{path}: {kept[:80]!r} is not a wandb run id (1-64 letters, digits, - or _): "
            "fix it, or delete it to log to a new wandb run"
        )
    return kept


class WandbLog:
    """A wandb run of project ``project`` holding ``config`` (the trainer's config as a dict).

    ``mode`` is wandb's: ``online``, ``offline``, ``disabled``, or empty for wandb's own choice
    (``WANDB_MODE``, else online). ``MissingDependency`` when wandb is not installed, ``InputError``
    when wandb cannot start the run (not logged in, say).
    """

    def __init__(self, run_dir: str | Path, config: dict[str, Any], project: str, mode: str = ""):
        wandb = _import_wandb()
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        self._table = wandb.Table
        try:
            self.run = wandb.init(
                project=project,
                dir=str(run_dir),
                config=config,
                id=run_id(run_dir),
                resume="allow",
                mode=mode or None,
            )
        except wandb.errors.Error as err:
            raise InputError(
                f"wandb could not start its run: {err} (wandb_mode=offline logs without an account)"
            ) from err

    def log(self, record: dict[str, Any]) -> None:
        """Logs the numbers of ``record`` at its ``step``."""
        numbers = {k: v for k, v in record.items() if k != "step" and isinstance(v, (int, float))}
        self.run.log(numbers, step=record["step"])

    def log_tables(self, step: int, tables: dict[str, list[dict[str, Any]]]) -> None:
        """Logs each non-empty list of records of ``tables`` as a ``wandb.Table`` of that name at ``step``
        (its columns: every key of its records, in the order they first appear)."""
        logged = {}
        for name, records in tables.items():
            if records:
                columns = list(dict.fromkeys(key for record in records for key in record))
                logged[name] = self._table(columns=columns, data=[[r.get(c) for c in columns] for r in records])
        if logged:
            self.run.log(logged, step=step)

    def close(self) -> None:
        """Finishes the run (its files are complete; an online run is uploaded)."""
        self.run.finish()
