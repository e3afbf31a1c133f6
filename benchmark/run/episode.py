"""One evaluation episode, as a pure function of its inputs (spec, policy, reference, instructions).

Scoring (the rules are defined, with their thresholds, in tasks/metrics.py):

    success       = policy_acted and no failure and every policy move passes MOVE_RULE, each judged against
                    the oracle's move run on a branch from the very state the policy acted on (read from
                    the reference instead while every earlier move was the oracle's own action)
    paper_success = policy_acted and no failure and PAPER_RULE passes the final mean particle error vs the
                    oracle's full rollout (the paper's rule)
    iou_success   = policy_acted and no failure and IOU_RULE passes the final top-down mask IoU vs that rollout

Per-move errors against the reference after the same move are recorded for analysis, never scored.
A policy that raises, returns a non-finite or unusable action, or an action the environment refuses
ends the episode as failed with the reason; so does an unstable simulation. Anything else that goes
wrong (a bug in the harness or the simulator) propagates: it must not be scored as a policy failure.
"""
from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.run.store import Reference
from policies.base import Policy, PolicyOutput
from tasks.env import FoldingEnv, PlannedStep, TaskSpec, oracle_rollout, plan_episode
from tasks.instructions import Instruction
from tasks.metrics import IOU_RULE, PAPER_RULE, mask_iou, mean_particle_error, move_score, top_down_mask
from tasks.names import EPISODE_SPLITS, FAMILY_IDS
from tasks.primitive import Action, InvalidActionError, PickPlace, TwoHanded, hands_of

# Keeps policy seeds apart from the environment's own streams (whose spawn keys start with 0 or 1).
POLICY_SEED_DOMAIN = 1000
GIF_FRAME_MS = 700

# failure_kind values; "policy" and "action" (and the runner's "worker") are the policy's fault.
POLICY_FAILURE_KINDS = ("policy", "action", "worker")


def policy_seed(spec: TaskSpec) -> int:
    """The seed given to `policy.reset`: a function of (seed, family, instance, split) only."""
    key = (POLICY_SEED_DOMAIN, FAMILY_IDS.index(spec.family), int(spec.instance), EPISODE_SPLITS.index(spec.split))
    return int(np.random.SeedSequence(int(spec.seed), spawn_key=key).generate_state(1, np.uint32)[0])


def reference_key(spec: TaskSpec, plan: Sequence[PlannedStep]) -> str:
    """Identifies the oracle rollout an episode is scored against.

    The rollout depends on the initial cloth (family, instance, seed, stream, mode) and on the moves
    executed, not on who executes them, so splits with the same sub-task sequence share one reference.
    The moves are hashed because sub-task ids alone are not unique (the trousers' two waist-to-hem folds).
    """
    moves = [[p.subtask.id, [[m.pick, m.target, m.gamma] for m in p.moves]] for p in plan]
    digest = hashlib.sha256(json.dumps(moves).encode()).hexdigest()[:12]
    subtasks = "+".join(dict.fromkeys(p.subtask.id for p in plan))
    return f"{spec.family}/{spec.instance}/{spec.seed}/{spec.stream}/{spec.mode}/{subtasks}/{digest}"


def compute_reference(spec: TaskSpec, custom_instructions: tuple[Instruction, ...] | None = None,
                      plan: Sequence[PlannedStep] | None = None) -> Reference:
    """The oracle's own rollout of the episode's plan (planned here when not given)."""
    states, failure = oracle_rollout(spec, custom_instructions, **({} if plan is None else {"plan": plan}))
    return Reference([np.asarray(s, dtype=np.float64) for s in states], failure)


def without_wall_times(value: Any) -> Any:
    """The record with every `*wall_s` entry removed: what must match across executors and workers."""
    if isinstance(value, Mapping):
        return {k: without_wall_times(v) for k, v in value.items() if not str(k).endswith("wall_s")}
    if isinstance(value, list):
        return [without_wall_times(v) for v in value]
    return value


def _finite_or_none(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if np.isfinite(number) else None


class _UnusableOutput(ValueError):
    def __init__(self, message: str, category: str = "unusable policy output"):
        super().__init__(message)
        self.category = category


def _check_output(output: Any) -> tuple[Action, float | None]:
    """The action and done estimate of a policy's output; _UnusableOutput (with the reason) if unusable."""
    if not isinstance(output, PolicyOutput):
        raise _UnusableOutput(f"policy returned {type(output).__name__}, expected policies.base.PolicyOutput")
    action = output.action
    if not isinstance(action, (PickPlace, TwoHanded)):
        raise _UnusableOutput(f"policy returned an action of type {type(action).__name__}, expected PickPlace "
                              "(one hand) or TwoHanded")
    for hand in (action.hands if isinstance(action, TwoHanded) else (action,)):
        if not isinstance(hand, PickPlace):
            raise _UnusableOutput(f"a TwoHanded action holds a {type(hand).__name__}, expected PickPlace")
        try:
            pick = np.asarray(hand.pick, dtype=np.float64)
            place = np.asarray(hand.place, dtype=np.float64)
            lift = None if hand.lift_m is None else float(hand.lift_m)
        except (TypeError, ValueError) as error:
            raise _UnusableOutput(f"policy returned an action that is not numeric ({error})") from None
        if not (np.all(np.isfinite(pick)) and np.all(np.isfinite(place)) and (lift is None or np.isfinite(lift))):
            raise _UnusableOutput(f"policy returned a non-finite action: pick={pick.tolist()}, "
                                  f"place={place.tolist()}, lift_m={lift}", "non-finite action")
    return action, _finite_or_none(output.done)


class _Episode:
    """The mutable state of one run_episode call, so the loop itself stays short."""

    def __init__(self, spec: TaskSpec, plan: Sequence[PlannedStep], reference: Reference):
        self.spec, self.reference = spec, reference
        self.actions: list[dict] = []
        self.move_scores: list[dict] = []   # one score per move the policy executed
        self.failure: tuple[str, str, str] | None = None   # (kind, reason, category)
        # True while every move so far was the oracle's own action: the cloth is then, bit for bit, where
        # the reference rollout has it, and the oracle's next move from here is the reference's next state.
        self.on_reference_path = True
        self.policy_steps = 0
        self.policy_wall_s = 0.0
        self.record: dict[str, Any] = {
            "family": spec.family, "split": spec.split, "instance": int(spec.instance), "seed": int(spec.seed),
            "mode": spec.mode, "stream": spec.stream, "policy_seed": policy_seed(spec),
            "reference_key": reference_key(spec, plan),
            "plan": [[p.subtask.id, p.actor] for p in plan],
            "instructions": [p.instruction for p in plan if p.actor == "policy"],
            "moves_planned": len(plan),
            "policy_moves_planned": sum(p.actor == "policy" for p in plan),
        }

    def fail(self, kind: str, reason: str, category: str) -> None:
        """`reason` is the full message; `category` a short label that summaries count by."""
        self.failure = (kind, reason, category)

    def add_move(self, env: FoldingEnv, done: float | None, policy_wall_s: float | None) -> None:
        step = env.history[-1]
        report = step.report
        hands = hands_of(step.action)
        self.actions.append({
            "step": step.step, "actor": step.actor, "subtask": step.subtask, "instruction": step.instruction,
            "hands": [{"pick": h.pick.tolist(), "place": h.place.tolist(), "lift_m": h.lift_m} for h in hands],
            "grasped_vertices": list(report.grasped_vertices), "settled_offsets_m": list(report.settled_offsets_m),
            "sim_steps": report.sim_steps,
            "settle_steps": report.settle_steps, "max_edge_strain": _finite_or_none(report.max_edge_strain),
            "done": done, "error_m": _finite_or_none(
                mean_particle_error(env.cloth_positions(), self.reference.states[step.step])),
            "wall_s": report.wall_s, "policy_wall_s": policy_wall_s,
        })

    def finish(self, final: np.ndarray | None, triangles: np.ndarray | None, wall_s: float) -> dict:
        error = iou = None
        if final is not None and np.all(np.isfinite(final)) and self.reference.states:
            target = self.reference.states[-1]
            error = mean_particle_error(final, target)
            iou = mask_iou(top_down_mask(final, triangles), top_down_mask(target, triangles))
        policy_acted = any(a["actor"] == "policy" for a in self.actions)
        ok = policy_acted and self.failure is None
        self.record.update({
            "actions": self.actions,
            "move_scores": self.move_scores,
            "step_errors_m": [a["error_m"] for a in self.actions],
            "final_error_m": _finite_or_none(error), "final_iou": _finite_or_none(iou),
            "policy_acted": policy_acted, "policy_steps": self.policy_steps, "moves_done": len(self.actions),
            "success": bool(ok and self.move_scores and all(m["success"] for m in self.move_scores)),
            "paper_success": bool(ok and PAPER_RULE.passes(error)),
            "iou_success": bool(ok and IOU_RULE.passes(iou)),
            "failure_kind": None if self.failure is None else self.failure[0],
            "failure_reason": None if self.failure is None else self.failure[1],
            "failure_category": None if self.failure is None else self.failure[2],
            "wall_s": wall_s, "sim_wall_s": float(sum(a["wall_s"] for a in self.actions)),
            "policy_wall_s": self.policy_wall_s,
            "final_particles": np.empty((0, 3)) if final is None else np.asarray(final, dtype=np.float64),
        })
        return self.record


def failed_record(spec: TaskSpec, reference: Reference, custom_instructions: tuple[Instruction, ...] | None,
                  kind: str, reason: str, category: str, plan: Sequence[PlannedStep] | None = None) -> dict:
    """The record of an episode that could not run at all (no cloth state survives: no particles)."""
    if plan is None:
        plan = plan_episode(spec, custom_instructions)
    episode = _Episode(spec, plan, reference)
    episode.fail(kind, reason, category)
    return episode.finish(None, None, 0.0)


def run_episode(spec: TaskSpec, policy: Policy, reference: Reference | None = None,
                custom_instructions: tuple[Instruction, ...] | None = None,
                record_path: str | Path | None = None, plan: Sequence[PlannedStep] | None = None) -> dict:
    """Runs one episode and returns its record (JSON-serialisable except `final_particles`).

    `reference` is the oracle's rollout from the same initial state (computed here when not given);
    `record_path` writes an animated GIF of the side camera after reset and after every move; `plan` is
    the episode's plan (tasks.env.plan_episode), made here when not given.
    """
    started = time.perf_counter()
    if plan is None:
        plan = plan_episode(spec, custom_instructions)
    if reference is None:
        reference = compute_reference(spec, custom_instructions, plan)
    if reference.failure is not None:
        # Nothing to score against: the episode is not run (it would only measure the simulator).
        return failed_record(spec, reference, custom_instructions, "reference",
                             f"oracle reference: {reference.failure}", "oracle reference failed", plan)
    episode = _Episode(spec, plan, reference)
    if len(reference.states) != len(plan):
        raise ValueError(f"reference has {len(reference.states)} states for a plan of {len(plan)} moves "
                         f"(key {episode.record['reference_key']}): it belongs to another episode")

    env = FoldingEnv(spec, custom_instructions=custom_instructions, reference_states=reference.states, plan=plan)
    frames: list[np.ndarray] = []
    try:
        timestep = env.reset()
        if record_path is not None:
            frames.append(env.scene.render_rgb())
        try:
            policy.reset(policy_seed(spec))
        except Exception as error:  # noqa: BLE001 - any policy exception is the policy's failure
            episode.fail("policy", f"policy.reset raised {type(error).__name__}: {error}",
                         f"policy raised {type(error).__name__}")
        while episode.failure is None and not timestep.last():
            timestep = _one_move(env, policy, timestep, episode)
            if record_path is not None and (episode.failure is None or episode.failure[0] == "simulation"):
                frames.append(env.scene.render_rgb())
        final = env.cloth_positions()
    finally:
        env.close()
    if record_path is not None:
        _write_gif(Path(record_path), frames)
    return episode.finish(final, env.cloth.triangles, time.perf_counter() - started)


class _Branch:
    """The state a policy move starts from, so that the move can be scored against the oracle's move from
    that very state (run on a branch of the simulation afterwards)."""

    def __init__(self, env: FoldingEnv):
        self.state = env.save_state()
        self.before = env.cloth_positions()
        self.planned = env.current()
        self.oracle_action = env.oracle_action()
        self.planned_step = env.step_index


def _one_move(env: FoldingEnv, policy: Policy, timestep, episode: _Episode):
    """Executes the next planned move; on failure records it on `episode` and returns `timestep` as is."""
    done = policy_wall = branch = None
    if env.actor() == "oracle":
        action = env.oracle_action()
    else:
        branch = _Branch(env)
        episode.policy_steps += 1
        tic = time.perf_counter()
        try:
            output = policy.act(timestep.observation, env if policy.privileged else None)
        except Exception as error:  # noqa: BLE001
            episode.fail("policy", f"policy raised {type(error).__name__}: {error}",
                         f"policy raised {type(error).__name__}")
            return timestep
        finally:
            policy_wall = time.perf_counter() - tic
            episode.policy_wall_s += policy_wall
        try:
            action, done = _check_output(output)
        except _UnusableOutput as error:
            episode.fail("policy", str(error), error.category)
            return timestep
    try:
        next_timestep = env.step(action)
    except InvalidActionError as error:
        episode.fail("action", f"invalid action: {error}", "invalid action")
        return timestep
    if env.failure is not None:
        episode.fail("simulation", env.failure, "unstable simulation")
        return next_timestep
    episode.add_move(env, done, policy_wall)
    if branch is not None:
        identical = _score_move(env, episode, branch, action)
        episode.on_reference_path &= identical
    return next_timestep


def _same_action(a: Action, b: Action) -> bool:
    try:
        a_hands, b_hands = hands_of(a), hands_of(b)
    except InvalidActionError:
        # The oracle's own action is impossible (the policy dragged a keypoint off the workspace): the
        # branch will say so (oracle_branch), and the policy's action was surely not the same.
        return False
    return len(a_hands) == len(b_hands) and all(
        np.array_equal(x.pick, y.pick) and np.array_equal(x.place, y.place) and x.lift_m == y.lift_m
        for x, y in zip(a_hands, b_hands))


def _score_move(env: FoldingEnv, episode: _Episode, branch: _Branch, action: Action) -> bool:
    """Scores the policy's move on `episode`; True when its action was the oracle's own."""
    achieved = env.cloth_positions()
    identical = _same_action(action, branch.oracle_action)
    if identical:
        # The simulator is deterministic (tested): the same action from the same state gives this state.
        oracle_after, failure, how = achieved, None, "identical action"
    elif episode.on_reference_path:
        # Every earlier move was the oracle's own, so this state is the reference's, and the oracle's move
        # from it is the reference's next state (tested against the branch): no need to simulate it again.
        oracle_after, failure, how = episode.reference.states[branch.planned_step], None, "reference"
    else:
        oracle_after, failure = env.oracle_branch(branch.state, branch.planned)
        how = "branch"
    entry: dict[str, Any] = {"step": branch.planned_step, "subtask": branch.planned.subtask.id,
                             "move": branch.planned.move_index, "counterfactual": how}
    if failure is not None:
        # The oracle itself fails from the state the policy acted on: the move cannot be scored.
        episode.fail("reference", f"oracle counterfactual of step {branch.planned_step}: {failure}",
                     "oracle counterfactual failed")
        entry.update(moved_vertices=0, moved_error_m=None, rest_error_m=None, keypoint_error_m=None, success=False)
    else:
        keypoints = [env.cloth.keypoints[move.pick] for move in branch.planned.moves]
        score = move_score(branch.before, achieved, oracle_after, keypoints)
        entry.update(moved_vertices=score.moved_vertices, moved_error_m=score.moved_error_m,
                     rest_error_m=score.rest_error_m, keypoint_error_m=score.keypoint_error_m, success=score.success)
    episode.move_scores.append(entry)
    return identical


def _write_gif(path: Path, frames: list[np.ndarray]) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    tmp = path.with_name(path.name + ".tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=GIF_FRAME_MS, loop=0)
    tmp.replace(path)   # never leave a truncated GIF behind if the worker dies while writing
