"""``TemplateBackend``: the four steps answered from a sample's facts, with no model at all.

It lets the embedded synthetic default produce CoT data. Its reasoning names the instruction's
intent, the object, what tells it apart when the instruction needs that (its colour, its place
next to another object), where it shows in the image, the part (and where each piece of it lies
when it shows in several) and the action, each in a sentence of its own (the non-repeat reward splits on '.').
Wording varies from sample to sample, chosen by a hash of the sample id, so the same data always gives the same text.
Rule distillation returns ``RULES``; verification really checks the response: the object, part,
action and distinguishing words are in the reasoning and the answer is the true one.
"""

from __future__ import annotations

import json
import zlib
from typing import Any, Sequence

from affgrasp_jax.data.cot.backends import Request
from affgrasp_jax.data.cot.config import TemplateStyle
from affgrasp_jax.data.cot.facts import Facts
from affgrasp_jax.rl.parsing import answer_content, think_content, thinking_format_ok

RULES = (
    "Step 1: read the instruction for the action it needs and the goal behind it, then list the objects on the "
    "table.\n"
    "Step 2: note each candidate's colour, shape and position relative to the others, since the instruction may "
    "single one out by them.\n"
    "Step 3: infer which action the goal calls for (grasp, hold, lift, swing) and which object affords it.\n"
    "Step 4: find the part of that object that a hand should take for the action, or the whole object when it has "
    "no such part.\n"
    "Step 5: locate every visible piece of that part, a box enclosing it and a point well inside it."
)


def _series(words: Sequence[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    words = list(words)
    return " and ".join(words) if len(words) < 3 else f"{', '.join(words[:-1])} and {words[-1]}"


def _pick(facts: Facts, slot: str, options: Sequence[str]) -> str:
    return options[zlib.crc32(f"{facts.sample_id}/{slot}".encode()) % len(options)]


def _place(x: float, y: float, size: int) -> str:
    """Which ninth of a ``size`` square ``(x, y)`` is in: ``upper left``, ``right``, ``centre``."""
    row = ("upper", "", "lower")[min(2, int(3 * y / size))]
    col = ("left", "", "right")[min(2, int(3 * x / size))]
    return " ".join(w for w in (row, col) if w) or "centre"


def _region(x: float, y: float, size: int) -> str:
    """Where ``(x, y)`` is in a ``size`` square: ``the upper left part of the image``."""
    place = _place(x, y, size)
    return "the centre of the image" if place == "centre" else f"the {place} part of the image"


def _centre(boxes: Sequence[Sequence[float]]) -> tuple[float, float]:
    """The centre of the box around ``boxes``."""
    return (
        (min(b[0] for b in boxes) + max(b[2] for b in boxes)) / 2,
        (min(b[1] for b in boxes) + max(b[3] for b in boxes)) / 2,
    )


def reasoning_sentences(facts: Facts) -> list[str]:
    """The reasoning about ``facts``'s target, one distinct sentence per entry (no final '.')."""
    cls, methods = facts.object_class, _series(facts.aff_methods or ("grasp",))
    part = _series(facts.aff_parts)
    asked = facts.instruction.strip().rstrip(".!? ")
    sentences = [
        _pick(
            facts,
            "intent",
            (
                f'The request "{asked}" comes down to finding an object a hand can {methods}, and the place to take it',
                f'To carry out "{asked}", the robot has to {methods} the right object at the right place',
            ),
        ),
        _pick(
            facts,
            "object",
            (
                f"Of the objects in view, the {cls} is the one this task needs",
                f"Looking over the table, the {cls} is the object that fits the task",
            ),
        ),
    ]
    if facts.relation:
        sentences.append(f"The instruction places it {facts.relation}, which is where this {cls} stands")
    if facts.colour and facts.colour_named:
        sentences.append(f"The instruction names its colour, so it is the {facts.colour} {cls} and no other")
    elif facts.colour:
        sentences.append(f"Its surface is {facts.colour}")
    where = _region(*_centre([item["bbox"] for item in facts.items]), facts.size)
    if facts.whole:
        sentences += [f"It shows in {where}", f"It has no separate part to aim for, so the target is the whole {cls}"]
    else:
        many = len(facts.items) > 1
        if not many:  # several pieces are placed one by one below
            sentences.append(f"Its {part} shows in {where}")
        sentences.append(
            _pick(
                facts,
                "part",
                (
                    f"The {part} is the part that lets a hand {methods} the {cls}",
                    f"A hand should {methods} the {cls} by the {part}, the part made for it",
                ),
            )
            + (f", and the {cls} has {len(facts.items)} of them" if many else "")
        )
    if len(facts.items) > 1:  # where each visible piece is, a sentence each
        name = "the object" if facts.whole else f"the {part}"
        sentences += [
            f"Piece {k} of {name} lies in {_region(*item['point'], facts.size)}"
            for k, item in enumerate(facts.items, 1)
        ]
    sentences.append(
        f"So the robot should {methods} the {cls} as a whole"
        if facts.whole
        else f"So the robot should {methods} the {cls} by its {part}"
    )
    return sentences


def brief_sentences(facts: Facts) -> list[str]:
    """The same steps as ``reasoning_sentences`` in a few words each: the action and the object (with
    the colour or place that tells it apart), the part, and where each piece of it shows."""
    cls, methods = facts.object_class, _series(facts.aff_methods or ("grasp",))
    thing = f"{facts.colour} {cls}" if facts.colour and facts.colour_named else cls
    sentences = [f"{methods.capitalize()} the {thing}" + (f" {facts.relation}" if facts.relation else "")]
    pieces = len(facts.items)
    if facts.whole:
        sentences.append(f"The whole {cls}")
    else:
        sentences.append(f"By its {_series(facts.aff_parts)}" + (f", {pieces} pieces" if pieces > 1 else ""))
    places = [_place(*item["point"], facts.size) for item in facts.items]
    # a sentence repeated word for word would cost the non-repeat reward: number the pieces then
    numbered = len(set(places)) < len(places)
    sentences += [f"Piece {k} at {p}" if numbered else f"At {p}" for k, p in enumerate(places, 1)]
    return sentences


def template_think(facts: Facts, style: TemplateStyle = "full") -> str:
    """The reasoning as one text: the sentences (``brief_sentences`` for the ``brief`` style), each closed by '.'."""
    sentences = brief_sentences(facts) if style == "brief" else reasoning_sentences(facts)
    return " ".join(f"{s}." for s in sentences)


def template_response(facts: Facts, style: TemplateStyle = "full") -> str:
    """``<think>`` the reasoning ``</think><answer>`` the true answer ``</answer>``."""
    return f"<think>{template_think(facts, style)}</think><answer>{facts.answer_json()}</answer>"


def review(facts: Facts, response: str) -> list[str]:
    """What is wrong with ``response`` as a CoT of ``facts``: missing words, a wrong answer; [] if nothing."""
    if not thinking_format_ok(response):
        return ["the response is not <think>...</think><answer>...</answer>"]
    think = (think_content(response) or "").lower()
    wanted = [facts.object_class, *([] if facts.whole else facts.aff_parts)]
    wanted += [facts.colour] if facts.colour_named else []
    wanted += [facts.relation] if facts.relation else []
    problems = [f"the reasoning never mentions {word!r}" for word in wanted if word.lower() not in think]
    if facts.aff_methods and not any(m.lower() in think for m in facts.aff_methods):
        problems.append(f"the reasoning names none of the actions {', '.join(facts.aff_methods)}")
    try:
        answer: Any = json.loads(answer_content(response) or "")
    except (ValueError, RecursionError):
        answer = None
    if answer != list(facts.items):
        problems.append("the answer is not the true answer")
    return problems


class TemplateBackend:
    """Writes every step from the request's facts; see the module docstring. ``style`` ``brief``
    writes the reasoning in a few words a step (``brief_sentences``), for small models with short
    completion budgets."""

    name = "template"
    style: TemplateStyle = "full"

    def __init__(self, style: TemplateStyle = "full") -> None:
        self.style = style

    def complete(self, request: Request) -> str:
        """The step's text: a reasoning, the rules, a CoT response or a verdict with the response."""
        if request.step == "rules":
            return RULES
        facts = request.facts
        if facts is None:
            raise ValueError(f"the template backend needs the sample's facts for the {request.step!r} step")
        if request.step == "sample":
            item = facts.items[0]
            check = (
                f"Check: the point {tuple(item['point'])} lies inside the box {tuple(item['bbox'])}, on {facts.target}"
            )
            return (
                " ".join(f"{s}." for s in [*reasoning_sentences(facts), check])
                + f" Final answer: {facts.answer_json()}"
            )
        if request.step == "write":
            return template_response(facts, self.style)
        problems = review(facts, request.reviewed or "")
        if not problems:
            return (
                f"<reason>The reasoning finds the object, its part and the action from the scene.</reason>"
                f"<validation>Valid</validation>{request.reviewed}"
            )
        return (
            f"<reason>{'; '.join(problems)}</reason><validation>Invalid</validation>"
            f"{template_response(facts, self.style)}"
        )
