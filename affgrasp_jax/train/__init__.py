"""Trainers and the pieces they share.

- ``loop``: the run loop (steps, metrics log, progress, periodic evaluation, checkpoints, resume,
  ``stop_after``, the non-finite guard's counting and ``TrainingError``).
- ``optim``: ``OptimConfig`` and ``make_optimizer`` (AdamW, schedules, clipping, weight-decay
  mask) and ``guarded_update``, the update that skips non-finite steps.
- ``checkpoint``: atomic orbax checkpoints of state and data-iterator position.
- ``metrics``: the JSONL metrics log, step timer, progress bar and curve plot.
- ``rundir``: one config per checkpoint folder, and the data root of a run.
- ``sharding``: the run's mesh, batch placement and fsdp placement of the trained state.
- ``sam``: SAM 2 LoRA fine-tuning on box + point prompts (``affgrasp train sam``), the one
  trainer so far.
"""
