"""AffordanceGrasp-R1 in JAX/Flax: reasoning affordance segmentation, GRPO and grasping."""

__version__ = "0.1.0"
