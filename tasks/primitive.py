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


SETTLE_QUANTILE = 0.95


@dataclass(frozen=True)
class PrimitiveConfig:
    grasp_threshold_m: float = 0.02
    grasp_radius_m: float = 0.0        # pinch every vertex within this distance of the grasped one
    # Mean speed along the arc. At 0.5 m/s a two-handed trouser-leg fold came down so fast that 20-39 % of
    # the leg ended under the other leg's edge (no continuous collision detection for flex); 0.3 m/s: 0-3 %.
    # A family may carry slower (tasks.families: the half fold at 0.25 m/s, the trousers at 0.3).
    carry_speed_m_s: float = 0.4
    min_carry_s: float = 0.35
    # How far above the layer beneath the grasped vertex is let go: 3 radii, 3 mm above resting on it.
    # From 4 radii (12 mm) a trouser fold could end 69 mm high; from 2 radii a two-handed half fold pressed
    # 12 % of its flap into the layer beneath (picker, instance 1; measured with the settle rule below).
    place_clearance_m: float = 0.009
    min_lift_m: float = 0.03            # the apex of a very short carry (the default apex: apex_scale x fold radius)
    apex_scale: float = 1.0             # the default apex as a fraction of the fold radius (1: a half circle)
    stack_radius_m: float = 0.02        # the cloth within this distance (top-down) of the place point is "beneath"
    hold_s: float = 0.05                # let the cloth follow before opening
    settle_speed_m_s: float = 0.03      # at rest once 95 % of the vertices are slower than this,
    settle_max_speed_m_s: float = 0.1   # none is faster than this (see settle) ...
    settle_quiet_s: float = 0.025       # ... for this long without a break
    max_settle_s: float = 2.0


@dataclass
class PrimitiveReport:
    grasped_vertex: int | None
    sim_steps: int
    settle_steps: int
    wall_s: float
    max_edge_strain: float               # max over carry steps of |length / rest length - 1|
    grasped_vertices: tuple[int, ...] = ()   # one per hand that grasped cloth
    # Per grasping hand: how far (top-down) its grasped vertex lies from the hand's place point once the
    # cloth has settled. It is within millimetres when the fingers open; what it gains after is the cloth
    # sliding or springing back on its own.
    settled_offsets_m: tuple[float, ...] = ()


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


@dataclass(frozen=True)
class TwoHanded:
    """Two pick-and-places carried out at once, one per hand, as the paper's two pickers do."""
    first: PickPlace
    second: PickPlace

    @property
    def hands(self) -> tuple[PickPlace, PickPlace]:
        return self.first, self.second

    def validated(self) -> "TwoHanded":
        return TwoHanded(self.first.validated(), self.second.validated())


Action = PickPlace | TwoHanded


def hands_of(action: Action) -> tuple[PickPlace, ...]:
    """The validated pick-and-places of an action, one per hand used."""
    if isinstance(action, TwoHanded):
        return action.validated().hands
    if isinstance(action, PickPlace):
        return (action.validated(),)
    raise InvalidActionError(f"an action is a PickPlace or a TwoHanded, got {type(action).__name__}")


@dataclass
class _Carry:
    hand: object
    vertex: int
    start: np.ndarray
    end: np.ndarray
    lift_m: float
    path: np.ndarray | None = None
    velocity: np.ndarray | None = None


def execute(scene: Scene, action: Action, config: PrimitiveConfig = PrimitiveConfig(),
            on_step: Callable[[int], None] | None = None) -> PrimitiveReport:
    """Runs one pick-and-place (or two at once) on the scene; raises UnstableSimulationError on a
    simulator warning and InvalidActionError, before anything moves, for an action it cannot carry out.

    `on_step(k)` is called after every physics step k (for recording videos; keep it None when timing).
    """
    import mujoco

    started = time.perf_counter()
    moves = hands_of(action)
    # A one-handed move is hand 0's; of two, hand 0 (the near side) takes the pick nearer to it.
    if len(moves) == 2 and moves[1].pick[1] < moves[0].pick[1]:
        moves = (moves[1], moves[0])
    model, data = scene.model, scene.data
    for hand, move in zip(scene.hands, moves):
        if hand.arm is not None:
            try:
                hand.arm.reach(move.pick)
                hand.arm.reach(move.place + [0.0, 0.0, config.place_clearance_m])
            except ValueError as error:
                raise InvalidActionError(str(error)) from error
    warnings_before = [w.number for w in data.warning]

    positions = scene.cloth_positions()
    carries: list[_Carry] = []
    for hand, move in zip(scene.hands, moves):
        distances = np.linalg.norm(positions - move.pick, axis=1)
        vertex = int(np.argmin(distances))
        if distances[vertex] > config.grasp_threshold_m or any(c.vertex == vertex for c in carries):
            continue   # nothing within reach of these fingers: the hand closes on air
        start, end = positions[vertex], move.place.copy()
        # Lower onto whatever already lies at the place point, as a gripper that stops on contact would:
        # pressing a folded flap into a stack of layers overstretched it (38 % strain).
        end[2] = max(end[2], 0.0, _stack_top(positions, end, config.stack_radius_m)) + config.place_clearance_m
        if move.lift_m is None:
            lift = min(max(config.apex_scale * fold_radius(start, end), config.min_lift_m),
                       MAX_ACTION_HEIGHT_M - max(start[2], end[2]))
        else:
            lift = move.lift_m
        carries.append(_Carry(hand, vertex, start, end, lift))
    if not carries:
        return PrimitiveReport(None, 0, 0, time.perf_counter() - started, 0.0)

    # Both hands move in step, for as long as the longer carry takes at the mean carry speed.
    duration = max(_arc_length(c.start, c.end, c.lift_m) for c in carries) / config.carry_speed_m_s
    steps = int(np.ceil(max(config.min_carry_s, duration) / model.opt.timestep))
    for c in carries:
        c.path, c.velocity = carry_path(c.start, c.end, c.lift_m, steps)
        c.velocity /= model.opt.timestep
        _move_gripper(scene, c.hand, c.start, np.zeros(3), teleport=True)
    for c in carries:
        _close_fingers(scene, c.hand, positions, c.vertex, config.grasp_radius_m)

    sim_steps = 0
    max_strain = 0.0
    for k in range(steps):
        for c in carries:
            _move_gripper(scene, c.hand, c.path[k], c.velocity[k])
        mujoco.mj_step(model, data)
        sim_steps += 1
        if on_step is not None:
            on_step(sim_steps)
        max_strain = max(max_strain, scene.max_edge_strain())
        check_stable(scene, warnings_before)
    dt = model.opt.timestep
    for _ in range(steps_for(config.hold_s, dt)):
        for c in carries:
            _move_gripper(scene, c.hand, c.end, np.zeros(3))
        mujoco.mj_step(model, data)
        sim_steps += 1
    check_stable(scene, warnings_before)
    data.eq_active[scene.grasp_eq_ids] = 0

    def hold_hands() -> None:
        for c in carries:
            if c.hand.arm is not None:
                c.hand.arm.control(data, c.end, np.zeros(3))

    settle_steps = settle(scene, config, config.max_settle_s, hold_hands,
                          None if on_step is None else (lambda k: on_step(sim_steps + k)))
    check_stable(scene, warnings_before)
    for arm in scene.arms:
        arm.home(data)
    # After mj_step the positions MuJoCo reports lag the state by one step; a forward pass makes what the
    # oracle and the metrics read a function of the state alone, so a restored state reads the same.
    mujoco.mj_forward(model, data)
    settled = scene.cloth_positions()
    offsets = tuple(float(np.linalg.norm(settled[c.vertex, :2] - c.end[:2])) for c in carries)
    return PrimitiveReport(carries[0].vertex, sim_steps + settle_steps, settle_steps, time.perf_counter() - started,
                           max_strain, tuple(c.vertex for c in carries), offsets)


def settle(scene: Scene, config: PrimitiveConfig, max_s: float, before_step: Callable[[], None] = lambda: None,
           on_step: Callable[[int], None] | None = None) -> int:
    """Steps the simulation until the cloth is at rest (at most `max_s`); returns the number of steps.

    At rest: 95 % of the vertices slower than `settle_speed_m_s` and none faster than
    `settle_max_speed_m_s`, for `settle_quiet_s` on end. The percentile, because in a stack a few
    vertices chatter against the layer beneath at a few cm/s (sub-millimetre motion) for ever, and a
    maximum alone kept every trouser fold settling for the whole limit; the cap, because the percentile
    alone let a trouser hem corner that sprang up after release still move at 0.4 m/s when the move was
    declared done, so the next move (and the score) read a cloth in mid-air.
    """
    import mujoco

    model, data = scene.model, scene.data
    dof = model.body_dofadr[scene.vertex_body_ids][:, None] + np.arange(3)
    dt = model.opt.timestep
    max_steps, quiet_needed = steps_for(max_s, dt), steps_for(config.settle_quiet_s, dt)
    steps, quiet = 0, 0
    while steps < max_steps and quiet < quiet_needed:
        before_step()
        mujoco.mj_step(model, data)
        steps += 1
        if on_step is not None:
            on_step(steps)
        speed = np.linalg.norm(data.qvel[dof], axis=1)
        at_rest = np.quantile(speed, SETTLE_QUANTILE) < config.settle_speed_m_s and speed.max() < config.settle_max_speed_m_s
        quiet = quiet + 1 if at_rest else 0
    return steps


def steps_for(duration_s: float, timestep_s: float) -> int:
    """Whole physics steps covering a duration (at least one), so durations mean the same at any timestep."""
    return max(1, int(round(duration_s / timestep_s)))


def _arc_length(start: np.ndarray, end: np.ndarray, lift_m: float) -> float:
    """Length of the carry's half ellipse (Ramanujan's approximation)."""
    a, b = max(fold_radius(start, end), 1e-6), max(lift_m, 1e-6)
    return float(0.5 * np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b))))


def _close_fingers(scene: Scene, hand, positions: np.ndarray, vertex: int, radius_m: float) -> None:
    """Pinches the cloth: the grasped vertex and every vertex within `radius_m` of it (all layers of a
    stack there) are held at their current offsets from the gripper, as a parallel gripper's pads hold a
    patch (radius 0, the default: the vertex alone, as SoftGym's pickers do)."""
    import mujoco

    model, data = scene.model, scene.data
    mujoco.mj_kinematics(model, data)   # the gripper was just moved: bring its pose up to date
    distance = np.linalg.norm(positions - positions[vertex], axis=1)
    patch = [vertex] + [int(v) for v in np.argsort(distance, kind="stable")
                        if v != vertex and distance[v] <= radius_m][:len(hand.eq_ids) - 1]
    grip_pos = data.xpos[hand.body_id]
    grip_rot = data.xmat[hand.body_id].reshape(3, 3)
    for eq_id, v in zip(hand.eq_ids, patch):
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


def _move_gripper(scene: Scene, hand, target: np.ndarray, velocity: np.ndarray, teleport: bool = False) -> None:
    if hand.arm is None:
        scene.data.mocap_pos[hand.mocap_id] = target
    elif teleport:
        import mujoco
        hand.arm.move_to(scene.data, target)
        mujoco.mj_forward(scene.model, scene.data)
    else:
        hand.arm.control(scene.data, target, velocity)


# Deeper than any contact can press a vertex into the table (its radius is 3 mm): the cloth went through it.
TABLE_TUNNEL_M = 0.01


def check_stable(scene: Scene, warnings_before: list[int]) -> None:
    """Raises UnstableSimulationError if any MuJoCo warning count grew (MuJoCo resets silently on NaN), or if
    the cloth is not finite or has passed through the table: MuJoCo 4.1 can diverge that way without a
    warning (a stiff cloth at a 40 ms step sank 11 cm below the table during the reset)."""
    import mujoco
    data = scene.data
    for index, (before, warning) in enumerate(zip(warnings_before, data.warning)):
        if warning.number > before:
            name = mujoco.mjtWarning(index).name
            raise UnstableSimulationError(f"unstable simulation: MuJoCo warning {name} at t={data.time:.3f} s")
    heights = data.xpos[scene.vertex_body_ids, 2]
    lowest = int(np.argmin(heights)) if np.all(np.isfinite(heights)) else None
    if lowest is None or heights[lowest] < -TABLE_TUNNEL_M:
        where = "a cloth position is not finite" if lowest is None else \
            f"vertex {lowest} is {-heights[lowest]:.3f} m below the table top"
        raise UnstableSimulationError(f"unstable simulation: the cloth went through the table ({where}) "
                                      f"at t={data.time:.3f} s")
