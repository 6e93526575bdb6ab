"""Manifests: a dataset of one's own as one record per sample, opened wherever a subset name is.

A manifest is a JSON-lines file (``*.jsonl``), a Parquet file (``*.parquet``, read with pyarrow)
or a folder written by ``datasets.Dataset.save_to_disk``, all with the same columns
(``COLUMNS``; docs/data.md, "Your own data: manifests"). ``open_subset`` takes a name that ends
in ``.jsonl`` or ``.parquet`` or holds a ``/`` for a manifest; a relative one is looked for under
the data root first, then in the working directory.

Paths in a record are relative to the manifest's folder, or absolute; every file must lie inside
that folder or inside the data root. A record that fails a check (a missing column, a value of
the wrong type, a path outside both, a missing file) is a counted skip, as a RAGNet entry is, or
a ``DataError`` in strict mode. A target given as boxes, and a camera given as inline
intrinsics, become a mask PNG and a camera JSON in ``DERIVED_DIR`` (named by their content),
since a sample names its mask and camera by file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any, Iterator, Literal, Sequence

import cv2
import numpy as np
from PIL import Image

from affgrasp_jax.data.config import DataConfig
from affgrasp_jax.data.ragnet import (
    _UNSAFE_ID_CHARS,
    SkipCounter,
    Subset,
    SubsetSpec,
    _inside_root,
    _report,
    _Skip,
    _untaken,
)
from affgrasp_jax.data.sample import AffordanceSample, DataError, resolve_path
from affgrasp_jax.durable import write_atomic
from affgrasp_jax.errors import MissingDependency

Format = Literal["jsonl", "parquet", "datasets"]
SUFFIXES: dict[str, Format] = {".jsonl": "jsonl", ".parquet": "parquet"}
# What save_to_disk writes: a Dataset's two files, or a DatasetDict's index of split folders.
DATASETS_FILES = ("dataset_info.json", "state.json", "dataset_dict.json")

# column -> what it holds; ``image``, ``object_class`` and one of ``mask`` / ``boxes`` are required.
COLUMNS = {
    "id": "the sample's id (default: from the mask's path, or the image's)",
    "image": "path of the RGB image",
    "mask": "path of the label image (label > 0, or label == class_id)",
    "boxes": "[x1, y1, x2, y2] or a list of them, inclusive pixel corners: the target is their filled union",
    "object_class": "the target object's class",
    "class_id": "the label value of the target in the mask",
    "instruction": "what the model is asked (default: the instruction template filled with the class)",
    "answer": "the reasoning answer",
    "aff_methods": "a string or a list of strings",
    "aff_parts": "a string or a list of strings",
    "depth": "path of the single-channel depth image (uint16, metres = value * depth_scale)",
    "camera": "path of a camera JSON (K, E, depth_scale)",
    "intrinsics": "the 3 x 3 K (nested or 9 numbers), instead of camera",
    "extrinsics": "the 4 x 4 camera-to-world E (nested or 16 numbers), with intrinsics",
    "depth_scale": "metres per depth unit, with intrinsics (default 0.001)",
}
PATH_COLUMNS = ("image", "mask", "depth", "camera")
TEXT_COLUMNS = ("id", "object_class", "instruction", "answer")
REQUIRED = ("image", "object_class")

DERIVED_DIR = Path(tempfile.gettempdir()) / "affgrasp-manifest-files"


def is_manifest(name: str) -> bool:
    """Whether ``name`` (one subset name, not a ``+`` pool) names a manifest rather than a subset."""
    return name.endswith(tuple(SUFFIXES)) or "/" in name or os.sep in name


def manifest_label(name: str) -> str:
    """The name a manifest's subset is reported and filed under: its file's or folder's name."""
    return Path(name).name or Path(name).resolve().name


def subset_label(names: str) -> str:
    """``names`` (subsets joined by ``+``) with each manifest path cut to ``manifest_label``: safe in a file name."""
    return "+".join(manifest_label(part) if is_manifest(part) else part for part in names.split("+"))


def open_manifest(root: Path, name: str, strict: bool = False, keep_empty: bool = False) -> Subset:
    """The manifest ``name`` as a ``Subset``; ``open_subset`` calls it with the data root it resolved.

    ``DataError`` when the manifest cannot be found or read; records that fail a check are
    counted in ``subset.skips`` (or raise ``DataError`` with ``strict``).
    """
    path = _find(root, name)
    fmt = _format(path)
    label = manifest_label(name)
    folder = path.parent
    skips, samples, taken = SkipCounter(label), [], set()
    for location, record in _records(path, fmt):
        try:
            sample = _sample(record, folder, root, label, location)
        except _Skip as skip:
            _report(skips, location, skip, strict)
            continue
        samples.append(dataclasses.replace(sample, sample_id=_untaken(sample.sample_id, taken)))
    spec = SubsetSpec(name=label, kind="manifest", split="eval", layout=fmt, file=str(path))
    return Subset(folder, spec, samples, skips, strict, keep_empty)


def _find(root: Path, name: str) -> Path:
    raw = Path(name)
    candidates = [raw] if raw.is_absolute() else [root / raw, Path.cwd() / raw]
    for candidate in candidates:
        path = resolve_path(candidate)
        if path.exists():
            return path
    raise DataError(f"manifest {name!r} not found (looked for {' and '.join(map(str, candidates))})")


def _format(path: Path) -> Format:
    if path.is_dir():
        if any((path / file).is_file() for file in DATASETS_FILES):
            return "datasets"
        raise DataError(f"{path}: a folder without a `datasets` save ({', '.join(DATASETS_FILES)})")
    if path.suffix not in SUFFIXES:
        raise DataError(f"{path}: not a manifest; expected a .jsonl or .parquet file or a `datasets` folder")
    return SUFFIXES[path.suffix]


# --------------------------------------------------------------------------------------------
# Manifest -> (location, record); a line that is not JSON comes as its skip.


def _records(path: Path, fmt: Format) -> Iterator[tuple[str, Any]]:
    if fmt == "jsonl":
        yield from _jsonl_records(path)
        return
    rows = _parquet_rows(path) if fmt == "parquet" else _datasets_rows(path)
    for i, row in enumerate(rows):
        yield f"{path} row {i}", row


def _jsonl_records(path: Path) -> Iterator[tuple[str, Any]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot be read as UTF-8 JSON lines ({err})") from None
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        location = f"{path} line {number}"
        try:
            yield location, json.loads(line)
        except ValueError as err:
            yield location, _Skip("bad entry", f"{location}: not JSON ({err})")


def optional_module(module: str, extra: str, what: str) -> ModuleType:
    """Imports ``module``; ``MissingDependency`` naming ``pip install 'affgrasp-jax[extra]'`` when it is missing."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingDependency(f"{what} need {module}: pip install 'affgrasp-jax[{extra}]' ({err})") from err


def _parquet_rows(path: Path) -> list[Any]:
    pq = optional_module("pyarrow.parquet", "parquet", "Parquet manifests")
    try:
        return pq.read_table(path).to_pylist()
    except (OSError, ValueError) as err:  # pyarrow's ArrowInvalid is a ValueError
        raise DataError(f"{path}: not a readable Parquet file ({err})") from None


def _datasets_rows(path: Path) -> list[Any]:
    datasets = optional_module("datasets", "datasets", "`datasets` folders")
    try:
        loaded = datasets.load_from_disk(str(path))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DataError(f"{path}: not a readable `datasets` save ({err})") from None
    if isinstance(loaded, datasets.DatasetDict):
        splits = list(loaded)
        raise DataError(
            f"{path}: a DatasetDict of splits {', '.join(splits)}; name one split's folder, e.g. {path / splits[0]}"
        )
    return loaded.to_list()


# --------------------------------------------------------------------------------------------
# Record -> sample: the columns checked, the paths inside the folder or the root and present.


def _sample(record: Any, folder: Path, root: Path, label: str, location: str) -> AffordanceSample:
    values = _columns(record, location)
    paths = {key: _checked_path(values[key], key, folder, root, location) for key in PATH_COLUMNS if key in values}
    if "mask" not in paths:
        paths["mask"] = _box_mask(paths["image"], _boxes(values["boxes"], location), location)
    camera = {key: values[key] for key in ("intrinsics", "extrinsics", "depth_scale") if key in values}
    if camera:
        if "intrinsics" not in camera:
            raise _Skip("bad entry", f"{location}: extrinsics and depth_scale are read only with intrinsics")
        if "camera" in paths:
            raise _Skip("bad entry", f"{location}: give camera or intrinsics, not both")
        paths["camera"] = _camera_file(camera, location)
    return AffordanceSample(
        sample_id=_id_base(values.get("id"), values.get("mask") or values["image"], values.get("class_id")),
        subset=label,
        image_path=paths["image"],
        mask_path=paths["mask"],
        object_class=values["object_class"],
        class_id=values.get("class_id"),
        question=values.get("instruction"),
        answer=values.get("answer"),
        aff_methods=values["aff_methods"],
        aff_parts=values["aff_parts"],
        depth_path=paths.get("depth"),
        camera_path=paths.get("camera"),
    )


def _bad(location: str, key: str, value: Any, expected: str) -> _Skip:
    return _Skip("bad entry", f"{location}: {key} is {value!r:.80}, expected {expected}")


def _columns(record: Any, location: str) -> dict[str, Any]:
    """The record's present columns (null and ``""`` are absent), their types checked: the
    required ones there, ``aff_methods`` / ``aff_parts`` as tuples, an integer ``id`` as text."""
    if isinstance(record, _Skip):
        raise record
    if not isinstance(record, dict):
        raise _Skip("bad entry", f"{location}: expected an object of columns, got {type(record).__name__}")
    values = {key: value for key, value in record.items() if value is not None and value != ""}
    missing = [key for key in REQUIRED if key not in values]
    if "mask" not in values and "boxes" not in values:
        missing.append("mask or boxes")
    if missing:
        raise _Skip("bad entry", f"{location}: missing column(s) {', '.join(missing)}")
    if isinstance(values.get("id"), int) and not isinstance(values["id"], bool):
        values["id"] = str(values["id"])
    for key in (*PATH_COLUMNS, *TEXT_COLUMNS):
        if key in values and not isinstance(values[key], str):
            raise _bad(location, key, values[key], "a string")
    class_id = values.get("class_id")
    if class_id is not None and (isinstance(class_id, bool) or not isinstance(class_id, int)):
        raise _bad(location, "class_id", class_id, "an integer")
    for key in ("aff_methods", "aff_parts"):
        value = values.get(key, ())
        value = (value,) if isinstance(value, str) else value
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise _bad(location, key, values[key], "a string or a list of strings")
        values[key] = tuple(value)
    return values


def _checked_path(raw: str, key: str, folder: Path, root: Path, location: str) -> Path:
    """``raw`` resolved against ``folder``, inside ``folder`` or else inside ``root``, and a file."""
    joined = str(folder / raw)  # an absolute ``raw`` stays as it is
    try:
        path = _inside_root(folder, joined, location)
    except _Skip as skip:
        if skip.reason != "path outside root":
            raise
        try:
            path = _inside_root(root, joined, location)
        except _Skip:
            raise _Skip(
                "path outside root", f"{location}: {key} {raw!r} resolves outside {folder} and {root}"
            ) from None
    if not path.is_file():
        raise _Skip("missing file", f"{location}: {key} file {path} not found")
    return path


def _id_base(given: str | None, path: str, class_id: int | None) -> str:
    """The id column, or RAGNet's rule on the path as written: ``/`` -> ``__``, suffix dropped."""
    if given is None:
        given = "__".join(part for part in Path(path).with_suffix("").parts if part != Path(path).anchor)
        if class_id is not None:
            given = f"{given}__id{class_id}"
    return _UNSAFE_ID_CHARS.sub("_", given)


def _numbers(value: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """``value`` as finite float64 numbers of ``shape`` (given nested or flat), or ``None``."""
    try:
        array = np.asarray(value, np.float64)
    except (ValueError, TypeError):
        return None
    if array.size != math.prod(shape) or array.shape not in (shape, (array.size,)):
        return None
    return array.reshape(shape) if np.isfinite(array).all() else None


def _boxes(value: Any, location: str) -> list[tuple[int, int, int, int]]:
    flat = _numbers(value, (4,))
    if flat is not None:
        return [tuple(int(round(v)) for v in flat)]
    count = len(value) if isinstance(value, (list, tuple)) else 0
    array = _numbers(value, (count, 4)) if count else None
    if array is None:
        raise _bad(location, "boxes", value, "[x1, y1, x2, y2] or a list of them")
    return [tuple(int(round(v)) for v in row) for row in array]


def _box_mask(image: Path, boxes: list[tuple[int, int, int, int]], location: str) -> Path:
    """The filled union of ``boxes`` on the image's frame, as a 0 / 255 PNG in ``DERIVED_DIR``."""
    try:
        with Image.open(image) as opened:
            width, height = opened.size
    except (OSError, ValueError, Image.DecompressionBombError) as err:
        raise _Skip("unreadable image", f"{location}: {image}: {err}") from None
    for x1, y1, x2, y2 in boxes:
        if not (0 <= x1 <= x2 < width and 0 <= y1 <= y2 < height):
            raise _Skip(
                "bad entry",
                f"{location}: box {[x1, y1, x2, y2]} is not inside the {width}x{height} image "
                "(inclusive corners: 0 <= x1 <= x2 < width, 0 <= y1 <= y2 < height)",
            )
    key = json.dumps([width, height, sorted(boxes)])
    mask = np.zeros((height, width), np.uint8)
    for x1, y1, x2, y2 in boxes:
        mask[y1 : y2 + 1, x1 : x2 + 1] = 255
    return _derived(f"box-{_digest(key)}.png", lambda: cv2.imencode(".png", mask)[1].tobytes())


def _camera_file(camera: dict[str, Any], location: str) -> Path:
    """The camera JSON (K, E, depth_scale) of inline values, in ``DERIVED_DIR``."""
    intrinsics = _numbers(camera["intrinsics"], (3, 3))
    if intrinsics is None:
        raise _bad(location, "intrinsics", camera["intrinsics"], "3 x 3 finite numbers (nested or flat)")
    extrinsics = _numbers(camera["extrinsics"], (4, 4)) if "extrinsics" in camera else None
    if "extrinsics" in camera and extrinsics is None:
        raise _bad(location, "extrinsics", camera["extrinsics"], "4 x 4 finite numbers (nested or flat)")
    scale = camera.get("depth_scale", 1e-3)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
        raise _bad(location, "depth_scale", scale, "a finite positive number")
    text = json.dumps(
        {"K": intrinsics.tolist(), "E": None if extrinsics is None else extrinsics.tolist(), "depth_scale": scale}
    )
    return _derived(f"camera-{_digest(text)}.json", text.encode)


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _derived(name: str, content: Any) -> Path:
    """``DERIVED_DIR / name``, written from ``content()`` unless an earlier opening wrote it."""
    path = DERIVED_DIR / name
    if path.is_file():
        return path
    try:
        DERIVED_DIR.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{name}.{os.getpid()}")
        partial.write_bytes(content())
        os.replace(partial, path)  # processes opening the same manifest each write whole files
    except OSError as err:
        raise DataError(f"{DERIVED_DIR}: cannot write the derived file {name} ({err.strerror or err})") from None
    return path


# --------------------------------------------------------------------------------------------
# Subset -> manifest (``affgrasp data convert``).


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
    """``affgrasp data convert``: the subset ``data.subset`` under ``data.root`` written as a manifest."""

    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    format: Literal["jsonl", "parquet"] = "jsonl"


def manifest_records(samples: Sequence[AffordanceSample], folder: Path) -> list[dict[str, Any]]:
    """One record of every column ``open_manifest`` reads back as ``samples`` (``None`` where absent).

    Paths under ``folder`` (the manifest's) are written relative to it, the others absolute; a mask
    or camera drawn from a manifest's boxes or intrinsics is copied into ``folder/files/``.
    """
    folder = resolve_path(folder)

    def where(path: Path | None) -> str | None:
        if path is None:
            return None
        if path.parent == DERIVED_DIR:
            copy = folder / "files" / path.name
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, copy)
            path = copy
        return path.relative_to(folder).as_posix() if path.is_relative_to(folder) else str(path)

    return [
        {
            "id": s.sample_id,
            "image": where(s.image_path),
            "mask": where(s.mask_path),
            "object_class": s.object_class,
            "class_id": s.class_id,
            "instruction": s.question,
            "answer": s.answer,
            "aff_methods": list(s.aff_methods),
            "aff_parts": list(s.aff_parts),
            "depth": where(s.depth_path),
            "camera": where(s.camera_path),
        }
        for s in samples
    ]


def check_manifest_path(path: str | Path, fmt: str) -> Path:
    """``path`` when its suffix names format ``fmt`` (``open_subset`` tells manifests by it), else ``DataError``."""
    path = Path(path)
    if SUFFIXES.get(path.suffix) != fmt:
        suffix = next(s for s, f in SUFFIXES.items() if f == fmt)
        raise DataError(f"{path}: a {fmt} manifest's name must end in {suffix} (open_subset tells manifests by it)")
    return path


def write_manifest(samples: Sequence[AffordanceSample], path: str | Path, fmt: str = "jsonl") -> Path:
    """Writes ``samples`` as the manifest ``path`` (``jsonl`` or ``parquet``, named by its suffix); returns it."""
    path = check_manifest_path(path, fmt)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = manifest_records(samples, path.parent)
    if fmt == "jsonl":
        lines = (json.dumps({k: v for k, v in record.items() if v is not None}) + "\n" for record in records)
        return write_atomic(path, "".join(lines))
    pa = optional_module("pyarrow", "parquet", "Parquet manifests")
    pq = optional_module("pyarrow.parquet", "parquet", "Parquet manifests")
    partial = path.with_name(f".{path.name}.partial")
    pq.write_table(pa.Table.from_pylist(records), partial)
    os.replace(partial, path)
    return path
