"""Ground-truth success of grasps in synthetic scenes, independent of the pipeline's filters.

The pipeline only sees the depth image: the visible surfaces, voxel-downsampled, with a
collision check that tolerates a few per cent of the hand's volume. Here a grasp is judged
against the exact geometry of the scene (every object's primitives and the table), with the
gripper boxes of :mod:`affgrasp_jax.grasp.filtering`:

* ``"collides"``: more than ``max_hand_volume`` of the scene's solids lies inside the fingers,
  the palm or the approach corridor;
* ``"empty"``: less than ``min_target_volume`` of anything lies between the jaws;
* ``"wrong_part"``: the jaws hold something, but less than ``min_target_volume`` of the target
  part or less than ``min_target_fraction`` of what they hold is that part (another part of the
  target object, a distractor, the table);
* ``"success"``: none of these.

The reasons are tested in that order, so a grasp that both collides and misses the target is a
collision. The geometry is a solid point cloud: the centres of a regular grid (``spacing``)
that lie inside a primitive or within half a spacing of its surface (so thin parts such as a knife
blade keep at least one layer), and two grid layers just below the table top. Penetrations
shallower than about one spacing can go unseen; touching the table is allowed.

This module and :mod:`affgrasp_jax.grasp.compare` are the grasp module's only ones that know the
synthetic scenes; ``affgrasp_jax.grasp`` itself does not import them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from affgrasp_jax.data.synthetic.raster import TABLE_CENTRE, TABLE_HALF
from affgrasp_jax.data.synthetic.scene import SyntheticScene
from affgrasp_jax.grasp.candidates import GraspGroup
from affgrasp_jax.grasp.filtering import Gripper, gripper_counts
from affgrasp_jax.grasp.pipeline import GraspResult

REASONS = ("success", "collides", "empty", "wrong_part")
TABLE = -1  # owner of table points


@dataclass(frozen=True)
class SuccessCriteria:
    """How a grasp is judged; lengths in metres, volumes in cubic metres."""

    spacing: float = 0.0025  # grid of the ground-truth solids
    min_target_volume: float = 5e-7  # 0.5 cm^3 of the part between the jaws (32 grid points)
    min_target_fraction: float = 0.5  # "most" of what lies between the jaws
    # Solid tolerated inside fingers, palm and corridor: about 1 mm of a finger's 1 x 2 cm face,
    # so grazing contact of the open hand (within the grid's resolution) is no collision.
    max_hand_volume: float = 2e-7
    table_margin: float = 0.12  # the table is sampled this far around the objects (a hand's reach)

    @property
    def min_target_points(self) -> int:
        """``min_target_volume`` as a count of grid points."""
        return int(np.ceil(self.min_target_volume / self.spacing**3))

    @property
    def max_hand_points(self) -> int:
        """``max_hand_volume`` as a count of grid points."""
        return int(np.floor(self.max_hand_volume / self.spacing**3))


@dataclass(frozen=True)
class GroundTruthCloud:
    """Solid grid points of a scene: ``owner[i]`` indexes ``parts`` (object index, part name),
    or is ``TABLE``."""

    points: np.ndarray
    owner: np.ndarray
    parts: tuple[tuple[int, str], ...]
    spacing: float

    def of_part(self, object_index: int, part: str) -> np.ndarray:
        """Flags of the points of ``part`` of object ``object_index``."""
        if (object_index, part) not in self.parts:
            return np.zeros(len(self.points), bool)
        return self.owner == self.parts.index((object_index, part))


def ground_truth_cloud(scene: SyntheticScene, criteria: SuccessCriteria = SuccessCriteria()) -> GroundTruthCloud:
    """The solids of ``scene``'s objects and the table top as grid points (see the module doc)."""
    s = criteria.spacing
    parts: list[tuple[int, str]] = []
    cells, owners = [], []
    for index, obj in enumerate(scene.objects):
        for part, prim, _ in obj.primitives:
            key = (index, part)
            if key not in parts:
                parts.append(key)
            low, high = prim.world_bounds()
            grid = _grid_cells(low - s, high + s, s)
            inside = prim.surface_distance((grid + 0.5) * s) <= s / 2
            cells.append(grid[inside])
            owners.append(np.full(int(inside.sum()), parts.index(key)))
    # The table under and around the objects, clipped to the table top's extent.
    reach = np.concatenate([np.stack(o.world_bounds()) for obj in scene.objects for _, o, _ in obj.primitives])
    centre, half = np.asarray(TABLE_CENTRE), np.asarray(TABLE_HALF)
    low = np.maximum(reach[:, :2].min(0) - criteria.table_margin, centre - half)
    high = np.minimum(reach[:, :2].max(0) + criteria.table_margin, centre + half)
    table = _grid_cells(np.append(low, -2 * s), np.append(high, -s / 2), s)  # z cells -2 and -1
    cells.append(table)
    owners.append(np.full(len(table), TABLE))
    cells, owners = np.concatenate(cells), np.concatenate(owners)
    # Where solids overlap (a handle entering the mug body) the first primitive listed owns the point.
    span = cells.max(0) - cells.min(0) + 1
    shifted = cells - cells.min(0)
    _, first = np.unique((shifted[:, 0] * span[1] + shifted[:, 1]) * span[2] + shifted[:, 2], return_index=True)
    first.sort()
    return GroundTruthCloud((cells[first] + 0.5) * s, owners[first], tuple(parts), s)


def _grid_cells(low: np.ndarray, high: np.ndarray, s: float) -> np.ndarray:
    """Integer cells ``k`` (M x 3) whose centres ``(k + 0.5) s`` lie in the box [low, high]."""
    lo = np.ceil(np.asarray(low) / s - 0.5).astype(np.int64)
    hi = np.floor(np.asarray(high) / s - 0.5).astype(np.int64)
    axes = [np.arange(a, b + 1) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


class JudgedGrasps:
    """What a judge says of each grasp: ``reasons`` (str), one of the judge's ``NAMES``, success first."""

    NAMES: ClassVar[tuple[str, ...]]
    reasons: np.ndarray

    @property
    def success(self) -> np.ndarray:
        return self.reasons == "success"

    def __len__(self) -> int:
        return len(self.reasons)

    def counts(self) -> dict[str, int]:
        """How many grasps have each reason."""
        return {reason: int(np.sum(self.reasons == reason)) for reason in self.NAMES}


@dataclass(frozen=True)
class GraspOutcome(JudgedGrasps):
    """Per grasp: the reason (one of ``REASONS``) and the ground-truth point counts behind it."""

    NAMES: ClassVar[tuple[str, ...]] = REASONS
    reasons: np.ndarray  # str
    hand_points: np.ndarray  # solid points in fingers, palm and corridor
    closing_points: np.ndarray  # solid points between the jaws
    target_points: np.ndarray  # of those, the target part's


def grasp_success(
    scene: SyntheticScene,
    grasps: GraspGroup | GraspResult,
    criteria: SuccessCriteria = SuccessCriteria(),
    gripper: Gripper = Gripper(),
    cloud: GroundTruthCloud | None = None,
) -> GraspOutcome:
    """Judges world-frame ``grasps`` against the scene's target part (see the module doc).

    ``cloud`` reuses a :func:`ground_truth_cloud` built with the same ``criteria``; the target
    is always the scene's own, whatever mask produced the grasps.
    """
    grasps = grasps.grasps if isinstance(grasps, GraspResult) else grasps
    cloud = ground_truth_cloud(scene, criteria) if cloud is None else cloud
    target = cloud.of_part(scene.target_index, scene.target.target_part)
    counts = gripper_counts(grasps, cloud.points, target, gripper)
    need = criteria.min_target_points
    on_target = (counts.closing_target >= need) & (
        counts.closing_target >= criteria.min_target_fraction * counts.closing
    )
    reasons = np.select(
        [counts.hand > criteria.max_hand_points, counts.closing < need, ~on_target],
        ["collides", "empty", "wrong_part"],
        "success",
    ).astype(str)
    return GraspOutcome(reasons, counts.hand, counts.closing, counts.closing_target)
