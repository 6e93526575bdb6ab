"""RAGNet's subsets (and the synthetic stand-in written in its layout) as lists of samples.

Every subset is found under one data root: most are one index pickle ``<root>/<file>``, in one
of two layouts (a list of per-sample dicts, or a dict of per-class parallel lists); full HANDAL is
a directory glob. Opening a subset runs the cheap checks (schema, paths inside the root, files
present); ``Subset.load`` reads the arrays and runs the rest. Entries that fail are counted and
logged by reason and left out, or raise ``DataError`` in strict mode.

An empty mask is a skip unless the subset is opened with ``keep_empty``: RAGNet's own evaluation
scores every entry of its index, an empty label included (I = 0, U = |prediction|, and IoU 1.0
when both are empty), so the scoring commands keep them and the others, which need a target
region, leave them out.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import threading
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np

from affgrasp_jax.data.safe_pickle import load_pickle
from affgrasp_jax.data.sample import (
    AffordanceSample,
    DataError,
    LoadedSample,
    read_image,
    read_mask,
    read_stored,
    resolve_path,
)

LOGGER = logging.getLogger("affgrasp_jax.data")

SkipReason = Literal[
    "missing file",
    "bad path",
    "path outside root",
    "unreadable image",
    "unreadable mask",
    "unreadable depth",
    "unreadable camera",
    "size mismatch",
    "empty mask",
    "bad entry",
]

# Depth PNGs hold millimetres unless the camera file says otherwise.
DEFAULT_DEPTH_SCALE = 1e-3
HANDAL_GLOB = "HANDAL/without_depth/handal_dataset_*/test/*/rgb/*.jpg"
RAGNET_DATA_DIR = "data"


@dataclasses.dataclass(frozen=True)
class SubsetSpec:
    """Where a subset's index lives and how it is laid out.

    ``kind`` groups subsets for ``subset_names``: RAGNet's ``eval`` and ``train`` sets, and the
    ``synthetic`` stand-in (``manifest`` for an opened manifest, which is not registered); ``split``
    says whether it is meant for training or evaluation.
    """

    name: str
    kind: Literal["eval", "train", "synthetic", "manifest"]
    split: Literal["train", "eval"]
    layout: Literal["list", "dict", "handal_glob", "jsonl", "parquet", "datasets"]
    file: str | None = None


def _spec(name: str, kind: str, layout: str, file: str | None = None, split: str | None = None) -> SubsetSpec:
    split = split or ("train" if kind == "train" else "eval")
    return SubsetSpec(name=name, kind=kind, split=split, layout=layout, file=file)


SUBSETS: dict[str, SubsetSpec] = {
    spec.name: spec
    for spec in (
        _spec("handal_mini", "eval", "dict", "handal_mini_val.pkl"),
        _spec("graspnet_seen", "eval", "dict", "graspnet_test_seen_val.pkl"),
        _spec("graspnet_novel", "eval", "dict", "graspnet_test_novel_val.pkl"),
        _spec("3doi", "eval", "dict", "3doi_val.pkl"),
        _spec("handal_easy", "eval", "list", "handal_easy_reasoning_val.pkl"),
        _spec("handal_hard", "eval", "list", "handal_hard_reasoning_val.pkl"),
        _spec("3doi_reasoning", "eval", "list", "3doi_easy_reasoning_val.pkl"),
        _spec("handal_all", "eval", "handal_glob"),
        *(
            _spec(name, "train", "list", f"{name}.pkl")
            for name in (
                "openx_train",
                "graspnet_train",
                "egoobjects_train",
                "rlbench_train",
                "handal_hard_reasoning_train",
                "egoobjects_easy_reasoning_train",
                "egoobjects_hard_reasoning_train",
            )
        ),
        _spec("synth_train", "synthetic", "list", "synth_train.pkl", split="train"),
        _spec("synth_reasoning_train", "synthetic", "list", "synth_reasoning_train.pkl", split="train"),
        _spec("synth_val_seen", "synthetic", "dict", "synth_val_seen.pkl"),
        _spec("synth_val_novel", "synthetic", "dict", "synth_val_novel.pkl"),
        _spec("synth_easy", "synthetic", "list", "synth_easy_reasoning_val.pkl"),
        _spec("synth_hard", "synthetic", "list", "synth_hard_reasoning_val.pkl"),
    )
}


def subset_names(kind: str | None = None) -> list[str]:
    """Names of the registered subsets, all or those of one kind (eval, train, synthetic)."""
    kinds = {spec.kind for spec in SUBSETS.values()}
    if kind is not None and kind not in kinds:
        raise ValueError(f"unknown subset kind {kind!r}; known: {', '.join(sorted(kinds))}")
    return [name for name, spec in SUBSETS.items() if kind is None or spec.kind == kind]


class SkipCounter:
    """Counts skipped samples by reason, keeps the first few, and logs each one once."""

    max_examples = 5

    def __init__(self, subset: str):
        self.subset = subset
        self.counts: dict[str, int] = {}
        self.examples: list[tuple[AffordanceSample | str, str]] = []
        self._seen: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def record(self, item: AffordanceSample | str, reason: SkipReason, detail: str) -> None:
        """Counts one skip; the same sample skipped again for the same reason counts once."""
        key = (item.sample_id if isinstance(item, AffordanceSample) else item, reason)
        with self._lock:
            if key in self._seen:
                return
            self._seen.add(key)
            self.counts[reason] = self.counts.get(reason, 0) + 1
            if len(self.examples) < self.max_examples:
                self.examples.append((item, reason))
        LOGGER.warning("%s: skipped (%s): %s", self.subset, reason, detail)

    def merge(self, other: "SkipCounter") -> None:
        """Adds ``other``'s counts and, up to ``max_examples``, its examples to this counter's."""
        with self._lock:
            for reason, count in other.counts.items():
                self.counts[reason] = self.counts.get(reason, 0) + count
            self.examples.extend(other.examples[: self.max_examples - len(self.examples)])
            self._seen |= other._seen

    @property
    def total(self) -> int:
        """Number of skipped samples over all reasons."""
        return sum(self.counts.values())

    def summary(self) -> str:
        """One line such as ``graspnet_seen: 3 skipped (missing file 2, empty mask 1)``."""
        if not self.counts:
            return f"{self.subset}: nothing skipped"
        parts = ", ".join(f"{reason} {count}" for reason, count in sorted(self.counts.items()))
        return f"{self.subset}: {self.total} skipped ({parts})"

    def __getstate__(self) -> dict[str, Any]:
        # Data-loading worker processes get a copy; a lock cannot be pickled.
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()


class _Skip(Exception):
    """Internal: one entry or sample fails a check."""

    def __init__(self, reason: SkipReason, detail: str):
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class Subset:
    """The samples of one subset that passed the cheap checks, and the reader of their arrays.

    ``samples[i].sample_id`` names sample ``i``; ``skips`` counts what was left out, at opening
    and at loading; ``strict`` makes every skip a ``DataError``; ``keep_empty`` loads a sample
    whose mask is empty instead of skipping it.
    """

    def __init__(
        self,
        root: Path,
        spec: SubsetSpec,
        samples: list[AffordanceSample],
        skips: SkipCounter,
        strict: bool,
        keep_empty: bool = False,
    ):
        self.name = spec.name
        self.spec = spec
        self.root = root
        self.samples = samples
        self.skips = skips
        self.strict = strict
        self.keep_empty = keep_empty

    def __len__(self) -> int:
        return len(self.samples)

    def with_samples(self, samples: list[AffordanceSample]) -> "Subset":
        """This subset holding ``samples`` instead, sharing its skip counter (load skips count there)."""
        return Subset(self.root, self.spec, samples, self.skips, self.strict, self.keep_empty)

    def load(self, index: int) -> LoadedSample | None:
        """The arrays of sample ``index``; ``None`` (a counted skip) or ``DataError`` if strict."""
        sample = self.samples[index]
        try:
            return _read_sample(sample, self.keep_empty)
        except _Skip as skip:
            _report(self.skips, sample, skip, self.strict)
            return None

    def iter_loaded(self) -> Iterator[LoadedSample]:
        """The samples whose files all read and pass the checks, in order."""
        for index in range(len(self.samples)):
            loaded = self.load(index)
            if loaded is not None:
                yield loaded

    def no_sample_error(self) -> DataError:
        """The error of a subset of which no sample is usable: the root and the skips by reason."""
        return DataError(f"{self.name}: no usable samples under {self.root} ({self.skips.summary()})")


def open_subset(root: str | Path, name: str, strict: bool = False, keep_empty: bool = False) -> Subset:
    """Reads the index of subset ``name`` under ``root`` and checks every entry's paths.

    A malformed index raises ``DataError``. An entry that fails a check (a missing key, a path
    the system cannot name, a path outside the root, a missing file) is left out and counted in
    ``subset.skips``; with ``strict`` it raises ``DataError`` instead, here and in
    ``Subset.load``. ``keep_empty`` keeps samples with an empty mask (see the module docstring).
    A ``name`` that ends in ``.jsonl`` or ``.parquet`` or holds a ``/`` is a manifest
    (``data.manifest``), read with the same checks.
    """
    from affgrasp_jax.data.manifest import is_manifest, open_manifest

    manifest = name not in SUBSETS and is_manifest(name)
    if name not in SUBSETS and not manifest:
        raise DataError(
            f"unknown subset {name!r}; known: {', '.join(SUBSETS)}, or a manifest (a .jsonl or .parquet file, "
            "or a path to a `datasets` folder)"
        )
    try:
        root = resolve_path(root)
    except DataError as err:
        raise DataError(f"data root {err}") from None
    if not root.is_dir():
        raise DataError(f"data root {root} is not a directory")
    if manifest:
        return open_manifest(root, name, strict, keep_empty)
    spec = SUBSETS[name]
    skips = SkipCounter(name)
    if spec.layout == "handal_glob":
        entries = _handal_entries(root)
    else:
        index_path = root / spec.file
        data = load_pickle(index_path)
        where = f"{name} ({index_path})"
        entries = _list_entries(data, where) if spec.layout == "list" else _dict_entries(data, where)
    samples = []
    for location, fields in entries:
        try:
            samples.append(_make_sample(root, spec.name, location, fields))
        except _Skip as skip:
            _report(skips, location, skip, strict)
    return Subset(root, spec, _with_unique_ids(root, samples), skips, strict, keep_empty)


POOL_SEPARATOR = "+"


def open_subsets(root: str | Path, names: str, strict: bool = False, keep_empty: bool = False) -> Subset:
    """Subset ``names`` as ``open_subset`` opens it, or several joined by ``+`` pooled into one.

    ``synth_train+synth_reasoning_train`` holds the samples of both, in that order, under that
    name; their skips count together. A sample whose id another pooled subset already took (the
    same mask asked about twice) gets a ``__N`` suffix, as within one subset.
    """
    parts = names.split(POOL_SEPARATOR)
    if len(parts) == 1:
        return open_subset(root, names, strict, keep_empty)
    if not all(parts) or len(set(parts)) != len(parts):
        raise DataError(f"subsets {names!r}: name each subset once, joined by {POOL_SEPARATOR!r}")
    opened = [open_subset(root, name, strict, keep_empty) for name in parts]
    skips = SkipCounter(names)
    for subset in opened:
        skips.merge(subset.skips)
    taken: set[str] = set()
    samples = [
        dataclasses.replace(sample, sample_id=_untaken(sample.sample_id, taken))
        for subset in opened
        for sample in subset.samples
    ]
    spec = dataclasses.replace(opened[0].spec, name=names)
    return Subset(opened[0].root, spec, samples, skips, strict, keep_empty)


def _report(skips: SkipCounter, item: AffordanceSample | str, skip: _Skip, strict: bool) -> None:
    if strict:
        raise DataError(f"{skips.subset}: {skip.detail} ({skip.reason})")
    skips.record(item, skip.reason, skip.detail)


# --------------------------------------------------------------------------------------------
# Index layouts -> (location, fields) with one field set: image, mask, object_class, class_id,
# question, answer, aff_methods, aff_parts, depth, camera. Structural problems raise; a missing
# key in one entry is that entry's skip.

_LIST_KEYS = {
    "frame_path": "image",
    "mask_path": "mask",
    "task_object_class": "object_class",
    "graspnet_object_id": "class_id",
    "question": "question",
    "instruction": "instruction",
    "answer": "answer",
    "aff_methods": "aff_methods",
    "aff_parts": "aff_parts",
    "depth_path": "depth",
    "camera_path": "camera",
}
_LIST_REQUIRED = ("frame_path", "mask_path", "task_object_class")

_DICT_KEYS = {
    "images": "image",
    "labels": "mask",
    "class_names": "object_class",
    "class_ids": "class_id",
    "instructions": "instruction",
    "aff_methods": "aff_methods",
    "aff_parts": "aff_parts",
    "depths": "depth",
    "cameras": "camera",
}
_DICT_REQUIRED = ("images", "labels", "class_names")

Entry = tuple[str, dict[str, Any]]


def _list_entries(data: object, where: str) -> list[Entry]:
    if not isinstance(data, list):
        raise DataError(f"{where}: expected a list of entries, got {type(data).__name__}")
    entries = []
    for i, entry in enumerate(data):
        location = f"{where} entry {i}"
        if not isinstance(entry, dict):
            raise DataError(f"{location}: expected a dict, got {type(entry).__name__}")
        missing = [key for key in _LIST_REQUIRED if key not in entry]
        if missing:
            entries.append((location, {"missing": missing}))
            continue
        fields = {_LIST_KEYS[key]: value for key, value in entry.items() if key in _LIST_KEYS}
        entries.append((location, _checked_fields(fields, location, _LIST_KEYS)))
    return entries


def _dict_entries(data: object, where: str) -> list[Entry]:
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a dict of per-class lists, got {type(data).__name__}")
    missing = [key for key in _DICT_REQUIRED if key not in data]
    if missing:
        raise DataError(f"{where}: missing key(s) {', '.join(missing)}")
    classes = data["images"].keys() if isinstance(data["images"], dict) else ()
    for key in (k for k in _DICT_KEYS if k in data):
        table = data[key]
        if not isinstance(table, dict):
            raise DataError(f"{where}: {key} is a {type(table).__name__}, expected a dict by class")
        if table.keys() != classes:
            diff = sorted(map(str, table.keys() ^ classes))
            raise DataError(f"{where}: {key} and images differ in class keys ({', '.join(diff)})")
    entries = []
    for cls in classes:
        lists = {key: data[key][cls] for key in _DICT_KEYS if key in data}
        for key, values in lists.items():
            if not isinstance(values, list):
                raise DataError(f"{where}: {key}[{cls!r}] is a {type(values).__name__}, expected a list")
        lengths = {key: len(values) for key, values in lists.items()}
        if len(set(lengths.values())) > 1:
            shown = ", ".join(f"{key} {n}" for key, n in lengths.items())
            raise DataError(f"{where}: class {cls!r} has lists of unequal length ({shown})")
        for i in range(lengths["images"]):
            location = f"{where} class {cls!r} entry {i}"
            fields = {_DICT_KEYS[key]: values[i] for key, values in lists.items()}
            entries.append((location, _checked_fields(fields, location, _DICT_KEYS)))
    return entries


def _handal_entries(root: Path) -> list[Entry]:
    entries = []
    for image in sorted(root.glob(HANDAL_GLOB)):
        # .../handal_dataset_<cls>/test/<sequence>/rgb/<frame>.jpg
        object_class = image.parents[3].name.removeprefix("handal_dataset_")
        mask = image.parent.parent / "mask_parts" / f"{image.stem}_000000_handle.png"
        fields = {"image": str(image), "mask": str(mask), "object_class": object_class}
        entries.append((str(image), _checked_fields(fields, str(image), {})))
    if not entries:
        raise DataError(f"handal_all: no frame matches {root / HANDAL_GLOB}")
    return entries


def _checked_fields(fields: dict[str, Any], location: str, index_keys: dict[str, str]) -> dict[str, Any]:
    """Type-checks one entry's fields; a value of the wrong type is a malformed index, named by
    its key in the index (``index_keys`` maps those keys to the fields)."""
    names = {field: key for key, field in index_keys.items()}

    def fail(key: str, expected: str) -> None:
        raise DataError(f"{location}: {names.get(key, key)} is {fields[key]!r:.80}, expected {expected}")

    for key in ("image", "mask", "object_class"):
        if not isinstance(fields[key], str):
            fail(key, "a string")
    for key in ("depth", "camera", "question", "instruction", "answer"):
        if fields.get(key) is not None and not isinstance(fields[key], str):
            fail(key, "a string or None")
    class_id = fields.get("class_id")
    if class_id is not None and (isinstance(class_id, bool) or not isinstance(class_id, int)):
        fail("class_id", "an integer or None")
    for key in ("aff_methods", "aff_parts"):
        value = fields.get(key, ())
        if isinstance(value, str):
            value = (value,)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            fail(key, "a string or a list of strings")
        fields[key] = tuple(value)
    return fields


# --------------------------------------------------------------------------------------------
# Entry -> sample: paths resolved inside the root and present on disk.


def _make_sample(root: Path, subset: str, location: str, fields: dict[str, Any]) -> AffordanceSample:
    if "missing" in fields:
        raise _Skip("bad entry", f"{location}: missing key(s) {', '.join(fields['missing'])}")
    paths = {
        key: _inside_root(root, fields[key], location)
        for key in ("image", "mask", "depth", "camera")
        if fields.get(key) is not None
    }
    for key, path in paths.items():
        if not path.is_file():
            raise _Skip("missing file", f"{location}: {key} file {path} not found")
    question = fields.get("question") or fields.get("instruction")
    return AffordanceSample(
        sample_id="",
        subset=subset,
        image_path=paths["image"],
        mask_path=paths["mask"],
        object_class=fields["object_class"],
        class_id=fields.get("class_id"),
        question=question,
        answer=fields.get("answer"),
        aff_methods=fields["aff_methods"],
        aff_parts=fields["aff_parts"],
        depth_path=paths.get("depth"),
        camera_path=paths.get("camera"),
    )


def _inside_root(root: Path, raw: str, location: str) -> Path:
    """``raw`` resolved against ``root`` (symlinks and ``..`` followed); it must stay inside.

    RAGNet's own index files name files as ``./data/<source>/...``, relative to the folder that
    holds ``data/``; such a path is also tried with that first ``data`` component dropped.
    """
    candidates = [Path(raw)]
    parts = candidates[0].parts
    if not candidates[0].is_absolute() and len(parts) > 1 and parts[0] == RAGNET_DATA_DIR:
        candidates.append(Path(*parts[1:]))
    try:
        # An absolute ``raw`` replaces ``root`` in the join.
        resolved = [resolve_path(root / c) for c in candidates]
    except DataError as err:
        raise _Skip("bad path", f"{location}: {err}") from None
    inside = [p for p in resolved if p.is_relative_to(root)]
    if not inside:
        raise _Skip("path outside root", f"{location}: {raw!r} resolves outside {root}")
    return next((p for p in inside if p.is_file()), inside[0])


_UNSAFE_ID_CHARS = re.compile(r"[^A-Za-z0-9._-]")


def _with_unique_ids(root: Path, samples: list[AffordanceSample]) -> list[AffordanceSample]:
    """Gives each sample its id: the mask path under the root, ``/`` -> ``__``, made unique."""
    taken: set[str] = set()
    result = []
    for sample in samples:
        relative = sample.mask_path.relative_to(root).with_suffix("")
        base = _UNSAFE_ID_CHARS.sub("_", "__".join(relative.parts))
        if sample.class_id is not None:
            base = f"{base}__id{sample.class_id}"
        result.append(dataclasses.replace(sample, sample_id=_untaken(base, taken)))
    return result


def _untaken(base: str, taken: set[str]) -> str:
    """``base``, or ``base__N`` with the first ``N`` not in ``taken``; the id returned is added to it."""
    sample_id, n = base, 0
    while sample_id in taken:
        n += 1
        sample_id = f"{base}__{n}"
    taken.add(sample_id)
    return sample_id


# --------------------------------------------------------------------------------------------
# Sample -> arrays, with the checks that need the decoded files.


def _read_sample(sample: AffordanceSample, keep_empty: bool) -> LoadedSample:
    for path in (sample.image_path, sample.mask_path, sample.depth_path, sample.camera_path):
        if path is not None and not path.is_file():
            raise _Skip("missing file", f"{sample.sample_id}: {path} not found")
    try:
        image = read_image(sample.image_path)
    except DataError as err:
        raise _Skip("unreadable image", str(err)) from None
    try:
        mask = read_mask(sample.mask_path, sample.class_id)
    except DataError as err:
        raise _Skip("unreadable mask", str(err)) from None
    _check_size(sample, "mask", mask, image)
    if not (keep_empty or mask.any()):
        what = f"label == {sample.class_id}" if sample.class_id is not None else "label > 0"
        raise _Skip("empty mask", f"{sample.mask_path}: no pixel with {what}")
    intrinsics = extrinsics = depth = None
    depth_scale = DEFAULT_DEPTH_SCALE
    if sample.camera_path is not None:
        intrinsics, extrinsics, depth_scale = _read_camera(sample.camera_path)
    if sample.depth_path is not None:
        try:
            raw = read_stored(sample.depth_path)
        except DataError as err:
            raise _Skip("unreadable depth", str(err)) from None
        if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
            raise _Skip(
                "unreadable depth",
                f"{sample.depth_path}: depth of {raw.ndim} dimensions and type "
                f"{raw.dtype}, expected a single-channel uint16 image",
            )
        _check_size(sample, "depth", raw, image)
        depth = raw.astype(np.float32) * np.float32(depth_scale)
    return LoadedSample(sample, image, mask, depth=depth, intrinsics=intrinsics, extrinsics=extrinsics)


def _check_size(sample: AffordanceSample, what: str, array: np.ndarray, image: np.ndarray) -> None:
    if array.shape[:2] != image.shape[:2]:
        raise _Skip(
            "size mismatch",
            f"{sample.sample_id}: {what} is {array.shape[1]}x{array.shape[0]}, "
            f"image {sample.image_path.name} is {image.shape[1]}x{image.shape[0]}",
        )


def _read_camera(path: Path) -> tuple[np.ndarray, np.ndarray | None, float]:
    """K (3 x 3), E (4 x 4 camera-to-world, optional) and depth_scale of a camera json."""
    try:
        data = json.loads(path.read_text())
        intrinsics = np.asarray(data["K"], np.float64)
        extrinsics = np.asarray(data["E"], np.float64) if data.get("E") is not None else None
        depth_scale = float(data.get("depth_scale", DEFAULT_DEPTH_SCALE))
    except (OSError, ValueError, TypeError, KeyError, RecursionError) as err:
        raise _Skip("unreadable camera", f"{path}: {type(err).__name__}: {err}") from None
    if intrinsics.shape != (3, 3) or (extrinsics is not None and extrinsics.shape != (4, 4)):
        raise _Skip("unreadable camera", f"{path}: K must be 3x3 and E 4x4")
    if not (np.isfinite(intrinsics).all() and (extrinsics is None or np.isfinite(extrinsics).all())):
        raise _Skip("unreadable camera", f"{path}: K or E holds NaN or inf")
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise _Skip("unreadable camera", f"{path}: depth_scale {depth_scale} is not a finite positive number")
    return intrinsics, extrinsics, depth_scale
