"""The ``affgrasp`` command: composes data, evaluation and grasping into runs.

Every command resolves one config dataclass (``--preset``, then ``--config FILE``, then trailing
``key=value`` overrides), prints it and saves it beside its outputs, so a run can be repeated.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from affgrasp_jax import __version__
from affgrasp_jax import config as C
from affgrasp_jax.errors import CheckpointError, InputError

log = logging.getLogger("affgrasp_jax")


# --------------------------------------------------------------------------------------------
# Shared plumbing


def _add_config_args(parser: argparse.ArgumentParser, cls: type, default_preset: str = "default") -> None:
    names = ["default", *[n for n in C.preset_names(cls) if n != "default"]]
    parser.add_argument("--preset", default=default_preset, choices=names, help="named preset (default: %(default)s)")
    parser.add_argument("--config", type=Path, help="JSON or YAML file applied over the preset")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="field overrides, dotted for nested fields")


def _resolve(args: argparse.Namespace, cls: type, flag_overrides: dict[str, Any]) -> Any:
    """The run's config; explicit flags (``--root`` ...) come last, so they win."""
    extra = [f"{key}={json.dumps(value)}" for key, value in flag_overrides.items() if value is not None]
    return C.resolve(cls, args.preset, args.config, [*args.overrides, *extra])


def _start(cfg: Any, out_dir: Path) -> None:
    print("config:\n" + textwrap.indent(C.dumps(cfg), "  "), end="")
    C.save(cfg, Path(out_dir) / "config.yaml")


def _write_json(path: Path, data: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def _open(cfg: C.DataConfig):
    from affgrasp_jax.data.ragnet import open_subset

    subset = open_subset(cfg.root, cfg.subset, strict=cfg.strict)
    print(f"subset {cfg.subset}: {len(subset)} entries under {cfg.root}")
    return subset


def _report_skips(subset: Any) -> dict[str, int]:
    if subset.skips.total:
        print(subset.skips.summary())
    return dict(subset.skips.counts)


# --------------------------------------------------------------------------------------------
# affgrasp data synth


def cmd_data_synth(args: argparse.Namespace) -> int:
    from affgrasp_jax.data.synthetic import generate

    cfg = _resolve(args, C.SynthConfig, {})
    _start(cfg, args.out)
    summary = generate(cfg, args.out)
    _write_json(Path(args.out) / "summary.json", summary)
    print(json.dumps(summary, indent=2))
    print(f"wrote the synthetic dataset to {args.out}")
    return 0


# --------------------------------------------------------------------------------------------
# affgrasp data inspect


def cmd_data_inspect(args: argparse.Namespace) -> int:
    from affgrasp_jax.data.inspect import class_histogram, render_grid

    cfg = _resolve(args, C.InspectConfig, {"data.root": args.root, "data.subset": args.subset})
    out = Path(args.out) if args.out else Path("runs/inspect") / cfg.data.subset
    _start(cfg, out)
    subset = _open(cfg.data)
    histogram = class_histogram(subset.samples)
    shown = []
    for index in range(len(subset)):
        if len(shown) >= cfg.limit:
            break
        loaded = subset.load(index)
        if loaded is not None:
            shown.append(loaded)
    grid = render_grid(shown, out / "samples.png", cols=cfg.cols, cell=cfg.cell)
    report = {"subset": cfg.data.subset, "entries": len(subset), "classes": histogram,
              "skipped": _report_skips(subset), "grid": str(grid)}
    _write_json(out / "inspect.json", report)
    width = max((len(name) for name in histogram), default=5)
    print(f"{'class':<{width}}  count")
    for name, count in histogram.items():
        print(f"{name:<{width}}  {count}")
    print(f"wrote {grid} ({len(shown)} samples)")
    return 0


# --------------------------------------------------------------------------------------------
# affgrasp data prompts


def cmd_data_prompts(args: argparse.Namespace) -> int:
    from affgrasp_jax.data.prompts import box_fill_predictor, prompt_records, self_consistency_filter

    cfg = _resolve(args, C.PromptsConfig, {"data.root": args.root, "data.subset": args.subset,
                                           "predictor": args.predictor})
    out = Path(args.out) if args.out else Path("runs/prompts") / cfg.data.subset
    _start(cfg, out)
    subset = _open(cfg.data)
    samples: Any = subset.iter_loaded()
    report: dict[str, Any] = {}
    if cfg.predictor == "box":
        kept, filter_report = self_consistency_filter(
            samples, box_fill_predictor, threshold=cfg.prompts.iou_threshold,
            per_component=cfg.prompts.per_component, min_area=cfg.prompts.min_area,
        )
        samples = kept
        report["self_consistency"] = filter_report.counts
    path = out / "prompts.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    written = 0
    with path.open("w") as f:
        for record in prompt_records(samples, cfg.prompts):
            f.write(json.dumps(record) + "\n")
            written += 1
    report.update(subset=cfg.data.subset, written=written, skipped=_report_skips(subset))
    _write_json(out / "prompts_report.json", report)
    print(json.dumps(report, indent=2))
    print(f"wrote {written} prompt records to {path}")
    return 0


# --------------------------------------------------------------------------------------------
# affgrasp metrics


def cmd_metrics(args: argparse.Namespace) -> int:
    from affgrasp_jax.eval.metrics import score_folder

    cfg = _resolve(args, C.ScoreConfig, {
        "data.root": args.root, "data.subset": args.subset, "pred_dir": args.pred,
        "metrics.convention": args.convention,
    })
    if not cfg.pred_dir:
        raise C.ConfigError("pred_dir is not set: pass --pred DIR (a folder of <sample_id>.png masks)")
    out = Path(args.out) if args.out else Path(cfg.pred_dir)
    _start(cfg, out)
    subset = _open(cfg.data)
    summary, records, missing = score_folder(Path(cfg.pred_dir), subset.iter_loaded(), cfg.metrics.convention, cfg.data.subset)
    report = {"subset": cfg.data.subset, "convention": cfg.metrics.convention, "summary": summary,
              "missing_predictions": len(missing), "skipped": _report_skips(subset), "records": records}
    path = _write_json(out / f"metrics_{cfg.data.subset}.json", report)
    _print_metrics({cfg.data.subset: summary[cfg.data.subset]})
    if missing:
        print(f"{len(missing)} predictions missing or unreadable (scored as failed), e.g. {missing[0]}")
    print(f"wrote {path}")
    return 0


def _print_metrics(rows: dict[str, dict[str, Any]]) -> None:
    width = max(len(name) for name in rows)
    print(f"{'subset':<{width}}  {'count':>5}  {'gIoU':>7}  {'cIoU':>7}")
    for name, row in rows.items():
        print(f"{name:<{width}}  {row['count']:>5}  {row['gIoU']:>7.4f}  {row['cIoU']:>7.4f}")


# --------------------------------------------------------------------------------------------
# affgrasp quickstart


def cmd_quickstart(args: argparse.Namespace) -> int:
    from affgrasp_jax.data.prompts import box_fill_predictor, prompt_arrays, prompts_from_mask, self_consistency_filter
    from affgrasp_jax.data.ragnet import open_subset
    from affgrasp_jax.data.synthetic import generate
    from affgrasp_jax.eval.metrics import score_folder

    cfg = _resolve(args, C.QuickstartConfig, {})
    out = Path(args.out)
    _start(cfg, out)
    started = time.perf_counter()
    root = out / "data"
    synth = generate(cfg.synth, root)
    print(f"[1/3] synthetic dataset: {synth['total']} samples under {root}")

    train = open_subset(root, "synth_train")
    _, consistency = self_consistency_filter(
        train.iter_loaded(), box_fill_predictor, threshold=cfg.prompts.iou_threshold,
        per_component=cfg.prompts.per_component, min_area=cfg.prompts.min_area,
    )
    print(f"[2/3] box-point prompts on synth_train, self-consistency with the box-fill baseline: {consistency.counts}")

    print("[3/3] box-fill baseline (box prompt filled as the mask) scored on the validation subsets:")
    results: dict[str, Any] = {}
    for name in cfg.subsets:
        subset = open_subset(root, name)
        pred_dir = out / "predictions" / name
        pred_dir.mkdir(parents=True, exist_ok=True)
        for loaded in subset.iter_loaded():
            items = prompts_from_mask(loaded.mask, cfg.prompts.per_component, cfg.prompts.min_area)
            masks = box_fill_predictor(loaded.image, *prompt_arrays(items))
            union = masks.any(axis=0) if len(masks) else np.zeros(loaded.mask.shape, bool)
            cv2.imwrite(str(pred_dir / f"{loaded.sample.sample_id}.png"), union.astype(np.uint8) * 255)
        summary, _, missing = score_folder(pred_dir, subset.iter_loaded(), cfg.metrics.convention, name)
        results[name] = summary[name] | {"missing": len(missing)}
    _print_metrics(results)
    report = {"synthetic": synth, "self_consistency": consistency.counts, "box_baseline": results,
              "seconds": round(time.perf_counter() - started, 2)}
    path = _write_json(out / "report.json", report)
    print(f"done in {report['seconds']} s; wrote {path}")
    return 0


# --------------------------------------------------------------------------------------------
# affgrasp grasp


def cmd_grasp(args: argparse.Namespace) -> int:
    from affgrasp_jax.grasp import GraspConfig, grasp_scene, render_grasp_view, write_png
    from affgrasp_jax.grasp.candidates import load_candidates
    from affgrasp_jax.grasp.files import read_depth, read_matrix

    cfg = _resolve(args, GraspConfig, {"depth_scale": args.depth_scale})
    out = Path(args.out)
    _check_target_flags(args)
    if args.depth is None:
        given = [flag for flag, value in (("--rgb", args.rgb), ("--intrinsics", args.intrinsics),
                                          ("--extrinsics", args.extrinsics), ("--mask", args.mask)) if value]
        if given:
            raise C.ConfigError(f"{', '.join(given)} given without --depth: pass --depth, or none of them for the synthetic scene")
        rgb, depth, K, E, mask = _synthetic_grasp_scene(args.scene_class, args.scene_seed, out)
        cfg = C.from_dict(type(cfg), {"depth_scale": 1.0}, base=cfg)  # the scene's depth is in metres
    else:
        if args.intrinsics is None or (args.mask is None and args.instruction is None):
            raise C.ConfigError("--depth needs --intrinsics K and --mask PNG (the target part's mask) or --instruction TEXT")
        if args.instruction is not None and args.rgb is None:
            raise C.ConfigError("--instruction segments the colour image: pass --rgb with --depth")
        depth = read_depth(args.depth)
        K = read_matrix(args.intrinsics, (3, 3))
        E = read_matrix(args.extrinsics, (4, 4)) if args.extrinsics else np.eye(4)
        mask = None if args.mask is None else _read_grasp_mask(args.mask)
        rgb = _read_grasp_rgb(args.rgb, depth)
    _start(cfg, out)
    if args.instruction is not None:
        mask = _segment_target(args, rgb, out)
    candidates = None
    if args.candidates:
        candidates = load_candidates(args.candidates, camera_to_world=E if args.candidates_frame == "camera" else None)
        print(f"imported {len(candidates)} candidates from {args.candidates} ({args.candidates_frame} frame)")
    result = grasp_scene(depth, K, mask, E, candidates=candidates, cfg=cfg)
    report = result.to_dict()
    _write_json(out / "grasp.json", report)
    view = write_png(out / "grasp.png", render_grasp_view(rgb, K, mask, result.grasps, E))
    print(f"mode {result.mode}: {result.status}" + (f" ({result.message})" if result.message else ""))
    print("grasps left after each stage: " + ", ".join(f"{k} {v}" for k, v in result.counts.items()))
    if report["best"] is not None:
        best = report["best"]
        print(f"best grasp: score {best['score']:.3f}, width {best['width'] * 100:.1f} cm, IoU {best['iou']:.3f}, "
              f"centre {np.round(best['translation'], 3).tolist()} m")
    print(f"wrote {out / 'grasp.json'} and {view}")
    return 0


def _check_target_flags(args: argparse.Namespace) -> None:
    """The target comes from exactly one of --mask and --instruction (with its two checkpoints)."""
    if args.instruction is not None and args.mask is not None:
        raise C.ConfigError("--mask and --instruction are alternatives: pass one of them")
    if args.instruction is not None and (args.model is None or args.sam is None):
        raise C.ConfigError("--instruction needs --model QWEN_DIR (Qwen2.5-VL checkpoint) and --sam SAM2_DIR (SAM 2 checkpoint)")
    if args.instruction is None and (args.model is not None or args.sam is not None):
        raise C.ConfigError("--model and --sam are used only with --instruction TEXT")
    if args.instruction is not None and not args.instruction.strip():
        raise C.ConfigError("--instruction is empty")


def _segmenter(args: argparse.Namespace):
    """The reasoning segmenter of --model and --sam, configured by --segment-preset."""
    from affgrasp_jax.eval.segment import Segmenter, SegmentConfig

    cfg = C.preset(SegmentConfig, args.segment_preset)
    print(f"segmenter: Qwen2.5-VL {args.model}, SAM 2 {args.sam}, preset {args.segment_preset}")
    return Segmenter.from_pretrained(args.model, args.sam, cfg)


def _segment_target(args: argparse.Namespace, rgb: np.ndarray, out: Path) -> np.ndarray:
    """The target mask of --instruction on ``rgb``; writes segment.json and segment_mask.png."""
    from affgrasp_jax.eval.segment import write_result

    result = _segmenter(args).segment([rgb], [args.instruction])[0]
    report, mask_png = write_result(result, out, instruction=args.instruction)
    if result.failed:
        print(f"segmentation failed: {result.failed}; the mask is empty")
    else:
        print(f"segmented {len(result.items)} object(s), {int(result.mask.sum())} pixels")
    print(f"wrote {report} and {mask_png}")
    return result.mask


def _synthetic_grasp_scene(object_class: str, seed: int, out: Path) -> tuple[np.ndarray, ...]:
    """A synthetic tabletop scene whose target part of ``object_class`` is to be grasped."""
    from affgrasp_jax.data.synthetic import CLASSES, render_scene
    from affgrasp_jax.grasp import write_png

    if object_class not in CLASSES:
        raise C.ConfigError(f"unknown scene class {object_class!r}; known: {', '.join(CLASSES)}")
    scene = render_scene(np.random.default_rng(seed), list(CLASSES), 640, 480, target_class=object_class)
    target = scene.target
    print(f"synthetic scene (seed {seed}): target the {target.target_part} of the {target.colour} {target.object_class}, "
          f"{len(scene.objects)} objects")
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "scene_rgb.png", scene.rgb)
    cv2.imwrite(str(out / "scene_mask.png"), scene.target_mask.astype(np.uint8) * 255)
    np.save(out / "scene_depth.npy", scene.depth)
    _write_json(out / "scene_K.json", scene.K.tolist())
    _write_json(out / "scene_E.json", scene.E.tolist())
    return scene.rgb, scene.depth, scene.K, scene.E, scene.target_mask


def _read_grasp_mask(path: str) -> np.ndarray:
    from affgrasp_jax.data.sample import read_mask

    return read_mask(Path(path))


def _read_grasp_rgb(path: str | None, depth: np.ndarray) -> np.ndarray:
    """The RGB image for the view; without one, the depth drawn in grey."""
    from affgrasp_jax.data.sample import read_image

    if path is not None:
        return read_image(Path(path))
    finite = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float64)
    scale = finite.max() or 1.0
    grey = (255 * (1 - finite / scale)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


# --------------------------------------------------------------------------------------------
# affgrasp train sam


def cmd_train_sam(args: argparse.Namespace) -> int:
    from affgrasp_jax.train.sam import SamTrainConfig, train_sam

    cfg = _resolve(args, SamTrainConfig, {})
    out = Path(args.out)
    _start(cfg, out)
    try:
        report = train_sam(cfg, out)
    except CheckpointError as err:
        raise CheckpointError(f"{err}; remove {out / 'checkpoints'} to start afresh") from err
    _write_json(out / "train_report.json", report)
    before, after = report["eval"]["before"], report["eval"]["after"]
    print(f"held-out {cfg.eval_subset} ({before['count']} samples, box + point prompts): "
          f"gIoU {before['gIoU']:.4f} -> {after['gIoU']:.4f}, cIoU {before['cIoU']:.4f} -> {after['cIoU']:.4f}")
    pace = "" if report["mean_step_s"] is None else f", {report['mean_step_s'] * 1000:.1f} ms/step"
    print(f"{report['steps']} steps{pace}; exported {report['model']}; metrics, curves.png and checkpoints in {out}")
    return 0


# --------------------------------------------------------------------------------------------
# The parser


EXAMPLES = {
    "synth": """examples:
  affgrasp data synth --out runs/synth
  affgrasp data synth --preset tiny --out /tmp/synth seed=3 novel_classes=[mug]""",
    "inspect": """examples:
  affgrasp data inspect --root runs/synth --subset synth_val_seen
  affgrasp data inspect --root /data/ragnet --subset handal_mini limit=32 cols=8""",
    "prompts": """examples:
  affgrasp data prompts --root runs/synth --subset synth_train
  affgrasp data prompts --root runs/synth --subset synth_train --predictor box prompts.iou_threshold=0.7""",
    "metrics": """examples:
  affgrasp metrics --pred runs/pred/handal_mini --root /data/ragnet --subset handal_mini
  affgrasp metrics --pred runs/pred --root runs/synth --subset synth_val_seen --convention visionreasoner""",
    "grasp": """examples:
  affgrasp grasp                                   # a synthetic scene: grasp the mug's handle
  affgrasp grasp --scene-class pot mode=affordancenet
  affgrasp grasp --rgb rgb.png --depth depth.png --depth-scale 0.001 --intrinsics K.json \\
                 --extrinsics E.txt --mask handle.png --candidates grasps.npy --candidates-frame camera
  affgrasp grasp --instruction "I want to pour tea" --model ckpt/qwen --sam ckpt/sam2   # synthetic scene
  affgrasp grasp --rgb rgb.png --depth depth.png --depth-scale 0.001 --intrinsics K.json \\
                 --instruction "hand me the knife safely" --model ckpt/qwen --sam ckpt/sam2""",
    "train sam": """examples:
  affgrasp train sam --preset tiny --out /tmp/sam_tiny          # random tiny SAM 2, synthetic data, seconds
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny lora.rank=16 steps=2000
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny data_root=/data/ragnet train_subset=graspnet_train eval_subset=graspnet_seen
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny   # again: resumes from the newest checkpoint
  affgrasp train sam --out runs/sam model=ckpt/sam2.1-hiera-tiny batch_size=8 mesh.data=4 mesh.fsdp=2   # 8 devices""",
    "quickstart": """examples:
  affgrasp quickstart
  affgrasp quickstart --preset tiny --out /tmp/quick metrics.convention=visionreasoner""",
}


def build_parser() -> argparse.ArgumentParser:
    """The ``affgrasp`` argument parser with every command and its examples."""
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="affgrasp", formatter_class=fmt,
        description="AffordanceGrasp-R1 in JAX: reasoning affordance segmentation and grasping.",
        epilog="Run 'affgrasp COMMAND --help' for a command's options and examples.",
    )
    parser.add_argument("--version", action="version", version=f"affgrasp-jax {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every skipped sample")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    data = commands.add_parser("data", help="build, inspect and prepare datasets", formatter_class=fmt)
    data_commands = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    synth = data_commands.add_parser("synth", help="write the synthetic RGB-D affordance dataset in RAGNet's layout",
                                     epilog=EXAMPLES["synth"], formatter_class=fmt)
    synth.add_argument("--out", type=Path, default=Path("runs/synth"), help="dataset root to write (default: %(default)s)")
    _add_config_args(synth, C.SynthConfig)
    synth.set_defaults(run=cmd_data_synth)

    inspect = data_commands.add_parser("inspect", help="counts, class histogram and a PNG grid of samples",
                                       epilog=EXAMPLES["inspect"], formatter_class=fmt)
    _add_data_flags(inspect)
    inspect.add_argument("--out", type=Path, help="output folder (default: runs/inspect/SUBSET)")
    _add_config_args(inspect, C.InspectConfig)
    inspect.set_defaults(run=cmd_data_inspect)

    prompts = data_commands.add_parser("prompts", help="box-point prompts per sample, optionally self-consistency filtered",
                                       epilog=EXAMPLES["prompts"], formatter_class=fmt)
    _add_data_flags(prompts)
    prompts.add_argument("--predictor", choices=["none", "box"], help="mask predictor of the self-consistency filter")
    prompts.add_argument("--out", type=Path, help="output folder (default: runs/prompts/SUBSET)")
    _add_config_args(prompts, C.PromptsConfig)
    prompts.set_defaults(run=cmd_data_prompts)

    metrics = commands.add_parser("metrics", help="gIoU/cIoU of a folder of predicted masks on a subset",
                                  epilog=EXAMPLES["metrics"], formatter_class=fmt)
    metrics.add_argument("--pred", help="folder of predicted masks named <sample_id>.png")
    _add_data_flags(metrics)
    metrics.add_argument("--convention", choices=["ragnet", "visionreasoner"], help="empty-mask convention (default: ragnet)")
    metrics.add_argument("--out", type=Path, help="folder for metrics_SUBSET.json (default: the predictions folder)")
    _add_config_args(metrics, C.ScoreConfig)
    metrics.set_defaults(run=cmd_metrics)

    grasp = commands.add_parser("grasp", help="the best grasp on a masked part of an RGB-D scene (JSON + PNG view)",
                                epilog=EXAMPLES["grasp"], formatter_class=fmt)
    grasp.add_argument("--rgb", help="colour image for the view (optional)")
    grasp.add_argument("--depth", help="depth image (.npy, 16-bit PNG/TIFF); without it a synthetic scene is used")
    grasp.add_argument("--depth-scale", type=float, help="metres per raw depth unit (0.001 for millimetre PNGs)")
    grasp.add_argument("--intrinsics", help="3 x 3 K (.npy, .json list or {fx, fy, cx, cy}, or text)")
    grasp.add_argument("--extrinsics", help="4 x 4 camera-to-world E (default: identity)")
    grasp.add_argument("--mask", help="PNG mask of the target part (foreground > 0)")
    grasp.add_argument("--instruction", help="segment the target from this instruction instead of --mask (needs --model, --sam)")
    grasp.add_argument("--model", help="Qwen2.5-VL checkpoint folder (with tokenizer files) for --instruction")
    grasp.add_argument("--sam", help="SAM 2 checkpoint folder for --instruction")
    from affgrasp_jax.eval.segment import SegmentConfig

    grasp.add_argument("--segment-preset", default="paper", choices=C.preset_names(SegmentConfig),
                       help="segmentation preset for --instruction (default: %(default)s)")
    grasp.add_argument("--candidates", help="grasp candidates: graspnetAPI .npy (N x 17) or Contact-GraspNet .npz")
    grasp.add_argument("--candidates-frame", choices=["camera", "world"], default="camera",
                       help="frame of the imported candidates (default: %(default)s, as grasp networks write them)")
    grasp.add_argument("--scene-class", default="mug", help="synthetic scene: the target object's class (default: %(default)s)")
    grasp.add_argument("--scene-seed", type=int, default=0, help="synthetic scene: its seed (default: %(default)s)")
    grasp.add_argument("--out", type=Path, default=Path("runs/grasp"), help="output folder (default: %(default)s)")
    from affgrasp_jax.grasp.config import GraspConfig

    _add_config_args(grasp, GraspConfig)
    grasp.set_defaults(run=cmd_grasp)

    train = commands.add_parser("train", help="fine-tune the models (stage 3: SAM 2 LoRA)", formatter_class=fmt)
    train_commands = train.add_subparsers(dest="train_command", metavar="TRAIN_COMMAND", required=True)
    sam = train_commands.add_parser("sam", help="SAM 2 LoRA fine-tuning on box + point prompts, exported as a HF folder",
                                    epilog=EXAMPLES["train sam"], formatter_class=fmt)
    sam.add_argument("--out", type=Path, required=True, help="run folder: config, metrics, checkpoints, model")
    from affgrasp_jax.train.sam import SamTrainConfig

    _add_config_args(sam, SamTrainConfig)
    sam.set_defaults(run=cmd_train_sam)

    quick = commands.add_parser("quickstart", help="the embedded default run: synthetic data, prompts, baseline evaluation",
                                epilog=EXAMPLES["quickstart"], formatter_class=fmt)
    quick.add_argument("--out", type=Path, default=Path("runs/quickstart"), help="output folder (default: %(default)s)")
    _add_config_args(quick, C.QuickstartConfig)
    quick.set_defaults(run=cmd_quickstart)
    return parser


def _add_data_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", help="data root holding the subset's pickle (RAGNet or synthetic)")
    parser.add_argument("--subset", help="subset name, e.g. handal_mini, graspnet_seen, synth_val_seen")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``affgrasp``; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except (InputError, FileNotFoundError) as err:
        print(f"affgrasp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
