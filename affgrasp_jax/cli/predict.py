"""``affgrasp predict IMAGE "instruction"``: the reasoning, the answer and the part mask of one image,
and with ``--depth`` / ``--intrinsics`` the best grasp on that mask (``affgrasp grasp``'s selection)."""

from __future__ import annotations

import argparse
from pathlib import Path

from affgrasp_jax.cli.common import (
    FORMATTER,
    add_config_args,
    add_sam_prompt,
    add_segment_preset,
    resolve,
    segment_base,
    start,
)

EXAMPLES = (
    "examples:\n"
    '  affgrasp predict kitchen.jpg "I want to pour tea" --model ckpt/qwen --sam ckpt/sam2\n'
    '  affgrasp predict kitchen.jpg "hand me the knife safely" --model ckpt/qwen --sam ckpt/sam2 '
    "--segment-preset visionreasoner\n"
    "  affgrasp predict --config runs/predict/config.yaml --out runs/predict_again      # repeat a run\n"
    '  affgrasp predict rgb.png "I want to pour tea" --model ckpt/qwen --sam ckpt/sam2 \\\n'
    "                   --depth depth.png --depth-scale 0.001 --intrinsics K.json      # and grasp the part"
)

# flag destination -> the config field it sets
FIELDS = {
    "image": "image",
    "instruction": "instruction",
    "model": "model",
    "sam": "sam",
    "adapters": "adapters",
    "sam_prompt": "segment.sam_prompt",
    "depth": "depth",
    "depth_scale": "grasp.depth_scale",
    "intrinsics": "intrinsics",
    "extrinsics": "extrinsics",
    "candidates": "candidates",
    "candidates_frame": "candidates_frame",
}


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Registers ``predict``."""
    from affgrasp_jax.predict import PredictConfig

    predict = commands.add_parser(
        "predict",
        help="reasoning, answer and part mask for one image and instruction",
        epilog=EXAMPLES,
        formatter_class=FORMATTER,
        description="With --depth and --intrinsics the predicted mask is grasped as "
        "affgrasp grasp does; key=value overrides any PredictConfig field, "
        "GraspConfig fields without their grasp. prefix (top_k=20).",
    )
    predict.add_argument("image", nargs="?", help="the image file; sets image")
    predict.add_argument("instruction", nargs="?", help="what to do with which object; sets instruction")
    predict.add_argument("--model", help="Qwen2.5-VL checkpoint folder (with tokenizer files); sets model")
    predict.add_argument("--sam", help="SAM 2 checkpoint folder; sets sam")
    predict.add_argument(
        "--adapters", help="PEFT folder of LoRA adapters loaded onto --model and merged; sets adapters"
    )
    add_segment_preset(predict)
    add_sam_prompt(predict)
    grasp = predict.add_argument_group("grasping the predicted part (as affgrasp grasp)")
    grasp.add_argument("--depth", help="depth image of the same view (.npy, 16-bit PNG/TIFF); sets depth")
    grasp.add_argument("--depth-scale", type=float, help="metres per raw depth unit (0.001 for millimetre PNGs)")
    grasp.add_argument(
        "--intrinsics", help="3 x 3 K (.npy, .json list or {fx, fy, cx, cy}, or text); needed with --depth"
    )
    grasp.add_argument("--extrinsics", help="4 x 4 camera-to-world E (default: identity)")
    grasp.add_argument("--candidates", help="grasp candidates: graspnetAPI .npy (N x 17) or Contact-GraspNet .npz")
    grasp.add_argument(
        "--candidates-frame",
        choices=["camera", "world"],
        help="frame of the imported candidates (default: camera, as grasp networks write them)",
    )
    predict.add_argument("--out", type=Path, default=Path("runs/predict"), help="output folder (default: %(default)s)")
    add_config_args(predict, PredictConfig)
    predict.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """``affgrasp predict``."""
    from affgrasp_jax.cli.grasp import geometry_shorthand, print_grasps
    from affgrasp_jax.predict import PredictConfig, check_predict, run_predict
    from affgrasp_jax.rl.parsing import answer_content, think_content
    from affgrasp_jax.shipped import with_shipped_models

    base = segment_base(PredictConfig, args)
    flags = {field: getattr(args, flag) for flag, field in FIELDS.items()}
    cfg = resolve(args, PredictConfig, flags, base=base, overrides=geometry_shorthand(args.overrides))
    check_predict(cfg, needs_checkpoints=False)
    cfg = with_shipped_models(cfg)
    start(cfg, args.out)
    done = run_predict(cfg, args.out)
    result = done.result
    print(f"reasoning: {think_content(result.response)}")
    print(f"answer: {answer_content(result.response)}")
    if result.failed:
        print(f"no mask: {result.failed}")
    else:
        print(f"segmented {len(result.items)} object(s), {int(result.mask.sum())} pixels")
    if done.grasp is not None:
        print_grasps(done.grasp, done.candidates, cfg.candidates, cfg.candidates_frame)
    print(f"wrote {done.files['answer']}, {done.files['mask']} and {done.files['overlay']}")
    return 0
