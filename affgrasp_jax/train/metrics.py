"""What a run records: a JSONL metrics log (also to TensorBoard, wandb), a progress bar, a step timer, curves.

The metrics log is appended to and flushed line by line, so a run that is stopped keeps every
record written so far, and a resumed run continues the same file (records past the restored step
are dropped first, so no step appears twice). The checkpoint is what a run resumes from: a line
torn by a kill mid-write or a full disk is dropped with a warning, and so is a damaged JSON record
(``eval.json``), whose evaluations are then repeated. Whole files are replaced atomically.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from tqdm.auto import tqdm

from affgrasp_jax.durable import append_to, write_atomic, write_json
from affgrasp_jax.errors import MissingDependency
from affgrasp_jax.train.wandb_log import WandbLog

log = logging.getLogger(__name__)


class MetricsLog:
    """Appends one JSON object per line to ``path``; ``truncate_after(step)`` prepares a resume.

    With ``tensorboard_dir``, every numeric value of a record is also a TensorBoard scalar at its
    ``step`` (event files by ``tensorboardX``, an optional dependency). ``wandb`` starts the
    Weights & Biases run (``train.wandb_log.WandbLog``) that every record also goes to, and
    ``write_tables`` too. In a multi-process run only the first process writes (every process logs
    the same figures), and only it starts the wandb run.
    """

    def __init__(
        self,
        path: str | Path,
        tensorboard_dir: str | Path | None = None,
        wandb: Callable[[], WandbLog] | None = None,
    ):
        import jax

        self.path = Path(path)
        self.writes = jax.process_index() == 0
        self._events = None
        self._wandb: WandbLog | None = None
        if self.writes:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if tensorboard_dir is not None:
                try:
                    from tensorboardX import SummaryWriter
                except ImportError as err:
                    raise MissingDependency(
                        "TensorBoard event files need tensorboardX: pip install 'affgrasp-jax[tensorboard]' "
                        "(or turn tensorboard off)"
                    ) from err
                self._events = SummaryWriter(str(tensorboard_dir))
            if wandb is not None:
                self._wandb = wandb()

    def truncate_after(self, step: int) -> None:
        """Keeps only the records whose ``step`` is at most ``step`` (those of the restored run)."""
        if self.writes:
            truncate_after(self.path, step)

    def write(self, record: dict[str, Any]) -> None:
        """Appends ``record`` (floats of arrays are converted) and flushes it to disk."""
        if not self.writes:
            return
        plain = {key: _plain(value) for key, value in record.items()}
        append_to(self.path, plain)
        if self._events is not None:
            for key, value in plain.items():
                if key != "step" and isinstance(value, (int, float)):
                    self._events.add_scalar(key, value, plain["step"])
            self._events.flush()
        if self._wandb is not None:
            self._wandb.log(plain)

    @property
    def logs_tables(self) -> bool:
        """Whether ``write_tables`` goes anywhere (a wandb run of this process)."""
        return self._wandb is not None

    def write_tables(self, step: int, tables: dict[str, list[dict[str, Any]]]) -> None:
        """Logs ``tables`` (name -> records) to the wandb run as tables at ``step``; nothing without one."""
        if self._wandb is not None:
            self._wandb.log_tables(step, tables)

    def close(self) -> None:
        """Closes the event files and finishes the wandb run (the JSONL log needs no closing)."""
        if self._events is not None:
            self._events.close()
        if self._wandb is not None:
            self._wandb.close()


def _plain(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        return value.item()
    return value


def truncate_after(path: str | Path, step: int) -> None:
    """Cuts the step-keyed JSON-lines log ``path`` back to its records of steps up to ``step``
    (a resumed run writes the later ones again); nothing to do when it does not exist."""
    path = Path(path)
    if path.exists():
        kept = [r for r in read_metrics(path) if r.get("step", 0) <= step]
        write_atomic(path, "".join(json.dumps(r) + "\n" for r in kept))


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """The records of a metrics log (``[]`` when it does not exist yet); lines that are not JSON
    objects (torn by an interrupted write) are dropped with a warning."""
    path = Path(path)
    if not path.exists():
        return []
    records, dropped = [], 0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            record = None
        if isinstance(record, dict):
            records.append(record)
        else:
            dropped += 1
    if dropped:
        log.warning("%s: dropped %d line(s) that are not JSON records (torn by an interrupted write)", path, dropped)
    return records


def read_record(path: str | Path) -> dict[str, Any]:
    """The JSON object of ``path`` (``eval.json``); ``{}`` when it does not exist, or, with a
    warning, when it is damaged (what it held is computed again)."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        record = err
    if isinstance(record, dict):
        return record
    log.warning(
        "%s is not a JSON object (%s): it is ignored and its evaluations run again",
        path,
        record if isinstance(record, Exception) else type(record).__name__,
    )
    return {}


def write_record(path: str | Path, record: dict[str, Any]) -> None:
    """Writes ``record`` as indented JSON, atomically."""
    write_json(Path(path), record)


def progress(total: int, initial: int = 0, desc: str = "train") -> tqdm:
    """A tqdm bar over ``total`` steps starting at ``initial`` (a resumed run starts part-way);
    drawn by the first process only (the others' would repeat it line for line)."""
    import jax

    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="step",
        dynamic_ncols=True,
        leave=True,
        disable=jax.process_index() != 0,
    )


class StepTimer:
    """Seconds per step, excluding the first measured step of a process (it includes compiling)."""

    def __init__(self) -> None:
        self._last: float | None = None
        self.times: list[float] = []

    def tick(self) -> float:
        """Marks the end of a step; returns its duration (``nan`` for the first mark)."""
        now = time.perf_counter()
        elapsed = math.nan if self._last is None else now - self._last
        self._last = now
        if not math.isnan(elapsed):
            self.times.append(elapsed)
        return elapsed

    def mean(self, skip_first: bool = True) -> float:
        """Mean step time, leaving out the compile step when ``skip_first`` and more are known."""
        times = self.times[1:] if skip_first and len(self.times) > 1 else self.times
        return sum(times) / len(times) if times else math.nan


def plot_curves(records: Iterable[dict[str, Any]], path: str | Path, keys: Sequence[str], title: str = "") -> Path:
    """One panel per key of ``keys`` against ``step`` (keys absent from every record are skipped).

    Uses matplotlib's Agg backend, so it works without a display.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = list(records)
    present = [k for k in keys if any(k in r for r in records)]
    if not present:
        raise ValueError(f"no record holds any of {', '.join(keys)}: nothing to plot")
    fig, axes = plt.subplots(1, len(present), figsize=(4.5 * len(present), 3.5), squeeze=False)
    for ax, key in zip(axes[0], present):
        points = [(r["step"], r[key]) for r in records if key in r and "step" in r]
        ax.plot([p[0] for p in points], [p[1] for p in points], marker="o" if len(points) < 30 else None)
        ax.set_xlabel("step")
        ax.set_title(key)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
