"""Tests for tasks.arm.KinovaArm in a small scene: a table plane and the arm, cloth-scene physics options."""

from __future__ import annotations

import os

# dm_control picks an OpenGL backend on import; glfw would need a display and nothing here renders.
os.environ.setdefault("MUJOCO_GL", "egl")

import math
import time

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from tasks.arm import KinovaArm

TIMESTEP = 0.005

# Corners and centre of the 0.6 m x 0.6 m cloth area.
AREA_XY = [(-0.3, -0.3), (-0.3, 0.3), (0.3, -0.3), (0.3, 0.3), (0.0, 0.0)]


def build_scene(arm: KinovaArm, angle: str | None = None) -> tuple[mjcf.RootElement, mujoco.MjModel, mujoco.MjData]:
    """Table plane at z = 0 plus the arm, with the physics options of the cloth scenes."""
    root = mjcf.RootElement(model="arm_test")
    if angle is not None:
        root.compiler.angle = angle
    root.option.timestep = TIMESTEP
    root.option.integrator = "discrete"
    root.option.solver = "CG"
    root.option.iterations = 50
    root.worldbody.add("geom", name="table", type="plane", size=(1.0, 1.0, 0.01))
    arm.attach(root)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    data = mujoco.MjData(model)
    arm.bind(model, data)
    return root, model, data


@pytest.fixture(scope="module")
def arm() -> KinovaArm:
    return KinovaArm()


@pytest.fixture(scope="module")
def scene(arm: KinovaArm) -> tuple[mjcf.RootElement, mujoco.MjModel, mujoco.MjData]:
    return build_scene(arm)


def grip_frame(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """Grip position and z-axis read from the full scene (not from the arm's private IK model)."""
    mujoco.mj_kinematics(model, data)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, KinovaArm.GRIP_BODY)
    return data.xpos[body].copy(), data.xmat[body].reshape(3, 3)[:, 2].copy()


def min_jerk_arc(p0: np.ndarray, p1: np.ndarray, height: float, duration: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity at time t of a minimum-jerk move p0 -> p1 lifted by a parabolic arc."""
    tau = min(max(t / duration, 0.0), 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    s_dot = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    up = np.array([0.0, 0.0, 1.0])
    pos = p0 + (p1 - p0) * s + up * 4 * height * s * (1 - s)
    vel = ((p1 - p0) + up * 4 * height * (1 - 2 * s)) * s_dot
    return pos, vel


def test_scene_compiles_and_steps_without_warnings(arm, scene):
    root, model, data = scene
    mujoco.mj_resetData(model, data)
    arm.home(data)
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert data.warning.number.sum() == 0
    assert data.ncon == 0  # no arm geom collides with the table or itself
    assert (model.geom_contype[model.geom_bodyid > 0] == 0).all()
    assert (model.geom_conaffinity[model.geom_bodyid > 0] == 0).all()
    # The arm held its home pose under gravity.
    home_pos = arm.grip_pos(data)
    assert home_pos[2] > 0.45
    assert np.abs(data.qvel).max() < 1e-6
    # Attaching the arm must not change the scene's options (dm_control's kinova common.xml disables
    # nativeccd) or its angle unit.
    assert model.opt.disableflags == 0
    assert root.compiler.angle is None


def test_joint_ranges_follow_the_scene_angle_unit(arm, scene):
    _, model_deg, _ = scene  # the fixture scene uses MJCF's default unit, degrees
    _, model_rad, _ = build_scene(KinovaArm(), angle="radian")
    np.testing.assert_allclose(model_deg.jnt_range, model_rad.jnt_range)
    joint_2 = mujoco.mj_name2id(model_deg, mujoco.mjtObj.mjOBJ_JOINT, "jaco_arm/joint_2")
    np.testing.assert_allclose(model_deg.jnt_range[joint_2], [0.820305, 5.462881])


@pytest.mark.parametrize("z", [0.003, 0.15])
def test_reach_puts_grip_on_targets_pointing_down(arm, scene, z):
    _, model, data = scene
    qadr = model.jnt_qposadr[[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in KinovaArm.JOINTS]]
    for x, y in AREA_XY:
        target = np.array([x, y, z])
        data.qpos[qadr] = arm.reach(target)
        pos, z_axis = grip_frame(model, data)
        assert np.linalg.norm(pos - target) < 2e-3, (target, pos)
        tilt = math.degrees(math.acos(np.clip(-z_axis[2], -1.0, 1.0)))
        assert tilt < 10.0, (target, tilt)


def test_min_jerk_carry_tracks_target(arm, scene):
    _, model, data = scene
    mujoco.mj_resetData(model, data)
    p0, p1 = np.array([-0.15, -0.15, 0.01]), np.array([0.12, 0.10, 0.01])
    duration, steps, hold = 0.6, 120, 20
    arm.move_to(data, p0)
    mujoco.mj_forward(model, data)
    assert np.linalg.norm(arm.grip_pos(data) - p0) < 2e-3

    errors = []
    for k in range(steps):
        # Target for the end of the coming step, as KinovaArm.control expects.
        pos, vel = min_jerk_arc(p0, p1, 0.10, duration, (k + 1) * TIMESTEP)
        arm.control(data, pos, vel)
        mujoco.mj_step(model, data)
        errors.append(np.linalg.norm(arm.grip_pos(data) - pos))
    for _ in range(hold):
        arm.control(data, p1, np.zeros(3))
        mujoco.mj_step(model, data)
    final = np.linalg.norm(arm.grip_pos(data) - p1)
    # The grip point read from the full scene agrees with grip_pos().
    np.testing.assert_allclose(grip_frame(model, data)[0], arm.grip_pos(data), atol=1e-9)

    print(f"\ncarry: max tracking error {max(errors) * 100:.2f} cm (step {int(np.argmax(errors))}), "
          f"error at end of carry {errors[-1] * 1e3:.2f} mm, after {hold} hold steps {final * 1e3:.3f} mm")
    assert data.warning.number.sum() == 0
    assert max(errors) < 0.025
    assert final < 2e-3


def test_arm_passes_through_cloth_without_contacts():
    """The grasp is an equality constraint: sweeping the hand through a flex cloth must not touch it."""
    arm = KinovaArm()  # its own instance, so the module fixture stays bound to the fixture scene
    root = mjcf.RootElement(model="arm_cloth_test")
    root.option.timestep = TIMESTEP
    root.option.integrator = "discrete"
    root.option.solver = "CG"
    root.option.iterations = 50
    root.worldbody.add("geom", name="table", type="plane", size=(1.0, 1.0, 0.01))
    cloth = root.worldbody.add("flexcomp", name="cloth", type="grid", dim=2, count=(8, 8, 1),
                               spacing=(0.04, 0.04, 0.04), pos=(0.0, 0.0, 0.01), radius=0.003, mass=0.06)
    cloth.contact.condim = 3
    cloth.contact.selfcollide = "auto"
    cloth.edge.equality = "true"
    arm.attach(root)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    data = mujoco.MjData(model)
    arm.bind(model, data)

    start, end = np.array([-0.2, -0.2, 0.003]), np.array([0.2, 0.2, 0.003])
    arm.move_to(data, start)
    steps = 100
    arm_geoms = np.nonzero(model.body_rootid[model.geom_bodyid] != 0)[0]
    for k in range(steps):
        frac = (k + 1) / steps
        arm.control(data, start + frac * (end - start), (end - start) / (steps * TIMESTEP))
        mujoco.mj_step(model, data)
        touching = np.isin(data.contact.geom[: data.ncon], arm_geoms).any()
        assert not touching, f"arm geom in contact at step {k}"
    assert data.ncon > 0  # the cloth does rest on the table
    assert data.warning.number.sum() == 0
    assert np.linalg.norm(arm.grip_pos(data) - end) < 0.02


def test_out_of_reach_target_raises(arm):
    with pytest.raises(ValueError, match="reach"):
        arm.reach(np.array([2.0, 2.0, 0.0]))
    # The arm still solves reachable targets afterwards.
    arm.reach(np.array([0.0, 0.0, 0.05]))


def test_step_cost(arm, scene):
    """Reports the wall time of 120 steps of the arm-only scene, with and without control(); no assert."""
    _, model, data = scene
    mujoco.mj_resetData(model, data)
    arm.move_to(data, np.array([0.0, 0.0, 0.05]))
    start = time.perf_counter()
    for _ in range(120):
        mujoco.mj_step(model, data)
    stepping = time.perf_counter() - start
    start = time.perf_counter()
    for k in range(120):
        t = (k + 1) * TIMESTEP  # a 0.1 m, 5 rad/s sway
        arm.control(data, np.array([0.1 * math.sin(5 * t), 0.0, 0.05]), np.array([0.5 * math.cos(5 * t), 0.0, 0.0]))
        mujoco.mj_step(model, data)
    controlled = time.perf_counter() - start
    print(f"\n120 steps arm-only scene: mj_step only {stepping * 1e3:.1f} ms, "
          f"with control() {controlled * 1e3:.1f} ms")
