"""Procedural RGB-D tabletop affordance scenes, written in RAGNet's file layout.

``render_scene`` draws one scene in memory (RGB, metric depth, camera, exact visible part masks);
``generate`` renders every split of a ``SynthConfig`` to disk as the project's embedded dataset.
"""

from affgrasp_jax.data.synthetic.catalogue import CLASSES, ClassSpec, PartSpec
from affgrasp_jax.data.synthetic.language import SampleText, describe
from affgrasp_jax.data.synthetic.scene import SceneObject, SyntheticScene, min_target_pixels, render_scene
from affgrasp_jax.data.synthetic.writer import PICKLES, SPLITS, class_split, generate

__all__ = [
    "CLASSES", "ClassSpec", "PartSpec", "SampleText", "SceneObject", "SyntheticScene", "PICKLES",
    "SPLITS", "class_split", "describe", "generate", "min_target_pixels", "render_scene",
]
