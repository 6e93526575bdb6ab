"""``affgrasp predict``: one image and instruction -> answer, mask and overlay, from the library and the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from affgrasp_jax import config as C
from affgrasp_jax.cli import main
from affgrasp_jax.models.sam2 import Sam2Model
from affgrasp_jax.models.sam2.predictor import Sam2Predictor
from affgrasp_jax.predict import PredictConfig, run_predict
from affgrasp_jax.segmentation import Segmenter, SegmentConfig

pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).parent))
from tiny_segmenter import write_tiny_qwen, write_tiny_sam  # noqa: E402

ANSWER = ('<think>The mug is on the left; its handle faces right.</think><answer>[{"bbox": [420, 210, 630, 630], '
          '"point": [525, 420], "aff_methods": ["grasp"], "aff_parts": ["handle"]}]</answer>')


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    return write_tiny_qwen(root / "qwen"), write_tiny_sam(root / "sam")


@pytest.fixture
def image_file(tmp_path):
    image = np.random.RandomState(0).randint(0, 256, (120, 160, 3)).astype(np.uint8)
    path = tmp_path / "scene.png"
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return path, image


def test_the_answer_its_mask_and_the_overlay_are_written(folders, image_file, tmp_path):
    path, image = image_file
    segmenter = Segmenter(lambda images, texts: [ANSWER] * len(images), Sam2Predictor(Sam2Model.from_pretrained(folders[1])),
                          SegmentConfig())
    cfg = PredictConfig(image=str(path), instruction="grasp the mug by its handle")
    done = run_predict(cfg, tmp_path / "out", segmenter=segmenter)
    report = json.loads(done.files["answer"].read_text())
    # 840-frame answer mapped to the 160 x 120 image: int(v * W / 840 + 0.5)
    assert report["items"][0]["box"] == [80, 30, 120, 90] and report["items"][0]["point"] == [100, 60]
    assert report["instruction"] == cfg.instruction and report["failed"] is None
    overlay = cv2.cvtColor(cv2.imread(str(done.files["overlay"])), cv2.COLOR_BGR2RGB)
    assert overlay.shape == image.shape
    assert tuple(overlay[30, 100]) == (64, 255, 64)  # the box's top edge is drawn in the box colour
    mask = cv2.imread(str(done.files["mask"]), cv2.IMREAD_GRAYSCALE) > 0
    np.testing.assert_array_equal(mask, done.result.mask)
    untouched = ~mask
    untouched[28:93, 78:123] = False  # away from the box and the point
    np.testing.assert_array_equal(overlay[untouched], image[untouched])


def test_the_command_runs_and_its_config_repeats_it(folders, image_file, tmp_path, capsys):
    path, _ = image_file
    out = tmp_path / "p"
    args = ["predict", str(path), "pick up the mug", "--model", str(folders[0]), "--sam", str(folders[1]),
            "--segment-preset", "smoke", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "reasoning:" in printed and "answer:" in printed and "predict_overlay.png" in printed
    saved = C.resolve(PredictConfig, file=out / "config.yaml")
    assert (saved.image, saved.instruction, saved.segment.max_new_tokens) == (str(path), "pick up the mug", 32)
    again = tmp_path / "again"
    assert main(["predict", "--config", str(out / "config.yaml"), "--out", str(again)]) == 0
    assert json.loads((again / "predict.json").read_text()) == json.loads((out / "predict.json").read_text())


@pytest.mark.parametrize(("args", "message"), [
    (["predict", "missing.png", "x", "--model", "q", "--sam", "s"], "missing.png"),
    (["predict", "scene.png"], "needs instruction, model, sam"),
])
def test_bad_input_is_one_line(args, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene.png").write_bytes(b"")
    assert main([*args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
