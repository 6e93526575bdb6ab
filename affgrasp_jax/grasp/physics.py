"""Grasps executed in MuJoCo: does the target stay in the hand?

The geometric judge (:mod:`affgrasp_jax.grasp.success`) asks whether the jaws' volumes hold the
part; this one runs the grasp. The scene is built from the synthetic scene's own primitives
(boxes, cylinders, capsules and ellipsoids, which MuJoCo has natively) at their metric size, each
object a free rigid body of ``density`` with ``friction``, on the table; the gripper is a
parallel-jaw hand of the grasp config's finger sizes, a palm and two force-limited sliding fingers,
driven by a mocap body through a weld. One execution:

1. the objects settle on the table; the hand appears open (the grasp's width plus
   ``open_margin``) at the pre-grasp pose, ``pre_grasp`` behind the grasp along its approach axis;
2. it moves along the approach axis to the grasp pose and stops there (``dwell_s``);
3. the fingers close with at most ``grip_force`` each;
4. the hand lifts by ``lift`` and holds.

The outcome, in this order:

* ``"collides"``: the hand overlaps something at the pre-grasp pose, is stopped on the way in
  (``max_lag`` from its path), or pushes an object more than ``max_push``;
* ``"empty"``: the closed fingers touch no object;
* ``"wrong_part"``: the closed fingers do not both touch the target part (they hold another part,
  a distractor, or only one finger reaches the part), or what stays in the hand after the lift is
  held by another part;
* ``"dropped"``: the target part was held but the object did not come off the table, rise by
  ``min_rise`` and stay in the hand;
* ``"success"``: none of these.

MuJoCo is deterministic for a fixed model and inputs, so one grasp always gives one outcome. Like
:mod:`affgrasp_jax.grasp.success`, this module knows the synthetic scenes; the grasp pipeline
itself does not import it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

from affgrasp_jax.data.synthetic.raster import TABLE_CENTRE, TABLE_HALF
from affgrasp_jax.data.synthetic.scene import SyntheticScene
from affgrasp_jax.data.synthetic.shapes import Box, Capsule, Cylinder, Ellipsoid, Primitive
from affgrasp_jax.errors import MissingDependency
from affgrasp_jax.grasp.candidates import GraspGroup
from affgrasp_jax.grasp.filtering import Gripper
from affgrasp_jax.grasp.success import JudgedGrasps

PHYSICS_REASONS = ("success", "collides", "empty", "wrong_part", "dropped")
MAX_OPENING = 0.06  # each finger's inner face at most this far from the hand's centre plane


@dataclasses.dataclass(frozen=True)
class PhysicsCriteria:
    """The simulation and its pass marks; SI units (metres, seconds, kilograms, newtons)."""

    timestep: float = 0.002
    density: float = 400.0  # a light plastic or wooden object: 40-300 g for the catalogue's sizes
    friction: float = 1.0
    grip_force: float = 40.0  # per finger (a Franka hand holds 70 N, a Robotiq 2F-85 20-235 N)
    torsional_friction: float = 0.02  # metres: the spin friction of a rubber pad's contact patch
    open_margin: float = 0.01  # the hand opens this much wider than the grasp's width
    pre_grasp: float = 0.08  # distance behind the grasp pose the approach starts from
    lift: float = 0.10
    settle_s: float = 0.2
    approach_s: float = 0.4
    dwell_s: float = 0.1
    close_s: float = 0.4
    lift_s: float = 0.8
    hold_s: float = 0.4
    max_overlap: float = 0.002  # penetration at the pre-grasp pose that counts as a collision
    max_lag: float = 0.004  # the hand this far from the grasp pose after the approach: blocked
    max_push: float = 0.015  # an object moved this far by the approach: a collision
    min_rise: float = 0.05  # the target's rise after the lift (off the table, in the hand) that counts


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """Every geom's world pose at one phase of an execution: ``positions`` (G, 3), ``rotations`` (G, 9)."""

    phase: str
    positions: np.ndarray
    rotations: np.ndarray


@dataclasses.dataclass(frozen=True)
class PhysicsOutcome(JudgedGrasps):
    """Per grasp: the reason (one of ``PHYSICS_REASONS``) and the target's rise (metres)."""

    NAMES: ClassVar[tuple[str, ...]] = PHYSICS_REASONS
    reasons: np.ndarray
    rise: np.ndarray


def _mujoco() -> Any:
    try:
        import mujoco
    except ImportError as err:
        raise MissingDependency(
            f"the physics grasp judge needs MuJoCo ({err}): pip install mujoco (or judge=geometric)"
        ) from None
    return mujoco


def _quat(rotation: np.ndarray) -> np.ndarray:
    mujoco = _mujoco()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rotation, np.float64).reshape(-1))
    return quat


def _fmt(values: Any) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _geom(name: str, prim: Primitive, offset: np.ndarray, density: float) -> str:
    """A primitive as an MJCF geom placed relative to its body at ``offset`` (world)."""
    if isinstance(prim, Box):
        kind, size = "box", prim.half
    elif isinstance(prim, Cylinder):
        kind, size = "cylinder", (prim.radius, prim.half_height)
    elif isinstance(prim, Capsule):
        kind, size = "capsule", (prim.radius, prim.half_length)
    elif isinstance(prim, Ellipsoid):
        kind, size = "ellipsoid", prim.radii
    else:
        raise TypeError(f"no MuJoCo geom for {type(prim).__name__}")
    return (
        f'<geom name="{name}" type="{kind}" size="{_fmt(size)}" pos="{_fmt(prim.centre - offset)}" '
        f'quat="{_fmt(_quat(prim.rotation))}" density="{density:g}"/>'
    )


def scene_xml(scene: SyntheticScene, gripper: Gripper, height: float, criteria: PhysicsCriteria) -> str:
    """The MJCF of ``scene`` with a parallel-jaw hand of ``gripper``'s fingers and ``height``.

    Object ``i``'s body is ``obj{i}`` and its geoms ``obj{i}/{part}/{k}``; the hand is ``hand``
    (palm ``palm``, fingers ``finger_l`` / ``finger_r`` on slide joints, closing inwards), driven by
    the mocap body ``hand_target``. The hand's frame is the grasp's: x the approach, y the closing
    direction, z the jaws' height, its origin between the fingertips (the grasp point moved by the
    grasp's depth along the approach, as graspnet places the fingers); a finger joint's position is
    its inner face's distance from the centre plane.
    """
    fw, fl, corridor = gripper.finger_width, gripper.finger_length, gripper.corridor
    objects = []
    for index, obj in enumerate(scene.objects):
        centre = np.mean([prim.centre for _, prim, _ in obj.primitives], axis=0)
        geoms = "".join(
            _geom(f"obj{index}/{part}/{k}", prim, centre, criteria.density)
            for k, (part, prim, _) in enumerate(obj.primitives)
        )
        objects.append(f'<body name="obj{index}" pos="{_fmt(centre)}"><freejoint/>{geoms}</body>')
    (cx, cy), (hx, hy) = TABLE_CENTRE, TABLE_HALF
    finger = f'type="box" size="{_fmt((fl / 2, fw / 2, height / 2))}" mass="0.05"'
    force = f'forcerange="{-criteria.grip_force:g} {criteria.grip_force:g}" kp="1000"'
    return f"""
<mujoco model="grasp">
  <option timestep="{criteria.timestep:g}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <default><geom friction="{criteria.friction:g} {criteria.torsional_friction:g} 0.0001" condim="4"
    solref="0.004 1"/></default>
  <worldbody>
    <geom name="table" type="box" size="{_fmt((hx, hy, 0.02))}" pos="{_fmt((cx, cy, -0.02))}"/>
    {"".join(objects)}
    <body name="hand_target" mocap="true"/>
    <body name="hand" gravcomp="1">
      <freejoint/>
      <geom name="palm" type="box" size="{_fmt((fw / 2, MAX_OPENING + fw, height / 2))}"
            pos="{_fmt((-fl - fw / 2, 0, 0))}" mass="0.3"/>
      <geom name="wrist" type="box" size="{_fmt((corridor / 2, fw / 2, height / 2))}"
            pos="{_fmt((-fl - fw - corridor / 2, 0, 0))}" mass="0.1"/>
      <body name="left" gravcomp="1">
        <joint name="left" type="slide" axis="0 1 0" range="0 {MAX_OPENING:g}" damping="5"/>
        <geom name="finger_l" {finger} pos="{_fmt((-fl / 2, fw / 2, 0))}"/>
      </body>
      <body name="right" gravcomp="1">
        <joint name="right" type="slide" axis="0 -1 0" range="0 {MAX_OPENING:g}" damping="5"/>
        <geom name="finger_r" {finger} pos="{_fmt((-fl / 2, -fw / 2, 0))}"/>
      </body>
    </body>
  </worldbody>
  <equality><weld body1="hand_target" body2="hand" solref="0.02 1"/></equality>
  <contact><exclude body1="hand" body2="left"/><exclude body1="hand" body2="right"/>
           <exclude body1="left" body2="right"/></contact>
  <actuator>
    <position name="left" joint="left" {force}/>
    <position name="right" joint="right" {force}/>
  </actuator>
</mujoco>"""


class PhysicsJudge:
    """Executes grasps in one scene; build once per scene, call ``judge`` on any number of grasps."""

    def __init__(
        self,
        scene: SyntheticScene,
        gripper: Gripper = Gripper(),
        height: float = 0.02,
        criteria: PhysicsCriteria = PhysicsCriteria(),
    ):
        mujoco = _mujoco()
        self.scene, self.gripper, self.criteria = scene, gripper, criteria
        self.model = mujoco.MjModel.from_xml_string(scene_xml(scene, gripper, height, criteria))
        self.data = mujoco.MjData(self.model)
        m = self.model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
        self._fingers = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in ("finger_l", "finger_r")}
        self._hand_geoms = self._fingers | {
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("palm", "wrist")
        }
        target = f"obj{scene.target_index}/{scene.target.target_part}/"
        self._target_part = {g for g, name in enumerate(names) if name and name.startswith(target)}
        self._object_geoms = {g for g, name in enumerate(names) if name and name.startswith("obj")}
        owner = f"obj{scene.target_index}/"
        self._target_object = {g for g, name in enumerate(names) if name and name.startswith(owner)}
        self._table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        self._bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(len(scene.objects))]
        self._hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._mocap = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand_target")]
        joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in ("left", "right")]
        self._finger_joints = [(m.jnt_qposadr[j], m.jnt_dofadr[j]) for j in joints]
        self._settled = self._settle()

    def _settle(self) -> Any:
        """The objects at rest on the table, with the hand parked far above (a saved state)."""
        mujoco = _mujoco()
        mujoco.mj_resetData(self.model, self.data)
        self._place_hand(np.array([0.0, 0.0, 2.0]), np.eye(3), MAX_OPENING)
        for _ in range(self._steps(self.criteria.settle_s)):
            mujoco.mj_step(self.model, self.data)
        size = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return state

    def _steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.criteria.timestep)))

    def _place_hand(self, position: np.ndarray, rotation: np.ndarray, opening: float) -> None:
        """Hand and mocap target at a pose, both fingers' inner faces ``opening`` from the centre."""
        mujoco = _mujoco()
        m, d = self.model, self.data
        joint = m.body_jntadr[self._hand]
        qpos, dof = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
        d.qpos[qpos : qpos + 3], d.qpos[qpos + 3 : qpos + 7] = position, _quat(rotation)
        d.qvel[dof : dof + 6] = 0.0
        d.mocap_pos[self._mocap], d.mocap_quat[self._mocap] = position, _quat(rotation)
        for qpos_adr, dof_adr in self._finger_joints:
            d.qpos[qpos_adr], d.qvel[dof_adr] = opening, 0.0
        d.ctrl[:] = opening
        mujoco.mj_forward(m, d)

    def _finger_contacts(self) -> list[set[int]]:
        """Per finger, the object geoms it touches."""
        d = self.data
        touched: list[set[int]] = [set(), set()]
        fingers = sorted(self._fingers)
        for c in d.contact[: d.ncon]:
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if a in self._fingers and b in self._object_geoms and c.dist < 0.001:
                    touched[fingers.index(a)].add(b)
        return touched

    def _on_table(self, body: int) -> bool:
        """Whether any geom of ``body`` touches the table."""
        d, m = self.data, self.model
        for c in d.contact[: d.ncon]:
            pair = {c.geom1, c.geom2}
            if self._table in pair and any(m.geom_bodyid[g] == body for g in pair - {self._table}):
                return True
        return False

    def _overlap(self) -> float:
        """The deepest penetration between the hand and anything else."""
        d = self.data
        deepest = 0.0
        for c in d.contact[: d.ncon]:
            if (c.geom1 in self._hand_geoms) != (c.geom2 in self._hand_geoms):
                deepest = max(deepest, -c.dist)
        return deepest

    def _positions(self) -> np.ndarray:
        return np.array([self.data.xpos[b] for b in self._bodies])

    def judge_one(
        self, rotation: np.ndarray, translation: np.ndarray, width: float, depth: float, snapshots: list | None = None
    ) -> tuple[str, float]:
        """``(reason, target rise)`` of the grasp at pose ``(rotation, translation)`` of ``width`` and
        ``depth``. ``snapshots``, when given, receives ``Snapshot`` s of the execution's phases."""
        mujoco = _mujoco()

        def snap(phase: str) -> None:
            if snapshots is not None:
                snapshots.append(Snapshot(phase, self.data.geom_xpos.copy(), self.data.geom_xmat.copy()))

        m, d, cr = self.model, self.data, self.criteria
        mujoco.mj_setState(m, d, self._settled, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)  # the derived positions too, not the last execution's
        approach = rotation[:, 0]
        opening = min((width + cr.open_margin) / 2, MAX_OPENING)
        goal = translation + depth * approach  # the fingertips' centre
        start = goal - cr.pre_grasp * approach
        rest = self._positions()
        self._place_hand(start, rotation, opening)
        snap("pre-grasp")
        if self._overlap() > cr.max_overlap:
            return "collides", 0.0
        hand = m.jnt_qposadr[m.body_jntadr[self._hand]]
        steps = self._steps(cr.approach_s)
        for k in range(1, steps + 1):
            d.mocap_pos[self._mocap] = start + (k / steps) * cr.pre_grasp * approach
            mujoco.mj_step(m, d)
        for _ in range(self._steps(cr.dwell_s)):  # the weld's spring catches up with its target
            mujoco.mj_step(m, d)
        snap("approached")
        lag = np.linalg.norm(d.qpos[hand : hand + 3] - goal)
        pushed = np.linalg.norm(self._positions() - rest, axis=1).max()
        if lag > cr.max_lag or pushed > cr.max_push:
            return "collides", 0.0
        d.ctrl[:] = 0.0
        for _ in range(self._steps(cr.close_s)):
            mujoco.mj_step(m, d)
        snap("closed")
        touched = self._finger_contacts()
        if not (touched[0] | touched[1]):
            return "empty", 0.0
        if not all(t & self._target_part for t in touched):
            return "wrong_part", 0.0
        target = self._bodies[self.scene.target_index]
        before = float(d.xpos[target][2])
        steps = self._steps(cr.lift_s)
        for k in range(1, steps + 1):
            d.mocap_pos[self._mocap] = goal + np.array([0.0, 0.0, cr.lift * k / steps])
            mujoco.mj_step(m, d)
        for _ in range(self._steps(cr.hold_s)):
            mujoco.mj_step(m, d)
        snap("lifted")
        rise = float(d.xpos[target][2]) - before
        touched = self._finger_contacts()
        if rise < cr.min_rise or self._on_table(target) or not (touched[0] | touched[1]) & self._target_object:
            return "dropped", rise
        return ("success" if all(t & self._target_part for t in touched) else "wrong_part"), rise

    def judge(self, grasps: GraspGroup) -> PhysicsOutcome:
        """Every world-frame grasp of ``grasps``, executed from the settled scene."""
        results = [
            self.judge_one(r, t, w, depth)
            for r, t, w, depth in zip(grasps.rotation_matrices, grasps.translations, grasps.widths, grasps.depths)
        ]
        return PhysicsOutcome(
            np.array([r for r, _ in results], dtype=str).reshape(-1), np.array([x for _, x in results], float)
        )
