"""A grasp run (``affgrasp grasp``): one RGB-D view and a target part -> ranked grasps and files.

The view comes from files (depth, intrinsics, optional extrinsics and colour image) or, without a
depth file, from a synthetic tabletop scene that is saved beside the results, so the same view can
be fed back from files. The target part is a mask file, or the mask the reasoning segmenter draws
for an instruction. Every input is a field of ``GraspRunConfig``, so a run's saved config repeats
it; the geometry is its ``grasp`` field, a ``GraspConfig``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from affgrasp_jax.config import ConfigError, number, preset, preset_names, register_preset
from affgrasp_jax.data.sample import MAX_IMAGE_PIXELS, read_image, read_mask
from affgrasp_jax.data.synthetic import SyntheticScene, target_scene, write_scene_files
from affgrasp_jax.grasp import GraspConfig, GraspError, GraspResult, grasp_scene, render_grasp_view, write_png
from affgrasp_jax.grasp.candidates import load_candidates
from affgrasp_jax.grasp.cloud import check_intrinsics, check_rigid
from affgrasp_jax.grasp.compare import SceneJudge
from affgrasp_jax.grasp.files import read_depth, read_matrix
from affgrasp_jax.prompting import SegmentConfig
from affgrasp_jax.segmentation import Segmenter, SegmentResult, write_result


@dataclasses.dataclass(frozen=True)
class GraspRunConfig:
    """``affgrasp grasp``: where the view and the target come from, and the grasp geometry.

    Without ``depth`` the view is the synthetic scene whose target is a part of a ``scene_class``
    object, drawn by ``scene_seed``; its depth is in metres, so ``grasp.depth_scale`` becomes 1.
    With ``depth`` (``.npy`` or a 16-bit image), ``intrinsics`` (3 x 3 K) is needed,
    ``extrinsics`` (4 x 4 camera-to-world) defaults to the identity and ``rgb`` to the depth drawn
    in grey. The target is ``mask`` (a PNG, foreground > 0) or the part ``instruction`` names,
    segmented by the Qwen2.5-VL checkpoint folder ``model`` and the SAM 2 one ``sam`` as
    ``segment`` says (on ``rgb``, required then, or on the synthetic scene's colour image).
    ``candidates`` imports grasps (graspnetAPI ``.npy`` or Contact-GraspNet ``.npz``) given in
    ``candidates_frame``; without them the built-in sampler proposes candidates. An image (depth,
    colour, mask) whose header declares more than ``max_image_pixels`` pixels is refused before it
    is decoded. On a synthetic scene, whose geometry is known, the ranked grasps are judged by
    ``judge`` (``physics``: executed in MuJoCo; ``geometric``: the jaws' volumes against the solids;
    ``none``), and ``grasp.json`` records each one's outcome.
    """

    rgb: str | None = None
    depth: str | None = None
    intrinsics: str | None = None
    extrinsics: str | None = None
    mask: str | None = None
    instruction: str | None = None
    model: str | None = None
    sam: str | None = None
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    candidates: str | None = None
    candidates_frame: Literal["camera", "world"] = "camera"
    scene_class: str = "mug"
    scene_seed: int = 0
    grasp: GraspConfig = dataclasses.field(default_factory=GraspConfig)
    max_image_pixels: int = number(MAX_IMAGE_PIXELS, ge=1)
    judge: Literal["physics", "geometric", "none"] = "physics"


# One run preset per geometry preset (default, fast, affordancenet).
for _name in preset_names(GraspConfig):
    register_preset(GraspRunConfig, _name)(lambda name=_name: GraspRunConfig(grasp=preset(GraspConfig, name)))


def named_field(field: str) -> str:
    """A field as the user may have set it: ``scene_class (--scene-class)``."""
    return f"{field} (--{field.replace('_', '-')})"


def check_grasp_run(cfg: GraspRunConfig) -> None:
    """Raises ``ConfigError`` naming the fields that do not fit together."""
    if cfg.instruction is not None and cfg.mask is not None:
        raise ConfigError(f"{named_field('mask')} and {named_field('instruction')} are alternatives: set one of them")
    if cfg.instruction is not None and (cfg.model is None or cfg.sam is None):
        raise ConfigError(
            f"{named_field('instruction')} needs {named_field('model')}, a Qwen2.5-VL checkpoint folder, "
            f"and {named_field('sam')}, a SAM 2 checkpoint folder"
        )
    if cfg.instruction is None and (cfg.model is not None or cfg.sam is not None):
        raise ConfigError(
            f"{named_field('model')} and {named_field('sam')} are used only with {named_field('instruction')}"
        )
    if cfg.instruction is not None and not cfg.instruction.strip():
        raise ConfigError(f"{named_field('instruction')} is empty")
    if cfg.depth is None:
        given = [named_field(f) for f in ("rgb", "intrinsics", "extrinsics", "mask") if getattr(cfg, f) is not None]
        if given:
            raise ConfigError(
                f"{', '.join(given)} given without {named_field('depth')}: set depth, "
                "or none of them for the synthetic scene"
            )
        return
    if cfg.intrinsics is None or (cfg.mask is None and cfg.instruction is None):
        raise ConfigError(
            f"{named_field('depth')} needs {named_field('intrinsics')} and a target: "
            f"{named_field('mask')}, a PNG of the part, or {named_field('instruction')}"
        )
    if cfg.instruction is not None and cfg.rgb is None:
        raise ConfigError(
            f"{named_field('instruction')} segments the colour image: set {named_field('rgb')} with depth"
        )


@dataclasses.dataclass(frozen=True)
class GraspView:
    """The arrays of a run: ``rgb`` (H, W, 3) uint8, raw ``depth`` (H, W), ``K`` 3 x 3, ``E``
    4 x 4 camera-to-world, the target ``mask`` (H, W) bool (``None`` until segmented) and the
    synthetic ``scene`` it was rendered from, if any."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    E: np.ndarray
    mask: np.ndarray | None
    scene: SyntheticScene | None = None


def load_view(cfg: GraspRunConfig, out: str | Path) -> tuple[GraspRunConfig, GraspView]:
    """The checked config and the view of a run: read from its files, or the synthetic scene,
    rendered and written into ``out`` (``SCENE_FILES``), with ``grasp.depth_scale`` set to 1."""
    check_grasp_run(cfg)
    if cfg.depth is None:
        scene = target_scene(cfg.scene_class, cfg.scene_seed)
        write_scene_files(scene, out)
        cfg = dataclasses.replace(cfg, grasp=dataclasses.replace(cfg.grasp, depth_scale=1.0))
        return cfg, GraspView(scene.rgb, scene.depth, scene.K, scene.E, scene.target_mask, scene)
    depth, K, E = read_camera_view(cfg.depth, cfg.intrinsics, cfg.extrinsics, cfg.max_image_pixels)
    mask = None if cfg.mask is None else read_mask(Path(cfg.mask), max_pixels=cfg.max_image_pixels)
    rgb = read_image(Path(cfg.rgb), cfg.max_image_pixels) if cfg.rgb is not None else _depth_in_grey(depth)
    # Checked here, before any work, so that the error names the file.
    for field, array in (("rgb", rgb), ("mask", mask)):
        if array is not None:
            check_fits_depth(array, getattr(cfg, field), named_field(field), depth, cfg.depth)
    return cfg, GraspView(rgb, depth, K, E, mask)


def read_camera_view(
    depth: str, intrinsics: str, extrinsics: str | None = None, max_pixels: int = MAX_IMAGE_PIXELS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw depth, the 3 x 3 K and the 4 x 4 camera-to-world E (the identity without
    ``extrinsics``) read from their files; a ``GraspError`` names the file that is bad."""
    raw = read_depth(depth, max_pixels)
    with np.errstate(invalid="ignore"):
        if not np.any(np.isfinite(raw) & (raw > 0)):
            raise GraspError(f"{depth}: no valid depth (every value is zero, negative, NaN or inf)")
    K = _read_camera(intrinsics, (3, 3), check_intrinsics)
    E = _read_camera(extrinsics, (4, 4), check_rigid) if extrinsics else np.eye(4)
    return raw, K, E


def check_fits_depth(array: np.ndarray, path: str | None, what: str, depth: np.ndarray, depth_path: str) -> None:
    """Raises ``GraspError`` naming ``path`` and ``what`` it is when ``array`` is not the depth's H x W."""
    if array.shape[:2] != depth.shape:
        raise GraspError(
            f"{path}: {what} is {array.shape[1]} x {array.shape[0]}, "
            f"the depth {depth_path} is {depth.shape[1]} x {depth.shape[0]}"
        )


def _read_camera(path: str, shape: tuple[int, int], check: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """The matrix in ``path`` after ``check``; its errors name the file."""
    try:
        return check(read_matrix(path, shape))
    except GraspError as err:
        message = str(err)
        raise GraspError(message if message.startswith(path) else f"{path}: {message}") from None


def _depth_in_grey(depth: np.ndarray) -> np.ndarray:
    """A colour image for the view when none is given: near is light, far and invalid dark."""
    finite = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float64)
    scale = finite.max() or 1.0
    grey = (255 * (1 - finite / scale)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


@dataclasses.dataclass(frozen=True)
class GraspRun:
    """What a run produced: the ranked ``result``, the ``segmentation`` of the instruction (if
    any), how many ``candidates`` were imported (``None``: sampled) and the written ``files``
    by role (``grasp``, ``view``, and ``segment``, ``segment_mask`` with an instruction)."""

    result: GraspResult
    segmentation: SegmentResult | None
    candidates: int | None
    files: dict[str, Path]


def run_grasp(cfg: GraspRunConfig, view: GraspView, out: str | Path, segmenter: Segmenter | None = None) -> GraspRun:
    """Grasps the target of ``view`` per ``cfg``; writes ``grasp.json`` and ``grasp.png`` into ``out``.

    With ``cfg.instruction`` the target is segmented first (by ``segmenter``, else one loaded from
    ``cfg.model`` and ``cfg.sam``) and ``segment.json`` / ``segment_mask.png`` are written too;
    an answer with nothing to segment gives an empty mask, and the result's status ``no_target``.
    """
    out = Path(out)
    files: dict[str, Path] = {}
    mask, segmentation = view.mask, None
    if cfg.instruction is not None:
        segmenter = segmenter or Segmenter.from_pretrained(cfg.model, cfg.sam, cfg.segment)
        segmentation = segmenter.segment([view.rgb], [cfg.instruction])[0]
        files["segment"], files["segment_mask"] = write_result(segmentation, out, instruction=cfg.instruction)
        mask = segmentation.mask
    result, candidates = select_grasps(view, mask, cfg.grasp, cfg.candidates, cfg.candidates_frame)
    summary = result.to_dict()
    if view.scene is not None and cfg.judge != "none":
        shown = result.grasps[: len(summary["grasps"])]
        reasons = SceneJudge(view.scene, cfg.judge, cfg.grasp).reasons(shown)
        summary["judge"] = cfg.judge
        for row, reason in zip(summary["grasps"], reasons):
            row["outcome"] = str(reason)
        if summary["best"] is not None:
            summary["best"]["outcome"] = str(reasons[0])
    out.mkdir(parents=True, exist_ok=True)
    files["grasp"] = out / "grasp.json"
    files["grasp"].write_text(json.dumps(summary, indent=2) + "\n")
    files["view"] = write_png(out / "grasp.png", render_grasp_view(view.rgb, view.K, mask, result.grasps, view.E))
    return GraspRun(result, segmentation, candidates, files)


def select_grasps(
    view: GraspView,
    mask: np.ndarray | None,
    cfg: GraspConfig,
    candidates: str | None = None,
    candidates_frame: Literal["camera", "world"] = "camera",
) -> tuple[GraspResult, int | None]:
    """The ranked grasps of ``grasp_scene`` on the part ``mask`` of ``view``, from the
    ``candidates`` file (moved by ``view.E`` when given in the camera frame) or, without one, the
    built-in sampler; returns them and how many candidates were imported (``None``: sampled)."""
    imported = None
    if candidates is not None:
        imported = load_candidates(candidates, camera_to_world=view.E if candidates_frame == "camera" else None)
    result = grasp_scene(view.depth, view.K, mask, view.E, candidates=imported, cfg=cfg)
    return result, None if imported is None else len(imported)
