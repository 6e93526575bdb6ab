steps: 200
log_every: 1
checkpoint_every: 25
keep_checkpoints: 2
eval_every: 0
max_nonfinite: 5
tensorboard: false
wandb: false
wandb_project: affgrasp-jax
wandb_mode: ''
model: runs/abl/cot_sft2/model
model_preset: demo
lora: {rank: 8, alpha: 16.0, dropout: 0.0, target: ^model/layers/(self_attn/(q|k|v|o)_proj|mlp/(gate|up|down)_proj)$}
adapters: ''
train_extra: ''
data_root: runs/abl/data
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
optim: {learning_rate: 0.001, schedule: cosine, warmup_steps: 0, min_lr_ratio: 0.1,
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
  w_box_iou: 0.0
  extra: []
  extra_weights: []
export: merged
sampler:
  max_new_tokens: 224
  temperature: 0.5
  top_k: 0
  top_p: 1.0
  group_size: 8
  stop_token_ids: [151645, 151643]
  pad_token_id: 151643
  prompt_buckets: [64, 128]
  suppress_vision_tokens: true
advantages: {std: unbiased, scale: group, eps: 1.0e-06}
update: {clip_eps: 0.2, clip_eps_high: 0.0, ratio_level: token, beta: 0.04, entropy_coeff: 0.0,
  aggregation: dapo, micro_batches: 1, temperature: 0.5, iterations: 1, mask_truncated: false}
dynamic_sampling: {enable: false, max_refills: 4}
prompts_per_step: 16
sample_every: 25
peak_flops: 0.0
rollout_mesh: null
