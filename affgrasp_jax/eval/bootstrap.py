"""Bootstrap intervals over scenes: a row's mean gIoU over subsets, and the difference of two rows.

A row's figure is the plain mean over its subsets of each subset's gIoU (the mean of its scenes'
IoUs), as the RAGNet tables average subsets. The bootstrap resamples each subset's scenes with
replacement (strata of their own sizes) and reads the 2.5th and 97.5th percentiles of the
figure over the draws. Two rows scored on the same scenes are compared paired: each draw takes
the same scenes for both, so the interval of their difference is not the spread of two
independent rows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

SceneIoUs = Mapping[str, tuple[Sequence[str], np.ndarray]]  # subset -> (scene ids, IoUs)


def scene_ious(eval_dir: str | Path, subsets: Sequence[str]) -> dict[str, tuple[list[str], np.ndarray]]:
    """Each subset's scene ids and IoUs from ``affgrasp eval``'s ``samples/<subset>.jsonl`` in ``eval_dir``."""
    out = {}
    for subset in subsets:
        path = Path(eval_dir) / "samples" / f"{subset}.jsonl"
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: {eval_dir} holds no per-scene scores of {subset}")
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        out[subset] = ([str(r["id"]) for r in rows], np.asarray([float(r["iou"]) for r in rows]))
    return out


def _draws(sizes: Sequence[int], draws: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, n, (draws, n)) for n in sizes]


def _figure(ious: Sequence[np.ndarray], picks: Sequence[np.ndarray]) -> np.ndarray:
    """The mean over subsets of each subset's mean IoU, per draw."""
    return np.mean([values[idx].mean(axis=1) for values, idx in zip(ious, picks)], axis=0)


def _interval(estimate: float, figures: np.ndarray, level: float) -> tuple[float, float, float]:
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(figures, [tail, 100 - tail])
    return float(estimate), float(low), float(high)


def mean_interval(row: SceneIoUs, level: float = 0.95, draws: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """(mean gIoU over the subsets, low, high) of one row."""
    ious = [np.asarray(values) for _, values in row.values()]
    if not ious or any(v.size == 0 for v in ious):
        raise ValueError("every subset needs at least one scored scene")
    estimate = float(np.mean([v.mean() for v in ious]))
    return _interval(estimate, _figure(ious, _draws([v.size for v in ious], draws, seed)), level)


def difference_interval(
    after: SceneIoUs, before: SceneIoUs, level: float = 0.95, draws: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """(mean gIoU of ``after`` minus ``before``, low, high), the two rows resampled on the same scenes.

    ``ValueError`` when the rows were not scored on the same subsets and scenes in the same order.
    """
    if list(after) != list(before) or any(list(after[s][0]) != list(before[s][0]) for s in after):
        raise ValueError("a paired difference needs both rows scored on the same subsets and scenes")
    a = [np.asarray(after[s][1]) for s in after]
    b = [np.asarray(before[s][1]) for s in after]
    picks = _draws([v.size for v in a], draws, seed)
    estimate = float(np.mean([x.mean() for x in a]) - np.mean([y.mean() for y in b]))
    return _interval(estimate, _figure(a, picks) - _figure(b, picks), level)
