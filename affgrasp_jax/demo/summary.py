"""The demo's rows and its summary: the paper's ablation and grasp comparison in miniature, as Markdown."""

from __future__ import annotations

from typing import Any

import numpy as np

from affgrasp_jax.demo.config import SHIPPED_STAGES

# (row, Qwen2.5-VL stage, SAM 2 stage, eval mode): the two floors, then the paper's ablation rows
# (tab:ablation), each named as there.
ABLATION: tuple[tuple[str, str | None, str | None, str], ...] = (
    ("mean box (floor)", None, None, "mean_box"),
    ("object box (floor)", None, None, "object_box"),
    ("Qwen2.5-VL + SAM 2", "base", "sam_base", "model"),
    ("SFT", "sft", "sam_base", "model"),
    ("CoT-SFT", "cot_sft", "sam_base", "model"),
    ("CoT-SFT + SFT", "control", "sam_base", "model"),
    ("CoT-SFT + GRPO", "grpo", "sam_base", "model"),
    ("CoT-SFT + GRPO + SAM 2 training", "grpo", "sam", "model"),
)
MODEL_ROWS = [name for name, _, _, mode in ABLATION if mode == "model"]
# (after, before): what each stage adds over its start, and GRPO against its SFT control
COMPARISONS: tuple[tuple[str, str], ...] = (
    ("SFT", "Qwen2.5-VL + SAM 2"),
    ("CoT-SFT", "SFT"),
    ("CoT-SFT + SFT", "CoT-SFT"),
    ("CoT-SFT + GRPO", "CoT-SFT"),
    ("CoT-SFT + GRPO", "CoT-SFT + SFT"),
    ("CoT-SFT + GRPO + SAM 2 training", "CoT-SFT + GRPO"),
)
# the subsets whose questions name no object: the paper's reasoning subsets in miniature
REASONING_SUBSETS = ("synth_easy", "synth_hard")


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


def _interval(figure: list[float]) -> str:
    """``[estimate, low, high]`` as ``0.394 [0.356, 0.432]``."""
    return f"{figure[0]:.3f} [{figure[1]:.3f}, {figure[2]:.3f}]"


def _signed(figure: list[float]) -> str:
    """A difference ``[estimate, low, high]`` as ``+0.087 [0.061, 0.116]``."""
    return f"{figure[0]:+.3f} [{figure[1]:+.3f}, {figure[2]:+.3f}]"


def ablation_table(
    ablation: dict[str, dict[str, dict[str, Any]]], subsets: tuple[str, ...], intervals: dict[str, Any] | None = None
) -> list[str]:
    """Markdown lines: a row per ablation row, gIoU / cIoU per subset, the mean gIoU (over the
    reasoning subsets too, with the bootstrap intervals when ``intervals`` holds them) and the parse rate."""
    groups = list((intervals or {}).get("groups", {}))
    level = f" [{(intervals or {}).get('level', 0.95):.0%}]" if intervals else ""
    names = {"all": "mean gIoU", "reasoning": "reasoning mean gIoU"}
    head = (
        "| row | "
        + " | ".join(f"{s} gIoU / cIoU" for s in subsets)
        + "".join(f" | {names[g]}{level}" for g in reversed(groups) if g != "all")
        + f" | mean gIoU{level} | answers parsed |"
    )
    extra = len(groups) - 1 if groups else 0
    lines = [head, "|" + " --- |" * (len(subsets) + 3 + extra)]
    for name, rows in ablation.items():
        cells = [f"{_cell(rows[s]['giou'])} / {_cell(rows[s]['ciou'])}" for s in subsets]
        figures = (intervals or {}).get("rows", {}).get(name)
        if figures:
            cells += [_interval(figures[g]) for g in reversed(groups) if g != "all"] + [_interval(figures["all"])]
        else:
            cells.append(_cell(mean_giou(rows)))
        parsed = parse_rate(rows) if name in MODEL_ROWS else None
        lines.append(f"| {name} | " + " | ".join(cells) + " | " + ("-" if parsed is None else f"{parsed:.0%}") + " |")
    return lines


def stage_notes(ablation: dict[str, dict[str, dict[str, Any]]], intervals: dict[str, Any] | None = None) -> list[str]:
    """One line per pair of ``COMPARISONS``: what the later row changed (the paired bootstrap
    interval of the difference when ``intervals`` holds it), and why where it did not help."""
    notes = []
    differences = {(d["after"], d["before"]): d for d in (intervals or {}).get("differences", [])}
    floor = max((mean_giou(ablation[name]) or 0.0) for name, _, _, mode in ABLATION if mode != "model")
    for after, before in COMPARISONS:
        a, b = mean_giou(ablation[before]), mean_giou(ablation[after])
        pa, pb = parse_rate(ablation[before]), parse_rate(ablation[after])
        if a is None or b is None:
            continue
        change = f"{after} against {before}: mean gIoU {a:.3f} -> {b:.3f}"
        difference = differences.get((after, before))
        if difference:
            change += f" ({_signed(difference['all'])})"
            if "reasoning" in difference:
                change += f", reasoning subsets {_signed(difference['reasoning'])}"
        change += f", answers parsed {pa:.0%} -> {pb:.0%}"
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
    lines += [f"| {stage} | `{models[stage]}` |" for stage in SHIPPED_STAGES]
    intervals = report.get("intervals")
    lines += ["", "## Ablation (gIoU / cIoU, RAGNet convention)", ""]
    lines += ablation_table(report["ablation"], cfg.subsets, intervals)
    if intervals:
        lines += [
            "",
            f"In brackets: {intervals['level']:.0%} bootstrap intervals over scenes (the differences paired: "
            "the same scenes resampled for both rows).",
        ]
    lines += [
        "",
        *stage_notes(report["ablation"], intervals),
        "",
        "## Grasp selection: the paper's order against AffordanceNet's",
        "",
    ]
    lines += grasp_table(report["grasp"])
    lines += ["", "Seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in report["seconds"].items()), ""]
    return "\n".join(lines)
