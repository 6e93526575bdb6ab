"""What a run records: metrics log, step timer, curve plot, progress bar."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from affgrasp_jax.train.metrics import MetricsLog, StepTimer, plot_curves, progress, read_metrics
from tests.helpers.tensorboard_events import read_scalars


def test_metrics_log_appends_and_truncates_for_a_resume(tmp_path):
    log = MetricsLog(tmp_path / "run" / "metrics.jsonl")
    for step in range(1, 6):
        log.write({"step": step, "loss": np.float32(1.0 / step)})
    assert [r["step"] for r in read_metrics(log.path)] == [1, 2, 3, 4, 5]
    assert read_metrics(log.path)[1]["loss"] == pytest.approx(0.5)
    log.truncate_after(3)
    log.write({"step": 4, "loss": 9.0})
    assert [(r["step"], r["loss"]) for r in read_metrics(log.path)][-2:] == [(3, pytest.approx(1 / 3)), (4, 9.0)]
    assert read_metrics(tmp_path / "absent.jsonl") == []


def test_step_timer_leaves_out_the_first_mark_and_the_compile_step():
    timer = StepTimer()
    assert math.isnan(timer.tick())
    assert math.isnan(timer.mean())
    for _ in range(3):
        assert timer.tick() >= 0
    assert len(timer.times) == 3
    assert timer.mean() == pytest.approx(sum(timer.times[1:]) / 2)


def test_plot_writes_a_png_with_one_panel_per_present_key(tmp_path):
    records = [{"step": s, "loss": 1 / s, "train_iou": s / 10} for s in range(1, 8)]
    path = plot_curves(records, tmp_path / "curves.png", ["loss", "train_iou", "absent"], title="t")
    image = cv2.imread(str(path))
    assert image is not None and image.shape[1] > image.shape[0]  # two panels side by side
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_curves(records, tmp_path / "none.png", ["absent"])


def test_progress_bar_starts_part_way():
    bar = progress(10, initial=4)
    bar.update(1)
    assert bar.n == 5 and bar.total == 10
    bar.close()


def test_metrics_log_writes_tensorboard_scalars(tmp_path):
    pytest.importorskip("tensorboardX")
    log = MetricsLog(tmp_path / "metrics.jsonl", tensorboard_dir=tmp_path / "tb")
    for step in (1, 2):
        log.write({"step": step, "loss": 1.0 / step, "reward/accuracy": 0.25 * step, "note": "text is not a scalar"})
    log.close()
    assert read_scalars(tmp_path / "tb") == [
        (1, "loss", 1.0),
        (1, "reward/accuracy", 0.25),
        (2, "loss", 0.5),
        (2, "reward/accuracy", 0.5),
    ]


def test_tensorboard_without_tensorboardx_says_what_to_install(tmp_path, monkeypatch):
    import sys

    from affgrasp_jax.errors import MissingDependency

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # as if it were not installed
    with pytest.raises(MissingDependency, match=r"pip install 'affgrasp-jax\[tensorboard\]'"):
        MetricsLog(tmp_path / "metrics.jsonl", tensorboard_dir=tmp_path / "tb")


def test_only_the_first_process_draws_the_progress_bar(monkeypatch):
    import jax

    from affgrasp_jax.train.metrics import progress

    assert not progress(10).disable
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    bar = progress(10, 3)
    bar.update(2)
    bar.set_postfix({"loss": "0.1"})
    bar.close()  # what the run loop calls: all of it a no-op
    assert bar.disable
