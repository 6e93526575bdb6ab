"""``train sft`` end to end on the tiny model: what a run writes, resume, CoT files, sharding, bad configs.

One trainer (one set of compiled programs) serves every in-process run of the tiny config.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from affgrasp_jax import config as C
from affgrasp_jax.data.ragnet import open_subset
from affgrasp_jax.errors import InputError
from affgrasp_jax.models.lora import LoraConfig
from affgrasp_jax.rl.rewards import score
from affgrasp_jax.train.checkpoint import Checkpointer
from affgrasp_jax.train.grpo import GrpoTrainConfig
from affgrasp_jax.train.metrics import read_metrics
from affgrasp_jax.train.policy import build_model
from affgrasp_jax.train.sft import SftTrainConfig, SftTrainer, check_config, cot_targets, resolved_steps, train_sft

STEPS = 6


def tiny_config(data_root: Path, **changes) -> SftTrainConfig:
    return dataclasses.replace(
        C.preset(SftTrainConfig, "tiny"),
        data_root=str(data_root),
        **{"steps": STEPS, "checkpoint_every": 2, "keep_checkpoints": 3, **changes},
    )


@pytest.fixture(scope="module")
def trainer(synth_root) -> SftTrainer:
    return SftTrainer(tiny_config(synth_root), STEPS)


@pytest.fixture(scope="module")
def uninterrupted(trainer, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sft_full")
    return out, train_sft(trainer.cfg, out, trainer=trainer)


def trained_leaves(trainer: SftTrainer, run_dir: Path, step: int | None = None) -> list[np.ndarray]:
    with Checkpointer(run_dir / "checkpoints", create=False) as ckpt:
        _, state, _ = ckpt.restore(trainer.initial_state(), step=step)
    return [np.asarray(x) for x in jax.tree.leaves(state["trainable"])]


def test_a_run_writes_metrics_evaluations_and_a_model_grpo_starts_from(trainer, uninterrupted):
    out, report = uninterrupted
    assert report["step"] == STEPS and not report["stopped"] and report["skipped_steps"] == 0
    records = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))
    assert all(np.isfinite(r[k]) for r in records for k in ("loss", "token_accuracy", "grad_norm", "lr", "tokens"))
    # warm-up then cosine: the rate rises for 2 steps, then falls
    rates = [r["lr"] for r in records]
    assert rates[0] < rates[1] < rates[2] and rates[2] > rates[-1]
    assert records[-1]["loss"] < records[0]["loss"]
    evals = json.loads((out / "eval.json").read_text())
    assert evals["before"]["count"] == evals["after"]["count"] == 4
    assert {"answer_format", "accuracy", "thinking_format"} <= set(evals["after"])
    assert (out / "curves.png").stat().st_size > 0
    # the export loads as GRPO's policy (adapters and all) with the logits of the trained SFT model
    grpo = dataclasses.replace(C.preset(GrpoTrainConfig, "tiny"), model=report["model"])
    policy, tokenizer = build_model(grpo)
    with Checkpointer(out / "checkpoints", create=False) as ckpt:
        trained = trainer.model_with(ckpt.restore(trainer.initial_state())[1]["trainable"])
    ids = np.asarray([[97, 5, 9, 14]], np.int32)
    np.testing.assert_allclose(
        np.asarray(policy(input_ids=ids).logits), np.asarray(trained(input_ids=ids).logits), atol=1e-5
    )
    assert len(tokenizer) == len(trainer.tokenizer)


def test_any_checkpoint_exports_as_the_runs_end_would(trainer, uninterrupted, tmp_path, capsys):
    from affgrasp_jax.cli import main
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration

    run, report = uninterrupted
    ids = np.asarray([[97, 5, 9, 14]], np.int32)

    def logits(model):
        return np.asarray(model(input_ids=ids).logits)

    assert main(["train", "export", str(run), "--out", str(tmp_path / "step2"), "--step", "2"]) == 0
    assert f"exported step 2 of the sft run {run}" in capsys.readouterr().out
    with Checkpointer(run / "checkpoints", create=False) as ckpt:
        at_2 = trainer.model_with(ckpt.restore(trainer.initial_state(), step=2)[1]["trainable"])
    exported = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "step2")
    np.testing.assert_allclose(logits(exported), logits(at_2), atol=1e-6)
    assert (tmp_path / "step2" / "tokenizer_config.json").is_file()
    # the newest checkpoint is the run's last step: its export is the run's own model/
    assert main(["train", "export", str(run), "--out", str(tmp_path / "newest")]) == 0
    np.testing.assert_allclose(
        logits(Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "newest")),
        logits(Qwen2_5_VLForConditionalGeneration.from_pretrained(report["model"])),
        atol=1e-6,
    )
    capsys.readouterr()
    for argv, message in [
        ([str(run), "--step", "99"], "no checkpoint of step 99"),
        ([str(tmp_path)], "is not a training run folder"),
    ]:
        assert main(["train", "export", *argv, "--out", str(tmp_path / "x")]) == 2
        assert message in capsys.readouterr().err


def test_a_stopped_run_resumes_to_the_same_parameters(trainer, uninterrupted, tmp_path):
    full_dir, _ = uninterrupted
    assert train_sft(trainer.cfg, tmp_path, stop_after=2, trainer=trainer)["stopped"]
    assert not (tmp_path / "model").exists()
    report = train_sft(trainer.cfg, tmp_path, trainer=trainer)
    assert report["step"] == STEPS and not report["stopped"]
    for a, b in zip(trained_leaves(trainer, full_dir), trained_leaves(trainer, tmp_path)):
        np.testing.assert_array_equal(a, b)
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == list(range(1, STEPS + 1))


def _cot_file(path: Path, synth_root: Path, ids: list[str], frame: int) -> Path:
    """A CoT file of ``ids`` whose answers hold one item in a ``frame`` square."""
    lines = [
        json.dumps(
            {
                "sample_id": i,
                "subset": "synth_train",
                "instruction": "",
                "think": f"reasoning {n}.",
                "answer": [
                    {"bbox": [10, 20, 110, 120], "point": [60, 70], "aff_methods": ["grasp"], "aff_parts": ["handle"]}
                ],
                "frame": [frame, frame],
                "status": "valid",
                "prompt_version": "test",
                "backend": "test",
            }
        )
        for n, i in enumerate(ids)
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cot_targets_are_rescaled_to_the_input_square_and_score_as_answers(synth_root, tmp_path):
    ids = [s.sample_id for s in open_subset(synth_root, "synth_train").samples[:2]]
    targets = cot_targets(_cot_file(tmp_path / "cot.jsonl", synth_root, ids, 224), 112)
    assert list(targets) == ids
    assert targets[ids[0]] == (
        '<think>reasoning 0.</think><answer>[{"bbox": [5, 10, 55, 60], "point": [30, 35], '
        '"aff_methods": ["grasp"], "aff_parts": ["handle"]}]</answer>'
    )
    truth = [[{"bbox": [5, 10, 55, 60], "point": [30, 35]}]]
    rewards = score([targets[ids[0]]], truth, np.array([[112.0, 112.0]]))
    assert rewards["thinking_format"][0] == 1 and rewards["accuracy"][0] == 3


def test_only_samples_with_a_cot_record_train(trainer, synth_root, tmp_path):
    ids = [s.sample_id for s in open_subset(synth_root, "synth_train").samples[:5]]
    cot = _cot_file(tmp_path / "cot.jsonl", synth_root, ids, 112)
    report = train_sft(dataclasses.replace(trainer.cfg, cot=str(cot)), tmp_path / "run", trainer=trainer, stop_after=2)
    assert report["train_samples"] == 5 and report["stopped"]
    # one epoch of 5 samples in batches of 4 is 2 steps
    assert resolved_steps(dataclasses.replace(trainer.cfg, steps=0, epochs=1.0), 5) == 2
    assert resolved_steps(dataclasses.replace(trainer.cfg, steps=0, epochs=3.0), 5) == 4


def test_answers_only_targets_drop_the_reasoning(trainer, tmp_path, monkeypatch):
    texts: list[str] = []
    batch = trainer.batch
    monkeypatch.setattr(trainer, "batch", lambda prompts, targets: texts.extend(targets) or batch(prompts, targets))
    train_sft(dataclasses.replace(trainer.cfg, answers_only=True), tmp_path / "run", trainer=trainer, stop_after=1)
    assert texts and all(t.startswith("<answer>[{") and t.endswith("</answer>") for t in texts if t)


def test_a_broken_cot_file_is_a_clear_error(synth_root, tmp_path):
    good = _cot_file(tmp_path / "cot.jsonl", synth_root, ["a"], 112)
    broken = tmp_path / "broken.jsonl"
    broken.write_text(good.read_text() + '{"sample_id": "b", "think": "x"}\n')
    with pytest.raises(InputError, match="broken.jsonl line 2 is not a CoT record"):
        cot_targets(broken, 112)
    with pytest.raises(InputError, match="0 training sample.* with a CoT record, fewer than one batch"):
        train_sft(tiny_config(synth_root, cot=str(good)), tmp_path / "run")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"lora": LoraConfig(), "train_extra": ""}, "nothing would train"),
        ({"batch_size": 4, "micro_batches": 3}, "must divide into micro_batches"),
        ({"steps": 0, "epochs": 0.0}, "epochs must be > 0"),
        ({"cot": "/no/such/file.jsonl"}, "is not a file"),
        ({"train_extra": "("}, "train_extra is not a regex"),
    ],
)
def test_configs_that_cannot_work_are_refused(synth_root, change, message):
    with pytest.raises(C.ConfigError, match=message):
        check_config(tiny_config(synth_root, **change))


# The first 2 steps of the tiny run on 8 devices (data=2 x fsdp=2 x tensor=2), without held-out evaluation;
# prints the logged losses. argv: run folder, data root.
SHARDED_RUN = (
    """
import dataclasses, json, sys
import jax
from affgrasp_jax import config as C
from affgrasp_jax.train.metrics import read_metrics
from affgrasp_jax.train.sft import SftTrainConfig, train_sft
from affgrasp_jax.parallel.mesh import MeshConfig

out, data = sys.argv[1], sys.argv[2]
cfg = dataclasses.replace(C.preset(SftTrainConfig, "tiny"), data_root=data, steps=%d, checkpoint_every=2,
                          keep_checkpoints=3, eval_subset="", mesh=MeshConfig(data=2, fsdp=2, tensor=2))
report = train_sft(cfg, out, stop_after=2)
print("RUN", json.dumps({"mesh": report["mesh"], "loss": [r["loss"] for r in read_metrics(out + "/metrics.jsonl")]}))
"""
    % STEPS
)


def test_steps_on_8_devices_with_a_tensor_axis_equal_one_device(trainer, uninterrupted, on_fake_devices, tmp_path):
    lines = on_fake_devices(SHARDED_RUN, "RUN", str(tmp_path / "run"), trainer.cfg.data_root)
    result = json.loads(lines[0].split(" ", 1)[1])
    assert result["mesh"] == {"data": 2, "fsdp": 2, "tensor": 2}
    one_device = uninterrupted[0]
    np.testing.assert_allclose(
        result["loss"], [r["loss"] for r in read_metrics(one_device / "metrics.jsonl")][:2], rtol=1e-5
    )
    for a, b in zip(trained_leaves(trainer, one_device, step=2), trained_leaves(trainer, tmp_path / "run", step=2)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
