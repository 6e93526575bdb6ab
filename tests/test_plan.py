"""``affgrasp plan``: topologies, the planned programs against the trainer's real step and FLOP count,
the TPU compiler."""

from __future__ import annotations

import dataclasses
import gzip
import json
import re

import jax
import numpy as np
import pytest
from flax import nnx

from affgrasp_jax import config as C
from affgrasp_jax.plan import PlanConfig, run_plan
from affgrasp_jax.plan.chips import parse_topology
from affgrasp_jax.plan.devices import libtpu_available
from affgrasp_jax.plan.hlo import matmul_flops
from affgrasp_jax.plan.programs import compile_iteration, image_grid, plan_mesh, prompt_length, update_batch
from affgrasp_jax.plan.report import iteration_flops, iteration_report

# a tiny run whose prompts fill their bucket exactly (no padding: the trainer's count sees real tokens only)
TINY = [
    "grpo.model_preset=tiny",
    "grpo.prompts_per_step=2",
    "grpo.sampler.group_size=2",
    "grpo.sampler.max_new_tokens=8",
    "grpo.segment.input_size=56",
    "grpo.sampler.prompt_buckets=[32]",
    "text_tokens=26",
    "grpo.mesh.fsdp=1",
]


def without_locations(hlo: str) -> str:
    """HLO text without its source locations (the two programs are traced from different call sites)."""
    return re.sub(r", metadata=\{[^}]*\}", "", hlo.split("\nFileNames")[0])


def tiny_plan(*overrides: str) -> PlanConfig:
    return C.layer(PlanConfig(), None, [*TINY, *overrides])


@pytest.fixture(scope="module")
def compiled_tiny():
    """The tiny plan's policy and programs on this process's one CPU device."""
    cfg = tiny_plan()
    policy, programs = compile_iteration(cfg.grpo, jax.devices()[:1], cfg.text_tokens)
    return cfg, policy, {p.name: p for p in programs}


def test_topologies_by_slice_name_and_accelerator_type():
    assert (parse_topology("v5e-16").name, parse_topology("v5e-16").chips) == ("v5e:4x4", 16)
    v5p = parse_topology("v5p-8")  # v5p counts TensorCores: 2 per chip
    assert (v5p.name, v5p.chips, v5p.accelerator_type) == ("v5p:2x2x1", 4, "v5p-8")
    assert parse_topology("v5e:2x4").accelerator_type == "v5litepod-8"
    assert parse_topology("cpu:8").chips == 8 and not parse_topology("cpu:8").is_tpu
    for bad in ("v5e-12", "v7:2x2", "v5p:2x2", "cpu-8"):
        with pytest.raises(C.ConfigError):
            parse_topology(bad)


def test_planned_update_is_the_program_the_step_runs_and_its_bytes_are_the_real_arrays(compiled_tiny):
    """The plan's update step, built from abstract inputs, is the trainer's compiled step for real arrays
    (same HLO, same buffer assignment). Its argument bytes are exactly the real inputs', its output
    bytes the real outputs' plus the output tuple's pointer table, its aliased bytes at most the
    donated state's. Temporaries are XLA's buffer assignment: the CPU client reports no allocator
    statistics to measure them against."""
    from affgrasp_jax.models.lora import split_trainable
    from affgrasp_jax.parallel.logical import place
    from affgrasp_jax.train.grpo_step import make_update_step
    from affgrasp_jax.train.optim import make_optimizer
    from affgrasp_jax.train.policy import build_model, place_update_batch

    cfg, policy, programs = compiled_tiny
    planned = programs["update"].executable
    mesh = plan_mesh(cfg.grpo, jax.devices()[:1])
    graphdef, trainable, frozen = split_trainable(build_model(cfg.grpo)[0], cfg.grpo.train_extra)
    tx, _ = make_optimizer(cfg.grpo.optim, cfg.grpo.steps)
    trainable, frozen = place(trainable, mesh), place(frozen, mesh)
    opt_state = place(tx.init(trainable), mesh)
    batch = place_update_batch(update_batch(cfg.grpo, policy.model_config, cfg.text_tokens), mesh)
    step = make_update_step(graphdef, tx, cfg.grpo.update)
    real = step.lower(trainable, opt_state, frozen, batch).compile()
    assert without_locations(real.as_text()) == without_locations(planned.as_text())
    memory, planned_memory = real.memory_analysis(), planned.memory_analysis()
    for name in ("argument", "output", "alias", "temp"):
        assert getattr(memory, f"{name}_size_in_bytes") == getattr(planned_memory, f"{name}_size_in_bytes"), name

    def nbytes(tree):
        return sum(x.nbytes for x in jax.tree.leaves(tree))

    inputs = (trainable, opt_state, frozen, batch)
    donated = nbytes((trainable, opt_state))
    assert planned_memory.argument_size_in_bytes == nbytes(inputs)
    outputs = real(*inputs)
    # the output is one tuple: XLA:CPU counts its table of 8-byte pointers, one per returned array
    assert 0 <= planned_memory.output_size_in_bytes - nbytes(outputs) <= 8 * (len(jax.tree.leaves(outputs)) + 1)
    assert 0 < planned_memory.alias_size_in_bytes <= donated
    assert all(x.is_deleted() for x in jax.tree.leaves(trainable))  # donated, as the plan counts them
    assert all(np.isfinite(np.asarray(v)) for v in outputs[2].values())


def test_planned_matmul_flops_match_the_trainer_count(compiled_tiny):
    """The programs' own matmul FLOPs (dots of the compiled HLO, loop bodies times their repeats) agree with
    ``train.flops.grpo_iteration_flops`` within 10% for the rollout, the update and in all. They differ
    where the conventions do: the trainer counts a backward pass as 2x its forward (frozen weights need
    no weight gradient) and only the keys a query may attend to (the programs compute masked ones too)."""
    cfg, policy, programs = compiled_tiny
    tokens, bucket = prompt_length(cfg.grpo, cfg.text_tokens)
    assert tokens == bucket == 32
    counted = iteration_flops(cfg.grpo, policy, tokens, int(np.prod(image_grid(cfg.grpo))))
    flops = {name: matmul_flops(p.hlo, p.repeats) for name, p in programs.items()}
    assert flops["prefill"] + flops["decode"] == pytest.approx(counted["rollout"], rel=0.1)
    assert flops["update"] == pytest.approx(counted["update"], rel=0.1)
    report = iteration_report(
        cfg.grpo,
        policy,
        list(programs.values()),
        parse_topology("v5e:1x1"),
        "cpu",
        0.1,
        tokens,
        int(np.prod(image_grid(cfg.grpo))),
    )
    assert report["matmul_to_trainer_flops"] == pytest.approx(1.0, rel=0.1)
    assert report["fits"] and report["mfu"] > 0 and report["iteration_s"] > 0


def test_search_compiles_each_other_setting_and_names_the_fastest_that_fits(compiled_tiny):
    """Sized for one v5e chip (CPU-compiled programs, the chip's HBM and peaks): the base plan's own
    setting is not compiled again, every other micro-batch count and remat setting is."""
    from affgrasp_jax.plan.markdown import search_line, search_table
    from affgrasp_jax.plan.plan import search

    cfg, policy, programs = compiled_tiny
    cfg = dataclasses.replace(cfg, topology="v5e:1x1", search_micro_batches=(1, 2))
    tokens, _ = prompt_length(cfg.grpo, cfg.text_tokens)
    base = iteration_report(
        cfg.grpo,
        policy,
        list(programs.values()),
        parse_topology(cfg.topology),
        "cpu",
        cfg.margin,
        tokens,
        int(np.prod(image_grid(cfg.grpo))),
    )
    base.update(micro_batches=cfg.grpo.update.micro_batches, remat=cfg.grpo.remat)
    found = search(cfg, jax.devices()[:1], base)
    trials = {(t["micro_batches"], t["remat"]): t for t in found["trials"]}
    assert set(trials) == {(1, False), (2, False), (1, True), (2, True)} and (1, False) == (
        cfg.grpo.update.micro_batches,
        cfg.grpo.remat,
    )
    assert trials[1, False]["update"] is next(r for r in base["programs"] if r["program"] == "update")
    assert all(
        t["update"]["program"] == "update" and t["update"]["compile_s"] > 0 and t["fits"] for t in trials.values()
    )
    assert trials[2, False]["update"]["repeats"] == 2 != trials[1, True]["update"]["repeats"]
    fastest = min(found["trials"], key=lambda t: t["iteration_s"])
    assert found["best"] == {k: fastest[k] for k in ("micro_batches", "remat", "iteration_s")}
    assert len(search_table({"search": found})) == 2 + 4
    assert search_line(found).startswith("search: fastest that fits: update.micro_batches=")
    unknown = [dict(t, fits=None) for t in found["trials"]]
    assert search_line({"trials": unknown, "best": None}).startswith("search: fake CPU devices have no HBM")
    assert search_line({"trials": [dict(t, fits=False) for t in unknown], "best": None}) == "search: no setting fits"


def test_decode_repeats_once_per_new_token(compiled_tiny):
    cfg, _, programs = compiled_tiny
    assert programs["decode"].repeats == cfg.grpo.sampler.max_new_tokens - 1
    assert programs["update"].repeats == cfg.grpo.update.micro_batches


def test_abstract_policy_allocates_nothing():
    from affgrasp_jax.plan.programs import abstract_policy

    cfg = C.layer(PlanConfig(), None, ["grpo.model_preset=qwen2p5_vl_7b", "grpo.mesh.data=1", "grpo.mesh.fsdp=1"])
    policy = abstract_policy(cfg.grpo, plan_mesh(cfg.grpo, jax.devices()[:1]))
    leaves = jax.tree.leaves((policy.trainable, policy.frozen, policy.opt_state))
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
    parameters = sum(int(np.prod(x.shape)) for x in jax.tree.leaves((policy.trainable, policy.frozen)))
    assert 8.29e9 < parameters < 8.34e9  # Qwen2.5-VL-7B with the vision tower (8.29 B), plus rank-16 adapters
    assert isinstance(policy.graphdef, nnx.GraphDef)


def test_plan_command_on_fake_cpu_devices(tmp_path, capsys):
    from affgrasp_jax.cli import main

    out = tmp_path / "plan"
    assert (
        main(
            [
                "plan",
                "--out",
                str(out),
                "--model",
                "tiny",
                "--topology",
                "cpu:2",
                "--mesh",
                "fsdp=2",
                "grpo.rollout_mesh.data=1",
                "grpo.rollout_mesh.tensor=2",
                *[o for o in TINY if not o.startswith(("grpo.model_preset", "grpo.mesh"))],
            ]
        )
        == 0
    )
    report = json.loads((out / "plan.json").read_text())
    assert report["compiler"] == "cpu" and report["mesh"] == {"data": 1, "fsdp": 2, "tensor": 1}
    assert report["rollout_mesh"] == {"data": 1, "fsdp": 1, "tensor": 2}
    # the reshard into the rollout layout is a program of its own, and every program counts its collectives
    assert [p["program"] for p in report["programs"]] == ["reshard", "prefill", "decode", "update"]
    moved = {p["program"]: p["collective_bytes"]["total"] for p in report["programs"]}
    assert moved["reshard"] > 0 and moved["update"] > 0 and report["decode_bytes_per_token"] > 0
    assert report["fits"] is None  # fake CPU devices have no HBM to fit
    assert "fake CPU devices" in (out / "plan.md").read_text()
    assert C.load_file(out / "config.yaml")["topology"] == "cpu:2"
    assert "plan.json and plan.md" in capsys.readouterr().out
    # the programs' HLO is kept: their figures can be counted again without compiling
    for row in report["programs"]:
        with gzip.open(out / "hlo" / f"{row['program']}.hlo.gz", "rt") as f:
            assert matmul_flops(f.read(), row["repeats"]) == row["matmul_flops"] > 0


@pytest.mark.skipif(
    not libtpu_available(),
    reason="libtpu is not installed (pip install 'affgrasp-jax[plan]'): no TPU compiler to compile for a TPU topology",
)
def test_tiny_plan_compiles_for_a_tpu_topology(tmp_path):
    """The FLOP check runs on one chip of the slice: split over several, the tiny model's work that no
    mesh axis splits (its images through the vision tower, whose patches are not rows) runs on every
    chip, and the programs' matmuls exceed the model's."""
    cfg = tiny_plan(
        "topology=v5e:2x2",
        "compiler=tpu",
        "grpo.mesh.fsdp=1",
        "grpo.mesh.data=1",
        "search=true",
        "search_micro_batches=[1,2]",
    )
    report = run_plan(cfg, tmp_path)
    assert report["compiler"] == "tpu" and report["chips"] == 4 and report["fits"]
    assert all(p["argument_bytes"] > 0 and p["flops"] > 0 for p in report["programs"])
    assert len(report["search"]["trials"]) == 4 and report["search"]["best"]["micro_batches"] in (1, 2)
    assert "TPU compiler" in (tmp_path / "plan.md").read_text()
    one_chip = sum(p["matmul_flops"] for p in report["programs"])
    assert one_chip == pytest.approx(report["trainer_flops"]["total"], rel=0.1)  # the TPU's dots are convolutions


def test_a_program_the_tpu_compiler_refuses_is_reported_as_not_fitting(compiled_tiny):
    """The TPU compiler refuses a program that cannot fit HBM: the plan reports it, with the memory the
    compiler says it needs, instead of failing (the others' figures stay)."""
    from affgrasp_jax.plan.markdown import search_table, summary_lines, to_markdown
    from affgrasp_jax.plan.programs import Compiled
    from affgrasp_jax.plan.report import required_bytes

    message = (
        "RESOURCE_EXHAUSTED: Ran out of memory on HBM, the total memory required for HLO temporaries (167.38G) "
        "exceeds available HBM (15.75G)."
    )
    assert required_bytes(message) == int(167.38 * 2**30) and required_bytes("no figure") is None
    placing = (
        "RESOURCE_EXHAUSTED: E1000: CompileTimeHbmOom: Used 15.76G of 15.75G hbm. Program hbm requirement "
        "13.66G: global 49.78M scoped 2.83M HLO temp 13.61G (99.7% utilization)"
    )
    assert required_bytes(placing) == int(13.61 * 2**30)
    cfg, policy, programs = compiled_tiny
    refused = Compiled("update", None, cfg.grpo.update.micro_batches, 1.0, 2.0, message)
    tokens, _ = prompt_length(cfg.grpo, cfg.text_tokens)
    report = iteration_report(
        cfg.grpo,
        policy,
        [programs["prefill"], programs["decode"], refused],
        parse_topology("v5e:1x1"),
        "tpu",
        0.1,
        tokens,
        int(np.prod(image_grid(cfg.grpo))),
    )
    update = report["programs"][2]
    assert update["fits"] is False and update["temp_bytes"] == int(167.38 * 2**30) and update["time_s"] is None
    assert report["fits"] is False and "iteration_s" not in report and report["matmul_to_trainer_flops"] is None
    assert report["programs"][0]["fits"] and report["programs"][0]["flops"] > 0
    lines = summary_lines(report)
    assert (
        lines[0].endswith("NO")
        and lines[1] == "update refused by the compiler: needs 167.38 GiB of temporaries per chip"
    )
    report.update(
        mesh={"data": 1, "fsdp": 1, "tensor": 1},
        prompt_tokens=tokens,
        prompt_bucket=32,
        image_patches=16,
        prompts=2,
        group=2,
        max_new_tokens=8,
        micro_batches=1,
        remat=False,
        lora_rank=8,
        train_extra="",
        trainable_parameters=1,
        parameters=2,
    )
    assert "| update | 1.0 (2.0) | - | - | 179.72 |" in to_markdown(report, "refused")
    trial = {"micro_batches": 1, "remat": False, "update": update, "fits": False, "iteration_s": None}
    assert (
        search_table({"search": {"trials": [trial]}})[2]
        == "| 1 | false | temporaries alone 179.72 | NO | - | - | 1.0 |"
    )
    placing_update = dataclasses.replace(refused, refused=placing)
    placed = iteration_report(
        cfg.grpo,
        policy,
        [programs["prefill"], programs["decode"], placing_update],
        parse_topology("v5e:1x1"),
        "tpu",
        0.1,
        tokens,
        int(np.prod(image_grid(cfg.grpo))),
    )
    assert summary_lines(placed)[1] == (
        "update refused by the compiler: needs 13.61 GiB of temporaries per chip "
        "(with its arguments it used 15.76G of the 15.75G of HBM)"
    )


def test_a_compile_process_that_dies_is_one_line_saying_how():
    from affgrasp_jax.errors import InputError
    from affgrasp_jax.plan import PlanError, _failure

    assert issubclass(PlanError, InputError)  # the command prints it as one error line
    assert _failure(-9).startswith(
        "the plan's compile process was killed by SIGKILL (SIGKILL: most often this machine ran out of memory"
    )
    assert _failure(1) == "the plan's compile process failed (exit status 1); its output is above"


def test_matmul_flops_count_the_convolutions_the_tpu_compiler_writes_for_dots():
    """The TPU compiler rewrites dots as convolutions (lines as libtpu prints them): features in per
    group times the window taps that read an input element, a batch dimension encoded as a window
    dilated as wide (one tap per output), a padded window only where it overlaps the input."""
    hlo = "\n".join(
        [
            "fused_computation {",
            "  %param_0 = f32[32,16]{1,0:T(8,128)} parameter(0)",
            "  %param_1 = f32[16,24]{1,0:T(8,128)} parameter(1)",
            "  ROOT %convolution.1 = f32[32,24]{0,1:T(8,128)} convolution(%param_0, %param_1), dim_labels=bf_io->bf",
            "}",
            "fused_computation.2 {",
            "  %param_0 = f32[2,16,8]{2,1,0:T(8,128)} parameter(0)",
            "  %param_1 = f32[2,8,16]{2,1,0:T(8,128)} parameter(1)",
            "  ROOT %convolution-base-dilated.2 = f32[2,16,16]{2,1,0:T(8,128)} convolution(%param_0, %param_1), "
            "window={size=2 lhs_dilate=2}, dim_labels=0bf_0oi->0bf",
            "}",
            "fused_computation.3 {",
            "  %param_0 = f32[4,12]{1,0} parameter(0)",
            "  %param_1 = f32[3,5]{1,0} parameter(1)",
            "  ROOT %convolution.3 = f32[4,5]{1,0} convolution(%param_0, %param_1), dim_labels=bf_io->bf, "
            "feature_group_count=4",
            "}",
            # an outer product as a window over a 1-long input padded to 13: each of the 7 outputs reads 1 tap of 7
            "fused_computation.4 {",
            "  %param_0 = f32[6,1,3]{2,1,0} parameter(0)",
            "  %param_1 = f32[7,3,5]{2,1,0} parameter(1)",
            "  ROOT %convolution.4 = f32[6,7,5]{2,1,0} convolution(%param_0, %param_1), "
            "window={size=7 pad=6_6 rhs_reversal=1}, dim_labels=b0f_0io->b0f",
            "}",
            "ENTRY %main (p: f32[32,16]) -> f32[32,24] {",
            *[
                f"  %fusion.{i} = f32[1]{{0}} fusion(%p), kind=kOutput, calls=%fused_computation{suffix}"
                for i, suffix in enumerate(["", ".2", ".3", ".4"])
            ],
            "}",
        ]
    )
    assert matmul_flops(hlo) == 2 * 32 * 24 * 16 + 2 * (2 * 16 * 16) * 8 + 2 * 4 * 5 * 3 + 2 * 6 * 7 * 5 * 3


def test_matmul_flops_count_each_loop_trip():
    """A loop body counts once per trip: ``known_trip_count`` (the CPU compiler's), or a condition
    ``i < N`` with the body adding a constant step to ``i`` (the TPU compiler's windowed einsums, here
    8 / 2 = 4 trips); a top-level loop with a data-dependent stop runs ``unknown_trips`` times, the
    computations it does not reach not at all."""

    def loop(name: str, extra: str = "") -> list[str]:
        return [
            f"%{name}.body (p: (u32[], f32[4,8])) -> (u32[], f32[4,8]) {{",
            "  %p = (u32[], f32[4,8]) parameter(0)",
            "  %i = u32[]{:T(128)} get-tuple-element(%p), index=0",
            "  %x = f32[4,8]{1,0} get-tuple-element(%p), index=1",
            "  %w = f32[8,8]{1,0} constant({...})",
            "  %step = u32[]{:T(128)} constant(2)",
            "  %next = u32[]{:T(128)} add(%i, %step)",
            "  %dot.1 = f32[4,8]{1,0} dot(%x, %w), lhs_contracting_dims={1}, rhs_contracting_dims={0}",
            "  ROOT %t = (u32[]{:T(128)}, f32[4,8]{1,0}) tuple(%next, /*index=1*/%dot.1)",
            "}",
            f"%{name}.cond (p: (u32[], f32[4,8])) -> pred[] {{",
            "  %p = (u32[], f32[4,8]) parameter(0)",
            "  %i = u32[]{:T(128)} get-tuple-element(%p), index=0",
            "  %n = u32[]{:T(128)} constant(8)",
            f"  ROOT %lt = pred[]{{:T(512)}} compare(%i, %n), direction={extra or 'LT'}",
            "}",
        ]

    body = 2 * 4 * 8 * 8
    unused = [
        "%unused (a: f32[4,8]) -> f32[4,4] {",
        "  %a = f32[4,8]{1,0} parameter(0)",
        "  %dot.9 = f32[4,4]{1,0} dot(%a, %a), lhs_contracting_dims={1}, rhs_contracting_dims={1}",
        "}",
    ]

    def entry(*lines):
        return "\n".join(
            [*loop("counted"), *loop("open", "NE"), *unused, "ENTRY %main (x: f32[4,8]) -> f32[4,8] {", *lines, "}"]
        )

    counted = "  %w1 = (u32[], f32[4,8]) while(%init), condition=%counted.cond, body=%counted.body"
    known = (
        "  %w2 = (u32[], f32[4,8]) while(%init), condition=%open.cond, body=%open.body, "
        'backend_config={"known_trip_count":{"n":"5"}}'
    )
    data_dependent = "  %w3 = (u32[], f32[4,8]) while(%init), condition=%open.cond, body=%open.body"
    assert matmul_flops(entry(counted)) == 4 * body
    assert matmul_flops(entry(known)) == 5 * body
    assert matmul_flops(entry(data_dependent), unknown_trips=7) == 7 * body
    with pytest.raises(ValueError, match="no ENTRY computation"):
        matmul_flops("\n".join(unused))


def test_collective_bytes_read_each_spelling_of_the_groups_and_count_loop_trips():
    """Per chip and collective, the ring algorithm's bytes from the operands' bytes B and the group size
    n (listed, iota, mesh-axes or empty groups), a loop's collectives once per trip."""
    from affgrasp_jax.plan.hlo import collective_bytes

    b = 4 * 8 * 4  # f32[4,8]
    body = [
        "%body (p: (u32[], f32[4,8])) -> (u32[], f32[4,8]) {",
        "  %p = (u32[], f32[4,8]) parameter(0)",
        "  %i = u32[]{:T(128)} get-tuple-element(%p), index=0",
        "  %x = f32[4,8]{1,0} get-tuple-element(%p), index=1",
        "  %step = u32[]{:T(128)} constant(1)",
        "  %next = u32[]{:T(128)} add(%i, %step)",
        "  %cp = f32[4,8]{1,0} collective-permute(%x), channel_id=9, source_target_pairs={{0,1},{1,0}}",
        "  ROOT %t = (u32[]{:T(128)}, f32[4,8]{1,0}) tuple(%next, /*index=1*/%cp)",
        "}",
        "%cond (p: (u32[], f32[4,8])) -> pred[] {",
        "  %p = (u32[], f32[4,8]) parameter(0)",
        "  %i = u32[]{:T(128)} get-tuple-element(%p), index=0",
        "  %n = u32[]{:T(128)} constant(3)",
        "  ROOT %lt = pred[]{:T(512)} compare(%i, %n), direction=LT",
        "}",
    ]
    entry = [
        "HloModule jit_step, num_partitions=8",
        *body,
        "ENTRY %main (x: f32[4,8], y: bf16[16]) -> f32[4,8] {",
        "  %x = f32[4,8]{1,0} parameter(0)",
        "  %y = bf16[16]{0} parameter(1)",
        "  %ag = f32[16,8]{1,0} all-gather(%x), channel_id=1, replica_groups={{0,1,2,3},{4,5,6,7}}, dimensions={0}",
        "  %rs = f32[2,8]{1,0} reduce-scatter(%x), channel_id=2, replica_groups=[4,2]<=[8], dimensions={0}",
        "  %ar = bf16[16]{0} all-reduce(%y), channel_id=3, replica_groups={}, to_apply=%add",
        "  %ars = bf16[16]{0} all-reduce-start(%y), channel_id=4, "
        "replica_groups=mesh['axis_0'=2,'axis_1'=4] {'axis_1'}, to_apply=%add",
        "  %ard = bf16[16]{0} all-reduce-done(%ars)",
        "  %a2a = f32[4,8]{1,0} all-to-all(%x), channel_id=5, replica_groups=[2,4]<=[8], dimensions={1}",
        "  ROOT %w = (u32[], f32[4,8]) while(%init), condition=%cond, body=%body",
        "}",
    ]
    moved = collective_bytes("\n".join(entry))
    assert moved["all-gather"] == 3 * b  # n = 4: three shards arrive
    assert moved["reduce-scatter"] == pytest.approx(b / 2)  # n = 2
    # empty groups: all 8 devices; the async start counts, its done does not; mesh axis_1: n = 4
    assert moved["all-reduce"] == pytest.approx(2 * 7 / 8 * 32 + 2 * 3 / 4 * 32)
    assert moved["all-to-all"] == pytest.approx(3 / 4 * b)
    assert moved["collective-permute"] == 3 * b  # once per loop trip
    assert moved["total"] == pytest.approx(sum(v for k, v in moved.items() if k != "total"))


def test_collective_bytes_of_a_compiled_gather_are_the_missing_shards(on_fake_devices):
    """On 8 fake CPU devices: a weight split 4 ways over fsdp and gathered moves 3/4 of its bytes to each chip."""
    script = """
import jax, jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec as P
from affgrasp_jax.parallel.mesh import make_mesh
from affgrasp_jax.plan.hlo import collective_bytes
mesh = make_mesh(data=2, fsdp=4)
w = jax.ShapeDtypeStruct((256, 512), jnp.float32, sharding=NamedSharding(mesh, P("fsdp", None)))
x = jax.ShapeDtypeStruct((16, 256), jnp.float32, sharding=NamedSharding(mesh, P("data", None)))
gather = lambda w, x: x @ jax.lax.with_sharding_constraint(w, NamedSharding(mesh, P()))
hlo = jax.jit(gather, out_shardings=NamedSharding(mesh, P("data", None))).lower(w, x).compile().as_text()
moved = collective_bytes(hlo)
print("MOVED", moved["all-gather"], moved["total"])
assert moved["all-gather"] == moved["total"] == 3 / 4 * 256 * 512 * 4
"""
    on_fake_devices(script, "MOVED")


def test_rollout_layouts_split_the_chips_into_data_and_tensor_dividing_the_kv_heads():
    from affgrasp_jax.plan.plan import rollout_layouts

    layouts = [(m.data, m.fsdp, m.tensor) for m in rollout_layouts(16, kv_heads=4, rows=128)]
    assert layouts == [(16, 1, 1), (8, 1, 2), (4, 1, 4)]
    assert [m.data for m in rollout_layouts(8, kv_heads=2, rows=4)] == [4]  # data 8 does not divide 4 rows


def test_rollout_search_reuses_the_base_rollout_and_compiles_each_mesh(compiled_tiny):
    """Sized for one v5e chip: the training layout's rollout is the base plan's; the one rollout mesh of
    one chip (data 1 x tensor 1) compiles its reshard, prefill and decode."""
    from affgrasp_jax.plan.markdown import rollout_search_line
    from affgrasp_jax.plan.plan import search_rollout

    cfg, policy, programs = compiled_tiny
    cfg = dataclasses.replace(cfg, topology="v5e:1x1")
    tokens, _ = prompt_length(cfg.grpo, cfg.text_tokens)
    base = iteration_report(
        cfg.grpo, policy, list(programs.values()), parse_topology(cfg.topology), "cpu", cfg.margin, tokens, 16
    )
    found = search_rollout(cfg, jax.devices()[:1], base)
    first, second = found["trials"]
    assert first["rollout_mesh"] is None and first["programs"] == base["programs"][:2]
    assert second["rollout_mesh"] == {"data": 1, "fsdp": 1, "tensor": 1}
    assert [r["program"] for r in second["programs"]] == ["reshard", "prefill", "decode"]
    assert all(t["fits"] and t["iteration_s"] > 0 for t in found["trials"])
    assert found["best"]["iteration_s"] == min(t["iteration_s"] for t in found["trials"])
    assert rollout_search_line(found).startswith("search: fastest rollout that fits: ")


def test_bytes_accessed_equal_xla_on_a_loop_free_program_and_count_every_layer_of_a_scan():
    """Per instruction the count is XLA's cost analysis (CPU compiler, unrolled layers); scanned, XLA reads the
    layer loop's body once while the count reads it once per layer, and comes to the unrolled program's."""
    from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, forward
    from affgrasp_jax.plan.hlo import bytes_accessed

    ids = jax.ShapeDtypeStruct((2, 16), np.int32)
    figures = {}
    for scan in (False, True):
        cfg = dataclasses.replace(C.preset(Qwen2_5_VLConfig, "tiny"), scan_layers=scan)
        cfg = dataclasses.replace(cfg, text=dataclasses.replace(cfg.text, num_hidden_layers=4))
        graphdef, state = nnx.split(
            nnx.eval_shape(lambda cfg=cfg: Qwen2_5_VLForConditionalGeneration(cfg, rngs=nnx.Rngs(0)))
        )

        def logits(state, ids, graphdef=graphdef):
            positions = jax.numpy.broadcast_to(jax.numpy.arange(16), (3, 2, 16))
            return forward(graphdef, state, input_ids=ids, attention_mask=ids * 0 + 1, position_ids=positions).logits

        compiled = jax.jit(logits).lower(state, ids).compile()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        text = compiled.as_text()
        figures[scan] = (cost["bytes accessed"], bytes_accessed(text), bytes_accessed(text, loops=False))
    xla, counted, once = figures[False]
    assert counted == once == pytest.approx(xla, rel=1e-3)
    xla_scanned, counted_scanned, once_scanned = figures[True]
    assert once_scanned == pytest.approx(xla_scanned, rel=1e-3)
    assert xla_scanned < 0.7 * xla  # the compiler's own count misses three of the four layers
    assert counted_scanned == pytest.approx(counted, rel=0.05)


def test_bytes_accessed_read_slices_and_in_place_updates_as_their_parts():
    """A fusion that slices one layer out of a stacked operand (here in a nested fusion) reads the layer; a buffer
    updated in place counts the update; an asynchronous copy counts its operand read and its result written; a
    loop body its trips."""
    from affgrasp_jax.plan.hlo import bytes_accessed

    text = "\n".join(
        [
            "%inner_slice (p0: f32[8,64,64], p1: s32[]) -> f32[1,64,64] {",
            "  %param_0 = f32[8,64,64]{2,1,0} parameter(0)",
            "  %param_1 = s32[]{:T(128)} parameter(1)",
            "  %zero = s32[] constant(0)",
            "  ROOT %ds = f32[1,64,64]{2,1,0} dynamic-slice(%param_0, %param_1, %zero, %zero), sizes={1,64,64}",
            "}",
            "%fused_slice (p0: f32[8,64,64], p1: s32[]) -> f32[64,64] {",
            "  %param_0 = f32[8,64,64]{2,1,0} parameter(0)",
            "  %param_1 = s32[]{:T(128)} parameter(1)",
            "  %ds = f32[1,64,64]{2,1,0} fusion(%param_0, %param_1), kind=kLoop, calls=%inner_slice",
            "  ROOT %r = f32[64,64]{1,0} bitcast(%ds)",
            "}",
            "%fused_update (p0: f32[8,64,64], p1: f32[1,64,64], p2: s32[]) -> f32[8,64,64] {",
            "  %param_0 = f32[8,64,64]{2,1,0} parameter(0)",
            "  %param_1 = f32[1,64,64]{2,1,0} parameter(1)",
            "  %param_2 = s32[] parameter(2)",
            "  %zero = s32[] constant(0)",
            "  ROOT %dus = f32[8,64,64]{2,1,0} dynamic-update-slice(%param_0, %param_1, %param_2, %zero, %zero)",
            "}",
            "%body (p: (s32[], f32[8,64,64])) -> (s32[], f32[8,64,64]) {",
            "  %p = (s32[], f32[8,64,64]) parameter(0)",
            "  %i = s32[] get-tuple-element(%p), index=0",
            "  %w = f32[8,64,64]{2,1,0} get-tuple-element(%p), index=1",
            "  %layer = f32[64,64]{1,0} fusion(%w, %i), kind=kLoop, calls=%fused_slice",
            "  %one = s32[] constant(1)",
            "  %next = s32[] add(%i, %one)",
            "  ROOT %t = (s32[], f32[8,64,64]) tuple(%next, %w)",
            "}",
            "%cond (p: (s32[], f32[8,64,64])) -> pred[] {",
            "  %p = (s32[], f32[8,64,64]) parameter(0)",
            "  %i = s32[] get-tuple-element(%p), index=0",
            "  %n = s32[] constant(8)",
            "  ROOT %lt = pred[] compare(%i, %n), direction=LT",
            "}",
            "ENTRY %main (w: f32[8,64,64], u: f32[1,64,64]) -> f32[8,64,64] {",
            "  %w = f32[8,64,64]{2,1,0} parameter(0)",
            "  %u = f32[1,64,64]{2,1,0} parameter(1)",
            "  %zero = s32[] constant(0)",
            "  %init = (s32[], f32[8,64,64]) tuple(%zero, %w)",
            "  %loop = (s32[], f32[8,64,64]) while(%init), condition=%cond, body=%body",
            "  %cs = (f32[1,64,64], f32[1,64,64], u32[]) copy-start(%u)",
            "  %cd = f32[1,64,64]{2,1,0} copy-done(%cs)",
            "  ROOT %out = f32[8,64,64]{2,1,0} fusion(%w, %cd, %zero), kind=kLoop, calls=%fused_update",
            "}",
        ]
    )
    layer, step = 64 * 64 * 4, 4 + 12  # a trip also reads its index and adds one to its counter
    # the loop: 8 trips of one layer sliced (read) and written; the copy: read and write; the update: read, write
    assert bytes_accessed(text) == 8 * (2 * layer + step) + 2 * layer + 2 * layer + 4
    assert bytes_accessed(text, loops=False) == (2 * layer + step) + 2 * layer + 2 * layer + 4
