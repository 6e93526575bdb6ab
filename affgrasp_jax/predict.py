"""One image and one instruction -> reasoning, answer and part mask (``affgrasp predict``).

The reasoning segmenter (``segmentation.Segmenter``) answers the instruction on the image; the
run writes the answer and the mask (``predict.json``, ``predict_mask.png``, as
``segmentation.write_result`` writes them) and an overlay of the mask, the answered boxes and
points on the image (``predict_overlay.png``). With a depth image of the same view (and its
intrinsics), the mask goes on into the grasp selection of ``affgrasp grasp``
(``grasping.select_grasps``): the result is saved under ``"grasp"`` in ``predict.json`` and its
grippers are drawn on the overlay. Every input is a field of ``PredictConfig``, so a run's saved
config repeats it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np

from affgrasp_jax.config import ConfigError, number, preset, preset_names, register_preset
from affgrasp_jax.data.inspect import draw_overlay
from affgrasp_jax.data.sample import MAX_IMAGE_PIXELS, read_image
from affgrasp_jax.grasp import GraspConfig, GraspResult, render_grasp_view, write_png
from affgrasp_jax.grasping import GraspView, check_fits_depth, named_field, read_camera_view, select_grasps
from affgrasp_jax.parallel.mesh import MeshConfig, local_mesh
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.segmentation import Segmenter, SegmentResult, write_result

STEM = "predict"


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """``affgrasp predict``: the ``image`` file, the ``instruction``, the Qwen2.5-VL checkpoint folder
    ``model`` (with its tokenizer files) and ``adapters``, a PEFT folder of LoRA adapters loaded onto
    it and merged (empty: none), the SAM 2 one ``sam``, and how an answer becomes a mask.

    To grasp the predicted part, ``depth`` (``.npy`` or a 16-bit image of the same view, raw
    units times ``grasp.depth_scale`` = metres) and ``intrinsics`` (3 x 3 K) are set together;
    ``extrinsics`` (4 x 4 camera-to-world) defaults to the identity, ``candidates`` imports grasps
    given in ``candidates_frame`` (else the built-in sampler proposes them) and ``grasp`` is the
    geometry, as in ``grasping.GraspRunConfig``. The model runs on ``mesh`` (default: all local
    devices on ``data``; ``mesh.fsdp`` splits the weights), as for ``affgrasp eval``. An image
    whose header declares more than ``max_image_pixels`` pixels is refused before it is decoded.
    """

    image: str = ""
    instruction: str = ""
    model: str = ""
    adapters: str = ""
    sam: str = ""
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    depth: str | None = None
    intrinsics: str | None = None
    extrinsics: str | None = None
    candidates: str | None = None
    candidates_frame: Literal["camera", "world"] = "camera"
    grasp: GraspConfig = dataclasses.field(default_factory=GraspConfig)
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)
    max_image_pixels: int = number(MAX_IMAGE_PIXELS, ge=1)


# One preset per grasp geometry preset (default, fast, affordancenet), as for ``affgrasp grasp``.
for _name in preset_names(GraspConfig):
    register_preset(PredictConfig, _name)(lambda name=_name: PredictConfig(grasp=preset(GraspConfig, name)))


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The segmenter's ``result``, the ``grasp`` result on its mask (``None`` without a depth),
    how many ``candidates`` were imported (``None``: sampled or no grasp) and the ``files``
    written (``answer``, ``mask``, ``overlay``)."""

    result: SegmentResult
    files: dict[str, Path]
    grasp: GraspResult | None = None
    candidates: int | None = None


def check_predict(cfg: PredictConfig, needs_checkpoints: bool = True) -> None:
    """Raises ``ConfigError`` naming the missing inputs."""
    missing = [name for name in ("image", "instruction") if not getattr(cfg, name).strip()]
    if needs_checkpoints:
        missing += [name for name in ("model", "sam") if not getattr(cfg, name)]
    if missing:
        raise ConfigError(f"affgrasp predict needs {', '.join(missing)}")
    if cfg.depth is not None and cfg.intrinsics is None:
        raise ConfigError(f"{named_field('depth')} needs {named_field('intrinsics')}, the 3 x 3 camera matrix")
    if cfg.depth is None:
        given = [named_field(f) for f in ("intrinsics", "extrinsics", "candidates") if getattr(cfg, f) is not None]
        if given:
            raise ConfigError(f"{', '.join(given)} given without {named_field('depth')}, the depth image to grasp in")


def run_predict(cfg: PredictConfig, out: str | Path, *, segmenter: Segmenter | None = None) -> Prediction:
    """Segments ``cfg.instruction`` on ``cfg.image`` (with ``segmenter``, else one loaded from
    ``cfg.model`` and ``cfg.sam``) and writes the answer, the mask and the overlay into ``out``;
    with ``cfg.depth``, grasps the mask as ``affgrasp grasp`` does and adds the grasps to both."""
    check_predict(cfg, needs_checkpoints=segmenter is None)
    # The files are read before the checkpoints load, so that a bad one fails fast.
    image = read_image(Path(cfg.image), cfg.max_image_pixels)
    view = None
    if cfg.depth is not None:
        depth, K, E = read_camera_view(cfg.depth, cfg.intrinsics, cfg.extrinsics, cfg.max_image_pixels)
        check_fits_depth(image, cfg.image, "the image", depth, cfg.depth)
        view = GraspView(image, depth, K, E, mask=None)
    segmenter = segmenter or Segmenter.from_pretrained(
        cfg.model, cfg.sam, cfg.segment, local_mesh(cfg.mesh), cfg.adapters
    )
    result = segmenter.segment([image], [cfg.instruction])[0]
    grasp, candidates = None, None
    if view is not None:
        grasp, candidates = select_grasps(view, result.mask, cfg.grasp, cfg.candidates, cfg.candidates_frame)
    extra = None if grasp is None else {"grasp": grasp.to_dict()}
    answer, mask = write_result(result, out, instruction=cfg.instruction, stem=STEM, extra=extra)
    boxes = np.asarray([item.box for item in result.items], np.float64).reshape(-1, 4)
    points = np.asarray([item.point for item in result.items], np.float64).reshape(-1, 2)
    picture = draw_overlay(image, result.mask, boxes, points)
    if view is not None:
        # The grasp view's grippers over the overlay; an empty mask keeps the overlay's own tint.
        picture = render_grasp_view(picture, view.K, np.zeros(result.mask.shape, bool), grasp.grasps, view.E)
    overlay = write_png(Path(out) / f"{STEM}_overlay.png", picture)
    return Prediction(
        result=result, files={"answer": answer, "mask": mask, "overlay": overlay}, grasp=grasp, candidates=candidates
    )
