"""Kinova Jaco arm + hand on a short linear rail, carrying the grip point of a pick-and-place.

The arm is dm_control's ``JacoArm`` (6 revolute joints) with a ``JacoHand`` on its wrist.  It stands in
for a picker: the grasp itself is a ``connect`` equality between ``KinovaArm.GRIP_BODY`` and a cloth
vertex (the scene owns it), so every arm and hand geom has ``contype = conaffinity = 0`` and the arm
touches neither the cloth, the table nor itself.

Why a rail.  With the gripper pointing straight down, the grip point of the Jaco reaches an annulus of
horizontal radius about 0.20 .. 0.70 m around the base at z = 0.003 m (0.08 .. 0.675 m at z = 0.25 m),
measured with this module's IK.  A 0.6 m x 0.6 m square seen from a base beside it spans more than
that: from a base at (0, -0.45) the far corners are 0.81 m away, and no fixed base outside the square
fits the whole square into the annulus.  So the base sits on a prismatic carriage ("rail") that slides
along the base's facing direction, -0.15 .. +0.20 m about ``base_pos``.  The rail is not a free IK
variable: its position is a fixed linear function of how far ahead of the base the target is
(``_rail_setpoint``), which keeps the base out of the cloth area for near targets, brings it up to
0.175 m closer for far ones, and leaves a 6-joint IK for the arm.

Changes to the dm_control entities, and why:

* Actuators: dm_control's velocity servos (kv=500, ctrl limited to +-0.63 rad/s on the large joints)
  are far too slow for a 0.6 s carry, and the dm_control joints carry armature 4 / 2 kg m^2, so the
  arm needs stiff servos.  They are replaced by ``position`` actuators with ``kp`` / ``kv`` per joint
  (``_KP``, ``_KV``) and no force limit; ``control`` feeds the desired joint velocity forward through
  ``ctrl = q_des + (kv / kp) * qdot_des``, so the servo force is ``kp (q_des - q) + kv (qdot_des - qdot)``.
  The "discrete" integrator treats actuator stiffness and damping implicitly, so these gains are stable
  at timestep 0.005.  The rail has a position actuator of the same form.  The forces are not limited
  because this arm is a carrier for the grip point, not a model of the real Jaco's limits: a 0.6 s,
  0.4 m carry peaks near 1.3 m/s and needs up to about 180 N m at the large joints (mostly to
  accelerate the dm_control armature), against the real arm's 30.5 / 6.8 N m and 0.2 m/s.
* Gravity: every arm and hand body has ``gravcomp = 1`` (gravity is cancelled by a passive force), so
  the links hold themselves up without the servos carrying a steady-state load.
* Fingers: their joints and velocity actuators are removed and the fingers are frozen closed
  (``_FINGER_ANGLE``); they are visual only.
* Torque sensors added by ``JacoArm`` are removed: torque sensors make MuJoCo run
  ``mj_rnePostConstraint`` over every body each step, cloth vertex bodies included.
* ``<flag nativeccd="disable"/>`` from dm_control's ``common.xml`` is removed, because attaching a model
  merges its ``<option>`` into the scene and would silently change the cloth's collision detection.
* ``<compiler angle="radian"/>`` is removed for the same reason; joint ranges are written in the angle
  unit of the scene they are attached to (MJCF's default is degrees).

Inverse kinematics is damped least squares on a private arm-only copy of the model, so it does not
depend on the cloth state and costs a few microseconds per iteration.  The task is the grip point
position plus the grip z-axis pointing along world -z: 5 constraints on 6 joints; the remaining freedom
(spin about the vertical) is left to the minimum-norm step, which keeps it near the warm start.
"""

from __future__ import annotations

import os

# dm_control chooses an OpenGL backend when it is imported; the default (glfw) needs an X display,
# and this module never renders.
os.environ.setdefault("MUJOCO_GL", "egl")

import math
from typing import Sequence

import mujoco
import numpy as np
from dm_control import mjcf
from dm_control.entities.manipulators.kinova import JacoArm, JacoHand

_ARM_MODEL = "jaco_arm"
_HAND_MODEL = "jaco_hand"
_GRIP = "grip"
_RAIL = "rail"

# Grip point in the hand body frame: on the hand's axis, 3 mm above the lowest point of the closed
# fingertips (they reach -0.198 m), so a grip point at z = 0.003 m puts the fingertips on the table.
_GRIP_POS_IN_HAND = (0.0, 0.0, -0.195)
# Same orientation as dm_control's "gripsite": a half turn about (1, 1, 0)/sqrt(2), whose z-axis is the
# hand's -z, i.e. the approach direction from the wrist out through the fingertips.
_GRIP_QUAT_IN_HAND = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)
# Finger joint angle at which the fingers are frozen (the joint range is 0.15 open .. 1.35 closed).
_FINGER_ANGLE = 1.35

# Rail travel (m) along the base's facing direction, relative to base_pos.
_RAIL_RANGE = (-0.15, 0.20)
# The workspace this mount is built for: a square of side 2 * _AREA_HALF centred _AREA_AHEAD ahead of
# base_pos (the cloth area |x|, |y| <= 0.3 m for the default mount), grip heights _AREA_HEIGHTS.
_AREA_AHEAD = 0.45
_AREA_HALF = 0.30
_AREA_HEIGHTS = (0.003, 0.25)
# Rail setpoint s = _RAIL_SLOPE * (a - _RAIL_PIVOT), clipped to _RAIL_RANGE, where a is the target's
# distance ahead of base_pos along the facing direction.  For the default mount and the cloth area
# (a = 0.15 .. 0.75 m) this keeps the target 0.27 .. 0.58 m ahead of the base: clear of the 0.20 m
# inner limit for near targets, and the far corners (0.3 m to the side) at 0.65 m, inside the 0.675 m
# outer limit at z = 0.25 m.
_RAIL_SLOPE = 0.5
_RAIL_PIVOT = 0.40

# Servo gains, rail first (N/m, N s/m), then joints 1-3 (large actuators) and 4-6 (wrist), N m/rad and
# N m s/rad.  With the dm_control armature (4 and 2 kg m^2) and the arm's 4.3 kg on the rail they give
# natural frequencies of about 50 rad/s, damped slightly above critical: stiff enough that the lag
# from unmodelled acceleration stays at a few mm during a carry.
_KP = np.array([1.0e4, 1.0e4, 1.0e4, 1.0e4, 5.0e3, 5.0e3, 5.0e3])
_KV = np.array([4.5e2, 4.5e2, 4.5e2, 4.5e2, 2.2e2, 2.2e2, 2.2e2])

# A posture (joint_1..6, rad) of the family this module uses: joint_1 near 0 (facing the rail
# direction), elbow up, gripper down; it is the fallback IK seed when a warm start fails.
_READY_SEED = np.array([-0.18, 2.40, 4.89, 2.94, 0.76, 0.95])
# Home: rail retracted, grip point 0.5 m above the table at base_pos (0.15 m ahead of the retracted
# carriage), gripper pointing down, so the arm stands folded over its base, clear of the cloth area.
_HOME_TARGET_IN_MOUNT = np.array([0.0, 0.0, 0.5])

# IK settings.
_IK_TOL = 1e-4  # m: converge well inside the 2 mm contract
_IK_TILT_TOL = math.radians(0.5)
_REACH_TOL = 2e-3  # m: contract of reach()
_REACH_TILT_TOL = math.radians(2.0)
_IK_MAX_ITERS = 100
_IK_DAMPING = 1e-2  # DLS damping (m): bounds the step near singularities
_IK_MAX_STEP = 0.4  # rad: largest joint change per iteration; long DLS steps far from the goal overshoot
_IK_TILT_WEIGHT = 0.3  # m/rad: tilt error counts less than position error
_Z_DOWN = np.array([0.0, 0.0, -1.0])
_DLS_REGULARISER = _IK_DAMPING**2 * np.eye(5)   # added to J J^T of the five arm joints' task rows


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors, as np.cross computes it; np.cross's generality cost 45 us a call, 7 % of an
    arm-mode fold (the IK calls it three times per iteration)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _build_arm_mjcf(angle_unit: str, name: str = _ARM_MODEL) -> mjcf.RootElement:
    """Returns rail + arm + hand as one MJCF model (root named `name`), adapted as described above.

    Args:
      angle_unit: "degree" or "radian", the compiler angle unit of the model it will be attached to.
      name: the model's name, which prefixes every element when attached (two arms need two names).
    """
    arm = JacoArm(name=name)
    hand = JacoHand(name=_HAND_MODEL)

    # Fingers: freeze each finger body at _FINGER_ANGLE about its hinge (the joint's default axis, local
    # z, through the body origin), then drop joint and actuator.
    for actuator in hand.actuators:
        actuator.remove()
    for joint in hand.joints:
        if joint.axis is not None or joint.pos is not None:
            raise RuntimeError("dm_control JacoHand changed: finger hinge no longer at the body origin about z")
        finger = joint.parent
        turn = (math.cos(_FINGER_ANGLE / 2), 0.0, 0.0, math.sin(_FINGER_ANGLE / 2))
        finger.quat = _quat_mul(finger.quat, turn)
        joint.remove()
    hand.mjcf_model.find("body", "hand").add("body", name=_GRIP, pos=_GRIP_POS_IN_HAND, quat=_GRIP_QUAT_IN_HAND)
    arm.attach(hand)

    # Rail: the base body slides along the mount frame's x-axis, which attach() turns to face base_yaw.
    base = arm.mjcf_model.find("body", "b_base")
    # No track geom is drawn: it would lie in the cloth area and show up in top-down depth images.
    rail = base.insert("joint", 0, name=_RAIL, type="slide", axis=(1, 0, 0), limited=True, range=_RAIL_RANGE)

    for actuator in arm.actuators:
        actuator.remove()
    for sensor in arm.joint_torque_sensors:
        sensor.site.remove()
        sensor.remove()
    for joint, kp, kv in zip([rail, *arm.joints], _KP, _KV):
        arm.mjcf_model.actuator.add(
            "position", name=joint.name, joint=joint, kp=kp, kv=kv, ctrllimited=False, forcelimited=False)

    # exclude_attachments: visit each model once (the hand is attached inside the arm).
    for model in (arm.mjcf_model, hand.mjcf_model):
        model.option.flag.nativeccd = None
        model.compiler.angle = None
        for geom in model.find_all("geom", exclude_attachments=True):
            geom.contype = 0
            geom.conaffinity = 0
        for body in model.find_all("body", exclude_attachments=True):
            # The hand's attachment frame is listed as a body but is massless and has no gravcomp.
            if "gravcomp" in body.spec.attributes:
                body.gravcomp = 1.0
        for joint in model.find_all("joint", exclude_attachments=True):
            if joint.range is not None and joint.type != "slide" and angle_unit == "degree":
                joint.range = np.degrees(joint.range)
    return arm.mjcf_model


class KinovaArm:
    """Kinova Jaco arm + hand mounted beside the table; moves a grip point along Cartesian targets.

    Joint vectors (``reach``'s result, ``home``) are ordered as ``JOINTS``: the rail position (m), then
    the arm's joint_1 .. joint_6 (rad).
    """

    GRIP_BODY: str = f"{_ARM_MODEL}/{_HAND_MODEL}/{_GRIP}"
    JOINTS: tuple[str, ...] = (f"{_ARM_MODEL}/{_RAIL}",) + tuple(f"{_ARM_MODEL}/joint_{i}" for i in range(1, 7))
    ACTUATORS: tuple[str, ...] = JOINTS  # each position actuator is named after its joint

    def __init__(self, base_pos: Sequence[float] = (0.0, -0.45, 0.0), base_yaw: float = math.pi / 2,
                 name: str = _ARM_MODEL):
        self.name = name
        self.GRIP_BODY = f"{name}/{_HAND_MODEL}/{_GRIP}"
        self.JOINTS = (f"{name}/{_RAIL}",) + tuple(f"{name}/joint_{i}" for i in range(1, 7))
        self.ACTUATORS = self.JOINTS
        self.base_pos = np.asarray(base_pos, dtype=float).reshape(3)
        self.base_yaw = float(base_yaw)
        self._facing = np.array([math.cos(self.base_yaw), math.sin(self.base_yaw), 0.0])
        self._kp = _KP.copy()
        self._kv = _KV.copy()

        # Private arm-only model for IK.
        root = mjcf.RootElement(model="kinova_arm_only")
        self._mount(root)
        self._ik_model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
        self._ik_data = mujoco.MjData(self._ik_model)
        m = self._ik_model
        self._ik_grip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self.GRIP_BODY)
        ik_joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.JOINTS]
        # The arm-only model holds exactly these 7 joints, in order, so qpos and qvel index them directly.
        assert m.nq == m.nv == 7 and list(m.jnt_qposadr[ik_joints]) == list(range(7))
        limited = m.jnt_limited[ik_joints].astype(bool)
        self._q_low = np.where(limited, m.jnt_range[ik_joints, 0], -np.inf)
        self._q_high = np.where(limited, m.jnt_range[ik_joints, 1], np.inf)

        self._qadr: np.ndarray | None = None
        self._dofadr: np.ndarray | None = None
        self._act: np.ndarray | None = None

        # Home pose: solved once from the ready posture, with the rail fully retracted.
        self._ready = np.concatenate([[0.0], _READY_SEED])
        home_target = self._mount_to_world(_HOME_TARGET_IN_MOUNT)
        q_home, err, tilt = self._solve(home_target, np.concatenate([[_RAIL_RANGE[0]], _READY_SEED]))
        if err > _REACH_TOL or tilt > _REACH_TILT_TOL:
            raise RuntimeError(f"KinovaArm: home pose IK failed ({err * 1e3:.1f} mm)")
        self._home = q_home
        centre = self._mount_to_world(np.array([_AREA_AHEAD, 0.0, 0.10]))
        self._ready = self._ik(centre, self._ready)  # canonical fallback seed for this mount
        self._seed = self._ready.copy()

    # ----------------------------------------------------------------------------------------------
    # Model building and binding

    def _mount(self, root: mjcf.RootElement) -> None:
        angle_unit = root.compiler.angle or "degree"
        frame = root.attach(_build_arm_mjcf(angle_unit, self.name))
        frame.pos = self.base_pos
        frame.quat = (math.cos(self.base_yaw / 2), 0.0, 0.0, math.sin(self.base_yaw / 2))

    def _mount_to_world(self, p: np.ndarray) -> np.ndarray:
        left = np.array([-self._facing[1], self._facing[0], 0.0])
        return self.base_pos + p[0] * self._facing + p[1] * left + np.array([0.0, 0.0, p[2]])

    def attach(self, root: mjcf.RootElement) -> None:
        """Adds the rail, arm and hand, mounted at base_pos / base_yaw, to a scene's worldbody."""
        self._mount(root)

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Resolves joint, actuator and body ids in the compiled full scene."""
        del data  # ids live in the model; data is taken so callers bind both together
        joint_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.JOINTS])
        act_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in self.ACTUATORS])
        grip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.GRIP_BODY)
        if (joint_ids < 0).any() or (act_ids < 0).any() or grip < 0:
            raise ValueError("KinovaArm.bind: the arm is not in this model; call attach() before compiling")
        self._qadr = model.jnt_qposadr[joint_ids]
        self._dofadr = model.jnt_dofadr[joint_ids]
        self._act = act_ids

    def _bound(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._qadr is None or self._dofadr is None or self._act is None:
            raise RuntimeError("KinovaArm: call bind(model, data) first")
        return self._qadr, self._dofadr, self._act

    # ----------------------------------------------------------------------------------------------
    # Kinematics on the private arm-only model

    def _rail_setpoint(self, target: np.ndarray) -> tuple[float, float]:
        """Rail position for a target, and d(rail)/d(target) along the facing direction (0 when clipped)."""
        ahead = float((target - self.base_pos) @ self._facing)
        s = _RAIL_SLOPE * (ahead - _RAIL_PIVOT)
        if s < _RAIL_RANGE[0] or s > _RAIL_RANGE[1]:
            return float(np.clip(s, *_RAIL_RANGE)), 0.0
        return s, _RAIL_SLOPE

    def _forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grip position and grip z-axis for joint vector q (leaves the private data at q)."""
        d = self._ik_data
        d.qpos[:] = q
        mujoco.mj_kinematics(self._ik_model, d)
        return d.xpos[self._ik_grip].copy(), d.xmat[self._ik_grip].reshape(3, 3)[:, 2].copy()

    def _jacobians(self, z_axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At the last _forward(): position Jacobian (3x7), weighted tilt Jacobian (2x7), tilt basis (2x3).

        Only rotations that tilt the grip z-axis matter; spin about it is left free.  The two unit vectors
        orthogonal to z span the tilt rates.
        """
        m, d = self._ik_model, self._ik_data
        mujoco.mj_comPos(m, d)  # mj_jacBody reads cdof and subtree_com
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jacp, jacr, self._ik_grip)
        helper = np.array([1.0, 0.0, 0.0]) if abs(z_axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = _cross(z_axis, helper)
        u /= np.linalg.norm(u)
        basis = np.vstack([u, _cross(z_axis, u)])
        return jacp, _IK_TILT_WEIGHT * (basis @ jacr), basis

    def _solve(self, target: np.ndarray, seed: np.ndarray) -> tuple[np.ndarray, float, float]:
        """DLS IK over joint_1..6 with the rail held at seed[0].  Returns (q, position error m, tilt rad)."""
        q = seed.copy()
        pos_err = tilt = math.inf
        for _ in range(_IK_MAX_ITERS):
            pos, z_axis = self._forward(q)
            e_pos = target - pos
            pos_err = float(np.linalg.norm(e_pos))
            tilt = math.acos(float(np.clip(-z_axis[2], -1.0, 1.0)))
            if pos_err < _IK_TOL and tilt < _IK_TILT_TOL:
                break
            jacp, jact, basis = self._jacobians(z_axis)
            jac = np.concatenate([jacp, jact])[:, 1:]  # arm joints only; the rail is set by _rail_setpoint
            # np.cross(z, z_down) is the rotation vector turning z onto z_down (magnitude sin(tilt)).
            err = np.concatenate([e_pos, _IK_TILT_WEIGHT * (basis @ _cross(z_axis, _Z_DOWN))])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + _DLS_REGULARISER, err)
            step = float(np.max(np.abs(dq)))
            if step > _IK_MAX_STEP:
                dq *= _IK_MAX_STEP / step
            q[1:] = np.clip(q[1:] + dq, self._q_low[1:], self._q_high[1:])
        return q, pos_err, tilt

    def _ik(self, target: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """IK with the rail at its setpoint; tries the warm start, then the ready posture."""
        rail, _ = self._rail_setpoint(target)
        best: tuple[np.ndarray, float, float] | None = None
        for start in (seed, self._ready):
            q, pos_err, tilt = self._solve(target, np.concatenate([[rail], start[1:]]))
            if pos_err < _REACH_TOL and tilt < _REACH_TILT_TOL:
                return q
            if best is None or pos_err < best[1]:
                best = (q, pos_err, tilt)
        assert best is not None
        raise ValueError(
            f"target {np.round(target, 4).tolist()} is out of the arm's reach: the IK gets the grip point only "
            f"to {best[1] * 1e3:.1f} mm of it with the gripper pointing down (tilt {math.degrees(best[2]):.1f} "
            f"deg), and the contract is {_REACH_TOL * 1e3:.0f} mm; {self.reachable_region()}")

    def reachable_region(self) -> str:
        """Where the grip point reaches with the gripper pointing down, in words (used in errors)."""
        centre = self._mount_to_world(np.array([_AREA_AHEAD, 0.0, 0.0]))
        return (f"reachable region (tested): a {2 * _AREA_HALF:.1f} m x {2 * _AREA_HALF:.1f} m square centred "
                f"at {np.round(centre[:2], 3).tolist()}, sides along yaw {self.base_yaw:.3f} rad, grip heights "
                f"{_AREA_HEIGHTS[0]} .. {_AREA_HEIGHTS[1]} m above the base at {np.round(self.base_pos, 3).tolist()}")

    def warm_start(self) -> np.ndarray:
        """The IK warm start: part of the simulation's state, since it decides the next IK solution."""
        return self._seed.copy()

    def set_warm_start(self, seed: np.ndarray) -> None:
        self._seed = np.array(seed, dtype=float)

    def reach(self, target_pos: np.ndarray) -> np.ndarray:
        """IK solution (rail + 6 joint angles, see ``JOINTS``) for the grip point at target_pos, gripper down.

        Warm-starts from the last solution (``move_to`` and ``control`` set it from the simulated arm) and
        falls back to a ready posture if the warm start ends in a local minimum.

        Raises:
          ValueError: if the grip point cannot be brought within 2 mm of target_pos.
        """
        q = self._ik(np.asarray(target_pos, dtype=float).reshape(3), self._seed)
        self._seed = q
        return q.copy()

    # ----------------------------------------------------------------------------------------------
    # Acting on the full scene

    def home(self, data: mujoco.MjData) -> None:
        """Teleports the arm to the home pose (rail retracted, folded over the base) at rest."""
        qadr, dofadr, act = self._bound()
        data.qpos[qadr] = self._home
        data.qvel[dofadr] = 0.0
        data.ctrl[act] = self._home  # hold the pose: position servos at rest target it
        self._seed = self._home.copy()

    def move_to(self, data: mujoco.MjData, target_pos: np.ndarray) -> None:
        """Teleports the arm (qpos = reach(target), qvel = 0) and makes the servos hold that pose."""
        qadr, dofadr, act = self._bound()
        self._seed = data.qpos[qadr].copy()
        q = self.reach(target_pos)
        data.qpos[qadr] = q
        data.qvel[dofadr] = 0.0
        data.ctrl[act] = q

    def control(self, data: mujoco.MjData, target_pos: np.ndarray, target_vel: np.ndarray) -> None:
        """Writes data.ctrl so the grip point tracks a moving target; call once per step before mj_step.

        Pass the target (position, velocity) for the end of the coming step, time data.time + timestep:
        the servos pull the arm toward it during that step.  Holding still is target_vel = 0.
        q_des is the IK solution for target_pos, warm-started from the current joints; qdot_des maps
        target_vel through the arm Jacobian at q_des (after the rail's share of it); the servos get
        ``q_des + (kv / kp) * qdot_des``.
        """
        qadr, _, act = self._bound()
        target = np.asarray(target_pos, dtype=float).reshape(3)
        velocity = np.asarray(target_vel, dtype=float).reshape(3)
        q_des = self._ik(target, data.qpos[qadr].copy())
        self._seed = q_des
        if not velocity.any():
            # Holding still: the feed-forward below is exactly zero, so skip its Jacobian (a quarter of
            # an arm-mode fold's steps are holds and settles).
            data.ctrl[act] = q_des
            return

        _, rail_rate = self._rail_setpoint(target)
        rail_vel = rail_rate * float(velocity @ self._facing)
        _, z_axis = self._forward(q_des)
        jacp, jact, _ = self._jacobians(z_axis)
        # Grip velocity = jacp[:, 0] * rail_vel + jacp[:, 1:] @ qdot_arm; keep the tilt rate at zero.
        jac = np.concatenate([jacp, jact])[:, 1:]
        rhs = np.concatenate([velocity - jacp[:, 0] * rail_vel, np.zeros(2)])
        qdot_arm = jac.T @ np.linalg.solve(jac @ jac.T + _DLS_REGULARISER, rhs)
        qdot_des = np.concatenate([[rail_vel], qdot_arm])
        data.ctrl[act] = q_des + (self._kv / self._kp) * qdot_des

    def grip_pos(self, data: mujoco.MjData) -> np.ndarray:
        """World position of the grip point for the arm's current joints in data.

        Computed from data.qpos on the arm-only model rather than read from data.xpos, which mj_step
        leaves at the positions from before its integration (one step stale).
        """
        qadr, _, _ = self._bound()
        pos, _ = self._forward(data.qpos[qadr])
        return pos
