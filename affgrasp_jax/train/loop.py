"""The run loop every trainer calls with its jitted step, its batches and its state.

``run_loop`` owns what is the same for every trainer: resuming from the newest checkpoint (state
and data-iterator position; a damaged newest one gives way to the newest that restores, logged:
``Checkpointer.restore_newest``), the steps, the metrics log (``metrics.jsonl``, and with
``tensorboard`` or ``wandb`` its TensorBoard and Weights & Biases copies), the progress bar, periodic
evaluation, checkpoints (``checkpoints/``) and stopping. What a step computes is the
trainer's: ``step_fn(state, batch) -> (state, metrics)``, where ``metrics`` holds at least
``loss`` and ``skipped`` (1.0 when the step dropped a non-finite update and returned the state it
was given: ``optim.guarded_update``).

Non-finite steps: each one is logged as a warning and counted (``skipped_steps`` in the metrics
log and the report, kept across resumes). A checkpoint that falls due on a skipped step is not
written, so the newest checkpoint always follows a step whose update was applied, and
``max_nonfinite`` skipped steps in a row end the run with ``TrainingError``, leaving that
checkpoint to resume from once the cause (a broken sample, a too-high learning rate) is gone.

Order within a step: update, log record (and wandb tables), periodic evaluation, checkpoint,
``stop_after``. A checkpoint therefore means "everything of this step is done", so a resumed run
neither repeats nor loses an evaluation. The evaluation at the end runs after the last checkpoint, and again each time
a finished run is started (it then runs no step).

Preemption: while the loop runs, SIGTERM (what a TPU VM or a spot instance gets before it goes)
and SIGINT (Ctrl-C) ask it to stop. The step under way finishes, its checkpoint is written, the
logs are on disk, and ``Interrupted`` is raised naming the step and the folder to resume from
(the CLI exits with ``errors.INTERRUPTED_STATUS``). A second signal stops the process at once. In a
multi-process run the processes agree on the step to stop at, so a signal that reaches one of
them stops all of them there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import signal
import threading
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Protocol, Sequence

import jax
import numpy as np
import optax

from affgrasp_jax import config as C
from affgrasp_jax.errors import CheckpointError, InputError, Interrupted
from affgrasp_jax.train.checkpoint import Checkpointer
from affgrasp_jax.train.metrics import MetricsLog, StepTimer, progress, truncate_after
from affgrasp_jax.train.wandb_log import WandbLog

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
TENSORBOARD_DIR = "tensorboard"

StepFn = Callable[[Any, Any], tuple[Any, dict[str, jax.Array]]]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class TrainingError(InputError):
    """A run that cannot go on (its loss or gradient stays non-finite); the message names the last good checkpoint."""


@contextlib.contextmanager
def _stop_requests() -> Iterator[Callable[[], str | None]]:
    """While the loop runs, the first SIGTERM or SIGINT is remembered (the function yielded returns
    its name, ``None`` before) and a second one ends the process at once, as it would have without
    the loop. Outside the main thread, where Python cannot take signals, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    received: list[str] = []

    def handle(signum: int, _frame: Any) -> None:
        if received:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        received.append(signal.Signals(signum).name)
        log.warning("%s: stopping after this step (a second signal stops at once)", received[0])

    previous = {signum: signal.signal(signum, handle) for signum in STOP_SIGNALS}
    try:
        yield lambda: received[0] if received else None
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _agreed(request: str | None) -> str | None:
    """The stop request any process of a multi-process run holds (every process calls this at the
    same step, so all of them stop at that step); a single process's own request otherwise."""
    if jax.process_count() == 1:
        return request
    from jax.experimental import multihost_utils

    codes = multihost_utils.process_allgather(np.int32(0 if request is None else signal.Signals[request].value))
    sent = int(np.max(codes))
    return request or (signal.Signals(sent).name if sent else None)


class Batches(Protocol):
    """An iterator whose position can be saved and restored (a grain ``DatasetIterator``)."""

    def __next__(self) -> Any: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """How long a run is and how often it logs, evaluates (0: only at the end) and checkpoints.

    ``max_nonfinite`` skipped (non-finite) steps in a row stop the run. ``tensorboard`` also
    writes the logged figures as TensorBoard event files under ``tensorboard/`` (needs tensorboardX).
    ``wandb`` also logs them to a Weights & Biases run of ``wandb_project`` holding the run's
    config (needs wandb; wandb's files go under ``wandb/``, its run id is kept in ``wandb_run_id``,
    so a resumed run continues the same wandb run). ``wandb_mode``: ``online`` (after ``wandb
    login``), ``offline`` (local files, uploaded later by ``wandb sync``), ``disabled``, or empty:
    wandb's own choice (``WANDB_MODE``, else online). The entity and the rest come from wandb's
    environment variables (``WANDB_ENTITY``, ...).
    """

    steps: int = C.number(ge=1)
    log_every: int = C.number(10, ge=1)
    checkpoint_every: int = C.number(100, ge=1)
    keep_checkpoints: int = C.number(3, ge=1)
    eval_every: int = 0
    max_nonfinite: int = C.number(5, ge=1)
    tensorboard: bool = False
    wandb: bool = False
    wandb_project: str = "affgrasp-jax"
    wandb_mode: Literal["", "online", "offline", "disabled"] = ""


def _set_position(batches: Batches, saved: dict[str, Any]) -> None:
    """Puts ``batches`` where a checkpoint's data state says; ``CheckpointError`` when it cannot."""
    try:
        batches.set_state(saved["iterator"])
        int(saved["skipped_steps"])
    except Exception as err:  # the iterator's own checks raise many kinds
        raise CheckpointError(f"its data-iterator state does not fit this run: {type(err).__name__}: {err}") from err


@dataclasses.dataclass(frozen=True)
class LoopResult:
    """Where a run ended: its ``state``, last ``step``, whether ``stop_after`` ``stopped`` it before
    the end, how many updates were skipped in all, and the mean step time (``None`` when unknown)."""

    state: Any
    step: int
    stopped: bool
    skipped_steps: int
    mean_step_s: float | None


def run_loop(
    cfg: LoopConfig,
    step_fn: StepFn,
    state: Any,
    batches: Batches,
    run_dir: str | Path,
    *,
    prepare: Callable[[Any, int], Any] | None = None,
    schedule: optax.Schedule | None = None,
    evaluate: Callable[[int, Any], None] | None = None,
    stop_after: int | None = None,
    desc: str = "train",
    bar_keys: Sequence[str] = ("loss",),
    step_logs: Sequence[str] = (),
    tables: Callable[[int], dict[str, list[dict[str, Any]]]] | None = None,
) -> LoopResult:
    """Runs (or resumes) ``cfg.steps`` steps of ``step_fn`` in ``run_dir``.

    ``state`` is the fresh state (a pytree of arrays), also the restore target of a checkpoint
    (restored arrays take its shardings). Each step's batch is ``prepare(next(batches), step)``
    (steps count from 1). ``schedule`` adds the learning rate of each logged step to the log.
    ``evaluate(step, state)`` runs every ``cfg.eval_every`` steps and at the end. ``stop_after``
    ends the run after the checkpoint of that step, as an interruption would (no evaluation at
    the end); calling again resumes it. ``step_logs`` are the trainer's own step-keyed JSON-lines
    files in ``run_dir`` (``samples.jsonl``), cut back to the restored step on resume as the
    metrics log is. ``tables(step)``, called after each step while a wandb run logs (``cfg.wandb``),
    gives a few records to log there as tables at that step (name -> records; ``{}``: none), such
    as sampled completions; they go to wandb only.
    """
    run_dir = Path(run_dir)
    wandb = partial(WandbLog, run_dir, C.to_dict(cfg), cfg.wandb_project, cfg.wandb_mode) if cfg.wandb else None
    metrics = MetricsLog(run_dir / METRICS_FILE, run_dir / TENSORBOARD_DIR if cfg.tensorboard else None, wandb)
    with (
        contextlib.closing(metrics),  # also when resuming fails: the wandb run is finished
        Checkpointer(run_dir / CHECKPOINT_DIR, keep=cfg.keep_checkpoints) as ckpt,
        _stop_requests() as requested,
    ):
        start, skipped_total = 0, 0
        if ckpt.latest_step() is not None:
            start, state, saved = ckpt.restore_newest(state, lambda saved: _set_position(batches, saved))
            skipped_total = saved["skipped_steps"]
            log.info("resumed from the checkpoint of step %d in %s", start, ckpt.directory)
        metrics.truncate_after(start)
        if jax.process_index() == 0:
            for name in step_logs:
                truncate_after(run_dir / name, start)
        timer = StepTimer()
        timer.tick()
        bar = progress(cfg.steps, start, desc=desc)
        step, streak = start, 0
        try:
            for step in range(start + 1, cfg.steps + 1):
                batch = next(batches)
                state, values = step_fn(state, batch if prepare is None else prepare(batch, step))
                values = {key: float(value) for key, value in jax.device_get(values).items()}
                seconds = timer.tick()
                bar.update(1)
                skipped = values["skipped"] > 0
                streak = streak + 1 if skipped else 0
                skipped_total += skipped
                if skipped:
                    log.warning(
                        "step %d: non-finite loss or gradient (loss %s), update skipped (%d in a row)",
                        step,
                        values["loss"],
                        streak,
                    )
                if step % cfg.log_every == 0 or step == cfg.steps:
                    lr = {} if schedule is None else {"lr": float(schedule(step - 1))}
                    metrics.write({"step": step, **values, **lr, "skipped_steps": skipped_total, "step_s": seconds})
                    bar.set_postfix({key: f"{values[key]:.4f}" for key in bar_keys if key in values})
                if tables is not None and metrics.logs_tables:
                    metrics.write_tables(step, tables(step))
                if streak >= cfg.max_nonfinite:
                    last = ckpt.latest_step()
                    where = (
                        "no checkpoint was written yet"
                        if last is None
                        else f"the last good checkpoint is step {last} in {ckpt.directory}"
                    )
                    raise TrainingError(
                        f"steps {step - streak + 1}-{step}: {streak} non-finite losses or gradients "
                        f"in a row (max_nonfinite {cfg.max_nonfinite}); {where}"
                    )
                if evaluate is not None and cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
                    evaluate(step, state)
                due = step % cfg.checkpoint_every == 0 or step == cfg.steps or step == stop_after
                interrupted = _agreed(requested())
                if due or interrupted:
                    if skipped:
                        log.warning("step %d: its update was skipped, so its checkpoint is not written", step)
                    else:
                        ckpt.save(step, state, {"iterator": batches.get_state(), "skipped_steps": skipped_total})
                if interrupted:
                    raise Interrupted(interrupted, step, ckpt.directory, saved=not skipped)
                if step == stop_after:
                    break
        finally:
            bar.close()
    stopped = step < cfg.steps
    if evaluate is not None and not stopped:
        evaluate(step, state)
    mean = timer.mean()
    return LoopResult(
        state=state,
        step=step,
        stopped=stopped,
        skipped_steps=skipped_total,
        mean_step_s=None if math.isnan(mean) else mean,
    )
