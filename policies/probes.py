"""Probe policies: checks of the benchmark, not methods.

Each probe has a known right answer, and `bench validate` runs them all to show that the success rule
tells a good fold from a bad one:

- `noisy-oracle` (sigma_mm): the oracle's action plus Gaussian xy noise on pick and place. A perfect
  heatmap policy is off by up to half a pixel (about 1.6 mm at 224 px) by rounding alone, so a valid rule
  passes this at 1.5 mm and 3 mm.
- `noop`: grasps the empty table every move, so nothing moves. Must fail.
- `skip` (move): the oracle, except one of its policy moves (the `move`-th, from 0), which does nothing.
  Must fail: an episode is only done when every instructed sub-task is.
- `mirror`: performs the mirrored sub-task of the same family instead of the instructed one (the
  diagonally opposite corner, the other diagonal pair, the opposite half, the other sleeve or leg). Must
  fail: a policy that ignores the instruction is not folding as told.
- `ceiling` (action_space): the oracle's action as a policy with that action space can express it, the
  best such a policy can score: `offset` (a learned policy's default: any pixel, lifted onto the highest
  cloth under it, as policies.shared.observation.lift_pixel does), `node` (the paper's pick: the nearest
  of K visible-graph nodes; place at the nearest pixel centre of the 224 px heatmap), `patch` (pick and
  place at the centre of the nearest 16 px patch: a patch classifier without offsets).
- `offset` (offset_mm): the oracle's pick, placed `offset_mm` farther along the move or short of it (an
  even draw). Must fail: a fold 3 cm longer or shorter is a different fold. Along the move, because a
  place off to the side of a hinged flap is one the cloth cannot reach without stretching: a T-shirt
  sleeve whose tip was put 3 cm up its side seam sprang back to the sleeve fold, the right fold, and a
  rule that passed it was right to (`direction="random"` still draws any direction).

All but `noop` read the true cloth state (they are the oracle perturbed) and declare themselves
privileged, which summaries and tables mark.
"""
from __future__ import annotations

import numpy as np

from policies.base import Policy, PolicyOutput, episode_rng
from policies.shared.graph import visible_graph
from policies.shared.observation import lift_pixel
from tasks.families import mirrored_subtask
from tasks.primitive import PickPlace, TwoHanded
from tasks.scene import WORKSPACE_HALF_M

def empty_table_action(cloth_points: np.ndarray) -> PickPlace:
    """A pick-and-place on the bare table: the workspace corner farthest from the visible cloth."""
    corners = np.array([[x, y, 0.0] for x in (-1.0, 1.0) for y in (-1.0, 1.0)])
    corners[:, :2] *= WORKSPACE_HALF_M - 0.01
    if len(cloth_points):
        distance = np.linalg.norm(corners[:, None, :2] - np.asarray(cloth_points)[None, :, :2], axis=2).min(axis=1)
        corner = corners[int(np.argmax(distance))]
    else:
        corner = corners[0]
    return PickPlace(corner.copy(), corner.copy())


def _is_last_move(env) -> float:
    return 1.0 if env.current().last_of_subtask else 0.0


def _each_hand(action, change):
    """`action` with `change(pick_place)` applied to each hand's PickPlace."""
    if isinstance(action, TwoHanded):
        return TwoHanded(change(action.first), change(action.second))
    return change(action)


class _SeededProbe(Policy):
    """A privileged probe that draws from the episode's generator, with one length option in millimetres."""
    privileged = True

    def __init__(self, option: str, value_mm: float):
        if not (np.isfinite(value_mm) and value_mm >= 0):
            raise ValueError(f"{option} must be a number >= 0, got {value_mm}")
        self._rng = episode_rng(0)

    def reset(self, seed: int) -> None:
        self._rng = episode_rng(seed)


class NoisyOracle(_SeededProbe):
    name = "noisy-oracle"

    def __init__(self, sigma_mm: float = 3.0):
        super().__init__("sigma_mm", sigma_mm)
        self.sigma_m = sigma_mm / 1000.0

    def act(self, observation, env=None) -> PolicyOutput:
        def noisy(hand: PickPlace) -> PickPlace:
            noise = np.zeros((2, 3))
            noise[:, :2] = self._rng.normal(0.0, self.sigma_m, (2, 2))
            return PickPlace(hand.pick + noise[0], hand.place + noise[1])
        return PolicyOutput(_each_hand(env.oracle_action(), noisy), done=_is_last_move(env))


class Noop(Policy):
    name = "noop"

    def act(self, observation, env=None) -> PolicyOutput:
        return PolicyOutput(empty_table_action(observation.points), done=1.0)


class Skip(Policy):
    name = "skip"
    privileged = True

    def __init__(self, move: int = 0):
        if move < 0:
            raise ValueError(f"move must be >= 0, got {move}")
        self.move = move
        self._calls = 0

    def reset(self, seed: int) -> None:
        self._calls = 0

    def act(self, observation, env=None) -> PolicyOutput:
        call, self._calls = self._calls, self._calls + 1
        if call == self.move:
            return PolicyOutput(empty_table_action(observation.points), done=_is_last_move(env))
        return PolicyOutput(env.oracle_action(), done=_is_last_move(env))


class Mirror(Policy):
    name = "mirror"
    privileged = True

    def act(self, observation, env=None) -> PolicyOutput:
        planned = env.current()
        other = env.family.subtasks[mirrored_subtask(env.spec.family, planned.subtask.id)]
        return PolicyOutput(env.action_for_moves(other.steps[planned.move_index]), done=_is_last_move(env))


class Offset(_SeededProbe):
    name = "offset"

    DIRECTIONS = ("along", "random")

    def __init__(self, offset_mm: float = 30.0, direction: str = "along"):
        super().__init__("offset_mm", offset_mm)
        if direction not in self.DIRECTIONS:
            raise ValueError(f"direction must be one of {', '.join(self.DIRECTIONS)}, got {direction!r}")
        self.offset_m = offset_mm / 1000.0
        self.direction = direction

    def act(self, observation, env=None) -> PolicyOutput:
        action = env.oracle_action()
        first = action.first if isinstance(action, TwoHanded) else action
        travel = (first.place - first.pick)[:2]
        if self.direction == "along" and np.linalg.norm(travel) > 1e-3:
            # Both hands of a pair along the first hand's move (the pairs of every family move in parallel).
            unit = travel / np.linalg.norm(travel)
            sign = 1.0 if self._rng.random() < 0.5 else -1.0
            shift = self.offset_m * sign * np.array([unit[0], unit[1], 0.0])
        else:   # "random", or a move of under a millimetre, which has no direction to be off along
            angle = self._rng.uniform(0.0, 2.0 * np.pi)
            shift = self.offset_m * np.array([np.cos(angle), np.sin(angle), 0.0])

        def shifted(hand: PickPlace) -> PickPlace:   # both hands of a pair by the same shift: the fold moves
            place = hand.place + shift
            place[:2] = np.clip(place[:2], -WORKSPACE_HALF_M, WORKSPACE_HALF_M)
            return PickPlace(hand.pick, place)
        return PolicyOutput(_each_hand(action, shifted), done=_is_last_move(env))


class Ceiling(Policy):
    name = "ceiling"
    privileged = True
    ACTION_SPACES = ("offset", "node", "patch")

    def __init__(self, action_space: str = "offset", nodes: int = 100, patch_px: int = 16):
        if action_space not in self.ACTION_SPACES:
            raise ValueError(f"action_space must be one of {', '.join(self.ACTION_SPACES)}, got {action_space!r}")
        if nodes < 1 or patch_px < 1:
            raise ValueError(f"nodes and patch_px must be >= 1, got {nodes} and {patch_px}")
        self.action_space, self.nodes, self.patch_px = action_space, nodes, patch_px

    def _pixel(self, uv: np.ndarray) -> np.ndarray:
        if self.action_space == "patch":
            return np.floor(uv / self.patch_px) * self.patch_px + (self.patch_px - 1) / 2
        return uv if self.action_space == "offset" else np.rint(uv)

    def act(self, observation, env=None) -> PolicyOutput:
        camera, depth, mask = observation.camera, observation.depth, observation.mask
        graph = visible_graph(observation.points, self.nodes) if self.action_space == "node" else None

        def expressed(hand: PickPlace) -> PickPlace:
            if graph is not None:
                nodes = graph.positions[graph.valid]
                pick = nodes[int(np.argmin(np.linalg.norm(nodes[:, :2] - hand.pick[:2], axis=1)))].copy()
            else:
                pick = lift_pixel(self._pixel(camera.world_to_pixel(hand.pick)), depth, mask, camera)
            place = lift_pixel(self._pixel(camera.world_to_pixel(hand.place)), depth, mask, camera)
            return PickPlace(pick, place)
        return PolicyOutput(_each_hand(env.oracle_action(), expressed), done=_is_last_move(env))
