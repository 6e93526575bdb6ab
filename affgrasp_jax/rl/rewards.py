"""GRPO rewards: thinking format, answer format, accuracy, non-repeat, an affordance-label term and a
dense box IoU term.

Two layers:

- ``score(responses, targets, image_sizes, cfg)``: the one call for any trainer. It parses the
  texts in Python (``parsing.parse_responses``), pads the batch to a bucket size so that only a
  handful of programs are ever compiled, runs one jitted vectorised call and returns NumPy arrays.
- ``reward_components`` and the per-component functions: pure ``jax.jit``-able functions over the
  parsed arrays, vectorised over the batch, for JAX users who parse elsewhere.

The presets: ``paper`` follows the paper's text, ``visionreasoner`` the public reward code of
VisionReasoner / Seg-Zero (``REFERENCE.md`` section 2).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Literal, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from affgrasp_jax.config import ConfigError, register_preset
from affgrasp_jax.config import preset as _preset
from affgrasp_jax.padding import pow2_bucket
from affgrasp_jax.rl.assignment import linear_sum_assignment
from affgrasp_jax.rl.extra_rewards import check_spec, extra_scores
from affgrasp_jax.rl.parsing import ParsedResponses, TargetArrays, encode_targets, parse_responses

COMPONENTS = ("thinking_format", "answer_format", "accuracy", "non_repeat", "affordance", "box_iou")

# Batches are padded to a power of two between these sizes; larger ones run in chunks. The item
# and sentence axes are cut to a power of two that holds the batch's longest (at least these),
# so that 1-4 items do not pay for a 16 x 16 assignment.
_MIN_BUCKET, _MAX_BUCKET = 8, 4096
_MIN_ITEMS, _MIN_SENTENCES = 4, 64


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """How each reward component is computed and weighted. The defaults are the ``paper`` preset.

    Answer format ``schema``: 1 when the answer holds at least one item and every item has exactly
    the schema's keys, the right types and its box and point inside the image; else 0.
    Answer format ``visionreasoner``: per item +1 for a 4-list box and +1 for a 2-list point,
    divided by the item count (0..2).
    Accuracy: matched one-to-one (optimal assignment) between predicted and true items; each
    criterion a matched pair meets adds ``1 / max(N, K)``: box IoU > ``iou_threshold``, box L1
    < ``box_l1_threshold`` and point distance < ``point_threshold``. Those two are pixels of an image
    whose longer side is ``threshold_size`` (0: of any image): with it set they scale with each
    image's longer side, so the paper's 10 px and 30 px at 840 px are 1.33 px and 4 px at 112 px.
    ``box_iou`` (weight ``w_box_iou``) is the matched pairs' box IoU itself, 0..1: a reward that
    grows with every pixel a box gains, where the accuracy's thresholds pay in steps.
    ``extra``: the user's own reward functions (``module:function`` or ``file.py:function``, TRL's
    convention: ``rl.extra_rewards``), weighted by ``extra_weights`` (empty: 1 each) into the total.
    """

    schema: Literal["paper", "visionreasoner"] = "paper"
    single_object: bool = True  # a lone JSON object answers as a one-item list
    answer_format: Literal["schema", "visionreasoner"] = "schema"
    max_items: int = 16
    max_sentences: int = 256
    repeat_scope: Literal["think", "response"] = "think"
    allowed_repeats: int = 0  # repeated sentences tolerated before non-repeat drops to 0
    iou_threshold: float = 0.5
    iou_plus_one: bool = False  # pixel-inclusive boxes: width = x2 - x1 + 1
    box_l1_threshold: float = 10.0
    box_l1: Literal["sum", "mean"] = "sum"  # L1 norm of the 4 differences, or their mean
    point_threshold: float = 30.0
    point_distance: Literal["l1", "euclidean"] = "l1"
    point_in_box: bool = False  # the point criterion also needs the point inside its own box
    threshold_size: float = 0.0  # the image side the pixel thresholds are for (0: any size)
    strict_items: bool = False  # one malformed item zeroes the accuracy of the response
    w_thinking_format: float = 1.0
    w_answer_format: float = 1.0
    w_accuracy: float = 1.0
    w_non_repeat: float = 1.0
    w_affordance: float = 0.0
    w_box_iou: float = 0.0
    extra: tuple[str, ...] = ()
    extra_weights: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for spec in self.extra:
            check_spec(spec)
        if self.extra_weights and len(self.extra_weights) != len(self.extra):
            raise ConfigError(
                f"rewards.extra_weights holds {len(self.extra_weights)} weights for {len(self.extra)} "
                "rewards.extra functions (empty: 1 each)"
            )
        if self.max_items < 1 or self.max_sentences < 1:
            raise ConfigError(f"max_items and max_sentences must be >= 1, got {self.max_items}, {self.max_sentences}")
        if self.allowed_repeats < 0:
            raise ConfigError(f"allowed_repeats must be >= 0, got {self.allowed_repeats}")
        if self.threshold_size < 0:
            raise ConfigError(
                f"threshold_size must be >= 0 (0: thresholds at any image size), got {self.threshold_size}"
            )

    @classmethod
    def preset(cls, name: str) -> "RewardConfig":
        """The named preset: ``"paper"`` or ``"visionreasoner"`` (``"default"`` is ``paper``)."""
        return _preset(cls, name)


register_preset(RewardConfig, "paper")(RewardConfig)
register_preset(RewardConfig, "visionreasoner")(
    lambda: RewardConfig(
        schema="visionreasoner",
        single_object=False,
        answer_format="visionreasoner",
        repeat_scope="response",
        allowed_repeats=1,
        iou_plus_one=True,
        box_l1="mean",
        point_distance="euclidean",
        point_in_box=True,
        strict_items=True,
    )
)


# ------------------------------------------------------------------------------------------
# Jitted core. Every function takes the parsed arrays with a leading batch axis B.


def thinking_format_reward(parsed: ParsedResponses) -> jax.Array:
    """[B] 1.0 where the whole response is ``<think>...</think>`` then ``<answer>...</answer>``."""
    return jnp.asarray(parsed.thinking_ok, jnp.float32)


def _inside_image(parsed: ParsedResponses, image_sizes: jax.Array) -> jax.Array:
    """[B, K] whether the box and the point lie in ``[0, width] x [0, height]``."""
    size = jnp.asarray(image_sizes, jnp.float32)[:, None, :]  # [B, 1, 2] (width, height)
    corners = jnp.stack([parsed.boxes[..., :2], parsed.boxes[..., 2:], parsed.points], axis=-2)
    return ((corners >= 0) & (corners <= size[:, :, None, :])).all(axis=(-1, -2))


def answer_format_reward(parsed: ParsedResponses, image_sizes: jax.Array, cfg: RewardConfig) -> jax.Array:
    """[B] answer format: 0/1 (``schema``) or 0..2 (``visionreasoner``); see ``RewardConfig``."""
    slots = jnp.arange(parsed.key_error.shape[-1]) < parsed.item_count[:, None]
    count = parsed.item_count.astype(jnp.float32)
    if cfg.answer_format == "visionreasoner":
        per_item = parsed.item_counted * (parsed.box_shape_ok.astype(jnp.float32) + parsed.point_shape_ok)
        return jnp.where(count > 0, per_item.sum(-1) / jnp.maximum(count, 1), 0.0)
    good = ~parsed.key_error & ~parsed.type_error & _inside_image(parsed, image_sizes)
    return ((count > 0) & (good | ~slots).all(-1)).astype(jnp.float32)


def non_repeat_reward(parsed: ParsedResponses, cfg: RewardConfig) -> jax.Array:
    """[B] 1.0 while at most ``allowed_repeats`` sentences repeat an earlier one, else 0.0."""
    ids = parsed.sentence_ids
    # Ids number sentences by first appearance: a sentence is new iff its id exceeds all before.
    before = jax.lax.cummax(jnp.pad(ids[:, :-1], ((0, 0), (1, 0)), constant_values=-1), axis=1)
    repeats = ((ids >= 0) & (ids <= before)).sum(-1)
    return (repeats <= cfg.allowed_repeats).astype(jnp.float32)


def threshold_scale(image_sizes: jax.Array | None, cfg: RewardConfig) -> jax.Array:
    """[B, 1, 1] (or a scalar) factor of the pixel thresholds: each image's longer side over
    ``cfg.threshold_size``, 1 where that is 0 or no sizes are given."""
    if not cfg.threshold_size or image_sizes is None:
        return jnp.float32(1.0)
    return (jnp.max(jnp.asarray(image_sizes, jnp.float32), axis=-1) / cfg.threshold_size)[:, None, None]


def _box_overlap(parsed: ParsedResponses, targets: TargetArrays, cfg: RewardConfig) -> tuple[jax.Array, jax.Array]:
    """[B, K, K] intersection and union areas of each (predicted box, true box) pair."""
    pred, true = parsed.boxes[:, :, None, :], targets.boxes[:, None, :, :]
    one = 1.0 if cfg.iou_plus_one else 0.0
    lo, hi = jnp.maximum(pred[..., :2], true[..., :2]), jnp.minimum(pred[..., 2:], true[..., 2:])
    inter = jnp.prod(jnp.maximum(hi - lo + one, 0.0), axis=-1)
    area_pred = jnp.prod(pred[..., 2:] - pred[..., :2] + one, axis=-1)
    area_true = jnp.prod(true[..., 2:] - true[..., :2] + one, axis=-1)
    return inter, area_pred + area_true - inter


def box_iou_matrix(parsed: ParsedResponses, targets: TargetArrays, cfg: RewardConfig) -> jax.Array:
    """[B, K, K] box IoU of each (predicted item, true item) pair, 0 off the valid block and where
    the boxes do not overlap."""
    inter, union = _box_overlap(parsed, targets, cfg)
    iou = jnp.where(inter > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)
    return jnp.where(parsed.coords_ok[:, :, None] & targets.valid[:, None, :], iou, 0.0)


def criteria_matrix(
    parsed: ParsedResponses, targets: TargetArrays, cfg: RewardConfig, image_sizes: jax.Array | None = None
) -> jax.Array:
    """[B, K, K] criteria met by each (predicted item, true item) pair: 0..3, 0 off the valid block.

    ``image_sizes`` [B, 2] scale the pixel thresholds when ``cfg.threshold_size`` is set."""
    pred, true = parsed.boxes[:, :, None, :], targets.boxes[:, None, :, :]
    inter, union = _box_overlap(parsed, targets, cfg)
    # inter / union > t without the division. Overlap implies both boxes have positive sides, so
    # the union is positive wherever the ratio can pass; NaN fails every comparison.
    iou_ok = (union > 0) & (inter > cfg.iou_threshold * union)
    factor = threshold_scale(image_sizes, cfg)
    l1 = jnp.abs(pred - true).sum(-1)
    l1_ok = l1 < cfg.box_l1_threshold * factor * (4.0 if cfg.box_l1 == "mean" else 1.0)
    delta = parsed.points[:, :, None, :] - targets.points[:, None, :, :]
    if cfg.point_distance == "euclidean":
        point_ok = (delta**2).sum(-1) < (cfg.point_threshold * factor) ** 2
    else:
        point_ok = jnp.abs(delta).sum(-1) < cfg.point_threshold * factor
    if cfg.point_in_box:
        p, b = parsed.points, parsed.boxes
        inside = ((p >= b[..., :2]) & (p <= b[..., 2:])).all(-1)  # each point in its own box
        point_ok = point_ok & inside[:, :, None]
    met = iou_ok.astype(jnp.float32) + l1_ok + point_ok
    return jnp.where(parsed.coords_ok[:, :, None] & targets.valid[:, None, :], met, 0.0)


def _matching(parsed: ParsedResponses, targets: TargetArrays, cfg: RewardConfig, image_sizes: jax.Array | None):
    """Optimal matching: (assigned true item per predicted item [B, K], met [B, K, K], scale [B])."""
    met = criteria_matrix(parsed, targets, cfg, image_sizes)
    num_pred = parsed.item_count
    num_true = targets.valid.sum(-1).astype(jnp.int32)
    # Minimising 3 - met over min(M, N) pairs is maximising the criteria met (they are >= 0).
    col_of_row, _ = linear_sum_assignment(3.0 - met, num_pred, num_true)
    usable = parsed.answer_parsed & (num_pred > 0) & (num_true > 0)
    if cfg.strict_items:
        slots = jnp.arange(met.shape[-1]) < num_pred[:, None]
        usable = usable & (parsed.coords_ok | ~slots).all(-1)
    scale = jnp.where(usable, 1.0 / jnp.maximum(jnp.maximum(num_pred, num_true), 1), 0.0)
    return col_of_row, met, scale


def accuracy_reward(
    parsed: ParsedResponses, targets: TargetArrays, cfg: RewardConfig, image_sizes: jax.Array | None = None
) -> jax.Array:
    """[B] criteria met by the optimally matched pairs, divided by max(N, K): 0..3 (``image_sizes``:
    ``criteria_matrix``'s)."""
    col_of_row, met, scale = _matching(parsed, targets, cfg, image_sizes)
    return _matched_sum(met, col_of_row) * scale


def _matched_sum(values: jax.Array, col_of_row: jax.Array) -> jax.Array:
    picked = jnp.take_along_axis(values, jnp.maximum(col_of_row, 0)[..., None], axis=-1)[..., 0]
    return jnp.where(col_of_row >= 0, picked, 0.0).sum(-1)


def reward_components(
    parsed: ParsedResponses, targets: TargetArrays, image_sizes: jax.Array, cfg: RewardConfig
) -> dict[str, jax.Array]:
    """Every component and the weighted ``total``, each [B] float32 (jit with ``cfg`` static).

    ``affordance`` (0..2) adds ``1 / max(N, K)`` for each matched pair whose ``aff_methods``, and
    again whose ``aff_parts``, equal the true item's; ``box_iou`` (0..1) is the matched pairs' box
    IoU over max(N, K), a dense term beside the accuracy's thresholds (both our extensions,
    weight 0 in both presets).
    """
    col_of_row, met, scale = _matching(parsed, targets, cfg, image_sizes)
    same = []
    pairs = ((parsed.method_ids, targets.method_ids), (parsed.part_ids, targets.part_ids))
    for pred_ids, true_ids in pairs:
        equal = (pred_ids[:, :, None] == true_ids[:, None, :]) & (true_ids[:, None, :] >= 0)
        same.append(equal.astype(jnp.float32))
    out = {
        "thinking_format": thinking_format_reward(parsed),
        "answer_format": answer_format_reward(parsed, image_sizes, cfg),
        "accuracy": _matched_sum(met, col_of_row) * scale,
        "non_repeat": non_repeat_reward(parsed, cfg),
        "affordance": _matched_sum(same[0] + same[1], col_of_row) * scale,
        "box_iou": _matched_sum(box_iou_matrix(parsed, targets, cfg), col_of_row) * scale,
    }
    out["total"] = sum(getattr(cfg, f"w_{name}") * out[name] for name in COMPONENTS)
    return out


reward_components_jit = jax.jit(reward_components, static_argnames="cfg")


# ------------------------------------------------------------------------------------------
# The Python entry point.


def _rows(x: np.ndarray, start: int, stop: int, rows: int, fill: float, width: int | None = None) -> np.ndarray:
    """Rows ``start:stop`` of ``x`` (and its first ``width`` columns), padded to ``rows`` rows."""
    x = x[start:stop] if width is None else x[start:stop, :width]
    if x.shape[0] == rows:
        return x
    return np.pad(x, [(0, rows - x.shape[0])] + [(0, 0)] * (x.ndim - 1), constant_values=fill)


def _chunk(tree: Any, start: int, stop: int, rows: int, items: int, sentences: int) -> Any:
    """A chunk of a NamedTuple of arrays with the item and sentence axes cut, padded: -1 for the
    id arrays, zeros and False else."""

    def cut(name: str, x: np.ndarray) -> np.ndarray:
        width = sentences if name == "sentence_ids" else items if x.ndim > 1 else None
        return _rows(x, start, stop, rows, -1 if name.endswith("_ids") else 0, width)

    return type(tree)(**{name: cut(name, x) for name, x in tree._asdict().items()})


def _image_sizes(image_sizes: Any, n: int) -> np.ndarray:
    """(n, 2) float32 sizes; ``ValueError`` naming the first malformed item.

    A numeric NumPy array is checked whole; any other sequence item by item (B pairs: cheap
    beside the parsing), since a NumPy conversion would read strings and booleans as numbers.
    """
    numeric = isinstance(image_sizes, np.ndarray) and image_sizes.dtype.kind in "iuf"
    problem = None if numeric else _size_problem(image_sizes)
    if problem is not None:
        raise problem
    sizes = np.asarray(image_sizes, np.float64)
    if sizes.shape != (n, 2):
        raise ValueError(f"image_sizes must be {n} (width, height) pairs, got shape {sizes.shape}")
    if not np.all(np.isfinite(sizes) & (sizes > 0)):
        raise _size_problem(sizes) or ValueError("image_sizes must be finite positive (width, height) pairs")
    return sizes.astype(np.float32)


def _size_problem(image_sizes: Any) -> ValueError | None:
    """The error naming the first item of ``image_sizes`` that is not a finite positive pair."""
    if not isinstance(image_sizes, (list, tuple, np.ndarray)):
        return ValueError(f"image_sizes must be a sequence of (width, height) pairs, got {type(image_sizes).__name__}")
    for i, size in enumerate(image_sizes):
        if not (isinstance(size, (list, tuple, np.ndarray)) and len(size) == 2 and all(map(_positive, size))):
            return ValueError(f"image_sizes[{i}]: expected (width, height), two finite positive numbers, got {size!r}")
    return None


def _positive(value: Any) -> bool:
    """Whether ``value`` is a finite positive real number (a boolean is not one)."""
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(value) and value > 0
    except OverflowError:  # an integer beyond float64
        return False


def score(
    responses: Sequence[str],
    targets: Sequence[Sequence[dict[str, Any]]],
    image_sizes: Sequence[tuple[float, float]],
    cfg: RewardConfig | None = None,
    prompts: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Scores responses against their ground truth; returns ``[B]`` float32 NumPy arrays.

    Args:
      responses: generated texts, one per sample.
      targets: per response, its true items: dicts with ``"bbox": [x1, y1, x2, y2]`` and
        ``"point": [x, y]`` (plus ``"aff_methods"`` / ``"aff_parts"`` where known).
      image_sizes: per response, the (width, height) of the image its coordinates refer to.
      cfg: the reward config (default: the ``paper`` preset).
      prompts: per response, its instruction (passed to ``cfg.extra``'s functions as ``prompts``).

    Returns:
      ``thinking_format``, ``answer_format``, ``accuracy``, ``non_repeat``, ``affordance``, each of
      ``cfg.extra`` as ``extra/<function>``, and the weighted ``total``. Malformed responses score
      low, never raise; malformed targets or sizes raise ``ValueError``.
    """
    cfg = RewardConfig() if cfg is None else cfg
    n = len(responses)
    if len(targets) != n:
        raise ValueError(f"got {n} responses but {len(targets)} targets")
    sizes = _image_sizes(image_sizes, n)
    vocab: dict[str, int] = {}
    parsed = parse_responses(
        responses,
        schema=cfg.schema,
        max_items=cfg.max_items,
        max_sentences=cfg.max_sentences,
        repeat_scope=cfg.repeat_scope,
        single_object=cfg.single_object,
        label_vocab=vocab,
    )
    truth = encode_targets(targets, max_items=cfg.max_items, label_vocab=vocab)
    out = score_parsed(parsed, truth, sizes, cfg)
    if cfg.extra:
        extra = extra_scores(cfg.extra, prompts, responses, targets, sizes)
        weights = cfg.extra_weights or (1.0,) * len(cfg.extra)
        out["total"] = out["total"] + sum(w * v for w, v in zip(weights, extra.values())).astype(np.float32)
        out.update(extra)
    return out


def score_parsed(
    parsed: ParsedResponses, targets: TargetArrays, image_sizes: np.ndarray, cfg: RewardConfig
) -> dict[str, np.ndarray]:
    """The jitted part of ``score``: pads to bucket sizes, runs, returns ``[B]`` NumPy arrays.

    ``parsed``, ``targets`` and ``image_sizes`` (B, 2) must share their batch axis (checked here,
    before padding could hide a mismatch).
    """
    n = parsed.thinking_ok.shape[0]
    chex.assert_equal_shape_prefix([*parsed, *targets, image_sizes], prefix_len=1)
    chex.assert_shape(image_sizes, (n, 2))
    # Slots past the longest answer, target and sentence list are empty: cutting them changes
    # nothing but the work.
    longest = max(int(parsed.item_count.max(initial=0)), int(targets.valid.sum(-1).max(initial=0)))
    items = min(pow2_bucket(longest, _MIN_ITEMS), parsed.item_counted.shape[1])
    sentences = int((parsed.sentence_ids >= 0).sum(-1).max(initial=0))
    sentences = min(pow2_bucket(sentences, _MIN_SENTENCES), parsed.sentence_ids.shape[1])
    chunks = []
    for start in range(0, max(n, 1), _MAX_BUCKET):
        stop = min(start + _MAX_BUCKET, n)
        rows = pow2_bucket(stop - start, _MIN_BUCKET)
        out = reward_components_jit(
            _chunk(parsed, start, stop, rows, items, sentences),
            _chunk(targets, start, stop, rows, items, sentences),
            _rows(image_sizes, start, stop, rows, 1.0),
            cfg,
        )
        out = jax.device_get(out)
        chunks.append({name: out[name][: stop - start] for name in (*COMPONENTS, "total")})
    return {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
