"""``affgrasp data cot``: the template backend's records, resuming, and the endpoint backend against a
loopback chat server that answers, fails, stalls and talks nonsense."""

from __future__ import annotations

import base64
import dataclasses
import json
import re
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest

from affgrasp_jax.cli import main
from affgrasp_jax.config import ConfigError, load_file
from affgrasp_jax.data.box_points import answer_items
from affgrasp_jax.data.config import DataConfig
from affgrasp_jax.data.cot.backends import BackendError, EndpointBackend, QwenBackend, Request
from affgrasp_jax.data.cot.config import CotConfig, EndpointConfig, QwenBackendConfig
from affgrasp_jax.data.cot.facts import facts_of
from affgrasp_jax.data.cot.pipeline import BACKEND_FAILURE, parse_verdict, response_problem, run_cot
from affgrasp_jax.data.cot.prompts import PROMPT_VERSION, SYSTEM
from affgrasp_jax.data.cot.records import RECORD_KEYS, CotError
from affgrasp_jax.data.cot.template import TemplateBackend, reasoning_sentences, review, template_response
from affgrasp_jax.data.pipeline import make_dataset
from affgrasp_jax.data.ragnet import open_subset
from affgrasp_jax.data.sample import AffordanceSample
from affgrasp_jax.rl.parsing import sentence_ids
from affgrasp_jax.rl.rewards import score


def _records(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "cot.jsonl").read_text().splitlines()]


def _truth(root: Path, subset: str, size: int) -> dict[str, list[dict[str, Any]]]:
    """The true answers as the trainers compute them: the pipeline's resized masks -> answer_items."""
    data = open_subset(root, subset)
    truth = {}
    for batch in make_dataset(data, DataConfig(root=str(root), subset=subset, image_size=size, batch_size=4)):
        for i in np.flatnonzero(batch["valid"]):
            sample = data.samples[int(batch["index"][i])]
            truth[sample.sample_id] = answer_items(batch["mask"][i], sample.aff_methods, sample.aff_parts, "paper")
    return truth


def _cfg(root: Path, subset: str = "synth_reasoning_train", size: int = 840, **changes: Any) -> CotConfig:
    return CotConfig(data=DataConfig(root=str(root), subset=subset, image_size=size), **changes)


def test_template_records_hold_the_true_answer_and_earn_full_rewards(synth_root, tmp_path):
    out = tmp_path / "cot"
    summary = run_cot(_cfg(synth_root), out)
    records, truth = _records(out), _truth(synth_root, "synth_reasoning_train", 840)
    assert len(records) == len(truth) == summary["selected"] > 0
    assert summary["counts"] == {"valid": len(records), "corrected": 0, "dropped": 0, "pending": 0}
    assert json.loads((out / "meta.json").read_text())["counts"] == summary["counts"]
    for record in records:
        assert tuple(record) == RECORD_KEYS
        assert record["answer"] == truth[record["sample_id"]] and record["answer"]
        assert (record["frame"], record["status"], record["prompt_version"], record["backend"]) == (
            [840, 840],
            "valid",
            PROMPT_VERSION,
            "template",
        )
        assert record["subset"] == "synth_reasoning_train" and record["instruction"]
    responses = [f"<think>{r['think']}</think><answer>{json.dumps(r['answer'])}</answer>" for r in records]
    rewards = score(responses, [r["answer"] for r in records], [(840, 840)] * len(records))
    np.testing.assert_array_equal(rewards["thinking_format"], 1.0)
    np.testing.assert_array_equal(rewards["non_repeat"], 1.0)
    np.testing.assert_allclose(rewards["accuracy"], 3.0)
    data = {s.sample_id: s for s in open_subset(synth_root, "synth_reasoning_train").samples}
    for record in records:
        think, sample = record["think"], data[record["sample_id"]]
        assert sample.object_class in think and all(part in think for part in sample.aff_parts if part != "whole")
        assert any(method in think for method in sample.aff_methods)
        assert len([s for s in think.split(".") if s.strip()]) >= 5
    rules = json.loads((out / "rules.json").read_text())
    assert rules["prompt_version"] == PROMPT_VERSION and 0 < len(rules["examples"]) <= CotConfig().rule_examples


def test_brief_template_records_pass_the_same_checks_in_fewer_words(synth_root, tmp_path):
    full = {r["sample_id"]: r for r in _records(_ran(run_cot(_cfg(synth_root), tmp_path / "full"), tmp_path / "full"))}
    brief = _records(_ran(run_cot(_cfg(synth_root, template_style="brief"), tmp_path / "b"), tmp_path / "b"))
    assert len(brief) == len(full) > 0 and {r["backend"] for r in brief} == {"template:brief"}
    responses = [f"<think>{r['think']}</think><answer>{json.dumps(r['answer'])}</answer>" for r in brief]
    rewards = score(responses, [r["answer"] for r in brief], [(840, 840)] * len(brief))
    np.testing.assert_array_equal(rewards["thinking_format"], 1.0)
    np.testing.assert_array_equal(rewards["non_repeat"], 1.0)
    np.testing.assert_allclose(rewards["accuracy"], 3.0)
    for record in brief:
        assert record["answer"] == full[record["sample_id"]]["answer"]
        assert len(record["think"]) < len(full[record["sample_id"]]["think"]) / 2


def _ran(summary: dict[str, Any], out: Path) -> Path:
    assert summary["counts"]["dropped"] == 0, summary
    return out


def _sample(question: str, answer: str | None = None, object_class: str = "mug", parts=("handle",)):
    return AffordanceSample(
        sample_id=f"id-{object_class}-{len(question)}",
        subset="s",
        image_path=Path("i.jpg"),
        mask_path=Path("m.png"),
        object_class=object_class,
        question=question,
        answer=answer,
        aff_methods=("grasp", "hold"),
        aff_parts=parts,
    )


ITEM = {"bbox": [10, 20, 60, 90], "point": [30, 50], "aff_methods": ["grasp", "hold"], "aff_parts": ["handle"]}


def test_template_reasoning_tells_the_target_apart_as_the_instruction_does():
    question = (
        "I want to pour tea from the mug to the left of the blue can without burning my fingers; where do I hold it?"
    )
    placed = facts_of(_sample(question, "the handle of the red mug"), question, [ITEM], 840)
    assert (placed.colour, placed.colour_named, placed.relation) == ("red", False, "to the left of the blue can")
    think = " ".join(reasoning_sentences(placed))
    assert "to the left of the blue can" in think and "Its surface is red" in think and "blue mug" not in think
    twin = facts_of(
        _sample("Pick up the red mug the way you would to drink from it."),
        "Pick up the red mug the way you would to drink from it.",
        [ITEM],
        840,
    )
    assert twin.colour_named and "so it is the red mug and no other" in " ".join(reasoning_sentences(twin))
    pot_items = [dict(ITEM, point=[30, 50]), dict(ITEM, bbox=[700, 20, 760, 90], point=[730, 50])]
    pot = facts_of(
        _sample("Carry the pot to the table.", object_class="pot"), "Carry the pot to the table.", pot_items, 840
    )
    sentences = reasoning_sentences(pot)
    assert len(set(sentences)) == len(sentences) and any("upper right" in s for s in sentences)
    ids = sentence_ids(" ".join(f"{s}." for s in sentences), 100)
    assert len(set(ids)) == len(ids)
    ball = facts_of(
        _sample("Throw the ball to me.", object_class="ball", parts=("whole",)),
        "Throw the ball to me.",
        [dict(ITEM, aff_parts=["whole"])],
        840,
    )
    assert "the whole ball" in " ".join(reasoning_sentences(ball))


def test_template_verifier_rejects_what_is_missing_or_wrong():
    facts = facts_of(_sample("Pick up the red mug by its handle."), "Pick up the red mug by its handle.", [ITEM], 840)
    assert review(facts, template_response(facts)) == []
    wrong = dict(ITEM, bbox=[0, 0, 5, 5])
    assert review(
        facts, f"<think>{' '.join(reasoning_sentences(facts))}</think><answer>{json.dumps([wrong])}</answer>"
    ) == ["the answer is not the true answer"]
    vague = f"<think>I should pick it up.</think><answer>{facts.answer_json()}</answer>"
    problems = review(facts, vague)
    assert any("'mug'" in p for p in problems) and any("'handle'" in p for p in problems)
    assert any("'red'" in p for p in problems) and any("actions" in p for p in problems)
    verdict = TemplateBackend().complete(Request("verify", "", facts=facts, reviewed=vague))
    assert "<validation>Invalid</validation>" in verdict and verdict.endswith(template_response(facts))


class _KilledAfter(TemplateBackend):
    """The template backend, killed (an exception out of ``complete``) at the ``kill_at``-th CoT it writes."""

    def __init__(self, kill_at: int | None = None):
        self.kill_at, self.writes = kill_at, 0

    def complete(self, request: Request) -> str:
        if request.step == "write":
            self.writes += 1
            if self.writes == self.kill_at:
                raise RuntimeError("killed")
        return super().complete(request)


def test_a_killed_run_resumes_without_duplicates(synth_root, tmp_path):
    out, cfg = tmp_path / "cot", _cfg(synth_root, "synth_train", 336)
    with pytest.raises(RuntimeError, match="killed"):
        run_cot(cfg, out, backend=_KilledAfter(kill_at=4))
    assert len(_records(out)) == 3
    assert (
        json.loads((out / "meta.json").read_text())["counts"]["pending"]
        == len(open_subset(synth_root, "synth_train")) - 3
    )
    with (out / "cot.jsonl").open("a") as f:
        f.write('{"sample_id": "torn')  # a kill in the middle of a line
    again = _KilledAfter()
    summary = run_cot(cfg, out, backend=again)
    ids = [r["sample_id"] for r in _records(out)]
    wanted = [s.sample_id for s in open_subset(synth_root, "synth_train").samples]
    assert sorted(ids) == sorted(wanted) and len(set(ids)) == len(ids)
    assert again.writes == len(wanted) - 3  # the three kept samples were not written again
    assert summary["counts"]["valid"] == len(wanted) and summary["counts"]["pending"] == 0
    assert run_cot(cfg, out, backend=_KilledAfter(kill_at=1))["counts"]["valid"] == len(wanted)  # nothing left to do
    with pytest.raises(CotError, match="backend template, this run uses cot-1 and other"):
        run_cot(cfg, out, backend=_Other())


class _Other(TemplateBackend):
    name = "other"


class _Vague(TemplateBackend):
    """Writes a CoT that passes the checks but names neither the object nor its part."""

    def complete(self, request: Request) -> str:
        if request.step == "write":
            return f"<think>I should pick it up.</think><answer>{request.facts.answer_json()}</answer>"
        return super().complete(request)


def test_a_rejected_cot_is_corrected_or_dropped(synth_root, tmp_path):
    cfg = _cfg(synth_root, "synth_train", 336, limit=2)
    summary = run_cot(cfg, tmp_path / "fixed", backend=_Vague())
    records = _records(tmp_path / "fixed")
    assert summary["counts"]["corrected"] == len(records) == 2
    assert all(r["status"] == "corrected" and "I should pick it up" not in r["think"] for r in records)
    summary = run_cot(dataclasses.replace(cfg, max_rounds=1), tmp_path / "dropped", backend=_Vague())
    assert summary["dropped_by_reason"] == {"rejected by the verifier": 2}
    assert [
        json.loads(line)["reason"] for line in (tmp_path / "dropped" / "dropped.jsonl").read_text().splitlines()
    ] == ["rejected by the verifier"] * 2


def test_every_cot_is_checked_whatever_wrote_it():
    facts = facts_of(_sample("Grasp the mug."), "Grasp the mug.", [ITEM], 840)
    answer = facts.answer_json()
    assert (
        response_problem(f"<think>The mug is near. Its handle is free.</think><answer>{answer}</answer>", facts) is None
    )
    assert "repeats" in response_problem(f"<think>Look. The mug. Look.</think><answer>{answer}</answer>", facts)
    assert "given answer" in response_problem(
        f"<think>The ground truth says so.</think><answer>{answer}</answer>", facts
    )
    assert "differs" in response_problem("<think>The mug.</think><answer>[]</answer>", facts)
    assert "form" in response_problem(f"Sure! <think>The mug.</think><answer>{answer}</answer>", facts)
    assert parse_verdict("<reason>ok</reason><validation> valid </validation>") == (True, "ok", None)
    assert parse_verdict(
        "<reason>no</reason><validation>Invalid</validation><think> t </think><answer>[]</answer>"
    ) == (False, "no", "<think>t</think><answer>[]</answer>")
    assert parse_verdict("looks fine to me")[0] is None


# --------------------------------------------------------------------------------------------
# The endpoint backend against a loopback OpenAI-compatible server.

Plan = Callable[[str, dict[str, Any]], tuple[int, bytes, float]]


def _completion(text: str) -> bytes:
    return json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": text}}]}).encode()


def _user_text(body: dict[str, Any]) -> str:
    return next(part["text"] for part in body["messages"][-1]["content"] if part["type"] == "text")


def _step(body: dict[str, Any]) -> str:
    starts = {"Work through": "sample", "Below are worked": "rules", "Follow these": "write", "Question:": "verify"}
    return next(step for start, step in starts.items() if _user_text(body).startswith(start))


def _good_answer(body: dict[str, Any]) -> bytes:
    """What a capable model would write: a reasoning, rules, a CoT copying the answer, a verdict."""
    text, step = _user_text(body), _step(body)
    if step == "sample":
        return _completion(
            "The object is in the middle of the table. Its handle sticks out, so that is where to hold it."
        )
    if step == "rules":
        return _completion("Step 1: find the object the instruction needs.\nStep 2: find its graspable part.")
    if step == "write":
        answer = re.search(r"^Answer: (.*)$", text, re.MULTILINE).group(1)
        return _completion(
            f"<think>The instruction needs something to hold. The part for the hand is clear in the "
            f"image.</think><answer>{answer}</answer>"
        )
    response = re.search(r"^Response: (.*?)\n\nAssess", text, re.DOTALL | re.MULTILINE).group(1)
    return _completion(f"<reason>Sound.</reason><validation>Valid</validation>{response}")


class FakeEndpoint:
    """A chat-completions server on 127.0.0.1; ``plan(step, body)`` gives each answer's status, body and delay."""

    def __init__(self, plan: Plan):
        self.plan, self.requests = plan, []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append((self.path, dict(self.headers), body))
                status, payload, delay = outer.plan(_step(body), body)
                time.sleep(delay)
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except OSError:  # the client gave up waiting
                    pass

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.02,), daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def endpoint(monkeypatch):
    """Starts ``FakeEndpoint(plan)`` servers; all are shut down after the test."""
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    servers = []

    def start(plan: Plan) -> FakeEndpoint:
        servers.append(FakeEndpoint(plan))
        return servers[-1]

    yield start
    for server in servers:
        server.close()


def _endpoint_cfg(url: str, **changes: Any) -> EndpointConfig:
    fields = dict(
        base_url=url,
        model="fake-vlm",
        api_key_env="COT_TEST_KEY",
        timeout_s=2.0,
        retries=2,
        backoff_s=0.01,
        backoff_max_s=0.02,
    )
    return EndpointConfig(**(fields | changes))


def test_endpoint_answers_become_records(synth_root, tmp_path, endpoint, monkeypatch):
    monkeypatch.setenv("COT_TEST_KEY", "sekret")
    server = endpoint(lambda step, body: (200, _good_answer(body), 0.0))
    cfg = _cfg(synth_root, size=336, backend="endpoint", endpoint=_endpoint_cfg(server.url), limit=2, rule_examples=1)
    summary = run_cot(cfg, tmp_path / "cot")
    records, truth = _records(tmp_path / "cot"), _truth(synth_root, "synth_reasoning_train", 336)
    assert summary["counts"] == {"valid": 2, "corrected": 0, "dropped": 0, "pending": 0}
    assert all(r["answer"] == truth[r["sample_id"]] and r["backend"] == "endpoint:fake-vlm" for r in records)
    assert records[0]["think"].startswith("The instruction needs")
    steps = [_step(body) for _, _, body in server.requests]
    assert steps == ["sample", "rules", "write", "verify", "write", "verify"]
    path, headers, body = server.requests[2]
    assert (
        path == "/v1/chat/completions" and headers["Authorization"] == "Bearer sekret" and body["model"] == "fake-vlm"
    )
    url = body["messages"][-1]["content"][0]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    image = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (336, 336, 3)


def test_endpoint_retries_a_failing_server_then_succeeds(endpoint):
    answers = iter([(500, b'{"error": "overloaded"}', 0.0), (503, b"busy", 0.0), (200, _completion("fine"), 0.0)])
    server = endpoint(lambda step, body: next(answers))
    waits = []
    backend = EndpointBackend(_endpoint_cfg(server.url), sleep=waits.append)
    assert backend.complete(Request("rules", "Below are worked examples")) == "fine"
    assert len(server.requests) == 3 and waits == [0.01, 0.02]


def test_endpoint_that_stalls_stops_the_run_with_the_url(synth_root, tmp_path, endpoint):
    server = endpoint(lambda step, body: (200, _completion("late"), 1.0))
    cfg = _cfg(
        synth_root,
        size=336,
        backend="endpoint",
        limit=2,
        rule_examples=2,
        max_consecutive_failures=2,
        endpoint=_endpoint_cfg(server.url, timeout_s=0.1, retries=1),
    )
    start = time.perf_counter()
    with pytest.raises(CotError) as failed:
        run_cot(cfg, tmp_path / "cot")
    assert server.url in str(failed.value) and "timed out" in str(failed.value) and "2 failed" in str(failed.value)
    assert time.perf_counter() - start < 5 and len(server.requests) == 4  # two tries of two requests
    assert not (tmp_path / "cot" / "cot.jsonl").exists()


def test_endpoint_nonsense_is_retried_dropped_and_counted(synth_root, tmp_path, endpoint):
    modes = {"write": "chatter"}

    def plan(step, body):
        mode = modes.get(step, "good")
        if mode == "chatter":  # a chat completion, but no CoT in it
            return 200, _completion("I am not sure what you mean."), 0.0
        if mode == "garbage":  # not a chat completion at all
            return 200, b"<html>gateway</html>", 0.0
        return 200, _good_answer(body), 0.0

    server = endpoint(plan)
    out = tmp_path / "cot"
    cfg = _cfg(
        synth_root,
        size=336,
        backend="endpoint",
        endpoint=_endpoint_cfg(server.url),
        limit=2,
        rule_examples=1,
        max_rounds=2,
    )
    summary = run_cot(cfg, out)
    assert summary["counts"] == {"valid": 0, "corrected": 0, "dropped": 2, "pending": 0}
    assert summary["dropped_by_reason"] == {"unusable response": 2}
    assert (out / "cot.jsonl").read_text() == ""
    modes["write"] = "garbage"
    with pytest.raises(BackendError, match="not a chat completion"):
        EndpointBackend(_endpoint_cfg(server.url, retries=1)).complete(Request("write", "Follow these principles"))
    out = tmp_path / "cot_garbage"
    summary = run_cot(dataclasses.replace(cfg, max_consecutive_failures=10), out)
    assert summary["dropped_by_reason"] == {BACKEND_FAILURE: 2}
    modes["write"] = "good"  # the server recovers: failed requests are tried again, the rest is kept
    summary = run_cot(cfg, out)
    assert summary["counts"] == {"valid": 2, "corrected": 0, "dropped": 0, "pending": 0}
    assert len(_records(out)) == 2


def test_endpoint_refusing_the_key_stops_at_once(tmp_path, endpoint):
    server = endpoint(lambda step, body: (401, b'{"error": "invalid api key"}', 0.0))
    with pytest.raises(BackendError, match=r"401 \(the key is read from \$COT_TEST_KEY") as failed:
        EndpointBackend(_endpoint_cfg(server.url)).complete(Request("rules", "Below are worked examples"))
    assert failed.value.fatal and len(server.requests) == 1


def test_endpoint_that_is_down_is_a_clear_error():
    with socket.socket() as sock:  # a port nothing listens on once the socket is closed
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}/v1"
    waits = []
    with pytest.raises(BackendError, match=r"/v1/chat/completions: no answer after 2 tries; last error: .*refused"):
        EndpointBackend(_endpoint_cfg(url, retries=1), sleep=waits.append).complete(Request("rules", "x"))
    assert waits == [0.01]


def test_qwen_backend_shows_the_model_the_image_or_a_blank():
    seen = []
    backend = QwenBackend(lambda images, texts: seen.append((images, texts)) or ["reply"], 56)
    image = np.full((56, 56, 3), 7, np.uint8)
    assert (
        backend.complete(Request("write", "Follow these", image))
        == backend.complete(Request("rules", "Below"))
        == "reply"
    )
    (first, text), (blank, _) = seen
    assert first[0] is image and blank[0].shape == (56, 56, 3) and not blank[0].any()
    assert text[0].startswith(SYSTEM) and text[0].endswith("Follow these")
    with pytest.raises(ConfigError, match="qwen.checkpoint is empty"):
        QwenBackend.from_config(QwenBackendConfig(), 56)


def test_cli_cot_writes_records_and_config(synth_root, tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "data",
                "cot",
                "--root",
                str(synth_root),
                "--subset",
                "synth_train",
                "--backend",
                "template",
                "--out",
                str(out),
                "limit=2",
                "data.image_size=336",
            ]
        )
        == 0
    )
    saved = load_file(out / "config.yaml")
    assert (saved["backend"], saved["data"]["subset"], saved["limit"]) == ("template", "synth_train", 2)
    assert len(_records(out)) == 2 and "wrote 2 CoT records" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["data", "cot", "--help"])
    assert "examples:" in capsys.readouterr().out
    assert main(["data", "cot", "--root", str(synth_root), "--backend", "endpoint", "--out", str(tmp_path / "e")]) == 2
    assert "endpoint.model is empty" in capsys.readouterr().err


def test_the_endpoint_key_reaches_no_config_log_record_or_error(
    synth_root, tmp_path, endpoint, monkeypatch, capsys, caplog
):
    """The key is read from the environment: the saved config names the variable, and a server that
    echoes the key back (in an error the run logs and retries) has it blanked."""
    secret = "sk-test-5f1e8c0d9a"
    monkeypatch.setenv("COT_TEST_KEY", secret)
    echoed = [True]

    def plan(step, body):
        if echoed[0]:
            echoed[0] = False
            return 500, f'{{"error": "bad key Bearer {secret}"}}'.encode(), 0.0
        return 200, _good_answer(body), 0.0

    server = endpoint(plan)
    out = tmp_path / "cli"
    argv = ["data", "cot", "--root", str(synth_root), "--subset", "synth_reasoning_train", "--backend", "endpoint"]
    argv += ["--out", str(out), "limit=1", "rule_examples=1", "data.image_size=336", f"endpoint.base_url={server.url}"]
    argv += ["endpoint.model=fake-vlm", "endpoint.api_key_env=COT_TEST_KEY", "endpoint.backoff_s=0.01"]
    assert main(argv) == 0
    assert server.requests[0][1]["Authorization"] == f"Bearer {secret}"  # it was sent
    printed = capsys.readouterr()
    written = [p.read_bytes().decode(errors="replace") for p in out.rglob("*") if p.is_file()]
    assert "try 1 of" in printed.err and "bad key Bearer ***" in printed.err  # the log goes to stderr
    for text in (printed.out, printed.err, *written):
        assert secret not in text
    assert load_file(out / "config.yaml")["endpoint"]["api_key_env"] == "COT_TEST_KEY"
