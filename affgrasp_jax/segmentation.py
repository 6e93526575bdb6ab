"""Reasoning segmentation: image + instruction -> Qwen2.5-VL answer -> boxes/points -> SAM 2 mask.

The model sees the image resized to a fixed ``input_size`` square (840 as the peers use), so its
answer's coordinates live in that square; they are mapped back to the image with
``int(v * W / S + 0.5)``. SAM 2 then runs on the original image, prompted per answered object with
its box and one positive point (or, as ``sam_prompt`` says, the box or the point alone); the best
of its three masks is kept and the masks of all objects are OR-ed. Coordinates outside the model's square are clipped to its edges first. An answer that
does not parse, or holds no usable item, is not an error: its result has an empty mask and a
``failed`` reason, so an evaluation scores it as a miss and carries on.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal, Protocol, Sequence

import numpy as np

from affgrasp_jax.config import ConfigError, preset, register_preset
from affgrasp_jax.data.prompts import box_fill_predictor, to_image_coords
from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.rl.parsing import answer_content, parse_responses, thinking_format_ok

if TYPE_CHECKING:  # jax is imported only where a model runs
    from jax.sharding import Mesh

    from affgrasp_jax.train.sharding import MeshConfig

# Placeholders of ``SegmentConfig.prompt_template``, replaced literally (the template's JSON braces
# need no escaping).
INSTRUCTION, SIZE = "{instruction}", "{size}"

PAPER_TEMPLATE = (
    "{instruction}\n"
    "Work out which part of which object in the image the instruction is about and how a robot "
    "hand should use it. Reason it through step by step inside <think> </think>. Then, inside "
    "<answer> </answer>, give a JSON list with one entry per object part to act on: "
    '{"bbox": [x1, y1, x2, y2], "point": [x, y], "aff_methods": [...], "aff_parts": [...]}. '
    "The box tightly encloses the part, the point lies on the part, both in pixels of the "
    "{size} x {size} image; aff_methods names the actions (such as grasp, pull, hold) and "
    "aff_parts the parts (such as handle, lid, whole). Reply in this form: "
    "<think>your reasoning</think><answer>[{\"bbox\": [120, 200, 310, 400], \"point\": [215, 300], "
    '"aff_methods": ["grasp"], "aff_parts": ["handle"]}]</answer>'
)

VISIONREASONER_TEMPLATE = (
    "{instruction}\n"
    "Find every object the instruction refers to. Reason it through step by step inside "
    "<think> </think>, then list each object inside <answer> </answer> as JSON: "
    '[{"bbox_2d": [x1, y1, x2, y2], "point_2d": [x, y]}, ...], in pixels of the {size} x {size} '
    "image, with the point on the object. Reply in this form: <think>your reasoning</think>"
    '<answer>[{"bbox_2d": [50, 80, 260, 300], "point_2d": [150, 190]}]</answer>'
)


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    """How an instruction becomes a mask.

    ``prompt_template`` is the user turn after the image; ``{instruction}`` and ``{size}`` (the
    ``input_size``) are replaced in it. ``schema`` names the answer's keys (``paper``: ``bbox``,
    ``point``, ``aff_methods``, ``aff_parts``; ``visionreasoner``: ``bbox_2d``, ``point_2d``).
    Decoding is greedy; ``max_new_tokens`` bounds the reasoning plus the answer. ``batch_size``
    images go through the model together; ``dtype`` (e.g. ``bfloat16``) overrides the Qwen
    checkpoint's compute dtype. ``sam_prompt`` is what SAM 2 is given per object: its box and point
    (``box_point``, as the peers do), or the ``box`` or the ``point`` alone (the paper's ablations).
    """

    input_size: int = 840
    max_new_tokens: int = 1024
    schema: Literal["paper", "visionreasoner"] = "paper"
    prompt_template: str = PAPER_TEMPLATE
    max_items: int = 16
    batch_size: int = 4
    dtype: str | None = None
    sam_prompt: Literal["box_point", "box", "point"] = "box_point"

    def __post_init__(self) -> None:
        if self.input_size <= 0 or self.input_size % 28:
            raise ConfigError(f"input_size must be a positive multiple of 28 (patch 14 x merge 2), got {self.input_size}")
        if self.max_new_tokens < 1 or self.max_items < 1 or self.batch_size < 1:
            raise ConfigError("max_new_tokens, max_items and batch_size must be >= 1, got "
                              f"{self.max_new_tokens}, {self.max_items}, {self.batch_size}")
        if INSTRUCTION not in self.prompt_template:
            raise ConfigError(f"prompt_template must contain {INSTRUCTION}")

    def prompt(self, instruction: str) -> str:
        """The user-turn text for ``instruction``."""
        return self.prompt_template.replace(INSTRUCTION, instruction).replace(SIZE, str(self.input_size))


register_preset(SegmentConfig, "paper")(SegmentConfig)
register_preset(SegmentConfig, "visionreasoner")(
    lambda: SegmentConfig(schema="visionreasoner", prompt_template=VISIONREASONER_TEMPLATE)
)
# A short token budget: checks that a checkpoint loads and runs, not how well it answers.
register_preset(SegmentConfig, "smoke")(lambda: SegmentConfig(max_new_tokens=32, batch_size=1))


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

    def predict(self, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray] | None,
                points: Sequence[np.ndarray] | None = None, *, union: bool = False) -> list[Any]: ...


class BoxFillPredictor:
    """A ``MaskPredictor`` with no model: each object's mask is its filled box (``data.prompts.box_fill_predictor``).

    With it a ``Segmenter`` scores the answered boxes alone, as the box floors of ``eval.floors`` are scored.
    """

    def predict(self, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray] | None,
                points: Sequence[np.ndarray] | None = None, *, union: bool = False) -> list[Any]:
        from affgrasp_jax.models.sam2.predictor import Prediction

        if boxes is None:
            raise ValueError("BoxFillPredictor needs the boxes: prompt with box_point or box")
        results = []
        for image, image_boxes in zip(images, boxes):
            masks = box_fill_predictor(image, np.asarray(image_boxes).reshape(-1, 4), np.zeros((0, 2)))
            results.append(Prediction(masks, np.ones(len(masks), np.float32), masks.any(axis=0) if union else None))
        return results


def sam_masks(predictor: MaskPredictor, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray],
              points: Sequence[np.ndarray], prompt: str = "box_point") -> list[Any]:
    """SAM 2's predictions (masks, scores, union) for each image's objects, ``boxes[i]`` (K, 4) and
    ``points[i]`` (K, 2) in image pixels, prompted with both or one of them as ``prompt``
    (``SegmentConfig.sam_prompt``) says. When no image has an object SAM 2 does not run: every
    union is empty."""
    if not any(len(b) for b in boxes):
        from affgrasp_jax.models.sam2.predictor import Prediction

        return [Prediction(np.zeros((0, *image.shape[:2]), bool), np.zeros(0, np.float32), np.zeros(image.shape[:2], bool))
                for image in images]
    return predictor.predict(images, None if prompt == "point" else boxes, None if prompt == "box" else points,
                             union=True)


def local_mesh(cfg: MeshConfig) -> Mesh:
    """The mesh of ``cfg`` over this process's devices (``jax.local_devices()``), for ``QwenResponder``.

    Several processes of an evaluation answer disjoint rows, so each has a mesh of its own. Any
    batch fits: ``QwenResponder`` pads its rows to the mesh's data axes.
    """
    import jax

    from affgrasp_jax.train.sharding import build_mesh, check_no_tensor_axis

    check_no_tensor_axis(cfg, "the answers are split over data and fsdp")
    return build_mesh(cfg, 0, jax.local_devices())  # batch size 0: every data-parallel size divides it


def mesh_summary(mesh: Mesh) -> dict[str, int]:
    """What a report says of ``mesh``: its ``data``, ``fsdp`` and ``tensor`` sizes and its ``devices``."""
    return {**{axis: int(size) for axis, size in mesh.shape.items()}, "devices": int(mesh.devices.size)}


class QwenResponder:
    """Greedy Qwen2.5-VL responses to (image, text) pairs, images resized to ``input_size`` squares.

    Without a ``mesh`` the model runs where its weights were loaded. With one, the weights are
    placed on it (replicated, or split over ``fsdp``: ``train.sharding.place_state``) and the
    rows of a call are split over ``data`` x ``fsdp``; a call whose rows do not divide them is
    padded with copies of its last row, whose answers are dropped (greedy rows do not depend on
    one another).
    """

    def __init__(self, model: Any, tokenizer: Any, config: SegmentConfig, mesh: Mesh | None = None) -> None:
        from flax import nnx

        from affgrasp_jax.models.qwen2_5_vl.processing import ImageProcessorConfig
        from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig, for_tokenizer
        from affgrasp_jax.train.sharding import data_parallel_size, place_state

        graphdef, self.state = nnx.split(model)
        self.mesh = mesh
        self.rows_multiple = 1
        if mesh is not None:
            self.state = place_state(self.state, mesh)
            self.rows_multiple = data_parallel_size(mesh)
        sampler = for_tokenizer(dataclasses.replace(preset(SamplerConfig, "greedy"), max_new_tokens=config.max_new_tokens),
                                tokenizer)
        self.engine = RolloutEngine(graphdef, model.config, sampler, mesh)
        self.tokenizer = tokenizer
        self.images = ImageProcessorConfig(fixed_size=(config.input_size, config.input_size))
        self.merge_size = model.config.vision.spatial_merge_size

    def update(self, model: Any) -> None:
        """Answers with ``model``'s weights (the same architecture) from now on, without recompiling."""
        from flax import nnx

        from affgrasp_jax.train.sharding import place_state

        state = nnx.state(model)
        self.state = state if self.mesh is None else place_state(state, self.mesh)

    @classmethod
    def from_pretrained(cls, folder: str | Path, config: SegmentConfig, mesh: Mesh | None = None) -> "QwenResponder":
        """The model and tokenizer (with its chat template) of a checkpoint folder, on ``mesh`` if given."""
        from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration
        from affgrasp_jax.models.qwen2_5_vl.processing import load_tokenizer

        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder, dtype=config.dtype)
        return cls(model, load_tokenizer(folder), config, mesh)

    def __call__(self, images: Sequence[np.ndarray], texts: Sequence[str]) -> list[str]:
        from affgrasp_jax.models.qwen2_5_vl.processing import chat_prompt, encode_prompts, process_images

        count = len(texts)
        # Padding to the data axes keeps every call split over all of them (the engine would
        # replicate rows that do not divide) and gives short last batches one shape.
        extra = -count % self.rows_multiple
        if count and extra:
            images, texts = [*images, *[images[-1]] * extra], [*texts, *[texts[-1]] * extra]
        pixels = process_images(images, self.images)
        prompts = [chat_prompt(self.tokenizer, [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}])
                   for text in texts]
        batch = encode_prompts(self.tokenizer, prompts, pixels["image_grid_thw"], merge_size=self.merge_size)
        rollout = self.engine.generate(self.state, batch["input_ids"], batch["attention_mask"], pixels["pixel_values"],
                                       pixels["image_grid_thw"], tokenizer=self.tokenizer)
        return list(rollout.text)[:count]


class Segmenter:
    """Instruction-conditioned masks: ``generate`` answers, ``predictor`` (SAM 2) segments.

    ``generate`` is any callable of the ``Generate`` shape, so the pipeline runs the same with a
    real model (``from_pretrained``) or with fixed responses.
    """

    def __init__(self, generate: Generate, predictor: MaskPredictor, config: SegmentConfig = SegmentConfig()) -> None:
        self.generate, self.predictor, self.config = generate, predictor, config

    @classmethod
    def from_pretrained(cls, qwen_folder: str | Path, sam_folder: str | Path,
                        config: SegmentConfig = SegmentConfig(), mesh: Mesh | None = None) -> "Segmenter":
        """A Qwen2.5-VL checkpoint folder (with tokenizer files) and a SAM 2 checkpoint folder; the
        Qwen2.5-VL answers run on ``mesh`` when one is given (``QwenResponder``)."""
        from affgrasp_jax.models.sam2 import Sam2Model
        from affgrasp_jax.models.sam2.predictor import Sam2Predictor

        # both folders are checked before the (large) Qwen2.5-VL weights are read
        for name, folder in (("Qwen2.5-VL", qwen_folder), ("SAM 2", sam_folder)):
            if not (Path(folder) / "config.json").is_file():
                raise CheckpointError(f"{name} checkpoint folder {folder} has no config.json")
        return cls(QwenResponder.from_pretrained(qwen_folder, config, mesh), Sam2Predictor(Sam2Model.from_pretrained(sam_folder)), config)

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
        parsed = parse_responses(responses, schema=self.config.schema, max_items=self.config.max_items,
                                 max_sentences=1, label_vocab=vocab)
        labels = {index: _label_values(key) for key, index in vocab.items()}
        prompts, failures, dropped = [], [], []
        for b, (image, response) in enumerate(zip(images, responses)):
            count = int(parsed.item_count[b])
            boxes, points = parsed.boxes[b, :count], parsed.points[b, :count]
            usable = parsed.coords_ok[b, :count] & np.isfinite(boxes).all(1) & np.isfinite(points).all(1)
            # Values inside the model's square map exactly as the peers map them; values outside it
            # are clipped to its edges, so that any finite answer gives an integer prompt on the image.
            boxes, points = (np.clip(np.where(usable[:, None], v, 0), 0, self.config.input_size) for v in (boxes, points))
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
            self.predictor, images, [np.asarray([item.box for item in items], np.float32).reshape(-1, 4) for items in prompts],
            [np.asarray([item.point for item in items], np.float32).reshape(-1, 2) for items in prompts],
            self.config.sam_prompt)
        return [
            SegmentResult(
                response=response,
                items=[dataclasses.replace(item, score=float(s)) for item, s in zip(items, prediction.scores)],
                mask=prediction.union, masks=prediction.masks, failed=failure, dropped=lost,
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


def write_result(result: SegmentResult, folder: str | Path, *, instruction: str, stem: str = "segment",
                 extra: dict[str, Any] | None = None) -> tuple[Path, Path]:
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
