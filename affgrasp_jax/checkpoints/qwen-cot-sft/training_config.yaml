steps: 300
log_every: 25
checkpoint_every: 100
keep_checkpoints: 2
eval_every: 0
max_nonfinite: 5
tensorboard: false
wandb: false
wandb_project: affgrasp-jax
wandb_mode: ''
model: affgrasp_jax/checkpoints/qwen-stage2
model_preset: demo
lora: {rank: 0, alpha: 16.0, dropout: 0.0, target: ''}
adapters: ''
train_extra: ^
data_root: runs/abl/cold
synth:
  seed: 0
  width: 112
  height: 112
  train: 30000
  reasoning_train: 3000
  val_seen: 128
  val_novel: 64
  reasoning_easy: 64
  reasoning_hard: 64
  min_objects: 1
  max_objects: 4
  max_yaw_degrees: 180.0
  novel_classes: [scoop, screwdriver]
  jpeg_quality: 95
train_subset: synth_train+synth_reasoning_train
eval_subset: ''
eval_batch_size: 64
optim: {learning_rate: 0.001, schedule: cosine, warmup_steps: 20, min_lr_ratio: 0.1,
  b1: 0.9, b2: 0.999, eps: 1.0e-08, weight_decay: 0.0, grad_clip: 1.0, no_decay: ''}
seed: 0
mesh: {data: -1, fsdp: 1, tensor: 1}
tokenizer: ''
dtype: null
remat: false
scan_layers: true
eval_limit: 0
segment: {input_size: 112, max_new_tokens: 256, schema: paper, prompt_template: '{instruction}
    ({size}x{size})', max_items: 16, batch_size: 16, dtype: null, sam_prompt: box_point}
rewards:
  schema: paper
  single_object: true
  answer_format: schema
  max_items: 16
  max_sentences: 256
  repeat_scope: think
  allowed_repeats: 0
  iou_threshold: 0.5
  iou_plus_one: false
  box_l1_threshold: 10.0
  box_l1: sum
  point_threshold: 30.0
  point_distance: l1
  point_in_box: false
  threshold_size: 0.0
  strict_items: false
  w_thinking_format: 1.0
  w_answer_format: 1.0
  w_accuracy: 1.0
  w_non_repeat: 1.0
  w_affordance: 0.0
  extra: []
  extra_weights: []
export: merged
cot: runs/abl/cold_cot.jsonl
answers_only: false
batch_size: 32
micro_batches: 1
epochs: 1.0
max_target_tokens: 256
prompt_buckets: [64, 128]
