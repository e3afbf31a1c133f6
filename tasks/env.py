"""The folding environment: one task instance, stepped one pick-and-place at a time (dm_env TimeStep style).

    env = tasks.load("corner", instance=3, split="seen", mode="picker")
    timestep = env.reset()
    while not timestep.last():
        action = env.oracle_action() if env.actor() == "oracle" else my_policy(timestep.observation)
        timestep = env.step(action)

Every instance is drawn from its own seed stream (evaluation and training streams are disjoint, so no
evaluated cloth was ever demonstrated): same spec, same cloth states, bit for bit.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import dm_env
import numpy as np

from tasks import instructions as instruction_sets
from tasks.camera import cloth_mask, visible_point_cloud
from tasks.cloth import ClothMesh, make_cloth
from tasks.families import Move, SubTask, check_split, get_family, policy_acts
from tasks.metrics import mean_particle_error
from tasks.primitive import (Action, InvalidActionError, PickPlace, PrimitiveConfig, PrimitiveReport, TwoHanded,
                             UnstableSimulationError, check_stable, execute, settle)
from tasks.names import CUSTOM_SPLIT, FAMILY_IDS, MODES, SPLITS, STREAMS as STREAM_NAMES
from tasks.scene import Scene, SceneConfig
from tasks.specs import Observation, action_spec, observation_spec, to_action

STREAMS = {name: index for index, name in enumerate(STREAM_NAMES)}   # a stream's index keys its seeds
SETTLE_AT_RESET_S = 0.3       # at most this long for the cloth to come to rest on the table before the first observation
TRAIN_SHIFT_M = 0.02
PLACE_MARGIN_M = 0.015       # the oracle stops this short of a target on the outline it would put a keypoint on


@dataclass(frozen=True)
class TaskSpec:
    """Everything that determines an episode's initial state and instructions."""
    family: str
    instance: int
    split: str = "seen"
    mode: str = "arm"
    seed: int = 0
    stream: str = "eval"

    def __post_init__(self) -> None:
        get_family(self.family)
        if self.split != CUSTOM_SPLIT:
            check_split(self.split)
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; accepted: {', '.join(MODES)}")
        if self.stream not in STREAMS:
            raise ValueError(f"unknown stream {self.stream!r}; accepted: {', '.join(STREAMS)}")
        if int(self.instance) < 0 or int(self.seed) < 0:
            raise ValueError(f"instance and seed must be >= 0, got {self.instance} and {self.seed}")

    def rng(self, purpose: int, *extra: int) -> np.random.Generator:
        """An independent generator per (seed, stream, family, instance, purpose)."""
        key = (STREAMS[self.stream], FAMILY_IDS.index(self.family), int(self.instance), purpose, *extra)
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(self.seed), spawn_key=key)))


@dataclass(frozen=True)
class PlannedStep:
    """One environment step: one move, or two at once (one per hand) in a two-handed sub-task."""
    subtask: SubTask
    move_index: int      # the step's index within its sub-task (SubTask.steps)
    actor: str           # "policy" | "oracle"
    instruction: str

    @property
    def moves(self) -> tuple[Move, ...]:
        return self.subtask.steps[self.move_index]

    @property
    def last_of_subtask(self) -> bool:
        return self.move_index == len(self.subtask.steps) - 1


@dataclass(frozen=True)
class SimState:
    """A saved simulator state (MuJoCo's full integration state plus every arm's IK warm start)."""
    physics: np.ndarray
    arm_seeds: tuple[np.ndarray, ...]


@dataclass
class StepRecord:
    step: int
    subtask: str
    actor: str
    instruction: str
    action: Action               # validated
    report: PrimitiveReport


def draw_cloth(spec: TaskSpec) -> tuple[ClothMesh, float, tuple[float, float]]:
    """The instance's cloth, posed: proportions, rotation (deg) and, for training only, a shift."""
    family = get_family(spec.family)
    rng = spec.rng(0)
    cloth = make_cloth(family.cloth_kind, rng)
    angle = float(rng.uniform(*family.rotation_deg))
    shift = tuple(rng.uniform(-TRAIN_SHIFT_M, TRAIN_SHIFT_M, 2)) if spec.stream == "train" else (0.0, 0.0)
    return cloth.transformed(np.radians(angle), shift), angle, shift


def custom_subtasks(family: str, custom: tuple[instruction_sets.Instruction, ...]) -> tuple[str, ...]:
    """The family's sub-tasks that a custom instruction file has lines for, in the family's order."""
    covered = {i.subtask for i in custom if i.family == family}
    return tuple(s for s in get_family(family).subtasks if s in covered)


def plan_episode(spec: TaskSpec, custom: tuple[instruction_sets.Instruction, ...] | None = None) -> list[PlannedStep]:
    """Who executes which move, with which instruction (docs/reference.md §2).

    With a custom instruction file, instance i of a family is planned around the i-th of the sub-tasks
    the file covers (cyclically), in a sequence that contains it, and each sub-task with lines takes
    line (i // covered) % lines: every line is evaluated once the instances reach the file's size.
    """
    family = get_family(spec.family)
    if custom is not None:
        covered = custom_subtasks(spec.family, custom)
        if not covered:
            raise ValueError(f"the instruction file has no line for family {spec.family!r}")
        subtasks = family.draw_sequence_containing(covered[int(spec.instance) % len(covered)], spec.rng(1))
        round_ = int(spec.instance) // len(covered)
    else:
        subtasks = family.draw_sequence("seen" if spec.split == CUSTOM_SPLIT else spec.split, spec.rng(1))
    rng = spec.rng(2, 0 if spec.split == CUSTOM_SPLIT else 1 + SPLITS.index(spec.split))
    plan = []
    for subtask in subtasks:
        if custom is not None:
            options = tuple(i for i in custom if i.family == spec.family and i.subtask == subtask.id)
            text = options[round_ % len(options)].text if options else None
        elif policy_acts(subtask.role, spec.split):
            options = instruction_sets.instructions_for(spec.family, subtask.id, spec.split)
            text = options[int(rng.integers(len(options)))].text
        else:
            options = ()
        if options:
            actor = "policy"
        else:
            actor, text = "oracle", instruction_sets.canonical_instruction(spec.family, subtask.id)
        plan.extend(PlannedStep(subtask, k, actor, text) for k in range(len(subtask.steps)))
    return plan


class FoldingEnv(dm_env.Environment):
    """One task instance. `reset` builds the scene; `step` executes one pick-and-place."""

    def __init__(self, spec: TaskSpec, scene_config: SceneConfig = SceneConfig(),
                 primitive_config: PrimitiveConfig | None = None,
                 custom_instructions: tuple[instruction_sets.Instruction, ...] | None = None,
                 reference_states: list[np.ndarray] | None = None, plan: Sequence[PlannedStep] | None = None,
                 render_observations: bool = True):
        self.spec = spec
        self.family = get_family(spec.family)
        self.scene_config = scene_config
        # None: each sub-task's own carry (tasks.families); a config given here serves every step instead.
        self.primitive_config = PrimitiveConfig() if primitive_config is None else primitive_config
        self._primitive_chosen = primitive_config is not None
        # `plan`: the episode's plan_episode(spec, custom_instructions), when the caller has made it already.
        self.plan = plan_episode(spec, custom_instructions) if plan is None else list(plan)
        self.cloth, self.rotation_deg, self.shift_m = draw_cloth(spec)
        self._outline = self.cloth.outline_vertices()
        self.reference_states = reference_states
        # False: timesteps carry no observation (None), for rollouts that read only the cloth state, such as
        # the oracle's reference rollout, which never needs its images.
        self.render_observations = render_observations
        self.scene: Scene | None = None
        self.history: list[StepRecord] = []
        self.failure: str | None = None
        self.on_sim_step = None   # optional callable(k) after every physics step, e.g. to record a video
        self._step = 0

    # -- dm_env API ----------------------------------------------------------------------------------
    def reset(self) -> dm_env.TimeStep:
        import mujoco
        self.close()
        self.scene = Scene(self.cloth.vertices, self.cloth.triangles, self.spec.mode, self.scene_config,
                           bending_scale=self.cloth.bending_scale, young_scale=self.cloth.young_scale)
        self.history, self.failure, self._step = [], None, 0
        warnings_before = [w.number for w in self.scene.data.warning]
        settle(self.scene, self.primitive_config, SETTLE_AT_RESET_S)
        mujoco.mj_forward(self.scene.model, self.scene.data)   # see tasks.primitive.execute
        try:
            check_stable(self.scene, warnings_before)
        except UnstableSimulationError as error:
            self.failure = str(error)
            return dm_env.TimeStep(dm_env.StepType.LAST, 0.0, 0.0, self._timestep_observation())
        return dm_env.restart(self._timestep_observation())

    def step(self, action) -> dm_env.TimeStep:
        """Executes one move: `action` is a PickPlace, a TwoHanded or arrays matching action_spec()
        (tasks.specs). Raises InvalidActionError (state unchanged) for an impossible action; an unstable
        simulation ends the episode with `failure` set instead of raising. As dm_env prescribes, a step
        on a fresh environment, or after the last step, starts a new episode (the action is ignored)."""
        if self.scene is None or self._step >= len(self.plan) or self.failure is not None:
            return self.reset()
        action = to_action(action)
        planned = self.plan[self._step]
        try:
            report = execute(self.scene, action, self.primitive_for(planned.subtask), self.on_sim_step)
        except UnstableSimulationError as error:
            self.failure = str(error)
            return dm_env.termination(0.0, self._timestep_observation())
        self.history.append(StepRecord(self._step, planned.subtask.id, planned.actor, planned.instruction,
                                       action.validated(), report))
        self._step += 1
        reward = self._reward()
        if self._step == len(self.plan):
            return dm_env.termination(reward, self._timestep_observation())
        return dm_env.transition(reward, self._timestep_observation())

    def observation_spec(self) -> Observation:
        return observation_spec(self.scene_config.image_size)

    def action_spec(self) -> dict:
        return action_spec()

    def close(self) -> None:
        if self.scene is not None:
            self.scene.close()

    # -- episode state -------------------------------------------------------------------------------
    @property
    def step_index(self) -> int:
        return self._step

    def actor(self) -> str:
        """Who executes the next move: "policy" or "oracle"."""
        return self.plan[self._step].actor

    def current(self) -> PlannedStep:
        return self.plan[min(self._step, len(self.plan) - 1)]

    def cloth_positions(self) -> np.ndarray:
        """Ground-truth vertex positions (N, 3); for the oracle and the metrics, not for policies."""
        return self.scene.cloth_positions()

    def keypoint_positions(self) -> dict[str, np.ndarray]:
        positions = self.cloth_positions()
        return {name: positions[index] for name, index in self.cloth.keypoints.items()}

    def oracle_action(self) -> Action:
        """The scripted expert's action for the next step, from the true keypoint positions."""
        return self.action_for_moves(self.plan[self._step].moves)

    def action_for_moves(self, moves: tuple[Move, ...]) -> Action:
        """One hand per move: a PickPlace, or a TwoHanded action for a pair."""
        actions = [self.action_for(move) for move in moves]
        return actions[0] if len(actions) == 1 else TwoHanded(*actions)

    def action_for(self, move: Move) -> PickPlace:
        """The scripted action of any move of this family (not only the planned one) in the current state."""
        return scripted_pick_place(self.keypoint_positions(), move, self.cloth.keypoints[move.target] in self._outline)

    # -- branching: what the oracle would have done from this very state -------------------------------
    def save_state(self) -> SimState:
        import mujoco
        scene = self.scene
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(scene.model, spec))
        mujoco.mj_getState(scene.model, scene.data, physics, spec)
        return SimState(physics, tuple(arm.warm_start() for arm in scene.arms))

    def restore_state(self, state: SimState) -> None:
        """Puts the simulator back bit for bit: stepping on from here gives what it gave the first time."""
        import mujoco
        scene = self.scene
        mujoco.mj_setState(scene.model, scene.data, state.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        for arm, seed in zip(scene.arms, state.arm_seeds):
            arm.set_warm_start(seed)
        mujoco.mj_forward(scene.model, scene.data)

    def primitive_for(self, subtask: SubTask) -> PrimitiveConfig:
        """How a step of `subtask` is carried out: its own configuration, unless the env was given one."""
        return self.primitive_config if self._primitive_chosen else subtask.primitive

    def oracle_branch(self, state: SimState, planned: PlannedStep) -> tuple[np.ndarray | None, str | None]:
        """The cloth after the oracle executes the moves of `planned` (one step: one hand per move) from
        `state`, and the failure if one occurred.

        The environment is left in the state it had before the call; episode bookkeeping (step index,
        history) is untouched. This is how a policy's move is scored against the oracle's move from
        the very state the policy acted on (tasks.metrics.move_score).
        """
        current = self.save_state()
        self.restore_state(state)
        failure = None
        try:
            execute(self.scene, self.action_for_moves(planned.moves), self.primitive_for(planned.subtask))
            positions = self.cloth_positions()
        except (UnstableSimulationError, InvalidActionError) as error:
            positions, failure = None, str(error)
        finally:
            self.restore_state(current)
        return positions, failure

    def _timestep_observation(self) -> Observation | None:
        return self.observation() if self.render_observations else None

    def observation(self) -> Observation:
        scene = self.scene
        depth = scene.render_depth()
        mask = cloth_mask(depth, scene.table_depth)
        planned = self.current()
        return Observation(depth, mask, visible_point_cloud(scene.camera_info, depth, mask), scene.camera_info,
                           planned.instruction)

    def _reward(self) -> float:
        """Negative mean particle error against the reference after the same number of moves, if known."""
        if self.reference_states is None:
            return 0.0
        return -mean_particle_error(self.cloth_positions(), self.reference_states[self._step - 1])



def scripted_pick_place(keypoints: dict[str, np.ndarray], move: Move, target_on_outline: bool) -> PickPlace:
    """The oracle's action for `move` from the keypoints' true positions (world metres): the pick keypoint,
    put down `move.gamma` of the way to the target keypoint. A pure function, so that training can label
    any cloth state it holds the particles of (training.samples.relabelled_samples)."""
    pick, target = keypoints[move.pick], keypoints[move.target]
    place = pick + move.gamma * (target - pick)
    if move.gamma == 1.0 and target_on_outline:
        # Onto, not over, the edge: a keypoint put exactly on another edge's keypoint lies on a cliff
        # (2 mm beyond the stack's corner a towel's flap slid off it and the fold moved 18 mm). A target
        # inside the cloth (a T-shirt sleeve's, mirrored across the side seam) has no cliff, and there
        # the margin did harm: it put the fold line half a cell off the seam's column of vertices, the
        # crease snapped back to a column, and the sleeve's tip sprang 8-14 mm back after release.
        horizontal = np.linalg.norm((target - pick)[:2])
        if horizontal > 2 * PLACE_MARGIN_M:
            place[:2] -= PLACE_MARGIN_M * (target - pick)[:2] / horizontal
    place[2] = target[2]
    # A vertex pressed into the soft table contact can sit a fraction of a millimetre below z = 0:
    # the oracle, like a camera, sees it on the table top.
    pick, place = pick.copy(), place.copy()
    pick[2], place[2] = max(pick[2], 0.0), max(place[2], 0.0)
    return PickPlace(pick, place)

def oracle_rollout(spec: TaskSpec, custom_instructions: tuple[instruction_sets.Instruction, ...] | None = None,
                   render_observations: bool = False, **env_kwargs) -> tuple[list[np.ndarray], str | None]:
    """The oracle's own rollout from the instance's initial state: cloth states after every move of the
    episode's plan (which, for a custom instruction file, depends on the file's sub-tasks). Images are
    rendered only on request (`render_observations`: what a demonstration costs)."""
    env = FoldingEnv(spec, custom_instructions=custom_instructions, render_observations=render_observations,
                     **env_kwargs)
    timestep = env.reset()
    states = []
    try:
        while not timestep.last():
            timestep = env.step(env.oracle_action())
            if env.failure is None:
                states.append(env.cloth_positions())
    finally:
        env.close()
    return states, env.failure
