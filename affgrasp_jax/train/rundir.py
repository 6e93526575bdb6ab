"""The run folder of any trainer: one config per checkpoint folder, and the data a run reads.

A run's checkpoint folder holds the config its checkpoints belong to (``config.yaml``): a run
started again on the same folder resumes only with the same config (fields named in
``may_change``, by default the mesh and the logging sinks, may differ: checkpoints restore onto
any layout, and TensorBoard or Weights & Biases may be switched on or off). ``steps``
may be raised: a run (finished or not) is then extended to the new length, its learning-rate
schedule planned again over it (a constant rate is unchanged; a decay stretches from where the run
is), and the folder's config records the new length.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Sequence

from affgrasp_jax import config as C
from affgrasp_jax.data.config import SynthConfig
from affgrasp_jax.train.checkpoint import has_checkpoints

log = logging.getLogger(__name__)


MAY_CHANGE = ("mesh", "rollout_mesh", "scan_layers", "tensorboard", "wandb", "wandb_project", "wandb_mode")


def check_resumable(cfg: Any, ckpt_dir: str | Path, may_change: Sequence[str] = MAY_CHANGE) -> bool:
    """Whether the run of ``cfg`` resumes from ``ckpt_dir``; writes ``cfg`` there when it starts afresh.

    ``ConfigError`` when the folder holds checkpoints of a config that differs from ``cfg``
    in a field outside ``may_change``, other than a raised ``steps`` (the run is extended).
    """
    ckpt_dir = Path(ckpt_dir)
    saved = ckpt_dir / "config.yaml"
    if not (saved.exists() and has_checkpoints(ckpt_dir)):
        C.save(cfg, saved)
        return False
    previous = C.from_dict(type(cfg), C.load_file(saved))
    extended = cfg.steps > previous.steps
    kept = {name: getattr(cfg, name) for name in (*may_change, *(("steps",) if extended else ())) if hasattr(cfg, name)}
    previous_steps, previous = previous.steps, dataclasses.replace(previous, **kept)
    if previous != cfg:
        old, new = C.to_dict(previous), C.to_dict(cfg)
        changed = sorted(k for k, v in new.items() if old[k] != v)
        raise C.ConfigError(
            f"{ckpt_dir} holds checkpoints of another config (differs in {', '.join(changed)}); "
            "resume with the same config (steps may only be raised) or choose a new output folder"
        )
    if extended:
        log.info("the run in %s is extended from %d to %d steps", ckpt_dir.parent, previous_steps, cfg.steps)
        C.save(cfg, saved)
    return True


def data_root(root: str, synth: SynthConfig, out: str | Path, resuming: bool) -> Path:
    """``root`` when given, else the synthetic dataset of ``synth`` generated under ``out/data``."""
    if root:
        return Path(root)
    from affgrasp_jax.data.synthetic import generate

    generated = Path(out) / "data"
    # generation is deterministic in ``synth``, and a resumed run has the same config: reuse it
    if not (resuming and (generated / "synth_meta.json").exists()):
        generate(synth, generated)
    return generated
