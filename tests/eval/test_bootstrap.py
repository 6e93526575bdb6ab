"""Bootstrap intervals over scenes: a row's mean gIoU over subsets, and the paired difference of two rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affgrasp_jax.eval.bootstrap import difference_interval, mean_interval, scene_ious


def _row(values: dict[str, list[float]]) -> dict[str, tuple[list[str], np.ndarray]]:
    return {s: ([f"{s}-{i}" for i in range(len(v))], np.asarray(v)) for s, v in values.items()}


def test_a_row_figure_is_the_mean_of_its_subsets_and_its_interval_holds_it():
    rng = np.random.default_rng(1)
    row = _row({"easy": list(rng.uniform(0.4, 1.0, 128)), "hard": list(rng.uniform(0.0, 0.6, 64))})
    mean, low, high = mean_interval(row)
    assert mean == pytest.approx((row["easy"][1].mean() + row["hard"][1].mean()) / 2)
    assert low < mean < high and high - low < 0.1
    # a constant row has no spread; more scenes, a narrower interval
    assert mean_interval(_row({"a": [0.5] * 10}))[1:] == (0.5, 0.5)
    wide = mean_interval(_row({"easy": list(row["easy"][1][:16]), "hard": list(row["hard"][1][:16])}))
    assert wide[2] - wide[1] > high - low


def test_a_paired_difference_sees_a_shift_the_rows_own_spreads_hide():
    rng = np.random.default_rng(2)
    before = rng.uniform(0.0, 1.0, 128)
    after = np.clip(before + 0.03, 0, 1)  # every scene a little better
    diff, low, high = difference_interval(_row({"s": list(after)}), _row({"s": list(before)}))
    assert diff == pytest.approx(after.mean() - before.mean()) and 0 < low <= diff <= high
    a, b = mean_interval(_row({"s": list(after)})), mean_interval(_row({"s": list(before)}))
    assert a[1] < b[2]  # unpaired, the two rows' intervals overlap
    same = difference_interval(_row({"s": list(before)}), _row({"s": list(before)}))
    assert same == (0.0, 0.0, 0.0)


def test_rows_on_other_scenes_cannot_be_paired_and_empty_subsets_are_refused():
    with pytest.raises(ValueError, match="same subsets and scenes"):
        difference_interval(_row({"s": [0.1, 0.2]}), {"s": (["x", "y"], np.asarray([0.1, 0.2]))})
    with pytest.raises(ValueError, match="at least one"):
        mean_interval({"s": ([], np.asarray([]))})


def test_scene_ious_read_the_evaluations_per_scene_records(tmp_path):
    (tmp_path / "samples").mkdir()
    lines = [json.dumps({"id": f"scene-{i}", "iou": i / 4}) for i in range(3)]
    (tmp_path / "samples" / "synth_easy.jsonl").write_text("\n".join(lines) + "\n")
    ids, ious = scene_ious(tmp_path, ["synth_easy"])["synth_easy"]
    assert ids == ["scene-0", "scene-1", "scene-2"] and ious.tolist() == [0.0, 0.25, 0.5]
    with pytest.raises(FileNotFoundError, match="synth_hard"):
        scene_ious(tmp_path, ["synth_hard"])
