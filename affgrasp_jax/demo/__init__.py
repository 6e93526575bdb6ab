"""``affgrasp demo``: synthetic data -> the shipped (or freshly trained) models -> the ablation in
miniature -> grasps, with a summary table and a folder of checkpoints, metrics, curves and views."""

from affgrasp_jax.demo.config import DemoConfig
from affgrasp_jax.demo.run import run_demo

__all__ = ["DemoConfig", "run_demo"]
