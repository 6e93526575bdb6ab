model: affgrasp_jax/checkpoints/sam2-base
model_preset: hiera-tiny
image_size: 256
lora: {rank: 0, alpha: 16.0, dropout: 0.0, target: ''}
train_extra: ^
data_root: runs/shipped/demo-stage2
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
train_subset: synth_train
eval_subset: synth_val_seen
masks: part
batch_size: 8
max_objects: 2
per_component: true
min_area: 16
jitter: {box: 4.0, point: 2.0}
steps: 3000
optim: {learning_rate: 0.001, schedule: cosine, warmup_steps: 50, min_lr_ratio: 0.1,
  b1: 0.9, b2: 0.999, eps: 1.0e-08, weight_decay: 0.01, grad_clip: 1.0, no_decay: ''}
loss: {weight_mask: 20.0, weight_dice: 5.0, weight_iou: 1.0, weight_class: 1.0, focal_alpha: 0.25,
  focal_gamma: 2.0, iou_use_l1: true, supervise_all_iou: true}
seed: 0
log_every: 10
checkpoint_every: 100
keep_checkpoints: 2
eval_every: 500
max_nonfinite: 5
eval_batch_size: 16
convention: ragnet
mesh: {data: -1, fsdp: 1, tensor: 1}
