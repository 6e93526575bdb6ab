"""The run folder: a checkpoint folder resumes only the config it belongs to (the mesh may change)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.parallel.mesh import MeshConfig
from affgrasp_jax.train.rundir import check_resumable, data_root


@dataclasses.dataclass(frozen=True)
class RunConfig:
    steps: int = 10
    learning_rate: float = 0.1
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)
    tensorboard: bool = False


def _fake_checkpoint(ckpt_dir, step=4):
    (ckpt_dir / str(step)).mkdir(parents=True)


def test_a_fresh_folder_gets_the_config_and_does_not_resume(tmp_path):
    cfg = RunConfig(steps=7)
    assert check_resumable(cfg, tmp_path / "checkpoints") is False
    assert C.from_dict(RunConfig, C.load_file(tmp_path / "checkpoints" / "config.yaml")) == cfg
    # a config beside no finished checkpoint is replaced, not compared
    assert check_resumable(dataclasses.replace(cfg, steps=9), tmp_path / "checkpoints") is False
    assert C.load_file(tmp_path / "checkpoints" / "config.yaml")["steps"] == 9


def test_checkpoints_resume_the_same_config_on_any_mesh(tmp_path):
    ckpt_dir = tmp_path / "checkpoints"
    check_resumable(RunConfig(), ckpt_dir)
    _fake_checkpoint(ckpt_dir)
    assert check_resumable(RunConfig(), ckpt_dir) is True
    assert check_resumable(RunConfig(mesh=MeshConfig(data=2, fsdp=4)), ckpt_dir) is True
    assert check_resumable(RunConfig(tensorboard=True), ckpt_dir) is True  # logging may be switched on
    with pytest.raises(C.ConfigError, match="another config \\(differs in learning_rate\\)"):
        check_resumable(RunConfig(steps=11, learning_rate=0.2), ckpt_dir)
    with pytest.raises(C.ConfigError, match="differs in steps.*steps may only be raised"):
        check_resumable(RunConfig(steps=9), ckpt_dir)
    with pytest.raises(C.ConfigError, match="differs in mesh"):
        check_resumable(RunConfig(mesh=MeshConfig(fsdp=2)), ckpt_dir, may_change=())


def test_raising_steps_extends_the_run_and_records_the_new_length(tmp_path):
    ckpt_dir = tmp_path / "checkpoints"
    check_resumable(RunConfig(steps=10), ckpt_dir)
    _fake_checkpoint(ckpt_dir, step=10)  # a finished run
    assert check_resumable(RunConfig(steps=15), ckpt_dir) is True
    assert C.load_file(ckpt_dir / "config.yaml")["steps"] == 15
    assert check_resumable(RunConfig(steps=15), ckpt_dir) is True  # and resumes as the longer run
    with pytest.raises(C.ConfigError, match="differs in steps"):
        check_resumable(RunConfig(steps=10), ckpt_dir)


def test_a_given_data_root_is_used_as_it_is(tmp_path):
    assert data_root(str(tmp_path / "ragnet"), SynthConfig(), tmp_path / "run", resuming=False) == tmp_path / "ragnet"
    assert not (tmp_path / "run").exists()


def test_the_synthetic_data_is_generated_once_per_run(tmp_path):
    synth = C.preset(SynthConfig, "tiny")
    root = data_root("", synth, tmp_path, resuming=False)
    assert root == tmp_path / "data" and (root / "synth_meta.json").exists()
    stamp = (root / "synth_meta.json").stat().st_mtime_ns
    assert data_root("", synth, tmp_path, resuming=True) == root
    assert (root / "synth_meta.json").stat().st_mtime_ns == stamp  # a resumed run reuses it


def test_an_extended_run_reads_on_where_its_data_stopped(synth_root):
    """The prompt iterator of a longer run (more epochs) takes the shorter run's saved position."""
    from affgrasp_jax.data.ragnet import open_subset
    from affgrasp_jax.prompting import SegmentConfig
    from affgrasp_jax.train.policy import train_batches

    subset, segment = open_subset(synth_root, "synth_train"), SegmentConfig(input_size=28)
    short = train_batches(subset, segment, steps=2, batch_size=4, seed=3)
    for _ in range(3):
        next(short)
    position = short.get_state()
    longer = train_batches(subset, segment, steps=40, batch_size=4, seed=3)
    uninterrupted = [next(longer)["index"] for _ in range(5)][3:]
    extended = train_batches(subset, segment, steps=40, batch_size=4, seed=3)
    extended.set_state(position)
    for want in uninterrupted:
        np.testing.assert_array_equal(next(extended)["index"], want)
