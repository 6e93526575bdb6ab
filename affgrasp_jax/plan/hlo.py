"""Matmul FLOPs and collective bytes of a compiled program, counted from its optimised HLO text.

XLA's cost analysis counts every operation (elementwise, reductions, the softmax), so it is not
comparable with the trainer's matmul-only count (``train.flops``). This counts only the matmuls,
2 FLOPs per multiply-add: ``dot`` instructions (the CPU compiler's), ``2 * prod(result dims) *
prod(lhs contracting dims)``, and the ``convolution`` instructions the TPU compiler rewrites dots
into: per output element, the input features of its group times the window taps that read an
input element (XLA encodes batch dimensions and outer products as windows over a dilated or
padded input, whose holes and padding read nothing).

Each computation counts as often as it runs, from the entry computation down its calls (fusions,
calls, the larger branch of a conditional): a loop body times its trip count, read from the
loop's ``known_trip_count`` (the CPU compiler's) or from its condition ``i < N`` with ``N`` a
constant (the loops the TPU compiler writes, its windowed einsums among them, which overlap an
all-gather or reduce-scatter with the matmul one shard at a time; the count assumes they start
at 0). XLA's cost analysis counts every loop body once instead. A loop whose trip count the HLO
does not hold (a ``while`` with a data-dependent stop, like the decode loop's) runs
``unknown_trips`` times at the top level and once below it. Instruction names are scoped by
computation (fused computations reuse ``param_0``...), so operand shapes are looked up per
computation.

HBM bytes (``bytes_accessed``) are counted the same way, for the compiler's cost analysis reads
every loop body once, which under-counts a scan over stacked layers by its depth. Per instruction
outside fused computations: its operands' and its result's bytes, as XLA's cost analysis counts
them; a fusion operand that the fused computation only slices counts as the slices (a layer of a
stacked weight, not the stack), a fusion or ``dynamic-update-slice`` that updates a buffer in place
as the update, a ``dynamic-slice`` or ``slice`` as its result read and written, an asynchronous
copy or collective as its operands read at its ``-start`` and its result written at its ``-done``
(an asynchronous slice as its result read and written); parameters, constants, tuples, bitcasts
and control flow move nothing themselves.

Collectives (``collective_bytes``) are counted the same way, loop trips included: per chip, the bytes
a ring algorithm moves over the interconnect for each ``all-gather``, ``reduce-scatter``,
``all-reduce``, ``all-to-all`` and ``collective-permute`` (or its ``-start`` half), from its
operands' bytes ``B`` and its group size ``n``: an all-gather receives ``(n - 1) B``, a
reduce-scatter and an all-to-all send ``(n - 1) / n B``, an all-reduce ``2 (n - 1) / n B`` (a
reduce-scatter, then an all-gather), a permute ``B``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import numpy as np

_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s")
_NAME = re.compile(r"^\s+(ROOT\s+)?%?([\w.\-]+)\s*=\s*")
_OP = re.compile(r"\s*([a-z][\w\-]*)\(")
_ARRAY = re.compile(r"([a-z]\w*)\[([\d,]*)\]")
_DEFINITION = re.compile(r"^\s+(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(\w+)\[([\d,]*)\]")
_DOT = re.compile(r"\bdot\(%?([\w.\-]+),")
_CONTRACTING = re.compile(r"lhs_contracting_dims=\{([\d,]*)\}")
_CONVOLUTION = re.compile(r"\bconvolution\(%?([\w.\-]+),")
_DIM_LABELS = re.compile(r"dim_labels=(\w+)_\w+->(\w+)")
_WINDOW = re.compile(r"window=\{([^}]*)\}")
_FEATURE_GROUPS = re.compile(r"feature_group_count=(\d+)")
_CALLED = re.compile(r"\b(?:calls|to_apply)=%?([\w.\-]+)")
_CALLED_LIST = re.compile(r"\bcalled_computations=\{([^}]*)\}")
_BRANCHES = re.compile(r"\bbranch_computations=\{([^}]*)\}|\b(?:true|false)_computation=%?([\w.\-]+)")
_WHILE = re.compile(r"\bwhile\(.*\bcondition=%?([\w.\-]+),\s*body=%?([\w.\-]+)")
_KNOWN_TRIPS = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
# the scalar integer instructions a loop counter is made of: constants, tuple elements, copies, adds, the bound's
# compare
_SCALAR = re.compile(r"^\s+(ROOT\s+)?%?([\w.\-]+)\s*=\s*(?:[su]\d+|pred)\[\]\S*\s+([\w\-]+)\(([^)]*)\)(.*)")
_TUPLE = re.compile(r"^\s+ROOT\s+%?[\w.\-]+\s*=\s*\(.*\)\s+tuple\(([^)]*)\)")
_COMMENT = re.compile(r"/\*.*?\*/")
COLLECTIVES = ("all-gather", "reduce-scatter", "all-reduce", "all-to-all", "collective-permute")
_COLLECTIVE = re.compile(r"\s(" + "|".join(COLLECTIVES) + r")(-start)?\((.*?)\)(?:,|$)")
_GROUPS_LIST = re.compile(r"replica_groups=\{(\{[\d,]*\})")
_GROUPS_IOTA = re.compile(r"replica_groups=\[([\d,]+)\]<=")
_GROUPS_MESH = re.compile(r"replica_groups=mesh\[([^\]]*)\].*?\{((?:'[^']+'(?:,\s*)?)+)\}")
_BITS = {"pred": 8, "bf16": 16}
_PARTITIONS = re.compile(r"num_partitions=(\d+)")


@dataclasses.dataclass
class _Computation:
    """One computation's own matmul FLOPs, what it calls, and the scalar integer instructions that make a
    loop counter (to read a loop's trip count off its condition and body)."""

    flops: float = 0.0
    moved: dict[str, float] = dataclasses.field(default_factory=dict)  # collective kind: bytes per chip
    calls: list[str] = dataclasses.field(default_factory=list)
    loops: list[tuple[str, str, int | None]] = dataclasses.field(default_factory=list)  # body, condition, known trips
    branches: list[list[str]] = dataclasses.field(default_factory=list)
    scalars: dict[str, tuple[str, list[str], str]] = dataclasses.field(default_factory=dict)  # name: op, operands, rest
    root: str = ""  # the root scalar's name (a condition's compare)
    root_tuple: list[str] = dataclasses.field(default_factory=list)
    # every instruction: (name, op, result bytes, operand names, fused computation it calls or "")
    instructions: list[tuple[str, str, float, list[str], str]] = dataclasses.field(default_factory=list)
    parameters: dict[int, str] = dataclasses.field(default_factory=dict)  # parameter number: instruction name
    root_instruction: str = ""
    subroutines: list[str] = dataclasses.field(default_factory=list)  # computations run by ``call``

    def source(self, name: str) -> str:
        """``name`` through copies and converts: the instruction it is a copy of."""
        while (
            name in self.scalars and self.scalars[name][0] in ("copy", "convert", "bitcast") and self.scalars[name][1]
        ):
            name = self.scalars[name][1][0]
        return name

    def constant(self, name: str) -> int | None:
        op, operands, _ = self.scalars.get(self.source(name), ("", [], ""))
        return int(operands[0]) if op == "constant" and operands and operands[0].lstrip("-").isdigit() else None

    def tuple_index(self, name: str) -> int | None:
        op, _, rest = self.scalars.get(self.source(name), ("", [], ""))
        found = re.search(r"index=(\d+)", rest) if op == "get-tuple-element" else None
        return int(found.group(1)) if found else None

    def bound(self) -> tuple[int, int] | None:
        """``(k, N)`` of a root ``i < N``: the counter is tuple element ``k``, ``N`` a constant."""
        op, operands, rest = self.scalars.get(self.root, ("", [], ""))
        if op != "compare" or "direction=LT" not in rest or len(operands) != 2:
            return None
        index, limit = self.tuple_index(operands[0]), self.constant(operands[1])
        return None if index is None or limit is None else (index, limit)

    def step(self, index: int) -> int | None:
        """The constant a body adds to its tuple element ``index`` (the loop counter's step), else ``None``."""
        if index >= len(self.root_tuple):
            return None
        op, operands, _ = self.scalars.get(self.source(self.root_tuple[index]), ("", [], ""))
        if op != "add" or len(operands) != 2:
            return None
        for counter, step in (operands, operands[::-1]):
            value = self.constant(step)
            if value and self.tuple_index(counter) == index:
                return value
        return None


def _dims(text: str) -> list[int]:
    return [int(d) for d in text.split(",") if d]


def _names(text: str) -> list[str]:
    return [name.strip().lstrip("%") for name in _COMMENT.sub("", text).split(",") if name.strip()]


@functools.lru_cache(maxsize=4)
def _parse(hlo_text: str) -> tuple[dict[str, _Computation], str | None]:
    """Every computation of ``hlo_text`` by name, and the entry computation's name."""
    partitions = _PARTITIONS.search(hlo_text[: hlo_text.find("\n") + 1 or None])
    devices = int(partitions.group(1)) if partitions else 1  # an empty replica group is every device
    computations: dict[str, _Computation] = {}
    entry, current, shapes = None, _Computation(), {}
    for line in hlo_text.splitlines():
        if line and not line[0].isspace():  # a computation's header: its own names start
            header = _HEADER.match(line)
            if header and line.rstrip().endswith("{"):
                current, shapes = _Computation(), {}
                computations[header.group(2)] = current
                entry = header.group(2) if header.group(1) else entry
            continue
        _read_instruction(line, current, shapes, devices)
    return computations, entry


def _split_instruction(line: str) -> tuple[bool, str, str, str, str, str] | None:
    """``(root, name, result type, op, operands, attributes)`` of an instruction line, else ``None``."""
    head = _NAME.match(line)
    if head is None:
        return None
    rest = line[head.end() :]
    if rest.startswith("("):  # a tuple type: up to its matching parenthesis
        depth, end = 0, 0
        for end, char in enumerate(rest):
            depth += {"(": 1, ")": -1}.get(char, 0)
            if depth == 0:
                break
        type_text, rest = rest[: end + 1], rest[end + 1 :]
    else:
        type_text, _, rest = rest.partition(" ")
    op = _OP.match(rest)
    if op is None:
        return None
    depth, end = 1, op.end()
    for end in range(op.end(), len(rest)):
        depth += {"(": 1, ")": -1}.get(rest[end], 0)
        if depth == 0:
            break
    return bool(head.group(1)), head.group(2), type_text, op.group(1), rest[op.end() : end], rest[end + 1 :]


def _type_bytes(type_text: str) -> float:
    """Bytes of every array of a result type (a tuple's summed)."""
    return sum(_bytes(dtype, _dims(dims)) for dtype, dims in _ARRAY.findall(_COMMENT.sub("", type_text)))


def _read_instruction(line: str, computation: _Computation, shapes: dict[str, list[int]], devices: int) -> None:
    """Adds one instruction line's matmul FLOPs, calls, bytes and loop-counter scalars to ``computation``."""
    parts = _split_instruction(line)
    if parts is not None:
        root, name, type_text, op, operands, attributes = parts
        fused = _CALLED.search(attributes) if op == "fusion" else None
        computation.instructions.append(
            (name, op, _type_bytes(type_text), _names(operands), fused.group(1) if fused else "")
        )
        if op == "parameter" and operands.strip().isdigit():
            computation.parameters[int(operands)] = name
        if op == "call":
            computation.subroutines.extend(_CALLED.findall(attributes))
        computation.root_instruction = name if root else computation.root_instruction
    scalar = _SCALAR.match(line)
    if scalar:
        root, name, op, operands, rest = scalar.groups()
        computation.scalars[name] = (op, _names(operands), rest)
        computation.root = name if root else computation.root
    root_tuple = _TUPLE.match(line)
    if root_tuple:
        computation.root_tuple = _names(root_tuple.group(1))
    loop = _WHILE.search(line)
    if loop:
        trips = _KNOWN_TRIPS.search(line)
        computation.loops.append((loop.group(2), loop.group(1), int(trips.group(1)) if trips else None))
    else:
        computation.calls.extend(_CALLED.findall(line))
        for names in _CALLED_LIST.findall(line):
            computation.calls.extend(_names(names))
    branches = [name for listed, single in _BRANCHES.findall(line) for name in (_names(listed) if listed else [single])]
    if branches:
        computation.branches.append(branches)
    collective = _COLLECTIVE.search(line)
    if collective is not None:
        kind = collective.group(1)
        size = sum(_bytes(*shapes[n]) for n in _names(collective.group(3)) if n in shapes)
        computation.moved[kind] = computation.moved.get(kind, 0.0) + _moved_bytes(kind, size, line, devices)
    definition = _DEFINITION.match(line)
    if definition is None:
        return
    name, dims = definition.group(1), _dims(definition.group(3))
    shapes[name] = (definition.group(2), dims)
    dot, convolution = _DOT.search(line), _CONVOLUTION.search(line)
    if dot is not None:
        contracting = _CONTRACTING.search(line)
        inner = math.prod(shapes[dot.group(1)][1][i] for i in _dims(contracting.group(1))) if contracting else 1
        computation.flops += 2.0 * math.prod(dims) * inner
    elif convolution is not None:
        computation.flops += _convolution_flops(line, shapes[convolution.group(1)][1], dims)


def _loop_trips(computations: dict[str, _Computation], body: str, condition: str) -> int | None:
    """Trips of a loop whose condition is ``i < N`` and whose body adds a constant step to ``i`` (from 0)."""
    bound = computations[condition].bound() if condition in computations else None
    if bound is None or body not in computations:
        return None
    step = computations[body].step(bound[0])
    return -(-bound[1] // step) if step and step > 0 else None


def _bytes(dtype: str, dims: list[int]) -> float:
    return math.prod(dims) * _BITS.get(dtype, int(re.sub(r"\D", "", dtype) or 8)) / 8


def _group_size(line: str, devices: int) -> int:
    """How many devices one group of a collective holds, in any of XLA's spellings of its replica groups:
    listed (``{{0,1},{2,3}}``), iota (``[2,2]<=[4]``), over mesh axes (``mesh['axis_0'=4,...] {'axis_0'}``),
    or empty (every device)."""
    listed, iota, mesh = _GROUPS_LIST.search(line), _GROUPS_IOTA.search(line), _GROUPS_MESH.search(line)
    if listed:
        return len(_dims(listed.group(1)[1:-1]))
    if iota:
        return _dims(iota.group(1))[-1]
    if mesh:
        sizes = dict(re.findall(r"'([^']+)'=(\d+)", mesh.group(1)))
        return math.prod(int(sizes.get(axis, 1)) for axis in re.findall(r"'([^']+)'", mesh.group(2)))
    return devices


def _moved_bytes(kind: str, size: float, line: str, devices: int) -> float:
    """Bytes one chip moves for one collective (module docstring) of operands of ``size`` bytes."""
    if kind == "collective-permute":
        return size
    n = _group_size(line, devices)
    if n <= 1:
        return 0.0
    share = {"all-gather": n - 1, "all-reduce": 2 * (n - 1) / n}.get(kind, (n - 1) / n)
    return share * size


def _totals(hlo_text: str, unknown_trips: int) -> np.ndarray:
    """``[matmul FLOPs, bytes moved per collective kind (COLLECTIVES order)]`` over one run of the program."""
    computations, entry = _parse(hlo_text)

    @functools.lru_cache(maxsize=None)
    def total(name: str, top: bool) -> np.ndarray:
        computation = computations.get(name)
        if computation is None:
            return np.zeros(1 + len(COLLECTIVES))
        own = np.asarray([computation.flops, *(computation.moved.get(kind, 0.0) for kind in COLLECTIVES)])
        counts = own + sum((total(callee, False) for callee in computation.calls), np.zeros_like(own))
        for body, condition, trips in computation.loops:
            if trips is None:
                trips = _loop_trips(computations, body, condition)
            counts = counts + (trips if trips is not None else unknown_trips if top else 1) * total(body, False)
        for branches in computation.branches:
            counts = counts + max((total(branch, False) for branch in branches), key=lambda c: c[0])
        return counts

    if entry is None:
        raise ValueError("the HLO text has no ENTRY computation: it is not a compiled program's")
    return total(entry, True)


# instructions that move no bytes themselves (control flow runs its computations, counted apart)
_FREE = frozenset(
    {
        "parameter",
        "constant",
        "get-tuple-element",
        "tuple",
        "bitcast",
        "while",
        "conditional",
        "call",
        "after-all",
        "partition-id",
        "replica-id",
        "opt-barrier",
        "add-dependency",
    }
)
_SLICES = frozenset({"dynamic-slice", "slice"})


def _read_bytes(fused: _Computation, index: int, full: float, computations: dict[str, _Computation]) -> float:
    """Bytes the fused computation ``fused`` reads of its operand ``index`` (``full`` bytes): the slices
    it takes of it (through nested fusions too), nothing of a buffer it updates in place, else all."""
    name = fused.parameters.get(index, "")
    uses = [(op, args.index(name), size, callee) for _, op, size, args, callee in fused.instructions if name in args]
    total = 0.0
    for op, position, size, callee in uses:
        if op in _SLICES and position == 0:
            total += size
        elif op == "fusion" and callee in computations:
            total += _read_bytes(computations[callee], position, full, computations)
        elif not (op == "dynamic-update-slice" and position == 0):
            return full
    return min(total, full) if uses else full


def _written_bytes(fused: _Computation, computations: dict[str, _Computation]) -> float:
    """Bytes the fused computation ``fused`` writes: its result, or the update of a buffer updated in place."""
    sizes = {name: size for name, _, size, _, _ in fused.instructions}
    ops = {name: (op, args, callee) for name, op, _, args, callee in fused.instructions}

    def written(name: str) -> float:
        op, args, callee = ops.get(name, ("", [], ""))
        if op == "tuple":
            return sum(written(arg) for arg in args)
        if op == "dynamic-update-slice" and len(args) > 1:
            return sizes.get(args[1], 0.0)
        if op == "fusion" and callee in computations:
            return _written_bytes(computations[callee], computations)
        return sizes.get(name, 0.0)

    return written(fused.root_instruction)


def _own_bytes(computation: _Computation, computations: dict[str, _Computation]) -> float:
    """HBM bytes of ``computation``'s own instructions, once (module docstring)."""
    sizes = {name: size for name, _, size, _, _ in computation.instructions}
    total = 0.0
    for _, op, size, args, fused in computation.instructions:
        if op in _FREE or op == "slice-start":
            continue
        if op.endswith("-start"):  # an asynchronous copy or collective reads its operands here
            total += sum(sizes.get(arg, 0.0) for arg in args)
        elif op == "slice-done" or op in _SLICES:
            total += 2 * size
        elif op.endswith("-done"):  # ... and writes its result here
            total += size
        elif op == "dynamic-update-slice":
            total += 2 * sizes.get(args[1], 0.0) if len(args) > 1 else 0.0
        elif op == "fusion" and fused in computations:
            called = computations[fused]
            total += _written_bytes(called, computations)
            total += sum(_read_bytes(called, i, sizes.get(arg, 0.0), computations) for i, arg in enumerate(args))
        else:
            total += size + sum(sizes.get(arg, 0.0) for arg in args)
    return total


def bytes_accessed(hlo_text: str, unknown_trips: int = 1, *, loops: bool = True) -> float:
    """HBM bytes one chip reads and writes in one run of ``hlo_text`` (module docstring): loop bodies
    times their trip counts, as ``matmul_flops`` counts them, the larger branch of a conditional.

    ``loops=False`` counts every loop body once, as XLA's cost analysis does (on the CPU compiler
    the two then agree; the TPU compiler's cost model is its own).
    """
    computations, entry = _parse(hlo_text)
    if entry is None:
        raise ValueError("the HLO text has no ENTRY computation: it is not a compiled program's")

    @functools.lru_cache(maxsize=None)
    def total(name: str, top: bool) -> float:
        computation = computations.get(name)
        if computation is None:
            return 0.0
        count = _own_bytes(computation, computations) + sum(total(callee, False) for callee in computation.subroutines)
        for body, condition, trips in computation.loops:
            if trips is None:
                trips = _loop_trips(computations, body, condition)
            if not loops:
                trips = 1
            count += (trips if trips is not None else unknown_trips if top else 1) * total(body, False)
        for branches in computation.branches:
            count += max(total(branch, False) for branch in branches)
        return count

    return total(entry, True)


def matmul_flops(hlo_text: str, unknown_trips: int = 1) -> float:
    """FLOPs of every matmul of ``hlo_text`` (``jax.stages.Compiled.as_text()``) over one run of the program:
    loop bodies times their trip counts, a top-level loop of unknown trips ``unknown_trips`` times."""
    return float(_totals(hlo_text, unknown_trips)[0])


def collective_bytes(hlo_text: str, unknown_trips: int = 1) -> dict[str, float]:
    """Bytes one chip moves over the interconnect in one run of ``hlo_text``, per collective kind (module
    docstring; loop trips counted as ``matmul_flops`` counts them) and ``total``."""
    moved = _totals(hlo_text, unknown_trips)[1:]
    return {**{kind: float(b) for kind, b in zip(COLLECTIVES, moved)}, "total": float(moved.sum())}


def _convolution_flops(line: str, lhs: list[int], out: list[int]) -> float:
    """FLOPs of a ``convolution``: per group, each output element sums input features times the window
    taps that land on input elements (not on padding or base-dilation holes), counted per window dimension."""
    labels = _DIM_LABELS.search(line)
    lhs_labels, out_labels = labels.group(1), labels.group(2)
    groups = _FEATURE_GROUPS.search(line)
    features = lhs[lhs_labels.index("f")] / (int(groups.group(1)) if groups else 1)
    spatial = sorted(c for c in out_labels if c.isdigit())
    window = _WINDOW.search(line)
    fields = dict(part.split("=", 1) for part in window.group(1).split()) if window else {}

    def per_dim(key, default):
        return [int(v) for v in fields[key].split("x")] if key in fields else [default] * len(spatial)

    sizes, strides = per_dim("size", 1), per_dim("stride", 1)
    lhs_dilations, rhs_dilations = per_dim("lhs_dilate", 1), per_dim("rhs_dilate", 1)
    pads = [int(p.split("_")[0]) for p in fields["pad"].split("x")] if "pad" in fields else [0] * len(spatial)
    pairs = 1.0
    for i, digit in enumerate(spatial):
        pairs *= _window_taps(
            lhs[lhs_labels.index(digit)],
            out[out_labels.index(digit)],
            sizes[i],
            strides[i],
            pads[i],
            lhs_dilations[i],
            rhs_dilations[i],
        )
    others = math.prod(n for label, n in zip(out_labels, out) if not label.isdigit())
    return 2.0 * others * pairs * features


@functools.lru_cache(maxsize=4096)
def _window_taps(
    length: int, outputs: int, size: int, stride: int, pad: int, lhs_dilation: int, rhs_dilation: int
) -> int:
    """(output position, window tap) pairs of one window dimension that read an input element: the input
    of ``length`` elements dilated by ``lhs_dilation`` (holes between them) and padded by ``pad`` below."""
    positions = np.arange(outputs)[:, None] * stride + np.arange(size)[None, :] * rhs_dilation - pad
    return int(((positions >= 0) & (positions <= (length - 1) * lhs_dilation) & (positions % lhs_dilation == 0)).sum())
