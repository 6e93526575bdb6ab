"""``affgrasp eval``: a reasoning segmenter scored on RAGNet's evaluation subsets (or the synthetic ones).

Per subset, each sample's instruction goes through ``Segmenter.segment`` (``mode=model``), or a
floor computed from the labels answers it (``mode=mean_box`` / ``object_box``, ``eval.floors``);
either way the OR-ed mask is scored by the one runner (``runner.score_subset``). Every scored
sample's mask is written to ``OUT/masks/<subset>/<id>.png``, then its record is appended as one
JSON line to ``OUT/samples/<subset>.jsonl`` and flushed, so a killed run resumes: samples found
there are not recomputed (their I and U are read back, the IoU recomputed under the run's
convention) and a torn last line is dropped. Resuming assumes the same mode, model and segment
settings: evaluate another one into another folder. The report and the sheet of best and worst
cases (``OUT/cases/<subset>.png``) are computed from the records and masks, so a resumed run
reports exactly what an uninterrupted one would. Several processes (``eval.hosts``) share a
subset's unrecorded samples out, each with a records file of its own.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from tqdm.auto import tqdm

from affgrasp_jax.config import ConfigError, preset, register_preset, to_dict
from affgrasp_jax.data.iou import IoUAccumulator, IoURecord, mask_iou
from affgrasp_jax.data.manifest import is_manifest
from affgrasp_jax.data.ragnet import SUBSETS, SkipReason, Subset, open_subset
from affgrasp_jax.data.sample import INSTRUCTION_TEMPLATE, AffordanceSample, LoadedSample, instruction_of
from affgrasp_jax.data.scoring import score_subset
from affgrasp_jax.data.synthetic.object_masks import check_object_masks
from affgrasp_jax.durable import append_line, read_appended, write_atomic, write_json
from affgrasp_jax.errors import CheckpointError, InputError
from affgrasp_jax.eval.floors import Answer, floor_answer, mean_box, object_box, scaled_box
from affgrasp_jax.eval.folder import write_mask
from affgrasp_jax.eval.grid import write_cases_grid
from affgrasp_jax.eval.hosts import Hosts
from affgrasp_jax.models.qwen2_5_vl.responder import QwenResponder
from affgrasp_jax.parallel.mesh import MeshConfig, local_mesh, mesh_summary
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.rl.parsing import answer_content, think_content
from affgrasp_jax.segmentation import MaskPredictor, Segmenter, SegmentResult

log = logging.getLogger(__name__)


REPORT_JSON, REPORT_MD, SAMPLES_DIR, MASKS_DIR, CASES_DIR = "report.json", "report.md", "samples", "masks", "cases"

RAGNET_MAIN = ("handal_mini", "graspnet_seen", "graspnet_novel", "3doi")
RAGNET_REASONING = ("handal_easy", "handal_hard", "3doi_reasoning")
SYNTH_EVAL = ("synth_val_seen", "synth_val_novel", "synth_easy", "synth_hard")

SKIP_REASONS: tuple[str, ...] = get_args(SkipReason)
# What resuming needs of a record; the others (instruction, reasoning, answer, ...) are for reading.
_RECORD_KEYS = {"id", "intersection", "union", "failed"}


class EvalError(InputError):
    """A per-sample records file of an earlier run that cannot be resumed from."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``affgrasp eval``: which checkpoints, on which subsets, scored how.

    ``model`` is a Qwen2.5-VL checkpoint folder (with tokenizer files), ``sam`` a SAM 2 one;
    ``adapters`` a PEFT folder of LoRA adapters loaded onto ``model`` and merged (``mode=model`` only);
    ``subsets`` are names of ``data.ragnet.SUBSETS`` under ``data_root``. ``batch_size`` samples go
    to the segmenter per call; ``limit`` > 0 scores only the first ``limit`` entries of each subset.
    A sample without a question or instruction is asked ``instruction_template`` with ``{object}``
    its class and ``{part}`` its ``aff_parts`` (``handle`` when it has none).

    ``mode`` is what answers: the ``model``, or a floor from the labels (``eval.floors``): the mean
    box of ``train_subsets`` (``mean_box``) or the whole object's box (``object_box``), its mask
    the box ``filled`` or SAM 2's (``floor_mask=sam2``, prompted as ``segment.sam_prompt`` says;
    needs ``sam``). ``grid_cases`` best and worst cases per subset are drawn (0: none).
    ``progress`` shows a progress bar per subset.

    The model's answers are split over ``mesh`` (``data`` x ``fsdp``, weights split over
    ``fsdp``; default: all of this process's local devices on ``data``), each process of a
    several-process run on its own devices.
    """

    model: str = ""
    sam: str = ""
    adapters: str = ""
    data_root: str = "runs/quickstart/data"
    subsets: tuple[str, ...] = SYNTH_EVAL
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    convention: Literal["ragnet", "visionreasoner"] = "ragnet"
    batch_size: int = 4
    limit: int = 0
    instruction_template: str = INSTRUCTION_TEMPLATE
    mode: Literal["model", "mean_box", "object_box"] = "model"
    floor_mask: Literal["filled", "sam2"] = "filled"
    train_subsets: tuple[str, ...] = ("synth_train",)
    grid_cases: int = 4
    progress: bool = True
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)

    def __post_init__(self) -> None:
        if not self.subsets:
            raise ConfigError("subsets is empty: name at least one subset")
        if self.adapters and self.mode != "model":
            raise ConfigError(f"adapters load onto the model, which mode={self.mode} does not run: drop adapters")
        if self.mode == "mean_box" and not self.train_subsets:
            raise ConfigError("mode=mean_box needs train_subsets (the split whose mean box it takes)")
        if self.grid_cases < 0:
            raise ConfigError(f"grid_cases must be >= 0, got {self.grid_cases}")
        unknown = [name for name in self.subsets + self.train_subsets if name not in SUBSETS and not is_manifest(name)]
        if unknown:
            raise ConfigError(
                f"unknown subset(s) {', '.join(unknown)}; known: {', '.join(SUBSETS)}, or a manifest path"
            )
        if self.batch_size < 1 or self.limit < 0:
            raise ConfigError(f"batch_size must be >= 1 and limit >= 0, got {self.batch_size} and {self.limit}")


register_preset(EvalConfig, "ragnet")(lambda: EvalConfig(subsets=RAGNET_MAIN + RAGNET_REASONING))
# Two samples per subset with a short token budget: checks that the checkpoints load and run.
register_preset(EvalConfig, "smoke")(lambda: EvalConfig(segment=preset(SegmentConfig, "smoke"), limit=2))


def is_reasoning(subset: str) -> bool:
    """Whether ``subset`` is a reasoning set (its index file is one of the ``*reasoning*`` pickles)."""
    file = SUBSETS[subset].file if subset in SUBSETS else None  # a manifest is not one
    return file is not None and "reasoning" in file


def read_records(path: Path) -> list[dict[str, Any]]:
    """The per-sample records of ``path`` (none if it does not exist); a torn last line is cut off
    (``durable.read_appended``), any other line that is not a record is an ``EvalError``."""
    return read_appended(
        path,
        _is_record,
        EvalError,
        "a sample record (id, intersection, union, failed); delete the file to score its subset again",
        redone="its sample is scored again",
    )


def _is_record(value: dict[str, Any]) -> bool:
    return (
        _RECORD_KEYS <= value.keys()
        and isinstance(value["id"], str)
        and all(type(value[key]) is int for key in ("intersection", "union"))
    )


def restored_accumulator(records: list[dict[str, Any]], subset: str, convention: str) -> IoUAccumulator:
    """An accumulator holding ``records`` (read by ``read_records``) under ``subset``: their I and
    U as written, the IoU recomputed under ``convention``, failed where the answer gave no mask."""
    accumulator = IoUAccumulator(convention)
    for r in records:
        accumulator.add_counts(r["id"], r["intersection"], r["union"], subset, failed=r["failed"] is not None)
    return accumulator


def _record(loaded: LoadedSample, instruction: str, result: SegmentResult, scored: IoURecord) -> dict[str, Any]:
    return {
        "id": loaded.sample.sample_id,
        "instruction": instruction,
        "reasoning": think_content(result.response),
        "answer": answer_content(result.response),
        "format_ok": result.format_ok,
        "failed": result.failed,
        "items": len(result.items),
        "boxes": [list(item.box) for item in result.items],
        "points": [list(item.point) for item in result.items],
        "intersection": scored.intersection,
        "union": scored.union,
        "iou": scored.iou,
    }


def selection(subset: Subset, cfg: EvalConfig) -> list[AffordanceSample]:
    """The entries of ``subset`` that are scored: the first ``cfg.limit``, or all."""
    return subset.samples[: cfg.limit] if cfg.limit else subset.samples


def records_path(out: Path, subset: str, hosts: Hosts = Hosts()) -> Path:
    """The records file this process appends to: ``samples/<subset>.jsonl``, or
    ``samples/<subset>.<k>.jsonl`` for process ``k`` of several."""
    return out / SAMPLES_DIR / (f"{subset}.jsonl" if hosts.count == 1 else f"{subset}.{hosts.index}.jsonl")


def subset_records(out: Path, subset: Subset, selected: list[AffordanceSample]) -> list[dict[str, Any]]:
    """The records of ``selected`` samples in every records file of ``subset`` under ``out`` (of
    any process count), in ``selected``'s order; records of other samples (an earlier run with
    another limit) are left out."""
    order = {sample.sample_id: i for i, sample in enumerate(selected)}
    files = sorted({records_path(out, subset.name), *(out / SAMPLES_DIR).glob(f"{subset.name}.*.jsonl")})
    return sorted((r for path in files for r in read_records(path) if r["id"] in order), key=lambda r: order[r["id"]])


def evaluate_subset(subset: Subset, answer: Answer, cfg: EvalConfig, out: Path, hosts: Hosts = Hosts()) -> None:
    """Scores ``answer`` on this process's share of the selected entries of ``subset`` that no
    records file under ``out`` holds yet, appending to this process's records file and writing the
    masks to ``out/masks/<subset>/``."""
    path, masks = records_path(out, subset.name, hosts), out / MASKS_DIR / subset.name
    selected = selection(subset, cfg)
    done = subset_records(out, subset, selected)
    # every process has read the same records before any is appended, so all shard one remainder
    hosts.wait(f"eval {subset.name}: records read")
    done_ids = {r["id"] for r in done}
    remaining = subset.with_samples([s for s in selected if s.sample_id not in done_ids])
    ious = [mask_iou(r["intersection"], r["union"], cfg.convention) for r in done]
    asked: dict[str, tuple[str, SegmentResult]] = {}

    def predict(batch: list[LoadedSample]) -> list[np.ndarray | None]:
        instructions = [instruction_of(loaded.sample, cfg.instruction_template) for loaded in batch]
        results = answer(batch, instructions)
        asked.update((loaded.sample.sample_id, pair) for loaded, pair in zip(batch, zip(instructions, results)))
        # None marks the answers that gave nothing to segment: scored I = 0, U = |GT|, counted as failed
        return [None if result.failed else result.mask for result in results]

    path.parent.mkdir(parents=True, exist_ok=True)
    with (
        path.open("a") as handle,
        tqdm(
            total=len(selected),
            initial=len(done),
            desc=subset.name,
            unit="sample",
            dynamic_ncols=True,
            disable=not (hosts.primary and cfg.progress),
        ) as bar,
    ):

        def on_result(loaded: LoadedSample, _mask: Any, scored: IoURecord) -> None:
            instruction, result = asked.pop(loaded.sample.sample_id)
            write_mask(masks, loaded.sample.sample_id, result.mask)  # before the record that says it is done
            append_line(handle, _record(loaded, instruction, result, scored))
            ious.append(scored.iou)
            bar.update(hosts.count)  # the others score as many meanwhile
            bar.set_postfix(gIoU=f"{sum(ious) / len(ious):.4f}")

        score_subset(
            remaining,
            predict,
            convention=cfg.convention,
            batch_size=cfg.batch_size,
            subset_name=subset.name,
            on_result=on_result,
            shard_index=hosts.index,
            shard_count=hosts.count,
        )


def _sam_predictor(folder: str, images_per_call: int) -> MaskPredictor:
    from affgrasp_jax.models.sam2 import Sam2Model
    from affgrasp_jax.models.sam2.predictor import Sam2Predictor

    if not (Path(folder) / "config.json").is_file():
        raise CheckpointError(f"SAM 2 checkpoint folder {folder} has no config.json")
    # every call is padded to the batch size, so a short last batch compiles nothing new
    return Sam2Predictor(Sam2Model.from_pretrained(folder), image_batch=images_per_call)


def _answer(
    cfg: EvalConfig, subsets: list[Subset], segmenter: Segmenter | None, predictor: MaskPredictor | None
) -> tuple[Answer, dict[str, Any]]:
    """What answers in ``cfg.mode``, and what the report says of it."""
    if cfg.mode == "model":
        if segmenter is None:
            if not cfg.model or not cfg.sam:
                raise ConfigError("model and sam must be set: pass --model QWEN_FOLDER --sam SAM2_FOLDER")
            mesh = local_mesh(cfg.mesh)
            segmenter = Segmenter.from_pretrained(cfg.model, cfg.sam, cfg.segment, mesh, cfg.adapters)
        about = {"mesh": _mesh_of(segmenter)}
        if about["mesh"]:
            log.info("eval: the answers are split over mesh %s", about["mesh"])
        return lambda batch, instructions: segmenter.segment([loaded.image for loaded in batch], instructions), about
    if cfg.mode == "mean_box":
        fractions, count = mean_box([open_subset(cfg.data_root, name) for name in cfg.train_subsets])
        about = {"mean_box": [float(v) for v in fractions], "mean_box_labels": count}

        def box_of(loaded: LoadedSample) -> np.ndarray:
            return scaled_box(fractions, (loaded.mask.shape[1], loaded.mask.shape[0]))
    else:
        for subset in subsets:
            check_object_masks(subset)
        about, box_of = {}, object_box
    if cfg.floor_mask == "sam2" and predictor is None:
        if not cfg.sam:
            raise ConfigError("floor_mask=sam2 needs sam: pass --sam SAM2_FOLDER")
        predictor = _sam_predictor(cfg.sam, cfg.batch_size)
    return floor_answer(box_of, cfg.floor_mask, predictor, cfg.segment.sam_prompt), about


def _mesh_of(segmenter: Segmenter) -> dict[str, int] | None:
    """The mesh a segmenter's Qwen2.5-VL answers on, as the report says it (None: no mesh, or another generator)."""
    generate = segmenter.generate
    return mesh_summary(generate.mesh) if isinstance(generate, QwenResponder) and generate.mesh is not None else None


def run_eval(
    cfg: EvalConfig,
    out: str | Path,
    *,
    segmenter: Segmenter | None = None,
    predictor: MaskPredictor | None = None,
    hosts: Hosts | None = None,
) -> dict[str, Any]:
    """Evaluates into ``out``: ``samples/<subset>.jsonl``, ``masks/<subset>/``, ``cases/<subset>.png``,
    ``report.json`` and ``report.md``.

    Every subset is opened (and the data checked) before the checkpoints are loaded; ``segmenter``
    replaces ``Segmenter.from_pretrained(cfg.model, cfg.sam, cfg.segment, local_mesh(cfg.mesh))``
    and ``predictor`` the SAM 2 of a floor with ``floor_mask=sam2``. ``hosts`` (default:
    ``Hosts.of_jax()``) shares the samples out among the processes of a ``jax.distributed`` run
    (``eval.hosts``); the report is computed from every process's records, so it equals a
    one-process run's, and process 0 writes it and the sheets. Returns the report: ``convention``,
    ``mode`` (with the ``mean_box`` fractions and how many labels they average in that mode; in mode
    ``model`` the ``mesh`` the answers ran on, ``mesh_summary``'s, None when unknown), ``subsets``
    {name: count, giou, ciou, parse_failures, skips {reason: n}} (giou and ciou None when nothing
    was scored) and the resolved ``config``.
    """
    out = Path(out)
    hosts = Hosts.of_jax() if hosts is None else hosts
    # Empty labels are scored, as RAGNet's evaluation scores them.
    subsets = [open_subset(cfg.data_root, name, keep_empty=True) for name in cfg.subsets]
    answer, about = _answer(cfg, subsets, segmenter, predictor)
    rows = {}
    for subset in subsets:
        opened = np.array([subset.skips.counts.get(reason, 0) for reason in SKIP_REASONS])  # the same on every process
        evaluate_subset(subset, answer, cfg, out, hosts)
        loads = np.array([subset.skips.counts.get(reason, 0) for reason in SKIP_REASONS]) - opened
        skips = opened + hosts.total(loads)
        hosts.wait(f"eval {subset.name}: scored")
        records = subset_records(out, subset, selection(subset, cfg))
        if hosts.primary:
            write_cases_grid(
                subset, records, out / MASKS_DIR / subset.name, out / CASES_DIR / f"{subset.name}.png", cfg.grid_cases
            )
        summary = restored_accumulator(records, subset.name, cfg.convention).summary().get(subset.name)
        rows[subset.name] = {
            "count": summary["count"] if summary else 0,
            "giou": summary["gIoU"] if summary else None,
            "ciou": summary["cIoU"] if summary else None,
            "parse_failures": summary["failed"] if summary else 0,
            "skips": {reason: int(n) for reason, n in sorted(zip(SKIP_REASONS, skips)) if n},
        }
    report = {"convention": cfg.convention, "mode": cfg.mode, **about, "subsets": rows, "config": to_dict(cfg)}
    if hosts.primary:
        write_json(out / REPORT_JSON, report)
        write_atomic(out / REPORT_MD, report_markdown(report))
    hosts.wait("eval: report written")
    return report


def report_markdown(report: dict[str, Any]) -> str:
    """The report as the paper lays it out: a table of the main subsets and one of the reasoning
    subsets, gIoU / cIoU in percent per subset and their plain average over the subsets."""
    groups = {"Affordance segmentation": [], "Reasoning affordance segmentation": []}
    for name, row in report["subsets"].items():
        groups["Reasoning affordance segmentation" if is_reasoning(name) else "Affordance segmentation"].append(
            (name, row)
        )
    mode = report["mode"] if report["mode"] == "model" else f"{report['mode']} floor, {report['config']['floor_mask']}"
    lines = [f"# Evaluation ({mode}, {report['convention']} convention)"]
    for title, rows in groups.items():
        if not rows:
            continue
        lines += [
            "",
            f"## {title}",
            "",
            "| subset | count | gIoU | cIoU | parse failures | skipped |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        lines += [
            f"| {name} | {row['count']} | {_percent(row['giou'])} | {_percent(row['ciou'])} | "
            f"{row['parse_failures']} | {sum(row['skips'].values())} |"
            for name, row in rows
        ]
        scored = [row for _, row in rows if row["count"]]
        average = {key: sum(row[key] for row in scored) / len(scored) if scored else None for key in ("giou", "ciou")}
        lines.append(
            f"| **average** | {sum(row['count'] for _, row in rows)} | {_percent(average['giou'])} | "
            f"{_percent(average['ciou'])} | {sum(row['parse_failures'] for _, row in rows)} | "
            f"{sum(sum(row['skips'].values()) for _, row in rows)} |"
        )
    return "\n".join(lines) + "\n"


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"
