"""Weights & Biases logging of the run loop, offline: the metrics history, the config, the tables,
the same wandb run on resume, and the errors of a missing wandb or a damaged run id."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from affgrasp_jax import config as C
from affgrasp_jax.errors import InputError, MissingDependency
from affgrasp_jax.train.loop import LoopConfig, run_loop
from affgrasp_jax.train.metrics import MetricsLog, read_metrics
from affgrasp_jax.train.wandb_log import RUN_ID_FILE, run_id
from tests.train.test_loop import ListBatches

CFG = LoopConfig(steps=6, log_every=2, checkpoint_every=2, wandb=True, wandb_project="affgrasp-test")


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """wandb offline and quiet, every file of its own under ``tmp_path``."""
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_CONSOLE", "off")
    for name in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR", "WANDB_ARTIFACT_DIR"):
        monkeypatch.setenv(name, str(tmp_path / "wandb_home" / name.lower()))


def step(state, batch):
    """A cheap stand-in for a trainer's step: no model, no compile."""
    return {"w": state["w"] + batch}, {"loss": 1.0 / batch, "skipped": 0.0}


def run(out, **kwargs):
    return run_loop(CFG, step, {"w": jnp.zeros(())}, ListBatches([1.0 + i for i in range(CFG.steps)]), out, **kwargs)


def samples(step):
    """Two sampled completions every third step."""
    if step % 3:
        return {}
    return {"samples": [{"prompt": f"p{step}", "response": "r", "reward": step / 10}, {"prompt": "q", "reward": 0.0}]}


def wandb_records(path: Path) -> list:
    """The protobuf records of an offline run's ``.wandb`` file: after wandb's 7-byte header, the
    LevelDB log framing (32 KiB blocks; each chunk: CRC, length, type; full = 1, last = 4)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    records, chunk, offset = [], b"", 7
    while offset + 7 <= len(data):
        if (left := 32768 - offset % 32768) < 7:  # a block's tail too short for a chunk is padding
            offset += left
            continue
        _, length, kind = struct.unpack("<IHB", data[offset : offset + 7])
        chunk += data[offset + 7 : offset + 7 + length]
        offset += 7 + length
        if kind in (1, 4):
            records.append(wandb_internal_pb2.Record.FromString(chunk))
            chunk = b""
    return records


def offline_run(out: Path, index: int) -> tuple[Path, str, dict, dict[int, dict]]:
    """The ``index``-th offline run (by start) in the run folder ``out``: its folder, id, config and
    history (step -> logged values)."""
    folder = sorted((out / "wandb").glob("offline-run-*"))[index]
    (file,) = folder.glob("run-*.wandb")
    records = wandb_records(file)
    (meta,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    config = {item.key: json.loads(item.value_json) for item in meta.config.update}
    history = {}
    for record in records:
        if record.WhichOneof("record_type") == "history":
            items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            history[items["_step"]] = items
    return folder, meta.run_id, config, history


def table(folder: Path, logged: dict, name: str) -> dict:
    """The table ``name`` of a history row ``logged`` (written to a file of the run, named in the row)."""
    assert logged[f"{name}/_type"] == "table-file"
    return json.loads((folder / "files" / logged[f"{name}/path"]).read_text())


def test_a_run_logs_metrics_config_and_tables_to_wandb_and_a_resume_continues_that_run(offline, tmp_path):
    out = tmp_path / "run"
    run(out, tables=samples, stop_after=4)
    kept = (out / RUN_ID_FILE).read_text().strip()
    folder, first_id, config, history = offline_run(out, 0)
    assert first_id == kept and folder.name.endswith(kept)
    assert config["steps"] == 6 and config["wandb"] is True and config["wandb_project"] == "affgrasp-test"
    logged = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in logged] == [2, 4]
    for record in logged:
        for key in ("loss", "skipped", "skipped_steps", "step_s"):
            assert history[record["step"]][key] == pytest.approx(record[key]), key
    assert table(folder, history[3], "samples") == {
        "columns": ["prompt", "response", "reward"],
        "data": [["p3", "r", 0.3], ["q", None, 0.0]],
    }
    assert history[3]["samples/nrows"] == 2 and "loss" not in history[3]  # tables only: step 3 is not logged

    run(out, tables=samples)  # resumes from the checkpoint of step 4
    folder, resumed_id, _, history = offline_run(out, 1)
    assert resumed_id == first_id and (out / RUN_ID_FILE).read_text().strip() == kept
    assert set(history) == {6}
    assert history[6]["loss"] == pytest.approx(1 / 6) and history[6]["samples/nrows"] == 2
    assert table(folder, history[6], "samples")["data"][0] == ["p6", "r", 0.6]


def test_without_wandb_the_tables_hook_is_not_called(tmp_path):
    def never(step):
        raise AssertionError("tables asked for without a wandb run")

    result = run_loop(LoopConfig(steps=2), step, {"w": jnp.zeros(())}, ListBatches([1.0, 2.0]), tmp_path, tables=never)
    assert result.step == 2 and not (tmp_path / "wandb").exists() and not (tmp_path / RUN_ID_FILE).exists()


def test_a_missing_wandb_is_one_line_naming_the_extra_before_any_step(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if it were not installed
    calls = []

    def counted(state, batch):
        calls.append(batch)
        return step(state, batch)

    with pytest.raises(MissingDependency, match=r"pip install 'affgrasp-jax\[wandb\]'") as err:
        run_loop(CFG, counted, {"w": jnp.zeros(())}, ListBatches([1.0] * CFG.steps), tmp_path)
    assert "\n" not in str(err.value) and calls == []
    assert not (tmp_path / "metrics.jsonl").exists() and not (tmp_path / "checkpoints").exists()


def test_only_the_first_process_starts_the_wandb_run(tmp_path, monkeypatch):
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    log = MetricsLog(tmp_path / "metrics.jsonl", wandb=lambda: pytest.fail("started on process 1"))
    log.write({"step": 1, "loss": 1.0})
    assert not log.logs_tables and not (tmp_path / "metrics.jsonl").exists()
    log.close()


def test_a_damaged_run_id_file_is_named(tmp_path):
    assert run_id(tmp_path) == run_id(tmp_path)  # made once, then kept
    (tmp_path / RUN_ID_FILE).write_text("not/an id\n")
    with pytest.raises(InputError, match=rf"{RUN_ID_FILE}: 'not/an id' is not a wandb run id"):
        run_id(tmp_path)


def test_wandb_mode_is_one_of_wandbs_modes():
    base = LoopConfig(steps=1)
    assert C.from_dict(LoopConfig, {"wandb_mode": "offline"}, base=base).wandb_mode == "offline"
    with pytest.raises(C.ConfigError, match="wandb_mode: 'cloud' is not one of"):
        C.from_dict(LoopConfig, {"wandb_mode": "cloud"}, base=base)
