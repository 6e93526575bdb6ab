"""One image and one instruction -> reasoning, answer and part mask (``affgrasp predict``).

The reasoning segmenter (``segmentation.Segmenter``) answers the instruction on the image; the
run writes the answer and the mask (``predict.json``, ``predict_mask.png``, as
``segmentation.write_result`` writes them) and an overlay of the mask, the answered boxes and
points on the image (``predict_overlay.png``). Every input is a field of ``PredictConfig``, so a
run's saved config repeats it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from affgrasp_jax.config import ConfigError
from affgrasp_jax.data.inspect import draw_overlay
from affgrasp_jax.data.sample import read_image
from affgrasp_jax.grasp import write_png
from affgrasp_jax.segmentation import Segmenter, SegmentConfig, SegmentResult, write_result

STEM = "predict"


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """``affgrasp predict``: the ``image`` file, the ``instruction``, the Qwen2.5-VL checkpoint folder
    ``model`` (with its tokenizer files), the SAM 2 one ``sam``, and how an answer becomes a mask."""

    image: str = ""
    instruction: str = ""
    model: str = ""
    sam: str = ""
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The segmenter's ``result`` and the ``files`` written (``answer``, ``mask``, ``overlay``)."""

    result: SegmentResult
    files: dict[str, Path]


def check_predict(cfg: PredictConfig, needs_checkpoints: bool = True) -> None:
    """Raises ``ConfigError`` naming the missing inputs."""
    missing = [name for name in ("image", "instruction") if not getattr(cfg, name).strip()]
    if needs_checkpoints:
        missing += [name for name in ("model", "sam") if not getattr(cfg, name)]
    if missing:
        raise ConfigError(f"affgrasp predict needs {', '.join(missing)}")


def run_predict(cfg: PredictConfig, out: str | Path, *, segmenter: Segmenter | None = None) -> Prediction:
    """Segments ``cfg.instruction`` on ``cfg.image`` (with ``segmenter``, else one loaded from
    ``cfg.model`` and ``cfg.sam``) and writes the answer, the mask and the overlay into ``out``."""
    check_predict(cfg, needs_checkpoints=segmenter is None)
    image = read_image(Path(cfg.image))  # before the checkpoints: a bad image fails fast
    segmenter = segmenter or Segmenter.from_pretrained(cfg.model, cfg.sam, cfg.segment)
    result = segmenter.segment([image], [cfg.instruction])[0]
    answer, mask = write_result(result, out, instruction=cfg.instruction, stem=STEM)
    boxes = np.asarray([item.box for item in result.items], np.float64).reshape(-1, 4)
    points = np.asarray([item.point for item in result.items], np.float64).reshape(-1, 2)
    overlay = write_png(Path(out) / f"{STEM}_overlay.png", draw_overlay(image, result.mask, boxes, points))
    return Prediction(result=result, files={"answer": answer, "mask": mask, "overlay": overlay})
