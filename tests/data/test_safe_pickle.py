"""The restricted unpickler: plain data loads, every global is refused before anything runs."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from affgrasp_jax.data.safe_pickle import load_pickle
from affgrasp_jax.data.sample import DataError

PLAIN = {
    "images": {"mug": ["a/b.jpg", "c.jpg"]},
    "class_ids": {"mug": [3, None]},
    "nested": [(1, 2.5, -7), {"x": True, "y": False}, "é"],
    "big": 2**80,
}
# Protocols 4 and 5 (Python 3's defaults) store bytes and sets without naming a class.
PLAIN_V4 = {**PLAIN, "more": [b"raw", frozenset({1, 2}), {3, 4}]}


class _CallsSystem:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _CallsEval:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return eval, (f"open({str(self.marker)!r}, 'w').close()",)


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_plain_data_round_trips(tmp_path, protocol):
    data = PLAIN_V4 if protocol >= 4 else PLAIN
    path = _write(tmp_path / "plain.pkl", pickle.dumps(data, protocol=protocol))
    assert load_pickle(path) == data


def test_old_protocol_sets_need_a_global_and_are_refused(tmp_path):
    path = _write(tmp_path / "set.pkl", pickle.dumps({1, 2}, protocol=2))
    with pytest.raises(DataError, match=r"refused to load global __builtin__\.set"):
        load_pickle(path)


@pytest.mark.parametrize(
    "payload, refused",
    [(_CallsSystem, f"{os.system.__module__}.system"), (_CallsEval, "builtins.eval")],
    ids=["os.system", "builtins.eval"],
)
def test_malicious_pickle_is_refused_without_side_effect(tmp_path, payload, refused):
    marker = tmp_path / "side_effect_happened"
    path = _write(tmp_path / "evil.pkl", pickle.dumps([{"frame_path": "a.jpg"}, payload(marker)]))
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert refused in str(err.value)
    assert str(path) in str(err.value)
    assert not marker.exists()


def test_objects_needing_a_class_are_refused(tmp_path):
    path = _write(tmp_path / "array.pkl", pickle.dumps({"ids": np.arange(3)}))
    with pytest.raises(DataError, match="refused to load global numpy"):
        load_pickle(path)


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "truncated or empty"),
        (pickle.dumps(PLAIN)[:-7], "truncated"),
        (b"this is not a pickle at all", "not a valid pickle"),
        (pickle.dumps([1, 2]) + b"junk", "unexpected bytes after the end"),
    ],
    ids=["empty", "truncated", "text", "trailing"],
)
def test_broken_files_are_clear_errors(tmp_path, data, message):
    path = _write(tmp_path / "broken.pkl", data)
    with pytest.raises(DataError, match=message) as err:
        load_pickle(path)
    assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="pickle file not found"):
        load_pickle(tmp_path / "absent.pkl")
