#!/usr/bin/env bash
# Trains the checkpoints shipped in affgrasp_jax/checkpoints/ with the project's own commands. Each
# stage's export is copied into the package as soon as the stage ends, and the next stage starts
# from that copy, so a stage whose checkpoint the package already holds is skipped (delete its
# folder there to train it again); an interrupted stage continues from its newest checkpoint in
# RUNS_DIR when the script runs again.
# Usage: scripts/train_shipped.sh [RUNS_DIR]   (default runs/shipped; about 5 hours on 2 CPU cores,
# each stage's time in affgrasp_jax/checkpoints/MODEL_CARD.md)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs/shipped}
affgrasp=${AFFGRASP:-.venv/bin/affgrasp}
shipped=affgrasp_jax/checkpoints
mkdir -p "$runs"

scenes() {  # scenes PRESET: writes the scenes of the SynthConfig preset PRESET into RUNS_DIR/PRESET once
  # (a fresh training process steps faster than one that wrote its scenes first)
  if [ ! -f "$runs/$1/synth_meta.json" ]; then
    echo "$1: writing the scenes"
    "$affgrasp" data synth --preset "$1" --out "$runs/$1" > "$runs/$1.log" 2>&1
  fi
}

cot() {  # cot PRESET SHIPPED_NAME...: brief template CoT of both training subsets of PRESET's scenes
  # (RUNS_DIR/PRESET.cot.jsonl), unless every checkpoint trained on it is shipped already
  local missing=0 ship
  for ship in "${@:2}"; do [ -f "$shipped/$ship/config.json" ] || missing=1; done
  [ $missing = 1 ] || return 0
  scenes "$1"
  if [ ! -f "$runs/$1.cot.jsonl" ]; then
    echo "$1: writing the brief CoT"
    for subset in synth_train synth_reasoning_train; do
      "$affgrasp" data cot --root "$runs/$1" --subset $subset --out "$runs/$1.cot/$subset" data.image_size=112 \
        template_style=brief >> "$runs/$1.cot.log" 2>&1
    done
    cat "$runs/$1.cot/synth_train/cot.jsonl" "$runs/$1.cot/synth_reasoning_train/cot.jsonl" > "$runs/$1.cot.jsonl"
  fi
}

stage() {  # stage NAME SHIPPED_NAME SCENES COMMAND...: runs COMMAND on the scenes of the SynthConfig
  # preset SCENES (logged to RUNS_DIR/NAME.log), then ships its export
  local name=$1 ship=$2 preset=$3; shift 3
  if [ -f "$shipped/$ship/config.json" ]; then echo "$name: shipped as $shipped/$ship"; return; fi
  scenes "$preset"
  echo "$name: $*"
  "$@" data_root="$runs/$preset" --out "$runs/$name" > "$runs/$name.log" 2>&1
  local staged="$runs/$name.shipped"  # assembled beside the run, then moved in whole
  rm -rf "$staged"
  mkdir -p "$staged"
  cp "$runs/$name/model/"* "$staged/"
  cp "$runs/$name/config.yaml" "$staged/training_config.yaml"
  mv "$staged" "$shipped/$ship"
}

# Qwen2.5-VL (demo preset) from random weights: SFT on one upright object, then on full scenes with
# plain instructions. qwen-stage2 is the base, the stand-in for a pretrained Qwen2.5-VL.
stage sft1 qwen-stage1 demo-stage1 "$affgrasp" train sft --preset demo-stage1
stage sft2 qwen-stage2 demo-stage2 "$affgrasp" train sft --preset demo-stage2 model="$shipped/qwen-stage1"
# The paper's ablation from the base: its SFT row (answers only) and its CoT cold start on the
# cold-start set, then on the RL set GRPO and the SFT control (the RL set's true answers as brief
# CoT targets), both from the cold start.
cot ablation-cold qwen-sft qwen-cot-sft
stage sft qwen-sft ablation-cold "$affgrasp" train sft --preset demo-cot model="$shipped/qwen-stage2" \
  cot="$runs/ablation-cold.cot.jsonl" answers_only=true
stage cot_sft qwen-cot-sft ablation-cold "$affgrasp" train sft --preset demo-cot model="$shipped/qwen-stage2" \
  cot="$runs/ablation-cold.cot.jsonl"
stage grpo qwen-grpo ablation-rl "$affgrasp" train grpo --preset demo model="$shipped/qwen-cot-sft"
cot ablation-rl qwen-cot-sft-sft
stage control qwen-cot-sft-sft ablation-rl "$affgrasp" train sft --preset demo-control \
  model="$shipped/qwen-cot-sft" cot="$runs/ablation-rl.cot.jsonl"
# SAM 2 (demo preset): a base on whole-object masks, then its training on the part masks.
stage sam_base sam2-base demo-stage2 "$affgrasp" train sam --preset demo-base
stage sam_parts sam2 demo-stage2 "$affgrasp" train sam --preset demo-parts model="$shipped/sam2-base"
echo "shipped: $(du -sh "$shipped" | cut -f1) in $shipped"
