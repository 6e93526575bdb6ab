"""The ``affgrasp`` command as a user runs it: help, each data command, metrics, quickstart, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest

from affgrasp_jax import config as C
from affgrasp_jax.cli import build_parser, main, parse
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.errors import INTERRUPTED_STATUS, MissingDependency
from affgrasp_jax.eval.config import QuickstartConfig
from affgrasp_jax.grasping import GraspRunConfig
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.train.sam import SamTrainer


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for command in ("data", "metrics", "quickstart"):
        assert command in text


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "synth"],
        ["data", "inspect"],
        ["data", "prompts"],
        ["data", "convert"],
        ["metrics"],
        ["quickstart"],
        ["grasp"],
        ["train", "sam"],
        ["train", "sft"],
        ["train", "grpo"],
        ["plan"],
    ],
)
def test_each_command_has_help_with_examples(argv, capsys):
    with pytest.raises(SystemExit) as done:
        main([*argv, "--help"])
    assert done.value.code == 0
    assert "examples:" in capsys.readouterr().out


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "affgrasp_jax.cli", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and "affgrasp-jax" in result.stdout


def _flags(parser):
    """Every option of every (sub)command: {command path: {dest}}."""
    import argparse

    found = {}

    def walk(p, path):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, (*path, name))
            elif action.option_strings and path:
                found.setdefault(path, set()).add(action.dest)

    walk(parser, ())
    return found


def test_every_command_flag_is_a_known_config_flag():
    """A new flag must be added here with the config field it sets (or be --out/--preset/--config)."""
    outside = {"help", "out", "preset", "config", "print_config"}
    sets_config = {
        ("data", "synth"): set(),
        ("data", "inspect"): {"root", "subset"},
        ("data", "cot"): {"root", "subset", "backend"},
        ("data", "prompts"): {"root", "subset", "predictor", "sam"},
        ("data", "convert"): {"root", "subset", "format"},
        ("metrics",): {"pred", "root", "subset", "convention"},
        ("grasp",): {
            "rgb",
            "depth",
            "depth_scale",
            "intrinsics",
            "extrinsics",
            "mask",
            "instruction",
            "model",
            "sam",
            "segment_preset",
            "candidates",
            "candidates_frame",
            "scene_class",
            "scene_seed",
        },
        ("train", "sam"): set(),
        ("quickstart",): set(),
        ("train", "grpo"): {
            "distributed",
            "coordinator",
            "num_processes",
            "process_id",
            "start_timeout",
            "heartbeat_timeout",
        },  # launch, not config
        ("train", "sft"): {
            "distributed",
            "coordinator",
            "num_processes",
            "process_id",
            "start_timeout",
            "heartbeat_timeout",
        },
        ("eval",): {
            "model",
            "adapters",
            "sam",
            "data_root",
            "subsets",
            "segment_preset",
            "sam_prompt",
            "convention",
            "batch_size",
            "limit",
            "mode",
            "floor_mask",
            "distributed",
            "coordinator",
            "num_processes",
            "process_id",
            "start_timeout",
            "heartbeat_timeout",
        },
        ("predict",): {
            "model",
            "adapters",
            "sam",
            "segment_preset",
            "sam_prompt",
            "depth",
            "depth_scale",
            "intrinsics",
            "extrinsics",
            "candidates",
            "candidates_frame",
        },  # and the positional image, instruction
        ("plan",): {"model", "topology", "mesh", "search"},
        ("demo",): {"length"},  # --quick / --long pick the preset
        ("train", "export"): {"step"},
    }
    found = _flags(build_parser())
    assert {
        path: dests - outside for path, dests in found.items() if dests - outside or path in sets_config
    } == sets_config


def test_overrides_may_stand_before_and_after_the_flags(capsys):
    args = parse(["train", "grpo", "--preset", "tiny", "steps=5", "--out", "runs/x", "seed=1", "eval_every=2"])
    assert (
        str(args.out) == "runs/x" and args.preset == "tiny" and args.overrides == ["steps=5", "seed=1", "eval_every=2"]
    )
    with pytest.raises(SystemExit):
        parse(["train", "grpo", "--out", "runs/x", "steps=5", "--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_data_flags_land_in_the_saved_config(synth_root, tmp_path):
    out = tmp_path / "p"
    assert (
        main(
            [
                "data",
                "prompts",
                "--root",
                str(synth_root),
                "--subset",
                "synth_val_seen",
                "--predictor",
                "box",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    saved = C.load_file(out / "config.yaml")
    assert (saved["data"]["root"], saved["data"]["subset"], saved["predictor"]) == (
        str(synth_root),
        "synth_val_seen",
        "box",
    )
    again = tmp_path / "again"
    assert main(["data", "prompts", "--config", str(out / "config.yaml"), "--out", str(again)]) == 0
    assert (again / "prompts.jsonl").read_text() == (out / "prompts.jsonl").read_text()
    pred = tmp_path / "pred"
    _copy_ground_truth(synth_root, "synth_val_seen", pred)
    assert (
        main(
            [
                "metrics",
                "--pred",
                str(pred),
                "--root",
                str(synth_root),
                "--subset",
                "synth_val_seen",
                "--convention",
                "visionreasoner",
                "--out",
                str(tmp_path / "m"),
            ]
        )
        == 0
    )
    saved = C.load_file(tmp_path / "m" / "config.yaml")
    assert (saved["pred_dir"], saved["metrics"]["convention"]) == (str(pred), "visionreasoner")


def test_synth_writes_dataset_and_config(tmp_path, capsys):
    out = tmp_path / "synth"
    assert main(["data", "synth", "--preset", "tiny", "--out", str(out), "seed=7", "train=3"]) == 0
    saved = C.resolve(SynthConfig, file=out / "config.yaml")
    assert saved.seed == 7 and saved.train == 3 and saved.width == 128
    assert (out / "synth_train.pkl").is_file() and (out / "summary.json").is_file()
    assert "seed: 7" in capsys.readouterr().out


def test_inspect_counts_and_grid(synth_root, tmp_path):
    out = tmp_path / "inspect"
    assert (
        main(["data", "inspect", "--root", str(synth_root), "--subset", "synth_val_seen", "--out", str(out), "limit=4"])
        == 0
    )
    report = json.loads((out / "inspect.json").read_text())
    assert sum(report["classes"].values()) == report["entries"] == C.preset(SynthConfig, "tiny").val_seen
    grid = cv2.imread(str(out / "samples.png"))
    assert grid is not None and grid.size > 0


def test_prompts_one_record_per_sample_and_filter(synth_root, tmp_path):
    out = tmp_path / "prompts"
    assert main(["data", "prompts", "--root", str(synth_root), "--subset", "synth_train", "--out", str(out)]) == 0
    records = [json.loads(line) for line in (out / "prompts.jsonl").read_text().splitlines()]
    assert len(records) == C.preset(SynthConfig, "tiny").train
    assert all(len(r["boxes"]) >= 1 for r in records)
    assert (
        main(
            [
                "data",
                "prompts",
                "--root",
                str(synth_root),
                "--subset",
                "synth_train",
                "--out",
                str(out),
                "--predictor",
                "box",
                "prompts.iou_threshold=0.0",
            ]
        )
        == 0
    )
    report = json.loads((out / "prompts_report.json").read_text())
    assert report["self_consistency"]["kept"] == report["written"] == len(records)


def _copy_ground_truth(root, subset_name, pred_dir):
    from affgrasp_jax.data.ragnet import open_subset

    subset = open_subset(root, subset_name)
    pred_dir.mkdir(parents=True, exist_ok=True)
    for loaded in subset.iter_loaded():
        cv2.imwrite(str(pred_dir / f"{loaded.sample.sample_id}.png"), loaded.mask.astype(np.uint8) * 255)
    return subset


def test_metrics_perfect_and_missing_predictions(synth_root, tmp_path):
    pred = tmp_path / "pred"
    subset = _copy_ground_truth(synth_root, "synth_val_novel", pred)
    assert main(["metrics", "--pred", str(pred), "--root", str(synth_root), "--subset", "synth_val_novel"]) == 0
    report = json.loads((pred / "metrics_synth_val_novel.json").read_text())
    assert report["summary"]["synth_val_novel"]["gIoU"] == pytest.approx(1.0, abs=1e-4)
    assert report["missing_predictions"] == 0
    first = sorted(pred.glob("*.png"))[0]
    first.unlink()
    assert (
        main(
            [
                "metrics",
                "--pred",
                str(pred),
                "--root",
                str(synth_root),
                "--subset",
                "synth_val_novel",
                "--convention",
                "visionreasoner",
            ]
        )
        == 0
    )
    report = json.loads((pred / "metrics_synth_val_novel.json").read_text())
    n = len(subset)
    assert report["missing_predictions"] == 1
    assert report["summary"]["synth_val_novel"]["gIoU"] == pytest.approx((n - 1) / n, abs=1e-4)


def test_quickstart_tiny_end_to_end(tmp_path):
    out = tmp_path / "quick"
    assert main(["quickstart", "--preset", "tiny", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    for name in QuickstartConfig().subsets:
        row = report["box_baseline"][name]
        assert row["missing"] == 0 and 0.0 < row["gIoU"] < 1.0 and 0.0 < row["cIoU"] < 1.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["data", "inspect", "--root", "{root}", "--subset", "no_such_subset", "--out", "{tmp}/o"], "no_such_subset"),
        (["data", "synth", "--out", "{tmp}/x", "widht=3"], "widht"),
        (["metrics", "--root", "{root}", "--subset", "synth_val_seen"], "pred_dir"),
        (
            ["data", "inspect", "--root", "{tmp}/missing", "--subset", "handal_mini", "--out", "{tmp}/o"],
            "is not a directory",
        ),
        (["data", "inspect", "--root", "{tmp}", "--subset", "handal_mini", "--out", "{tmp}/o"], "handal_mini_val.pkl"),
    ],
)
def test_bad_input_is_a_clear_error(argv, message, synth_root, tmp_path, capsys):
    argv = [a.format(root=synth_root, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_grasp_synthetic_default_then_the_same_scene_from_files(tmp_path):
    synthetic = tmp_path / "synthetic"
    assert main(["grasp", "--preset", "fast", "--out", str(synthetic)]) == 0
    report = json.loads((synthetic / "grasp.json").read_text())
    assert report["status"] == "ok" and report["best"]["iou"] > 0
    # the synthetic scene's geometry is known: each listed grasp is executed in MuJoCo
    assert report["judge"] == "physics" and report["best"]["outcome"] == report["grasps"][0]["outcome"]
    assert {g["outcome"] for g in report["grasps"]} <= {"success", "collides", "empty", "wrong_part", "dropped"}
    view = cv2.imread(str(synthetic / "grasp.png"))
    assert view.shape == (480, 640, 3)

    from_files = tmp_path / "files"
    assert (
        main(
            [
                "grasp",
                "--preset",
                "fast",
                "--out",
                str(from_files),
                "--rgb",
                str(synthetic / "scene_rgb.png"),
                "--depth",
                str(synthetic / "scene_depth.npy"),
                "--intrinsics",
                str(synthetic / "scene_K.json"),
                "--extrinsics",
                str(synthetic / "scene_E.json"),
                "--mask",
                str(synthetic / "scene_mask.png"),
                "--depth-scale",
                "1",
            ]
        )
        == 0
    )
    again = json.loads((from_files / "grasp.json").read_text())
    np.testing.assert_allclose(again["best"]["pose"], report["best"]["pose"], atol=1e-6)
    assert again["counts"] == report["counts"]
    assert "judge" not in again  # files alone carry no geometry to judge against


def _candidates_of(report, path):
    """The ranked grasps of a grasp.json as a graspnetAPI (N, 17) .npy file, world frame."""
    rows = [
        [g["score"], g["width"], g["height"], g["depth"], *np.ravel(g["rotation"]), *g["translation"], -1]
        for g in report["grasps"]
    ]
    np.save(path, np.asarray(rows, np.float64))
    return path


def test_grasp_runs_repeat_from_their_saved_config(tmp_path, capsys):
    synthetic = tmp_path / "synthetic"
    assert (
        main(
            [
                "grasp",
                "--preset",
                "fast",
                "--out",
                str(synthetic),
                "--scene-class",
                "pot",
                "--scene-seed",
                "3",
                "mode=affordancenet",
                "top_k=4",
            ]
        )
        == 0
    )
    cfg = C.resolve(GraspRunConfig, file=synthetic / "config.yaml")
    assert (cfg.scene_class, cfg.scene_seed, cfg.grasp.mode, cfg.grasp.top_k) == ("pot", 3, "affordancenet", 4)
    assert cfg.grasp.num_seeds == C.preset(GraspRunConfig, "fast").grasp.num_seeds
    again = tmp_path / "synthetic_again"
    assert main(["grasp", "--config", str(synthetic / "config.yaml"), "--out", str(again)]) == 0
    assert (again / "grasp.json").read_text() == (synthetic / "grasp.json").read_text()
    assert (again / "scene_rgb.png").read_bytes() == (synthetic / "scene_rgb.png").read_bytes()

    ranked = json.loads((synthetic / "grasp.json").read_text())
    assert ranked["status"] == "ok" and len(ranked["grasps"]) >= 1
    candidates = _candidates_of(ranked, tmp_path / "candidates.npy")
    files = tmp_path / "files"
    assert (
        main(
            [
                "grasp",
                "--out",
                str(files),
                "--depth",
                str(synthetic / "scene_depth.npy"),
                "--intrinsics",
                str(synthetic / "scene_K.json"),
                "--extrinsics",
                str(synthetic / "scene_E.json"),
                "--mask",
                str(synthetic / "scene_mask.png"),
                "--rgb",
                str(synthetic / "scene_rgb.png"),
                "--depth-scale",
                "1",
                "--candidates",
                str(candidates),
                "--candidates-frame",
                "world",
                "grasp.mode=paper",
            ]
        )
        == 0
    )
    assert f"imported {len(ranked['grasps'])} candidates" in capsys.readouterr().out
    saved = C.load_file(files / "config.yaml")
    assert saved["depth"] == str(synthetic / "scene_depth.npy") and saved["candidates"] == str(candidates)
    assert saved["candidates_frame"] == "world" and saved["grasp"]["depth_scale"] == 1.0
    files_again = tmp_path / "files_again"
    assert main(["grasp", "--config", str(files / "config.yaml"), "--out", str(files_again)]) == 0
    report = json.loads((files_again / "grasp.json").read_text())
    assert report == json.loads((files / "grasp.json").read_text())
    assert report["mode"] == "paper" and report["counts"]["candidates"] == len(ranked["grasps"])
    assert not (files_again / "scene_rgb.png").exists()  # a view from files renders no scene


def test_grasp_empty_mask_and_bad_flags(tmp_path, capsys):
    synthetic = tmp_path / "synthetic"
    assert main(["grasp", "--preset", "fast", "--out", str(synthetic), "--scene-class", "can"]) == 0
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((480, 640), np.uint8))
    files = [
        "--depth",
        str(synthetic / "scene_depth.npy"),
        "--intrinsics",
        str(synthetic / "scene_K.json"),
        "--depth-scale",
        "1",
        "--out",
        str(tmp_path / "empty"),
    ]
    assert main(["grasp", "--preset", "fast", *files, "--mask", str(tmp_path / "empty.png")]) == 0
    assert json.loads((tmp_path / "empty" / "grasp.json").read_text())["status"] == "no_target"
    assert main(["grasp", "--mask", str(tmp_path / "empty.png"), "--out", str(tmp_path / "x")]) == 2
    assert "mask (--mask) given without depth (--depth)" in capsys.readouterr().err
    assert main(["grasp", *files]) == 2
    assert "a target: mask (--mask), a PNG of the part, or instruction" in capsys.readouterr().err
    assert main(["grasp", "--scene-class", "teapot", "--out", str(tmp_path / "x")]) == 2
    assert "unknown scene class 'teapot'" in capsys.readouterr().err


def test_grasp_from_an_instruction_with_random_checkpoints(tiny_segmenter_folders, tmp_path, capsys):
    qwen, sam = map(str, tiny_segmenter_folders)
    out = tmp_path / "instructed"
    assert (
        main(
            [
                "grasp",
                "--preset",
                "fast",
                "--out",
                str(out),
                "--instruction",
                "grasp the mug by its handle",
                "--model",
                qwen,
                "--sam",
                sam,
                "--segment-preset",
                "smoke",
            ]
        )
        == 0
    )
    # random weights do not answer in the format: an honest empty target, with the reason recorded
    assert json.loads((out / "grasp.json").read_text())["status"] == "no_target"
    segment = json.loads((out / "segment.json").read_text())
    assert segment["instruction"] == "grasp the mug by its handle" and segment["failed"]
    assert isinstance(segment["response"], str) and segment["items"] == []
    mask = cv2.imread(str(out / "segment_mask.png"), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (480, 640) and not mask.any()
    assert "segmentation failed" in capsys.readouterr().out
    saved = C.load_file(out / "config.yaml")
    assert (saved["instruction"], saved["model"], saved["sam"]) == ("grasp the mug by its handle", qwen, sam)
    assert saved["segment"]["max_new_tokens"] == C.preset(SegmentConfig, "smoke").max_new_tokens

    scene = ["--depth", str(out / "scene_depth.npy"), "--intrinsics", str(out / "scene_K.json"), "--depth-scale", "1"]
    for argv, message in [
        (
            ["--instruction", "x", "--model", qwen, "--sam", sam, "--mask", str(out / "scene_mask.png"), *scene],
            "alternatives",
        ),
        (["--model", qwen, "--sam", sam], "used only with instruction (--instruction)"),
        (["--instruction", "  ", "--model", qwen, "--sam", sam], "instruction (--instruction) is empty"),
        (["--instruction", "x", "--model", qwen, "--sam", sam, *scene], "set rgb (--rgb) with depth"),
        (["--instruction", "x", "--model", str(tmp_path), "--sam", sam], "has no config.json"),
    ]:
        assert main(["grasp", "--out", str(tmp_path / "bad"), *argv]) == 2
        assert message in capsys.readouterr().err


def test_train_sam_tiny_writes_the_run_and_records_held_out_iou(tmp_path, capsys, monkeypatch):
    """The run is preempted (SIGTERM during step 1), then the same command resumes it to the end."""
    out = tmp_path / "sam"
    argv = ["train", "sam", "--preset", "tiny", "--out", str(out), "steps=4", "log_every=2", "checkpoint_every=2"]
    step = SamTrainer.step

    def preempted(self, state, batch):
        os.kill(os.getpid(), signal.SIGTERM)
        return step(self, state, batch)

    with monkeypatch.context() as patch:
        patch.setattr(SamTrainer, "step", preempted)
        assert main(argv) == INTERRUPTED_STATUS
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == f"affgrasp: stopped by SIGTERM after step 1; its checkpoint is in {out / 'checkpoints'}: " + (
        "run the same command to resume"
    )
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.is_dir()) == ["1"]
    assert not (out / "model").exists()
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "held-out synth_val_seen" in text and "gIoU" in text
    for name in (
        "config.yaml",
        "metrics.jsonl",
        "curves.png",
        "eval.json",
        "train_report.json",
        "checkpoints/config.yaml",
        "model/config.json",
        "model/model.safetensors",
        "data/synth_train.pkl",
    ):
        assert (out / name).is_file(), name
    evals = json.loads((out / "eval.json").read_text())
    assert evals["subset"] == "synth_val_seen" and {"before", "after"} <= set(evals)
    assert 0 <= evals["after"]["gIoU"] <= 1 and evals["after"]["count"] == 6
    assert json.loads((out / "train_report.json").read_text())["eval"] == evals
    assert C.load_file(out / "config.yaml")["steps"] == 4
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.is_dir()) == ["2", "4"]


def test_missing_input_files_are_one_line_errors(tmp_path, capsys):
    missing = str(tmp_path / "missing")
    assert (
        main(
            [
                "grasp",
                "--depth",
                f"{missing}.npy",
                "--intrinsics",
                f"{missing}.json",
                "--mask",
                f"{missing}.png",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    assert "depth file not found" in capsys.readouterr().err


def test_a_full_disk_anywhere_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    """Any write the commands make that meets a full disk (here the config a run saves first)."""
    import errno

    from affgrasp_jax.cli import data as data_cli

    def full(cfg, out, name="config.yaml"):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out / name))

    monkeypatch.setattr(data_cli, "start", full)
    assert main(["data", "synth", "--preset", "tiny", "--out", str(tmp_path / "synth")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"affgrasp: error: {tmp_path / 'synth' / 'config.yaml'}: No space left on device; free space and run again"
    ]


def test_a_distributed_start_that_cannot_join_is_one_line(tmp_path, capsys):
    """Process 1 of 2 whose coordinator never answers: it gives up after --start-timeout, in one line."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = (
        "import sys; from affgrasp_jax.cli import main; "
        f"sys.exit(main(['train', 'sft', '--preset', 'tiny', '--out', {str(tmp_path / 'run')!r}, "
        f"'--coordinator', '127.0.0.1:{port}', '--num-processes', '2', '--process-id', '1', '--start-timeout', '3']))"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180, env=env)
    errors = [line for line in done.stderr.splitlines() if line.startswith("affgrasp: error:")]
    assert done.returncode == 2, done.stderr[-3000:]
    assert len(errors) == 1 and "jax.distributed could not start (process 1 of 2, coordinator 127.0.0.1:" in errors[0]
    assert "the coordinator does not answer" in errors[0]
    assert "--start-timeout 3 s" in errors[0] and "Traceback" not in done.stderr


def test_print_config_prints_the_resolved_config_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as done:
        main(["train", "grpo", "--preset", "tiny", "--out", str(out), "steps=3", "--print-config", "seed=7"])
    assert done.value.code == 0 and not out.exists()
    printed = C.load_file(_write(tmp_path / "printed.yaml", capsys.readouterr().out))
    assert (printed["steps"], printed["seed"], printed["prompts_per_step"]) == (3, 7, 4)


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("raised", "line"),
    [
        (lambda out: PermissionError(13, "Permission denied", str(out)), "{out}: Permission denied"),
        (
            lambda out: MissingDependency("open3d is missing: pip install x"),
            "open3d is missing: pip install x",
        ),
    ],
    ids=["permission", "missing-dependency"],
)
def test_a_refused_folder_or_a_missing_optional_dependency_is_one_line(tmp_path, capsys, monkeypatch, raised, line):
    from affgrasp_jax.cli import data as data_cli

    out = tmp_path / "synth"

    def refuse(cfg, where, name="config.yaml"):
        raise raised(out)

    monkeypatch.setattr(data_cli, "start", refuse)
    assert main(["data", "synth", "--preset", "tiny", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"affgrasp: error: {line.format(out=out)}"]


# transformers imported where PyTorch is not installed (its finder is made to see none)
IMPORT_WITHOUT_TORCH = """
import importlib.util, sys
find_spec = importlib.util.find_spec
importlib.util.find_spec = lambda name, *a: None if name.split(".")[0] == "torch" else find_spec(name, *a)
if sys.argv[1] == "quiet":
    from affgrasp_jax.cli import quiet_libraries
    quiet_libraries()
import transformers
"""


def test_the_command_quiets_the_pytorch_banner_of_transformers(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "TRANSFORMERS_NO_ADVISORY_WARNINGS"}
    script = tmp_path / "import_transformers.py"
    script.write_text(IMPORT_WITHOUT_TORCH)
    results = {
        mode: subprocess.run([sys.executable, str(script), mode], env=env, capture_output=True, text=True, timeout=120)
        for mode in ("library", "quiet")
    }
    assert all(r.returncode == 0 for r in results.values()), {m: r.stderr[-500:] for m, r in results.items()}
    assert "PyTorch was not found" in results["library"].stderr  # a library user keeps the banner
    assert "PyTorch was not found" not in results["quiet"].stderr
