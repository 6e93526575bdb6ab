"""``affgrasp eval`` with the answers split over 4 fake CPU devices equals the one-device run.

Runs in a subprocess (``on_fake_devices``): the device count must be set before jax starts.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
from tests.helpers.tiny_segmenter import write_tiny_qwen, write_tiny_sam

# argv: Qwen folder, SAM 2 folder, data root, output folder. Five samples in batches of 3: neither
# batch divides the 4 devices. Prints one RUN line per run: the report and every response.
SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    import contextlib, io, json, sys
    import jax
    from affgrasp_jax.models.qwen2_5_vl import responder
    from affgrasp_jax.cli import main
    from affgrasp_jax.eval.evaluate import EvalConfig, run_eval
    from affgrasp_jax.prompting import SegmentConfig
    from affgrasp_jax.parallel.mesh import MeshConfig

    assert len(jax.local_devices()) == 4, jax.local_devices()
    qwen, sam, data, out = sys.argv[1:]
    responses, placements, caches = [], [], []
    answer = responder.QwenResponder.__call__

    def recorded(self, images, texts):
        leaves = jax.tree.leaves(self.state)
        # the weights' devices, and whether any weight is split rather than replicated
        placements.append([sorted({len(leaf.sharding.device_set) for leaf in leaves}),
                           any(not leaf.sharding.is_fully_replicated for leaf in leaves)])
        got = answer(self, images, texts)
        responses.extend(got)
        # the decode cache of the call just made: its rows (padded to the data axes) and their devices
        cache = list(self.engine._buffers.values())[-1].keys  # (layers, rows, ...)
        caches.append([cache.shape[1], len(cache.sharding.device_set)])
        return got

    responder.QwenResponder.__call__ = recorded
    keys = ["--subsets", "synth_val_seen", "limit=5", "batch_size=3", "segment.batch_size=3",
            "segment.input_size=112", "segment.max_new_tokens=6"]

    def show(name, report):
        print("RUN", json.dumps({"name": name, "mesh": report["mesh"], "subsets": report["subsets"],
                                 "responses": responses, "placements": placements,
                                 "caches": caches}))
        responses.clear(), placements.clear(), caches.clear()

    cfg = EvalConfig(model=qwen, sam=sam, data_root=data, subsets=("synth_val_seen",), limit=5, batch_size=3,
                     segment=SegmentConfig(batch_size=3, input_size=112, max_new_tokens=6), mesh=MeshConfig(data=1))
    show("one", run_eval(cfg, out + "/one"))
    # the default mesh (every local device on data), through the command
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["eval", "--model", qwen, "--sam", sam, "--data-root", data, "--out", out + "/four", *keys]) == 0
    assert "answers split over 4 local device(s): mesh data=4 fsdp=1" in printed.getvalue(), printed.getvalue()
    show("four", json.load(open(out + "/four/report.json")))
    assert main(["eval", "--model", qwen, "--sam", sam, "--data-root", data, "--out", out + "/fsdp", *keys,
                 "mesh.data=2", "mesh.fsdp=2"]) == 0
    show("fsdp", json.load(open(out + "/fsdp/report.json")))
    """
)


def _untied(folder: Path) -> Path:
    """``folder``'s model with a random output head of its own: the tied tiny model answers every
    prompt with its last token repeated, which would make any two runs agree."""
    import numpy as np
    from safetensors.numpy import load_file, save_file

    weights = load_file(str(folder / "model.safetensors"))
    embed = weights["model.embed_tokens.weight"]
    weights["lm_head.weight"] = np.random.RandomState(0).normal(0, 0.5, embed.shape).astype(embed.dtype)
    save_file(weights, str(folder / "model.safetensors"), metadata={"format": "pt"})
    config = json.loads((folder / "config.json").read_text())
    config["tie_word_embeddings"] = config["text_config"]["tie_word_embeddings"] = False
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def test_answers_on_4_devices_equal_one_device(synth_root, on_fake_devices, tmp_path):
    qwen, sam = _untied(write_tiny_qwen(tmp_path / "qwen")), write_tiny_sam(tmp_path / "sam")
    lines = on_fake_devices(SCRIPT, "RUN", str(qwen), str(sam), str(synth_root), str(tmp_path / "out"))
    runs = {run["name"]: run for run in (json.loads(line.split(" ", 1)[1]) for line in lines)}
    one, four, fsdp = runs["one"], runs["four"], runs["fsdp"]
    assert one["mesh"] == {"data": 1, "fsdp": 1, "tensor": 1, "devices": 1}
    assert four["mesh"] == {"data": 4, "fsdp": 1, "tensor": 1, "devices": 4}
    assert fsdp["mesh"] == {"data": 2, "fsdp": 2, "tensor": 1, "devices": 4}
    # the weights live on every device of the mesh, split over fsdp only where it is > 1
    assert one["placements"] == [[[1], False]] * 2 and four["placements"] == [[[4], False]] * 2
    assert fsdp["placements"] == [[[4], True]] * 2
    # batches of 3 and 2 rows: as they are on one device, padded to 4 rows over 4 devices on the mesh
    assert one["caches"] == [[3, 1], [2, 1]] and four["caches"] == fsdp["caches"] == [[4, 4]] * 2
    assert one["subsets"]["synth_val_seen"]["count"] == 5 and len(one["responses"]) == 5
    assert len(set(one["responses"])) > 1  # the answers depend on the image
    for run in (four, fsdp):
        assert run["responses"] == one["responses"]
        assert run["subsets"] == one["subsets"]  # count, giou, ciou, parse_failures, skips
    records = [
        [json.loads(line) for line in (tmp_path / "out" / name / "samples" / "synth_val_seen.jsonl").open()]
        for name in ("one", "four", "fsdp")
    ]
    assert records[0] == records[1] == records[2]
