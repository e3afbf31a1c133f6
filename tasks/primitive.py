"""The pick-and-place primitive: approach, grasp, lift, carry, lower, release, settle.

Grasping works as in SoftGym: a `connect` equality ties the gripper to the cloth vertex nearest the pick
point, if one lies within `grasp_threshold_m`. The robot's geoms never collide with the cloth, so
free-space motions (approach before the grasp, retreat after the release) cannot move the cloth and are
solved kinematically; everything the cloth feels is simulated step by step.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from tasks.metrics import edge_strain
from tasks.scene import MAX_ACTION_HEIGHT_M, WORKSPACE_HALF_M, Scene


class InvalidActionError(ValueError):
    """The action cannot be executed (not finite, outside the workspace, out of the arm's reach)."""


class UnstableSimulationError(RuntimeError):
    """MuJoCo raised a warning (e.g. bad QACC) during the primitive: the state is not trustworthy."""


@dataclass(frozen=True)
class PickPlace:
    """One action: grasp the cloth at `pick`, put that point down at `place` (world metres)."""
    pick: np.ndarray
    place: np.ndarray
    lift_m: float | None = None   # apex of the carry above the straight rise; None: half the fold distance

    def validated(self) -> "PickPlace":
        pick = np.asarray(self.pick, dtype=np.float64).reshape(-1)
        place = np.asarray(self.place, dtype=np.float64).reshape(-1)
        for name, point in (("pick", pick), ("place", place)):
            if point.shape != (3,) or not np.all(np.isfinite(point)):
                raise InvalidActionError(f"{name} point must be 3 finite numbers (x, y, z in metres), got {point!r}")
            if np.any(np.abs(point[:2]) > WORKSPACE_HALF_M) or not 0.0 <= point[2] <= MAX_ACTION_HEIGHT_M:
                raise InvalidActionError(
                    f"{name} point {np.round(point, 4).tolist()} is outside the workspace: accepted "
                    f"|x|, |y| <= {WORKSPACE_HALF_M} m and 0 <= z <= {MAX_ACTION_HEIGHT_M} m")
        lift = self.lift_m
        if lift is not None and not (np.isfinite(lift) and 0.0 < lift <= MAX_ACTION_HEIGHT_M):
            raise InvalidActionError(f"lift must be in (0, {MAX_ACTION_HEIGHT_M}] m, got {lift!r}")
        return PickPlace(pick, place, None if lift is None else float(lift))


@dataclass(frozen=True)
class PrimitiveConfig:
    grasp_threshold_m: float = 0.02
    grasp_radius_m: float = 0.0        # pinch every vertex within this distance of the grasped one
    carry_speed_m_s: float = 0.5        # mean speed along the arc; 0.8 is 30 % faster but overstretches (39 %) a triangle fold
    min_carry_s: float = 0.35
    place_clearance_m: float = 0.006    # lower the grasped vertex onto, not into, the layer beneath
    min_lift_m: float = 0.03            # the apex of a very short carry (the default apex is the fold radius)
    stack_radius_m: float = 0.02        # the cloth within this distance (top-down) of the place point is "beneath"
    hold_steps: int = 10                # let the cloth follow before opening
    settle_speed_m_s: float = 0.03      # at rest once every vertex is slower than this ...
    settle_quiet_steps: int = 5         # ... for this many consecutive steps
    max_settle_steps: int = 400


@dataclass
class PrimitiveReport:
    grasped_vertex: int | None
    sim_steps: int
    settle_steps: int
    wall_s: float
    max_edge_strain: float               # max over carry steps of |length / rest length - 1|


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def carry_path(start: np.ndarray, end: np.ndarray, lift_m: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (steps, 3) of the carry; the velocity is per unit of step index.

    The grasped point turns about the fold line (the perpendicular bisector of start and end, seen from
    above) on a half ellipse, with a minimum-jerk angle: horizontally ``mid + half * cos(angle)``, vertically
    ``lift_m * sin(angle)`` over a straight rise from start to end height. With ``lift_m`` equal to half the
    fold distance it is a half circle: the flap turns over like a page, taut, and lies down flat. A lower
    arc (the sine bump over a straight line used before) brought the flap's tip closer to the fold line
    than the flap is long: the flap buckled, dragged the cloth it should leave (6 mm in a triangle fold)
    and lay down as a tent (a towel's second diagonal fold ended 5 cm high).
    """
    s = _min_jerk(np.linspace(0.0, 1.0, steps + 1)[1:])
    angle = np.pi * s
    mid = 0.5 * (start + end)
    half = 0.5 * (start - end)
    path = mid + half * np.cos(angle)[:, None]
    path[:, 2] = start[2] + (end[2] - start[2]) * s + lift_m * np.sin(angle)
    velocity = np.gradient(path, axis=0)
    return path, velocity


def fold_radius(start: np.ndarray, end: np.ndarray) -> float:
    """Half the top-down distance of a carry: the apex of the default (half-circle) carry."""
    return 0.5 * float(np.linalg.norm(np.asarray(end)[:2] - np.asarray(start)[:2]))


def execute(scene: Scene, action: PickPlace, default_lift_m: float, rest_lengths: np.ndarray,
            edges: np.ndarray, config: PrimitiveConfig = PrimitiveConfig(),
            on_step: Callable[[int], None] | None = None) -> PrimitiveReport:
    """Runs one pick-and-place on the scene; raises UnstableSimulationError on a simulator warning.

    `on_step(k)` is called after every physics step k (for recording videos; keep it None when timing).
    """
    import mujoco

    started = time.perf_counter()
    action = action.validated()
    model, data = scene.model, scene.data
    if scene.arm is not None:
        try:
            scene.arm.reach(action.pick)
            scene.arm.reach(action.place + [0.0, 0.0, config.place_clearance_m])
        except ValueError as error:
            raise InvalidActionError(str(error)) from error
    warnings_before = [w.number for w in data.warning]

    positions = scene.cloth_positions()
    distances = np.linalg.norm(positions - action.pick, axis=1)
    vertex = int(np.argmin(distances))
    if distances[vertex] > config.grasp_threshold_m:
        # Nothing within reach of the fingers: the gripper closes on air and the cloth stays as it is.
        return PrimitiveReport(None, 0, 0, time.perf_counter() - started, 0.0)

    start = positions[vertex]
    end = action.place.copy()
    # Lower onto whatever already lies at the place point, as a gripper that stops on contact would:
    # pressing a folded flap into a stack of layers overstretched it (38 % strain).
    end[2] = max(end[2], 0.0, _stack_top(positions, end, config.stack_radius_m)) + config.place_clearance_m
    if action.lift_m is None:
        lift = min(max(fold_radius(start, end), config.min_lift_m), MAX_ACTION_HEIGHT_M - max(start[2], end[2]))
    else:
        lift = action.lift_m
    radius = fold_radius(start, end)
    # Length of the half ellipse (Ramanujan's approximation), at the mean carry speed.
    a, b = max(radius, 1e-6), max(lift, 1e-6)
    arc_length = 0.5 * np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
    steps = int(np.ceil(max(config.min_carry_s, arc_length / config.carry_speed_m_s) / model.opt.timestep))
    path, velocity = carry_path(start, end, lift, steps)
    velocity /= model.opt.timestep

    _move_gripper(scene, start, np.zeros(3), teleport=True)
    _close_fingers(scene, positions, vertex, config.grasp_radius_m)

    sim_steps = 0
    max_strain = 0.0
    for target, target_velocity in zip(path, velocity):
        _move_gripper(scene, target, target_velocity)
        mujoco.mj_step(model, data)
        sim_steps += 1
        if on_step is not None:
            on_step(sim_steps)
        strain = edge_strain(data.xpos[scene.vertex_body_ids], edges, rest_lengths)
        max_strain = max(max_strain, float(strain.max()))
        check_stable(data, warnings_before)
    for _ in range(config.hold_steps):
        _move_gripper(scene, end, np.zeros(3))
        mujoco.mj_step(model, data)
        sim_steps += 1
    check_stable(data, warnings_before)
    data.eq_active[scene.grasp_eq_ids] = 0

    settle_steps, quiet = 0, 0
    dof = model.body_dofadr[scene.vertex_body_ids][:, None] + np.arange(3)
    while settle_steps < config.max_settle_steps and quiet < config.settle_quiet_steps:
        if scene.arm is not None:
            scene.arm.control(data, end, np.zeros(3))
        mujoco.mj_step(model, data)
        settle_steps += 1
        if on_step is not None:
            on_step(sim_steps + settle_steps)
        speed = np.linalg.norm(data.qvel[dof], axis=1).max()
        quiet = quiet + 1 if speed < config.settle_speed_m_s else 0
    check_stable(data, warnings_before)
    if scene.arm is not None:
        scene.arm.home(data)
    # After mj_step the positions MuJoCo reports lag the state by one step; a forward pass makes what the
    # oracle and the metrics read a function of the state alone, so a restored state reads the same.
    mujoco.mj_forward(model, data)
    return PrimitiveReport(vertex, sim_steps + settle_steps, settle_steps, time.perf_counter() - started, max_strain)


def _close_fingers(scene: Scene, positions: np.ndarray, vertex: int, radius_m: float) -> None:
    """Pinches the cloth: the grasped vertex and every vertex within `radius_m` of it (all layers of a
    stack there) are held at their current offsets from the gripper, as a parallel gripper's pads hold a
    patch. One held vertex lets the cloth pivot about it: a two-layer flap hung from one vertex turned
    and crumpled in a triangle fold."""
    import mujoco

    model, data = scene.model, scene.data
    mujoco.mj_kinematics(model, data)   # the gripper was just moved: bring its pose up to date
    distance = np.linalg.norm(positions - positions[vertex], axis=1)
    patch = [vertex] + [int(v) for v in np.argsort(distance, kind="stable")
                        if v != vertex and distance[v] <= radius_m][:len(scene.grasp_eq_ids) - 1]
    grip_pos = data.xpos[scene.gripper_body_id]
    grip_rot = data.xmat[scene.gripper_body_id].reshape(3, 3)
    for eq_id, v in zip(scene.grasp_eq_ids, patch):
        model.eq_obj2id[eq_id] = scene.vertex_body_ids[v]
        # Anchors: the vertex's offset in the gripper's frame, and the vertex body's origin (data[3:6]);
        # never the compile-time ones, which would pull the vertex somewhere else.
        model.eq_data[eq_id, :3] = grip_rot.T @ (positions[v] - grip_pos)
        model.eq_data[eq_id, 3:6] = 0.0
        data.eq_active[eq_id] = 1


def _stack_top(positions: np.ndarray, point: np.ndarray, radius_m: float) -> float:
    """Height of the highest cloth vertex within `radius_m` of `point` seen from above (0 if none)."""
    near = np.linalg.norm(positions[:, :2] - point[:2], axis=1) < radius_m
    return float(positions[near, 2].max()) if near.any() else 0.0


def _move_gripper(scene: Scene, target: np.ndarray, velocity: np.ndarray, teleport: bool = False) -> None:
    if scene.arm is None:
        scene.data.mocap_pos[scene.mocap_id] = target
    elif teleport:
        import mujoco
        scene.arm.move_to(scene.data, target)
        mujoco.mj_forward(scene.model, scene.data)
    else:
        scene.arm.control(scene.data, target, velocity)


def check_stable(data, warnings_before: list[int]) -> None:
    """Raises UnstableSimulationError if any MuJoCo warning count grew (MuJoCo resets silently on NaN)."""
    import mujoco
    for index, (before, warning) in enumerate(zip(warnings_before, data.warning)):
        if warning.number > before:
            name = mujoco.mjtWarning(index).name
            raise UnstableSimulationError(f"unstable simulation: MuJoCo warning {name} at t={data.time:.3f} s")
