#!/usr/bin/env bash
# Trains the checkpoints shipped in affgrasp_jax/checkpoints/ with the project's own commands, then
# copies their exports there. Every stage is resumable: run the script again after an interruption
# and each finished stage is skipped, an unfinished one continues from its newest checkpoint.
# Usage: scripts/train_shipped.sh [RUNS_DIR]   (default runs/shipped; about 8 hours on 2 CPU cores)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs/shipped}
affgrasp=${AFFGRASP:-.venv/bin/affgrasp}
shipped=affgrasp_jax/checkpoints
mkdir -p "$runs"

stage() {  # stage NAME COMMAND...: runs COMMAND unless NAME's model/ export exists, logging to NAME.log
  local name=$1; shift
  if [ -f "$runs/$name/model/config.json" ]; then echo "$name: done"; return; fi
  echo "$name: $*"
  "$@" --out "$runs/$name" > "$runs/$name.log" 2>&1
}

# Qwen2.5-VL (demo preset) from random weights: SFT on one upright object, then on full scenes, then GRPO.
stage sft1 "$affgrasp" train sft --preset demo-stage1
stage sft2 "$affgrasp" train sft --preset demo-stage2 model="$runs/sft1/model"
stage grpo "$affgrasp" train grpo --preset demo model="$runs/sft2/model"
# SAM 2 (demo preset): a base on whole-object masks, then LoRA on the part masks from it.
stage sam_base "$affgrasp" train sam --preset demo-base
stage sam_parts "$affgrasp" train sam --preset demo-parts model="$runs/sam_base/model"

for pair in qwen-sft:sft2 qwen-grpo:grpo sam2-base:sam_base sam2:sam_parts; do
  name=${pair%%:*} run=${pair##*:}
  rm -rf "${shipped:?}/$name"
  mkdir -p "$shipped/$name"
  cp "$runs/$run/model/"* "$shipped/$name/"
  cp "$runs/$run/config.yaml" "$shipped/$name/training_config.yaml"
done
echo "shipped: $(du -sh "$shipped" | cut -f1) in $shipped"
