"""Manifests (JSON lines, Parquet, `datasets` folders) opened as subsets, and ``affgrasp data convert``."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from affgrasp_jax.cli import main
from affgrasp_jax.config import ConfigError
from affgrasp_jax.data import manifest
from affgrasp_jax.data.config import DataConfig
from affgrasp_jax.data.manifest import COLUMNS, write_manifest
from affgrasp_jax.data.pipeline import make_dataset
from affgrasp_jax.data.ragnet import open_subset, open_subsets
from affgrasp_jax.data.sample import DataError, instruction_of
from affgrasp_jax.errors import MissingDependency

SIZE = 32
K = [[30.0, 0.0, 16.0], [0.0, 30.0, 16.0], [0.0, 0.0, 1.0]]
RECORDS = [
    {
        "id": "a",
        "image": "img/a.png",
        "mask": "mask/a.png",
        "object_class": "mug",
        "instruction": "grasp the mug",
        "aff_parts": "handle",
        "depth": "depth/a.png",
        "intrinsics": K,
        "depth_scale": 0.002,
    },
    {"image": "img/b.png", "boxes": [[2, 3, 9, 7], [20, 20, 25, 30]], "object_class": "knife"},
    {"image": "img/b.png", "mask": "mask/b.png", "class_id": 2, "object_class": "pot", "aff_methods": ["grasp"]},
]


@pytest.fixture(autouse=True)
def derived_dir(tmp_path, monkeypatch) -> Path:
    """Masks drawn from boxes and cameras from intrinsics go under the test's folder."""
    folder = tmp_path / "derived"
    monkeypatch.setattr(manifest, "DERIVED_DIR", folder)
    return folder


def own_data(folder: Path) -> Path:
    """A folder of one's own: two PNG images, two label images and one depth image, 32 x 32."""
    rng = np.random.default_rng(0)
    for path in ("img/a.png", "img/b.png", "mask/a.png", "mask/b.png", "depth/a.png"):
        (folder / path).parent.mkdir(parents=True, exist_ok=True)
    for name in ("a", "b"):
        assert cv2.imwrite(str(folder / f"img/{name}.png"), rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8))
    label = np.zeros((SIZE, SIZE), np.uint8)
    label[4:12, 5:20] = 1
    label[20:28, 2:9] = 2
    assert cv2.imwrite(str(folder / "mask/a.png"), label)
    assert cv2.imwrite(str(folder / "mask/b.png"), label)
    assert cv2.imwrite(str(folder / "depth/a.png"), np.full((SIZE, SIZE), 500, np.uint16))
    return folder


def write_jsonl(path: Path, records: list) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in records))
    return path


def full_rows(records: list[dict]) -> list[dict]:
    """Every column in every row (None where absent), as a table holds them."""
    return [{key: record.get(key) for key in COLUMNS} for record in records]


def plain(samples):
    """Samples without the subset name they were opened under."""
    return [dataclasses.replace(s, subset="") for s in samples]


def test_jsonl_manifest_through_the_pipeline(tmp_path):
    folder = own_data(tmp_path / "mine")
    path = write_jsonl(folder / "train.jsonl", RECORDS)
    subset = open_subset(tmp_path / "mine", "train.jsonl", strict=True)
    assert subset.name == "train.jsonl" and subset.spec.kind == "manifest" and subset.spec.layout == "jsonl"
    assert subset.root == folder and subset.spec.file == str(path)
    assert [s.sample_id for s in subset.samples] == ["a", "img__b", "mask__b__id2"]
    first, boxed, labelled = subset.samples
    assert instruction_of(first) == "grasp the mug" and first.aff_parts == ("handle",)
    assert instruction_of(labelled) == "grasp the handle of the pot" and labelled.aff_methods == ("grasp",)

    batches = list(make_dataset(subset, DataConfig(image_size=SIZE, batch_size=2)))
    assert [b["valid"].tolist() for b in batches] == [[True, True], [True, False]]
    batch = np.concatenate([b["mask"] for b in batches])
    label = cv2.imread(str(folder / "mask/a.png"), cv2.IMREAD_UNCHANGED)
    expected_boxes = np.zeros((SIZE, SIZE), bool)
    expected_boxes[3:8, 2:10] = expected_boxes[20:31, 20:26] = True
    assert np.array_equal(batch[0], label > 0)
    assert np.array_equal(batch[1], expected_boxes)
    assert np.array_equal(batch[2], label == 2)
    rgb = cv2.cvtColor(cv2.imread(str(folder / "img/a.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(batches[0]["image"][0], rgb)

    loaded = subset.load(0)
    assert np.allclose(loaded.depth, 1.0) and np.array_equal(loaded.intrinsics, np.asarray(K))
    assert subset.load(1).depth is None and subset.skips.total == 0


def test_parquet_and_datasets_folders_give_the_jsonl_samples(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    datasets = pytest.importorskip("datasets")
    import pyarrow as pa

    folder = own_data(tmp_path / "mine")
    write_jsonl(folder / "m.jsonl", RECORDS)
    pq.write_table(pa.Table.from_pylist(full_rows(RECORDS)), folder / "m.parquet")
    datasets.Dataset.from_list(full_rows(RECORDS)).save_to_disk(str(folder / "m_hf"))
    opened = {name: open_subset(folder, name, strict=True) for name in ("m.jsonl", "m.parquet", "m_hf/")}
    assert opened["m_hf/"].name == "m_hf" and opened["m_hf/"].spec.layout == "datasets"
    reference = opened["m.jsonl"]
    for name, subset in opened.items():
        assert plain(subset.samples) == plain(reference.samples), name
        for mine, theirs in zip(subset.iter_loaded(), reference.iter_loaded()):
            assert np.array_equal(mine.mask, theirs.mask) and np.array_equal(mine.image, theirs.image)

    datasets.DatasetDict({"train": datasets.Dataset.from_list(full_rows(RECORDS))}).save_to_disk(str(folder / "dd"))
    with pytest.raises(DataError, match=r"DatasetDict of splits train; name one split's folder"):
        open_subset(folder, "dd/")
    (folder / "plain").mkdir()
    with pytest.raises(DataError, match="a folder without a `datasets` save"):
        open_subset(folder, "plain/")


def test_convert_reproduces_the_subset(synth_root, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "manifests" / "val.jsonl"  # outside the root: paths written absolute
    assert main(["data", "convert", "--root", str(synth_root), "--subset", "synth_val_seen", "--out", str(out)]) == 0
    assert "wrote 6 records" in capsys.readouterr().out and (out.parent / "val.jsonl.config.yaml").is_file()
    assert json.loads(out.read_text().splitlines()[0])["image"].startswith(str(synth_root))
    assert main(["data", "convert", "--root", str(synth_root), "--subset", "synth_easy", "--format", "parquet"]) == 0
    default = "runs/manifests/synth_easy.parquet"  # found in the working directory
    for name, written in (("synth_val_seen", str(out)), ("synth_easy", default)):
        original, copy = open_subset(synth_root, name), open_subset(synth_root, written, strict=True)
        assert len(copy) == len(original) > 0
        assert plain(copy.samples) == plain(original.samples)
        assert [instruction_of(s) for s in copy.samples] == [instruction_of(s) for s in original.samples]
        for mine, theirs in zip(copy.iter_loaded(), original.iter_loaded(), strict=True):
            assert np.array_equal(mine.mask, theirs.mask) and np.array_equal(mine.depth, theirs.depth)

    pooled = open_subsets(synth_root, f"synth_val_seen+{out}")
    assert len(pooled) == 12 and pooled.samples[6].sample_id == pooled.samples[0].sample_id + "__1"


def test_convert_copies_drawn_masks_next_to_the_manifest(tmp_path, derived_dir):
    folder = own_data(tmp_path / "mine")
    write_jsonl(folder / "m.jsonl", RECORDS)
    again = write_manifest(open_subset(folder, "m.jsonl").samples, tmp_path / "copy" / "m.jsonl")
    rows = [json.loads(line) for line in again.read_text().splitlines()]
    assert rows[1]["mask"].startswith("files/box-") and rows[0]["camera"].startswith("files/camera-")
    for path in derived_dir.iterdir():
        path.unlink()  # the copy no longer needs the derived files
    copy = open_subset(folder, str(again), strict=True)
    assert [loaded.mask.sum() for loaded in copy.iter_loaded()] == [8 * 15 + 8 * 7, 5 * 8 + 11 * 6, 8 * 7]
    with pytest.raises(DataError, match=r"must end in \.parquet"):
        write_manifest(copy.samples, tmp_path / "m.jsonl", "parquet")


def test_bad_records_are_counted_skips_or_errors_in_strict(tmp_path, caplog):
    folder = own_data(tmp_path / "root" / "mine")
    (tmp_path / "outside.png").write_bytes((folder / "mask/a.png").read_bytes())
    (tmp_path / "root" / "mask").mkdir()
    (tmp_path / "root" / "mask" / "b.png").write_bytes((folder / "mask/b.png").read_bytes())
    good = {"image": "img/a.png", "mask": "mask/a.png", "object_class": "mug"}
    bad = [
        "{not json",
        "[1, 2]",
        {"mask": "mask/a.png", "object_class": "mug"},  # no image
        {"image": "img/a.png", "object_class": "mug"},  # no target
        {**good, "mask": "../../outside.png"},
        {**good, "mask": str(tmp_path / "outside.png")},
        {**good, "image": "img/gone.png"},
        {**good, "class_id": "2"},
        {**good, "aff_parts": [1]},
        {**good, "mask": None, "boxes": [[0, 0, SIZE, 4]]},  # past the image's edge
        {**good, "mask": None, "boxes": [[0, 0, 4]]},
        {**good, "intrinsics": [[1, 2], [3, 4]]},
        {**good, "extrinsics": np.eye(4).tolist()},  # without intrinsics
        {**good, "intrinsics": K, "camera": "mask/a.png"},
        {**good, "intrinsics": K, "depth_scale": -1},
    ]
    write_jsonl(folder / "m.jsonl", [good, *bad, {**good, "mask": "../mask/b.png"}])  # the last one: inside the root
    with caplog.at_level(logging.WARNING, logger="affgrasp_jax.data"):
        subset = open_subset(tmp_path / "root", "mine/m.jsonl")
    assert [s.sample_id for s in subset.samples] == ["mask__a", "..__mask__b"]
    assert subset.skips.counts == {"bad entry": 12, "path outside root": 2, "missing file": 1}
    assert "m.jsonl line 2: not JSON" in caplog.text and "missing column(s) mask or boxes" in caplog.text
    assert "class_id is '2', expected an integer" in caplog.text
    assert "box [0, 0, 32, 4] is not inside the 32x32 image" in caplog.text
    assert f"resolves outside {folder} and {tmp_path / 'root'}" in caplog.text
    with pytest.raises(DataError, match=r"m.jsonl line 2: not JSON .*\(bad entry\)"):
        open_subset(tmp_path / "root", "mine/m.jsonl", strict=True)

    cv2.imwrite(str(folder / "mask/small.png"), np.ones((4, 4), np.uint8))
    write_jsonl(folder / "load.jsonl", [{**good, "mask": "mask/small.png"}])
    loading = open_subset(folder, "load.jsonl")
    assert list(loading.iter_loaded()) == [] and loading.skips.counts == {"size mismatch": 1}


def test_where_a_manifest_is_found(tmp_path, monkeypatch):
    root, cwd = own_data(tmp_path / "root"), own_data(tmp_path / "cwd")
    monkeypatch.chdir(cwd)
    write_jsonl(root / "m.jsonl", RECORDS[:1])
    write_jsonl(cwd / "m.jsonl", RECORDS)
    write_jsonl(cwd / "only_here.jsonl", RECORDS[1:])
    assert len(open_subset(root, "m.jsonl")) == 1  # the data root first
    assert open_subset(root, "only_here.jsonl").root == cwd.resolve()  # then the working directory
    with pytest.raises(DataError, match=r"manifest 'gone.jsonl' not found \(looked for .*root/gone.jsonl and "):
        open_subset(root, "gone.jsonl")
    (cwd / "x.csv").write_text("")
    with pytest.raises(DataError, match="not a manifest; expected a .jsonl or .parquet file"):
        open_subset(root, "./x.csv")
    with pytest.raises(DataError, match=r"unknown subset 'mine'; known: .*, or a manifest"):
        open_subset(root, "mine")


def test_missing_optional_dependencies_name_the_extra(tmp_path, monkeypatch):
    (tmp_path / "m.parquet").write_bytes(b"")
    (tmp_path / "hf").mkdir()
    (tmp_path / "hf" / "state.json").write_text("{}")
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    monkeypatch.setitem(sys.modules, "datasets", None)
    with pytest.raises(MissingDependency, match=r"pip install 'affgrasp-jax\[parquet\]'"):
        open_subset(tmp_path, "m.parquet")
    with pytest.raises(MissingDependency, match=r"pip install 'affgrasp-jax\[datasets\]'"):
        open_subset(tmp_path, "hf/")
    with pytest.raises(MissingDependency, match=r"pip install 'affgrasp-jax\[parquet\]'"):
        write_manifest([], tmp_path / "out.parquet", "parquet")


def test_eval_takes_manifest_paths():
    from affgrasp_jax.eval.evaluate import EvalConfig, is_reasoning

    cfg = EvalConfig(subsets=("synth_val_seen", "mine/val.jsonl", "/data/x.parquet"), train_subsets=("a/b/",))
    assert cfg.subsets[1:] == ("mine/val.jsonl", "/data/x.parquet") and not is_reasoning("val.jsonl")
    with pytest.raises(ConfigError, match="unknown subset"):
        EvalConfig(subsets=("nope",))
