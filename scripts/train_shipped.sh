#!/usr/bin/env bash
# Trains the checkpoints shipped in affgrasp_jax/checkpoints/ with the project's own commands. Each
# stage's export is copied into the package as soon as the stage ends, and the next stage starts
# from that copy, so a stage whose checkpoint the package already holds is skipped (delete its
# folder there to train it again); an interrupted stage continues from its newest checkpoint in
# RUNS_DIR when the script runs again.
# Usage: scripts/train_shipped.sh [RUNS_DIR]   (default runs/shipped; about 4 hours on 2 CPU cores,
# each stage's time in affgrasp_jax/checkpoints/MODEL_CARD.md)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs/shipped}
affgrasp=${AFFGRASP:-.venv/bin/affgrasp}
shipped=affgrasp_jax/checkpoints
mkdir -p "$runs"

stage() {  # stage NAME SHIPPED_NAME SCENES COMMAND...: runs COMMAND on the scenes of the SynthConfig
  # preset SCENES (logged to RUNS_DIR/NAME.log), then ships its export
  local name=$1 ship=$2 scenes=$3; shift 3
  if [ -f "$shipped/$ship/config.json" ]; then echo "$name: shipped as $shipped/$ship"; return; fi
  # the scenes are written once, by their own command: a fresh training process steps faster
  # than one that wrote its scenes first
  if [ ! -f "$runs/$scenes/synth_meta.json" ]; then
    echo "$scenes: writing the scenes"
    "$affgrasp" data synth --preset "$scenes" --out "$runs/$scenes" > "$runs/$scenes.log" 2>&1
  fi
  echo "$name: $*"
  "$@" data_root="$runs/$scenes" --out "$runs/$name" > "$runs/$name.log" 2>&1
  local staged="$runs/$name.shipped"  # assembled beside the run, then moved in whole
  rm -rf "$staged"
  mkdir -p "$staged"
  cp "$runs/$name/model/"* "$staged/"
  cp "$runs/$name/config.yaml" "$staged/training_config.yaml"
  mv "$staged" "$shipped/$ship"
}

# Qwen2.5-VL (demo preset) from random weights: SFT on one upright object, then on full scenes, then
# on full scenes with the reasoning questions pooled in, then GRPO.
stage sft1 qwen-stage1 demo-stage1 "$affgrasp" train sft --preset demo-stage1
stage sft2 qwen-stage2 demo-stage2 "$affgrasp" train sft --preset demo-stage2 model="$shipped/qwen-stage1"
stage sft3 qwen-sft demo-stage2 "$affgrasp" train sft --preset demo-stage3 model="$shipped/qwen-stage2"
stage grpo qwen-grpo demo-stage2 "$affgrasp" train grpo --preset demo model="$shipped/qwen-sft"
# SAM 2 (demo preset): a base on whole-object masks, then LoRA on the part masks from it.
stage sam_base sam2-base demo-stage2 "$affgrasp" train sam --preset demo-base
stage sam_parts sam2 demo-stage2 "$affgrasp" train sam --preset demo-parts model="$shipped/sam2-base"
echo "shipped: $(du -sh "$shipped" | cut -f1) in $shipped"
