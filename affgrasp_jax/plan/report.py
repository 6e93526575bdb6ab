"""Per-chip memory, roofline time and the implied GRPO iteration figures of compiled programs.

Memory is XLA's buffer assignment of each program for one device (``memory_analysis``):
arguments, outputs, temporaries, and the bytes of donated arguments the outputs reuse (aliased,
counted once). A program's peak is ``arguments + outputs - aliased + temporaries`` (XLA's own
``peak_memory_in_bytes`` where the compiler reports one). Arrays of the iteration that live on
through a program without being its arguments are added to it: the optimizer state during the
rollout (and, with a rollout mesh, the training layout's weights beside the rollout's merged
copy), the decode cache buffer (kept by the engine between iterations) during the update. It
fits when that total leaves ``margin`` of the chip's HBM free.

Time is a roofline per program and device: ``max(FLOPs / peak FLOP/s, bytes accessed / HBM
bandwidth)``. XLA's cost analysis counts every loop body once: the decode loop (once per new
token), the update's scan over micro-batches, the TPU compiler's windowed einsums, and the scans
over the stacked layers, whose bodies are most of every program. Bytes are therefore counted from
the HLO (``hlo.bytes_accessed``: per instruction as XLA's cost analysis counts them, equal to it
on the CPU compiler, with every loop's trips, the decode loop's ``repeats``); XLA's own figure,
every body once, is kept beside it (``xla_bytes_accessed``). FLOPs are XLA's times the repeats,
and at least the programs' own matmul FLOPs (``hlo.matmul_flops``, which counts every loop's
trips too).

Collectives: the bytes each chip moves over the interconnect (``hlo.collective_bytes``, every loop
trip counted) at the chip's ICI bandwidth give ``collective_s``. The iteration is reported two
ways: collectives overlapped with the roofline (``iteration_s``, each program's ``max``) and
serial (``iteration_serial_s``, the sum); ``iteration_roofline_s`` leaves them out. Host work
(prompt encoding, rewards) and early stops of the decode loop are not modelled. MFU divides the
trainer's matmul FLOP count (``train.flops.grpo_iteration_flops``, what ``affgrasp train grpo``
reports) by that time and the slice's peak; the programs' matmul FLOPs, summed over the devices,
check that count.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from affgrasp_jax.plan.chips import Topology
from affgrasp_jax.plan.hlo import bytes_accessed, collective_bytes, matmul_flops
from affgrasp_jax.plan.programs import Compiled, Policy
from affgrasp_jax.train.flops import grpo_iteration_flops
from affgrasp_jax.train.grpo import GrpoTrainConfig
from affgrasp_jax.train.grpo_step import vision_trains

GB = 1e9


def per_device_bytes(tree: Any) -> int:
    """Bytes one device holds of ``tree``'s abstract arrays (each shard of its sharding)."""
    import jax
    import numpy as np

    leaves = [x for x in jax.tree.leaves(tree) if hasattr(x, "shape")]
    return int(sum(np.prod(x.sharding.shard_shape(x.shape)) * np.dtype(x.dtype).itemsize for x in leaves))


def _cost(executable: Any) -> dict[str, float]:
    cost = executable.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"flops": float(cost.get("flops", 0.0)), "bytes_accessed": float(cost.get("bytes accessed", 0.0))}


def required_bytes(refused: str) -> int | None:
    """The temporaries the TPU compiler's out-of-memory message says a program needs (``... required for
    HLO temporaries (167.38G) exceeds available HBM (15.75G)``, or, where it ran out while placing them,
    ``Program hbm requirement 13.66G: ... HLO temp 13.61G``), ``None`` without one."""
    found = re.search(r"required[^(]*\(([\d.]+)([KMGT]?)\)", refused) or re.search(
        r"\bHLO temp ([\d.]+)([KMGT]?)\b", refused
    )
    if not found:
        return None
    return int(float(found.group(1)) * 1024 ** "_KMGT".index(found.group(2) or "_"))


def refused_figures(program: Compiled, resident_bytes: int) -> dict[str, Any]:
    """The figures of a program the compiler refused: it does not fit; the memory it said it needs."""
    needed = required_bytes(program.refused)
    return {
        "program": program.name,
        "compile_s": round(program.compile_s, 1),
        "compile_cpu_s": round(program.compile_cpu_s, 1),
        "repeats": program.repeats,
        "refused": program.refused,
        **{f"{name}_bytes": None for name in ("argument", "output", "alias", "generated_code", "peak")},
        "temp_bytes": needed,
        "resident_bytes": resident_bytes,
        "total_bytes": None,
        "fits": False,
        "flops": None,
        "matmul_flops": None,
        "bytes_accessed": None,
        "xla_bytes_accessed": None,
        "compute_s": None,
        "memory_s": None,
        "time_s": None,
        "bound": None,
        "collective_bytes": None,
        "collective_s": None,
        "overlapped_s": None,
        "serial_s": None,
    }


def program_figures(program: Compiled, resident_bytes: int, topology: Topology, margin: float) -> dict[str, Any]:
    """One program's per-device memory, fit, cost and roofline time (see the module docstring)."""
    if program.executable is None:
        return refused_figures(program, resident_bytes)
    memory = program.executable.memory_analysis()
    figures = {
        name: int(getattr(memory, f"{name}_size_in_bytes"))
        for name in ("argument", "output", "alias", "temp", "generated_code")
    }
    peak = int(getattr(memory, "peak_memory_in_bytes", 0) or 0)
    if not peak:
        peak = figures["argument"] + figures["output"] - figures["alias"] + figures["temp"]
    total = peak + resident_bytes
    chip = topology.chip
    cost = _cost(program.executable)
    flops, accessed = cost["flops"] * program.repeats, bytes_accessed(program.hlo, program.repeats)
    matmuls = matmul_flops(program.hlo, program.repeats)
    compute_s = max(flops, matmuls) / chip.peak_flops if chip.peak_flops else None
    memory_s = accessed / chip.hbm_bandwidth if chip.hbm_bandwidth else None
    times = [t for t in (compute_s, memory_s) if t is not None]
    moved = collective_bytes(program.hlo, program.repeats)
    collective_s = moved["total"] / chip.ici_bandwidth if chip.ici_bandwidth else None
    time_s = max(times) if times else None
    both = None if time_s is None or collective_s is None else (time_s, collective_s)
    return {
        "program": program.name,
        "compile_s": round(program.compile_s, 1),
        "compile_cpu_s": round(program.compile_cpu_s, 1),
        "repeats": program.repeats,
        "refused": "",
        **{f"{name}_bytes": value for name, value in figures.items()},
        "peak_bytes": peak,
        "resident_bytes": resident_bytes,
        "total_bytes": total,
        "fits": (total <= (1 - margin) * chip.hbm_bytes) if chip.hbm_bytes else None,
        "flops": flops,
        "matmul_flops": matmuls,
        "bytes_accessed": accessed,
        "xla_bytes_accessed": cost["bytes_accessed"],
        "compute_s": compute_s,
        "memory_s": memory_s,
        "time_s": time_s,
        "bound": None if len(times) < 2 else ("compute" if compute_s >= memory_s else "memory"),
        "collective_bytes": moved,
        "collective_s": collective_s,
        "overlapped_s": None if both is None else max(both),
        "serial_s": None if both is None else sum(both),
    }


def iteration_flops(cfg: GrpoTrainConfig, policy: Policy, prompt_tokens: int, image_patches: int) -> dict[str, float]:
    """The trainer's matmul FLOP count of one full-length iteration (``grpo_iteration_flops``)."""
    return grpo_iteration_flops(
        policy.model_config,
        prompts=cfg.prompts_per_step,
        group=cfg.sampler.group_size,
        prompt_tokens=prompt_tokens,
        image_patches=image_patches,
        completion_tokens=float(cfg.sampler.max_new_tokens),
        lora_rank=cfg.lora.rank,
        lora_target=cfg.lora.target,
        reference=cfg.update.beta > 0,
        vision_trains=vision_trains(policy.trainable),
    )


def iteration_report(
    cfg: GrpoTrainConfig,
    policy: Policy,
    programs: list[Compiled],
    topology: Topology,
    compiler: str,
    margin: float,
    prompt_tokens: int,
    image_patches: int,
) -> dict[str, Any]:
    """The plan of one config: every program's figures and the iteration they imply."""
    opt_bytes = per_device_bytes(policy.opt_state)
    decode = next((p for p in programs if p.name == "decode"), None)
    cache_bytes = 0
    if decode is not None and decode.executable is not None:  # the decode buffer: the donated argument it returns
        cache_bytes = int(decode.executable.memory_analysis().alias_size_in_bytes)
    # the rollout's programs leave out the optimizer state and the KL reference's copy, which stay allocated
    reference_bytes = per_device_bytes(policy.reference) if policy.reference is not None else 0
    # with a rollout mesh the training layout's weights stay allocated beside the rollout's merged copy
    training_weights = per_device_bytes((policy.trainable, policy.frozen)) if policy.rollout_mesh else 0
    rolling = opt_bytes + reference_bytes + training_weights
    resident = {"reshard": opt_bytes + reference_bytes + cache_bytes, "prefill": rolling, "decode": rolling}
    rows = [program_figures(p, resident.get(p.name, cache_bytes), topology, margin) for p in programs]
    chips = topology.chips
    counted = iteration_flops(cfg, policy, prompt_tokens, image_patches)
    report: dict[str, Any] = {
        "topology": topology.name,
        "accelerator_type": topology.accelerator_type,
        "chip": dataclasses.asdict(topology.chip),
        "chips": chips,
        "compiler": compiler,
        "margin": margin,
        "state_bytes": {
            "trainable": per_device_bytes(policy.trainable),
            "frozen": per_device_bytes(policy.frozen),
            "opt_state": opt_bytes,
            "reference": reference_bytes,
            "decode_cache": cache_bytes,
        },
        "programs": rows,
        "fits": None if any(r["fits"] is None for r in rows) else all(r["fits"] for r in rows),
        "trainer_flops": counted,
        "xla_flops": _total(rows, "flops", chips),
        "matmul_flops": _total(rows, "matmul_flops", chips),
    }
    report["matmul_to_trainer_flops"] = (
        report["matmul_flops"] / counted["total"] if counted["total"] and report["matmul_flops"] is not None else None
    )
    decode_row = next((r for r in rows if r["program"] == "decode"), None)
    if decode_row is not None and decode_row["bytes_accessed"] is not None:
        report["decode_bytes_per_token"] = decode_row["bytes_accessed"] / decode_row["repeats"]
    if all(r["time_s"] is not None for r in rows) and {r["program"] for r in rows} >= {"prefill", "decode", "update"}:
        tokens = cfg.prompts_per_step * cfg.sampler.group_size * cfg.sampler.max_new_tokens
        report["iteration_roofline_s"] = sum(r["time_s"] for r in rows)
        if all(r["overlapped_s"] is not None for r in rows):
            for suffix, key in (("", "overlapped_s"), ("_serial", "serial_s")):
                seconds = sum(r[key] for r in rows)
                report[f"iteration{suffix}_s"] = seconds
                report[f"tokens_per_s_per_chip{suffix}"] = tokens / seconds / chips
                report[f"mfu{suffix}"] = counted["total"] / seconds / (chips * topology.chip.peak_flops)
    return report


def _total(rows: list[dict[str, Any]], key: str, chips: int) -> float | None:
    """``key`` summed over the programs and the chips; ``None`` when a refused program has none."""
    values = [r[key] for r in rows]
    return None if any(v is None for v in values) else sum(values) * chips
