"""The demo's rows and its summary: the paper's ablation and grasp comparison in miniature, as Markdown."""

from __future__ import annotations

from typing import Any

import numpy as np

# (row, Qwen2.5-VL stage, SAM 2 stage, eval mode): the two floors, then one row per training stage.
ABLATION: tuple[tuple[str, str | None, str | None, str], ...] = (
    ("mean box (floor)", None, None, "mean_box"),
    ("object box (floor)", None, None, "object_box"),
    ("base model (random weights)", "base", "sam_base", "model"),
    ("SFT", "sft", "sam_base", "model"),
    ("SFT + GRPO", "grpo", "sam_base", "model"),
    ("SFT + GRPO + SAM 2 training", "grpo", "sam", "model"),
)
MODEL_ROWS = [name for name, _, _, mode in ABLATION if mode == "model"]


def mean_giou(subsets: dict[str, dict[str, Any]]) -> float | None:
    """The mean gIoU of a row over its subsets (None when nothing was scored)."""
    values = [row["giou"] for row in subsets.values() if row["giou"] is not None]
    return float(np.mean(values)) if values else None


def parse_rate(subsets: dict[str, dict[str, Any]]) -> float | None:
    """The fraction of a row's answers that parsed into something to segment."""
    count = sum(row["count"] for row in subsets.values())
    return 1.0 - sum(row["parse_failures"] for row in subsets.values()) / count if count else None


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def ablation_table(ablation: dict[str, dict[str, dict[str, Any]]], subsets: tuple[str, ...]) -> list[str]:
    """Markdown lines: a row per ablation row, gIoU / cIoU per subset, the mean gIoU and the parse rate."""
    head = "| row | " + " | ".join(f"{s} gIoU / cIoU" for s in subsets) + " | mean gIoU | answers parsed |"
    lines = [head, "|" + " --- |" * (len(subsets) + 3)]
    for name, rows in ablation.items():
        cells = [f"{_cell(rows[s]['giou'])} / {_cell(rows[s]['ciou'])}" for s in subsets]
        parsed = parse_rate(rows) if name in MODEL_ROWS else None
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {_cell(mean_giou(rows))} | "
            + ("-" if parsed is None else f"{parsed:.0%}")
            + " |"
        )
    return lines


def stage_notes(ablation: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """One line per training stage: what it changed over the row before, and why where it did not help."""
    notes = []
    floor = max((mean_giou(ablation[name]) or 0.0) for name, _, _, mode in ABLATION if mode != "model")
    for before, after in zip(MODEL_ROWS, MODEL_ROWS[1:]):
        a, b = mean_giou(ablation[before]), mean_giou(ablation[after])
        pa, pb = parse_rate(ablation[before]), parse_rate(ablation[after])
        if a is None or b is None:
            continue
        change = f"{after}: mean gIoU {a:.3f} -> {b:.3f}, answers parsed {pa:.0%} -> {pb:.0%}"
        if b > a:
            notes.append(f"- {change}.")
        elif pb < pa:
            notes.append(f"- {change}: no gain; fewer answers parse, and an unparsed answer scores an empty mask.")
        else:
            notes.append(
                f"- {change}: no gain; the answers parse as often, so the boxes and points "
                f"(or the masks drawn from them) are no closer to the parts."
            )
    final = mean_giou(ablation[MODEL_ROWS[-1]])
    if final is not None:
        verdict = "above" if final > floor else "not above"
        notes.append(f"- The last row is {verdict} the better floor ({final:.3f} against {floor:.3f}).")
    return notes


def grasp_table(grasp: dict[str, Any]) -> list[str]:
    """Markdown lines: per candidate order, on the predicted and on the true masks, the success rate
    of the chosen grasp (with its 95 % Wilson interval) and how many scenes failed for each reason;
    over all grasped scenes, then per subset when there are several."""
    if not grasp:
        return ["No grasps were run (grasp_scenes=0)."]
    reasons = list(next(iter(grasp["orders"].values()))["failures"])
    judged = {"physics": "executed in MuJoCo (grasp.physics)", "geometric": "the jaws' volumes (grasp.success)"}
    lines = [
        f"Each order's chosen grasp, judged by {grasp['judge']}: {judged[grasp['judge']]}.",
        "",
        "| scenes | masks | order | success | 95% interval | " + " | ".join(reasons) + " |",
        "|" + " --- |" * (len(reasons) + 5),
    ]
    subsets = grasp.get("subsets", {})
    parts = [("all", grasp)] + (list(subsets.items()) if len(subsets) > 1 else [])
    for name, part in parts:
        for masks, orders in (("predicted", part["orders"]), ("true", part["true_masks"])):
            for order, row in orders.items():
                low, high = row["success_interval"]
                lines.append(
                    f"| {name} | {masks} | {order} | {row['success_rate']:.0%} ({row['successes']}/{part['scenes']}) | "
                    f"{low:.0%}-{high:.0%} | " + " | ".join(str(row["failures"][reason]) for reason in reasons) + " |"
                )
    return lines


def summary_markdown(report: dict[str, Any], cfg: Any) -> str:
    """The demo's ``summary.md``: the models, the ablation, the notes, the grasp comparison, the time."""
    models, runs = report["models"], report["models"]["runs"]
    lines = [
        "# affgrasp demo",
        "",
        f"Synthetic data: seed {cfg.synth.seed}, {cfg.synth.width} x {cfg.synth.height} px, "
        f"{report['synthetic']['total']} samples. Trained in this run: {', '.join(runs) or 'none (shipped models)'}.",
        "",
        "| stage | checkpoint |",
        "| --- | --- |",
    ]
    lines += [f"| {stage} | `{models[stage]}` |" for stage in ("base", "sft", "grpo", "sam_base", "sam")]
    lines += ["", "## Ablation (gIoU / cIoU, RAGNet convention)", ""]
    lines += ablation_table(report["ablation"], cfg.subsets)
    lines += [
        "",
        *stage_notes(report["ablation"]),
        "",
        "## Grasp selection: the paper's order against AffordanceNet's",
        "",
    ]
    lines += grasp_table(report["grasp"])
    lines += ["", "Seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in report["seconds"].items()), ""]
    return "\n".join(lines)
