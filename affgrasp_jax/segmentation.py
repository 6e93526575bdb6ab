"""Reasoning segmentation: image + instruction -> Qwen2.5-VL answer -> boxes/points -> SAM 2 mask.

The model sees the image resized to a fixed ``input_size`` square (840 as the peers use), so its
answer's coordinates live in that square; they are mapped back to the image with
``int(v * W / S + 0.5)``. SAM 2 then runs on the original image, prompted per answered object with
its box and one positive point (or, as ``sam_prompt`` says, the box or the point alone); the best
of its three masks is kept and the masks of all objects are OR-ed. Coordinates outside the model's
square are clipped to its edges first. An answer that does not parse, or holds no usable item, is
not an error: its result has an empty mask and a ``failed`` reason, so an evaluation scores it as a
miss and carries on.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence

import numpy as np

from affgrasp_jax.data.box_points import box_fill_predictor, to_image_coords
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.rl.parsing import answer_content, parse_responses, thinking_format_ok

if TYPE_CHECKING:  # jax is imported only where a model runs
    from jax.sharding import Mesh


@dataclasses.dataclass(frozen=True)
class SegmentItem:
    """One answered object: ``box`` (x1, y1, x2, y2) and ``point`` (x, y) in image pixels, the
    answer's labels (lower-cased) and the predicted IoU ``score`` of its SAM 2 mask."""

    box: tuple[int, int, int, int]
    point: tuple[int, int]
    aff_methods: tuple[str, ...] = ()
    aff_parts: tuple[str, ...] = ()
    score: float = float("nan")


@dataclasses.dataclass(frozen=True)
class SegmentResult:
    """One image's outcome: the response text, its usable items, the OR-ed ``mask`` (H, W) bool at
    the image's size and the per-item ``masks`` (K, H, W). ``failed`` says why the mask is empty
    when the answer gave nothing to segment (None otherwise); ``dropped`` counts answer items
    without a box of 4 and a point of 2 finite numbers; ``format_ok`` is the think/answer check."""

    response: str
    items: list[SegmentItem]
    mask: np.ndarray
    masks: np.ndarray
    failed: str | None
    dropped: int = 0
    format_ok: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no masks): response, items, failure reason, counts."""
        return {
            "response": self.response,
            "failed": self.failed,
            "format_ok": self.format_ok,
            "dropped_items": self.dropped,
            "mask_pixels": int(self.mask.sum()),
            "items": [dataclasses.asdict(item) for item in self.items],
        }


Generate = Callable[[Sequence[np.ndarray], Sequence[str]], list[str]]
"""Images (H, W, 3) uint8 and user-turn texts -> one response text each."""


class MaskPredictor(Protocol):
    """What the segmenter needs of SAM 2 (``models.sam2.predictor.Sam2Predictor`` provides it)."""

    def predict(
        self,
        images: Sequence[np.ndarray],
        boxes: Sequence[np.ndarray] | None,
        points: Sequence[np.ndarray] | None = None,
        *,
        union: bool = False,
    ) -> list[Any]: ...


class BoxFillPredictor:
    """A ``MaskPredictor`` with no model: each object's mask is its filled box (``data.box_points.box_fill_predictor``).

    With it a ``Segmenter`` scores the answered boxes alone, as the box floors of ``eval.floors`` are scored.
    """

    def predict(
        self,
        images: Sequence[np.ndarray],
        boxes: Sequence[np.ndarray] | None,
        points: Sequence[np.ndarray] | None = None,
        *,
        union: bool = False,
    ) -> list[Any]:
        from affgrasp_jax.models.sam2.predictor import Prediction

        if boxes is None:
            raise ValueError("BoxFillPredictor needs the boxes: prompt with box_point or box")
        results = []
        for image, image_boxes in zip(images, boxes):
            masks = box_fill_predictor(image, np.asarray(image_boxes).reshape(-1, 4), np.zeros((0, 2)))
            results.append(Prediction(masks, np.ones(len(masks), np.float32), masks.any(axis=0) if union else None))
        return results


def sam_masks(
    predictor: MaskPredictor,
    images: Sequence[np.ndarray],
    boxes: Sequence[np.ndarray],
    points: Sequence[np.ndarray],
    prompt: str = "box_point",
) -> list[Any]:
    """SAM 2's predictions (masks, scores, union) for each image's objects, ``boxes[i]`` (K, 4) and
    ``points[i]`` (K, 2) in image pixels, prompted with both or one of them as ``prompt``
    (``SegmentConfig.sam_prompt``) says. When no image has an object SAM 2 does not run: every
    union is empty."""
    if not any(len(b) for b in boxes):
        from affgrasp_jax.models.sam2.predictor import Prediction

        return [
            Prediction(np.zeros((0, *image.shape[:2]), bool), np.zeros(0, np.float32), np.zeros(image.shape[:2], bool))
            for image in images
        ]
    return predictor.predict(
        images, None if prompt == "point" else boxes, None if prompt == "box" else points, union=True
    )


class Segmenter:
    """Instruction-conditioned masks: ``generate`` answers, ``predictor`` (SAM 2) segments.

    ``generate`` is any callable of the ``Generate`` shape, so the pipeline runs the same with a
    real model (``from_pretrained``) or with fixed responses.
    """

    def __init__(self, generate: Generate, predictor: MaskPredictor, config: SegmentConfig = SegmentConfig()) -> None:
        self.generate, self.predictor, self.config = generate, predictor, config

    @classmethod
    def from_pretrained(
        cls,
        qwen_folder: str | Path,
        sam_folder: str | Path,
        config: SegmentConfig = SegmentConfig(),
        mesh: Mesh | None = None,
        adapters: str | Path = "",
    ) -> "Segmenter":
        """A Qwen2.5-VL checkpoint folder (with tokenizer files) and a SAM 2 checkpoint folder; the
        Qwen2.5-VL answers run on ``mesh`` when one is given (``QwenResponder``). ``adapters``, a PEFT
        folder of LoRA adapters for the Qwen2.5-VL, is loaded onto it and merged."""
        from affgrasp_jax.models.hf_checkpoint import read_adapter_config
        from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
        from affgrasp_jax.models.sam2 import Sam2Model
        from affgrasp_jax.models.sam2.predictor import Sam2Predictor

        # the folders are checked before the (large) Qwen2.5-VL weights are read
        for name, folder in (("Qwen2.5-VL", qwen_folder), ("SAM 2", sam_folder)):
            if not (Path(folder) / "config.json").is_file():
                raise CheckpointError(f"{name} checkpoint folder {folder} has no config.json")
        if adapters:
            read_adapter_config(adapters)
        return cls(
            QwenResponder.from_pretrained(qwen_folder, config, mesh, adapters),
            Sam2Predictor(Sam2Model.from_pretrained(sam_folder)),
            config,
        )

    def segment(self, images: Sequence[np.ndarray], instructions: Sequence[str]) -> list[SegmentResult]:
        """One ``SegmentResult`` per (image (H, W, 3) uint8, instruction) pair, in order."""
        if len(images) != len(instructions):
            raise ValueError(f"{len(images)} images need as many instructions, got {len(instructions)}")
        for i, image in enumerate(images):
            image = np.asarray(image)
            if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
                raise ValueError(f"images[{i}] must be a uint8 (H, W, 3) array, got {image.dtype} {image.shape}")
        results: list[SegmentResult] = []
        step = self.config.batch_size
        for start in range(0, len(images), step):
            chunk = [np.asarray(image) for image in images[start : start + step]]
            texts = [self.config.prompt(instruction) for instruction in instructions[start : start + step]]
            responses = self.generate(chunk, texts)
            if len(responses) != len(chunk):
                raise ValueError(f"the generator returned {len(responses)} responses for {len(chunk)} prompts")
            results.extend(self._segment_responses(chunk, responses))
        return results

    def _segment_responses(self, images: list[np.ndarray], responses: Sequence[str]) -> list[SegmentResult]:
        vocab: dict[str, int] = {}
        parsed = parse_responses(
            responses, schema=self.config.schema, max_items=self.config.max_items, max_sentences=1, label_vocab=vocab
        )
        labels = {index: _label_values(key) for key, index in vocab.items()}
        prompts, failures, dropped = [], [], []
        for b, (image, response) in enumerate(zip(images, responses)):
            count = int(parsed.item_count[b])
            boxes, points = parsed.boxes[b, :count], parsed.points[b, :count]
            usable = parsed.coords_ok[b, :count] & np.isfinite(boxes).all(1) & np.isfinite(points).all(1)
            # Values inside the model's square map exactly as the peers map them; values outside it
            # are clipped to its edges, so that any finite answer gives an integer prompt on the image.
            boxes, points = (
                np.clip(np.where(usable[:, None], v, 0), 0, self.config.input_size) for v in (boxes, points)
            )
            failures.append(_failure(response, bool(parsed.answer_parsed[b]), count, int(usable.sum())))
            dropped.append(int(count - usable.sum()))
            size = (image.shape[1], image.shape[0])  # (W, H)
            kept = np.flatnonzero(usable)
            items = [
                SegmentItem(
                    box=tuple(int(v) for v in to_image_coords(boxes[k], size, self.config.input_size)),
                    point=tuple(int(v) for v in to_image_coords(points[k], size, self.config.input_size)),
                    aff_methods=labels.get(int(parsed.method_ids[b, k]), ()),
                    aff_parts=labels.get(int(parsed.part_ids[b, k]), ()),
                )
                for k in kept
            ]
            prompts.append(items)
        predictions = sam_masks(
            self.predictor,
            images,
            [np.asarray([item.box for item in items], np.float32).reshape(-1, 4) for items in prompts],
            [np.asarray([item.point for item in items], np.float32).reshape(-1, 2) for items in prompts],
            self.config.sam_prompt,
        )
        return [
            SegmentResult(
                response=response,
                items=[dataclasses.replace(item, score=float(s)) for item, s in zip(items, prediction.scores)],
                mask=prediction.union,
                masks=prediction.masks,
                failed=failure,
                dropped=lost,
                format_ok=thinking_format_ok(response),
            )
            for response, items, prediction, failure, lost in zip(responses, prompts, predictions, failures, dropped)
        ]


def _label_values(key: str) -> tuple[str, ...]:
    """The labels of a canonical label key of ``rl.parsing`` (one text, or sorted texts joined by '|')."""
    return tuple(key.split("|")) if key else ()


def _failure(response: str, parsed: bool, count: int, usable: int) -> str | None:
    """Why an answer yields no mask, or None when at least one item is usable."""
    if usable:
        return None
    if answer_content(response) is None:
        return "no <answer>...</answer> block in the response"
    if not parsed:
        return "the answer is not valid JSON"
    if not count:
        return "the answer holds no items"
    return "no answer item has a box of 4 and a point of 2 finite numbers"


def write_result(
    result: SegmentResult,
    folder: str | Path,
    *,
    instruction: str,
    stem: str = "segment",
    extra: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Writes ``{stem}.json`` (instruction + ``to_dict`` + the ``extra`` keys) and ``{stem}_mask.png``
    (0/255) into ``folder``."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    report, mask = folder / f"{stem}.json", folder / f"{stem}_mask.png"
    report.write_text(json.dumps({"instruction": instruction, **result.to_dict(), **(extra or {})}, indent=2) + "\n")
    if not cv2.imwrite(str(mask), result.mask.astype(np.uint8) * 255):
        raise OSError(f"could not write {mask}")
    return report, mask
