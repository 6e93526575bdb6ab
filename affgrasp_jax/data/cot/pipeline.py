"""``run_cot``: the paper's four CoT steps over one subset, into a resumable output folder.

Each sample is read as the trainers read it (``data.pipeline.RowReader``: the image resized to the
model's square, the mask by nearest neighbour) and its true answer is ``answer_items`` of that
mask. Then:

1. a few samples (``rule_examples``) get a reasoning written with their answer as a hint;
2. rules are distilled from those reasonings (once per output folder, kept in ``rules.json``);
3. every sample gets a CoT written with the rules;
4. the CoT must pass the checks below and the verifier; a failing one is replaced by the
   verifier's repair or written again, at most ``max_rounds`` rounds, then dropped.

The checks every CoT must pass, whatever wrote it: the ``<think>..</think><answer>..</answer>``
form, a non-empty reasoning without a repeated sentence that never cites the hint, and an answer
equal to the true one. Kept records have status ``valid`` (the first CoT passed) or ``corrected``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
from tqdm.auto import tqdm

from affgrasp_jax.config import to_dict
from affgrasp_jax.data.box_points import answer_items
from affgrasp_jax.data.cot import prompts
from affgrasp_jax.data.cot.backends import Backend, BackendError, EndpointBackend, QwenBackend, Request, Step
from affgrasp_jax.data.cot.config import CotConfig
from affgrasp_jax.data.cot.facts import Facts, facts_of
from affgrasp_jax.data.cot.records import DROPPED, META, RECORD_KEYS, RECORDS, RULES, CotError, read_lines
from affgrasp_jax.data.cot.template import TemplateBackend
from affgrasp_jax.data.pipeline import RowReader
from affgrasp_jax.data.ragnet import Subset, open_subset
from affgrasp_jax.data.sample import AffordanceSample, instruction_of
from affgrasp_jax.durable import append_line, write_json
from affgrasp_jax.rl.parsing import answer_content, sentence_ids, think_content, thinking_format_ok

# A drop for this reason is not final: the sample is tried again by the next run.
BACKEND_FAILURE = "backend failure"
_DROP_KEYS = ("sample_id", "reason", "detail")
_CITES_HINT = re.compile(r"ground[- ]truth|reference answer|(given|provided) answer", re.IGNORECASE)
_VERDICT = re.compile(r"<validation>\s*(valid|invalid)\s*</validation>", re.IGNORECASE)
_REASON = re.compile(r"<reason>(.*?)</reason>", re.DOTALL)
_MAX_SENTENCES = 10_000


def make_backend(cfg: CotConfig) -> Backend:
    """The generator ``cfg.backend`` names, built from its config section."""
    if cfg.backend == "endpoint":
        return EndpointBackend(cfg.endpoint)
    if cfg.backend == "qwen":
        return QwenBackend.from_config(cfg.qwen, cfg.data.image_size)
    return TemplateBackend(cfg.template_style)


def backend_label(backend: Backend, cfg: CotConfig) -> str:
    """What records name as their ``backend``: the kind and, for a model, which one."""
    if isinstance(backend, EndpointBackend):
        return f"endpoint:{cfg.endpoint.model}"
    if isinstance(backend, QwenBackend):
        return f"qwen:{Path(cfg.qwen.checkpoint).name}"
    return backend.name if cfg.template_style == "full" else f"{backend.name}:{cfg.template_style}"


class _Calls:
    """Sends requests to the backend; ``max_failures`` failures in a row stop the run."""

    def __init__(self, backend: Backend, max_failures: int):
        self.backend, self.max_failures, self.failures = backend, max_failures, 0

    def __call__(self, request: Request) -> str:
        try:
            text = self.backend.complete(request)
        except BackendError as err:
            self.failures += 1
            if err.fatal or self.failures >= self.max_failures:
                raise CotError(f"stopping after {self.failures} failed request(s) in a row: {err}") from err
            raise
        self.failures = 0
        return text


def response_problem(response: str, facts: Facts) -> str | None:
    """Why ``response`` cannot be a CoT target of ``facts`` (see the module docstring), or None."""
    if not thinking_format_ok(response):
        return "not in the form <think>...</think><answer>...</answer>"
    think = (think_content(response) or "").strip()
    if not think:
        return "the reasoning is empty"
    if _CITES_HINT.search(think):
        return "the reasoning cites the given answer"
    ids = sentence_ids(think, _MAX_SENTENCES)
    if len(set(ids)) != len(ids):
        return "a sentence of the reasoning repeats"
    try:
        answer = json.loads(answer_content(response) or "")
    except (ValueError, RecursionError):
        return "the answer is not JSON"
    return None if answer == list(facts.items) else "the answer differs from the true answer"


def parse_verdict(text: str) -> tuple[bool | None, str, str | None]:
    """(valid, reason, repaired response) of a verifier's reply; valid is None when it gives no verdict.

    The repaired response is the ``<think>..</think><answer>..</answer>`` after the verdict.
    """
    verdict = _VERDICT.search(text)
    reason = _REASON.search(text)
    reason_text = " ".join(reason.group(1).split()) if reason else ""
    if verdict is None:
        return None, reason_text, None
    rest = text[verdict.end() :].strip()
    think, answer = think_content(rest), answer_content(rest)
    repaired = None if think is None or answer is None else f"<think>{think.strip()}</think><answer>{answer}</answer>"
    return verdict.group(1).lower() == "valid", reason_text, repaired


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What became of one sample: kept with ``status`` and ``think``, or dropped for ``reason``."""

    status: Literal["valid", "corrected"] | None = None
    think: str = ""
    reason: str = ""
    detail: str = ""


class CotRun:
    """One run of the pipeline over ``subset`` into folder ``out`` (see ``run_cot``)."""

    def __init__(self, cfg: CotConfig, subset: Subset, backend: Backend, out: Path):
        self.cfg, self.subset, self.out = cfg, subset, out
        self.label = backend_label(backend, cfg)
        self.call = _Calls(backend, cfg.max_consecutive_failures)
        self.size = cfg.data.image_size
        self.reader = RowReader(subset, self.size)
        self.index_of = {sample.sample_id: i for i, sample in enumerate(subset.samples)}

    def request(
        self,
        step: Step,
        text: str,
        image: np.ndarray | None = None,
        facts: Facts | None = None,
        reviewed: str | None = None,
    ) -> str:
        """The backend's answer to one step's prompt."""
        return self.call(Request(step, text, image, facts, reviewed, self.cfg.image_format))

    def prepare(self, sample: AffordanceSample) -> tuple[np.ndarray, Facts] | str:
        """The sample's image at the model's square and its facts, or the reason it is dropped."""
        row = self.reader(self.index_of[sample.sample_id])
        if not row["valid"]:
            return "unreadable sample"
        items = answer_items(row["mask"], sample.aff_methods, sample.aff_parts, "paper")
        if not items:
            return "no answer item"
        return row["image"], facts_of(sample, instruction_of(sample), items, self.size)

    def rules(self, selected: list[AffordanceSample]) -> str:
        """Steps 1 and 2, or the rules an earlier run of this folder distilled."""
        path = self.out / RULES
        if path.exists():
            try:
                saved = json.loads(path.read_text())
                rules = saved["rules"]
            except (ValueError, KeyError, TypeError, RecursionError) as err:
                raise CotError(
                    f"{path} is not a rules file of this pipeline ({err}); delete it to distil again"
                ) from None
            self._check_same(saved, path)
            return rules
        rng = np.random.default_rng(self.cfg.seed)
        picked = sorted(rng.choice(len(selected), min(self.cfg.rule_examples, len(selected)), replace=False))
        examples = []
        for index in tqdm(picked, desc="reasoning samples", unit="sample", dynamic_ncols=True):
            prepared = self.prepare(selected[index])
            if isinstance(prepared, str):
                continue
            image, facts = prepared
            text = prompts.sampling_prompt(facts.instruction, facts.target, facts.answer_json(), self.size)
            try:
                reasoning = self.request("sample", text, image, facts).strip()
            except BackendError:
                continue  # logged by the backend; this example is left out
            if reasoning:
                examples.append(
                    {"sample_id": facts.sample_id, "instruction": facts.instruction, "reasoning": reasoning}
                )
        if not examples:
            raise CotError(f"no reasoning to distil rules from: none of the {len(picked)} examples gave one")
        rules = self.request(
            "rules", prompts.rules_prompt([(e["instruction"], e["reasoning"]) for e in examples])
        ).strip()
        if not rules:
            raise CotError(f"the {self.label} backend returned empty rules")
        write_json(
            path,
            {"prompt_version": prompts.PROMPT_VERSION, "backend": self.label, "rules": rules, "examples": examples},
        )
        return rules

    def write(self, image: np.ndarray, facts: Facts, rules: str) -> Outcome:
        """Steps 3 and 4 for one sample."""
        writing = prompts.writing_prompt(rules, facts.instruction, facts.answer_json(), facts.size)
        response: str | None = None
        changed = False
        failure = Outcome(reason="unusable response")
        for _ in range(self.cfg.max_rounds):
            if response is None:
                response = self.request("write", writing, image, facts)
            problem = response_problem(response, facts)
            if problem:
                failure, response, changed = Outcome(reason="unusable response", detail=problem), None, True
                continue
            verdict = self.request(
                "verify", prompts.verifying_prompt(facts.instruction, response), image, facts, reviewed=response
            )
            valid, reason, repaired = parse_verdict(verdict)
            if valid:
                return Outcome("corrected" if changed else "valid", (think_content(response) or "").strip())
            if valid is None:  # the same response is put to the verifier again
                failure = Outcome(reason="unusable verdict", detail=verdict[:200])
                continue
            failure, changed = Outcome(reason="rejected by the verifier", detail=reason), True
            response = repaired if repaired is not None and response_problem(repaired, facts) is None else None
        return failure

    def _check_same(self, saved: dict[str, Any], path: Path) -> None:
        mine = (prompts.PROMPT_VERSION, self.label)
        theirs = (saved.get("prompt_version"), saved.get("backend"))
        if theirs != mine:
            raise CotError(
                f"{path} was written with prompt version {theirs[0]} and backend {theirs[1]}, this run "
                f"uses {mine[0]} and {mine[1]}: write to another folder or delete it"
            )

    def run(self, selected: list[AffordanceSample]) -> dict[str, Any]:
        """Resumes the folder, processes every pending sample and returns the summary (also ``meta.json``)."""
        records = read_lines(self.out / RECORDS, RECORD_KEYS)
        for record in records[:1]:
            self._check_same(record, self.out / RECORDS)
        drops = read_lines(self.out / DROPPED, _DROP_KEYS)
        done = {r["sample_id"] for r in records} | {d["sample_id"] for d in drops if d["reason"] != BACKEND_FAILURE}
        pending = [s for s in selected if s.sample_id not in done]
        start = time.perf_counter()
        try:
            rules = self.rules(selected) if pending else ""
            with (
                (self.out / RECORDS).open("a") as kept,
                (self.out / DROPPED).open("a") as dropped,
                tqdm(
                    total=len(selected),
                    initial=len(selected) - len(pending),
                    desc=self.subset.name,
                    unit="sample",
                    dynamic_ncols=True,
                ) as bar,
            ):
                for sample in pending:
                    self._one(sample, rules, kept, dropped)
                    bar.update(1)
        finally:
            summary = self.summary(selected, time.perf_counter() - start)
            write_json(self.out / META, summary)
        return summary

    def _one(self, sample: AffordanceSample, rules: str, kept: IO[str], dropped: IO[str]) -> None:
        """Processes one sample and appends its record, or its drop, to its file."""
        prepared = self.prepare(sample)
        if isinstance(prepared, str):
            append_line(dropped, {"sample_id": sample.sample_id, "reason": prepared, "detail": ""})
            return
        image, facts = prepared
        try:
            outcome = self.write(image, facts, rules)
        except BackendError as err:
            outcome = Outcome(reason=BACKEND_FAILURE, detail=str(err))
        if outcome.status is None:
            append_line(dropped, {"sample_id": sample.sample_id, "reason": outcome.reason, "detail": outcome.detail})
            return
        append_line(
            kept,
            {
                "sample_id": sample.sample_id,
                "subset": sample.subset,
                "instruction": facts.instruction,
                "think": outcome.think,
                "answer": list(facts.items),
                "frame": [self.size, self.size],
                "status": outcome.status,
                "prompt_version": prompts.PROMPT_VERSION,
                "backend": self.label,
            },
        )

    def summary(self, selected: list[AffordanceSample], seconds: float) -> dict[str, Any]:
        """Counts over the whole folder (earlier runs included), the version, backend and config."""
        wanted = {s.sample_id for s in selected}
        records = [r for r in read_lines(self.out / RECORDS, RECORD_KEYS) if r["sample_id"] in wanted]
        kept = {r["sample_id"] for r in records}
        last_drop = {
            d["sample_id"]: d["reason"]
            for d in read_lines(self.out / DROPPED, _DROP_KEYS)
            if d["sample_id"] in wanted and d["sample_id"] not in kept
        }
        reasons: dict[str, int] = {}
        for reason in last_drop.values():
            reasons[reason] = reasons.get(reason, 0) + 1
        counts = {status: sum(r["status"] == status for r in records) for status in ("valid", "corrected")}
        counts |= {"dropped": len(last_drop), "pending": len(wanted) - len(kept) - len(last_drop)}
        return {
            "prompt_version": prompts.PROMPT_VERSION,
            "backend": self.label,
            "subset": self.subset.name,
            "records": RECORDS,
            "selected": len(selected),
            "counts": counts,
            "dropped_by_reason": reasons,
            "index_skips": dict(self.subset.skips.counts),
            "seconds": round(seconds, 3),
            "config": to_dict(self.cfg),
        }


def run_cot(cfg: CotConfig, out: str | Path, *, backend: Backend | None = None) -> dict[str, Any]:
    """Writes the CoT data of ``cfg.data.subset`` into folder ``out``; returns the summary.

    ``out/cot.jsonl`` gets one record per kept sample: ``sample_id``, ``subset``, ``instruction``,
    ``think``, ``answer`` (the true items in the paper's schema, coordinates in the model's square),
    ``frame`` ``[S, S]``, ``status`` (``valid`` or ``corrected``), ``prompt_version`` and ``backend``.
    A run in a folder that already holds records goes on from them (same prompt version and
    backend, else ``CotError``): kept and finally dropped samples are not done again, samples
    dropped for a failed request are. ``backend`` replaces the one ``cfg.backend`` names.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    subset = open_subset(cfg.data.root, cfg.data.subset, strict=cfg.data.strict)
    if not len(subset):
        raise subset.no_sample_error()
    selected = subset.samples[: cfg.limit] if cfg.limit else subset.samples
    return CotRun(cfg, subset, backend or make_backend(cfg), out).run(selected)
