"""The five folding families: which cloth, which sub-tasks, which keypoints move where.

A task instance is a *sequence of sub-tasks*; each sub-task has one instruction and one or more
pick-and-place *moves*. The oracle executes a move by picking the `pick` keypoint and placing it at
``pick + gamma * (target - pick)`` (docs/reference.md §1). The paper's two-picker moves (a towel's
edge corners, a garment's hem corners, a trouser leg's waist and hem) are two-handed: both moves of a
pair happen in one environment step, one per hand. Done one after the other by a single hand, the first
move of a pair twisted the cloth, dragged the half it should leave by 16-23 mm and sprang back by
11-41 mm after release, so that 3 mm of noise changed a trouser fold by 20-33 mm.

Roles decide who acts in an episode (docs/reference.md §2): in the `seen` and `unseen-instructions`
splits the policy executes the ``seen`` sub-tasks, in `unseen-tasks` only the ``unseen`` ones; the
oracle executes everything else, including the ``oracle`` sub-tasks of the garments.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from tasks.names import CORNERS, FAMILY_IDS, OPPOSITE_CORNER, POLICY_ROLE, SPLITS, check_name
from tasks.primitive import PrimitiveConfig

#: The triangle family's unseen sub-tasks: the two orders of this corner pair (docs/reference.md §1).
UNSEEN_TRIANGLE_PAIR = frozenset({"top_right", "bottom_right"})


@dataclass(frozen=True)
class Move:
    """One pick-and-place of the oracle: keypoint `pick` goes a fraction `gamma` of the way to `target`."""
    pick: str
    target: str
    gamma: float


@dataclass(frozen=True)
class SubTask:
    id: str
    role: str  # "seen" | "unseen" | "oracle"
    moves: tuple[Move, ...]
    two_handed: bool = False   # the moves are done in pairs, one per hand, as the paper's two pickers do
    primitive: PrimitiveConfig = PrimitiveConfig()   # how its pick-and-places are carried out (FoldingEnv)

    @property
    def steps(self) -> tuple[tuple[Move, ...], ...]:
        """The moves grouped by environment step: pairs when two-handed (an odd last move goes alone)."""
        size = 2 if self.two_handed else 1
        return tuple(self.moves[i:i + size] for i in range(0, len(self.moves), size))


@dataclass(frozen=True)
class Family:
    id: str
    cloth_kind: str
    lift_m: float     # the paper's lift height, for reference: our carry turns the flap about its fold line,
    # its apex half the fold distance (tasks.primitive.carry_path), which the paper's fixed lift is not
    rotation_deg: tuple[float, float]
    subtasks: dict[str, SubTask]
    sequence: Callable[[str, np.random.Generator], tuple[str, ...]]
    """Draws the ordered sub-task ids of one instance for a split (the order may be random)."""
    containing: Callable[[str, np.random.Generator], tuple[str, ...]]
    """Draws a sequence that contains a given sub-task (a custom instruction file evaluates every line's)."""

    def draw_sequence(self, split: str, rng: np.random.Generator) -> tuple[SubTask, ...]:
        check_split(split)
        return tuple(self.subtasks[s] for s in self.sequence(split, rng))

    def draw_sequence_containing(self, subtask: str, rng: np.random.Generator) -> tuple[SubTask, ...]:
        if subtask not in self.subtasks:
            raise ValueError(f"unknown {self.id} sub-task {subtask!r}; accepted: {', '.join(self.subtasks)}")
        return tuple(self.subtasks[s] for s in self.containing(subtask, rng))


def check_split(split: str) -> None:
    check_name(split, SPLITS, "split")


def policy_acts(role: str, split: str) -> bool:
    """Whether the policy (rather than the oracle) executes a sub-task of this role in this split."""
    # A "custom" episode planned without its instruction file is planned as the seen split.
    return role == POLICY_ROLE.get(split, POLICY_ROLE["seen"])


def subtask_roles(family: str) -> dict[str, str]:
    """Sub-task id -> role ("seen" | "unseen" | "oracle"), in declaration order. The trousers' two
    waist-to-hem variants share one id (and one instruction), so they appear once."""
    return {s.id: s.role for s in get_family(family).subtasks.values()}


# The corner and triangle folds carry faster than the default 0.4 m/s: they lay a corner on the middle or
# on the far corner, not an edge on an edge, and at 0.5 m/s they take 15-18 % fewer steps with the same
# landings (oracle, arm mode, instances 0-7: settled offsets at most 16.8 and 21.0 mm, median 0.8 and
# 13.5, against 12.5 and 23.9, median 1.0 and 12.3; no layer pressed into another) and 3 mm of noise
# passed 145 of 150 corner episodes (143 at 0.4) and 150 of 150 triangle episodes (150). At 0.6 m/s the
# corners ended up to 29 mm off and a triangle fold pressed 1 % of its flap into the layer beneath. The
# folds that lay an edge on an edge carry slower (below).
_TOWEL_CARRY = PrimitiveConfig(carry_speed_m_s=0.5)


def _corner_family() -> Family:
    subtasks = {c: SubTask(c, "unseen" if c == "bottom_right" else "seen", (Move(c, "centre", 0.9),),
                        primitive=_TOWEL_CARRY)
                for c in CORNERS}

    def sequence(split: str, rng: np.random.Generator) -> tuple[str, ...]:
        return tuple(CORNERS[i] for i in rng.permutation(len(CORNERS)))

    return Family("corner", "square", 0.10, (0.0, 40.0), subtasks, sequence, lambda subtask, rng: sequence("seen", rng))


def _triangle_family() -> Family:
    subtasks = {}
    for first in CORNERS:
        for second in CORNERS:
            if second in (first, OPPOSITE_CORNER[first]):
                continue
            moves = (Move(first, OPPOSITE_CORNER[first], 1.0), Move(second, OPPOSITE_CORNER[second], 1.0))
            sid = f"{first}__{second}"
            subtasks[sid] = SubTask(sid, "unseen" if {first, second} == UNSEEN_TRIANGLE_PAIR else "seen", moves,
                                   primitive=_TOWEL_CARRY)

    def sequence(split: str, rng: np.random.Generator) -> tuple[str, ...]:
        role = POLICY_ROLE[split]
        choices = sorted(s.id for s in subtasks.values() if s.role == role)
        return (choices[int(rng.integers(len(choices)))],)

    return Family("triangle", "square", 0.10, (0.0, 40.0), subtasks, sequence, lambda subtask, rng: (subtask,))


# Half fold: the direction names where the moving half travels ("left": the right half onto the left).
_HALF_MOVES = {
    "left": (("top_right", "top_left"), ("bottom_right", "bottom_left"), ("right", "left")),
    "right": (("top_left", "top_right"), ("bottom_left", "bottom_right"), ("left", "right")),
    "up": (("bottom_left", "top_left"), ("bottom_right", "top_right"), ("bottom", "top")),
    "down": (("top_left", "bottom_left"), ("top_right", "bottom_right"), ("top", "bottom")),
}


# A slower carry: the two corners are laid 10 % short of the far corners, at the edge of the layer
# beneath. At 0.4 m/s they sprang back or slid over that edge, and 3 mm of noise passed 44 of 50 seen
# episodes; at 0.25 m/s 48 of 50 (unseen instructions 50 and 50, unseen tasks 50 and 47). The trousers'
# leg fold carries at 0.3 m/s: 0.25 made it worse.
# Its arc rises to 0.8 of the fold radius, not a half circle: after a half-circle carry the corners slid
# on by 9-21 mm once let go (oracle, arm mode, instances 0-3), after this lower arc by at most 2 mm.
_HALF_CARRY = PrimitiveConfig(carry_speed_m_s=0.25, apex_scale=0.8)


def _half_family() -> Family:
    subtasks = {}
    for direction, pairs in _HALF_MOVES.items():
        moves = tuple(Move(p, t, g) for (p, t), g in zip(pairs, (0.9, 0.9, 1.0)))
        # Two hands take the two corners, then one hand the middle of the edge.
        subtasks[direction] = SubTask(direction, "unseen" if direction == "down" else "seen", moves, two_handed=True,
                                      primitive=_HALF_CARRY)

    def sequence(split: str, rng: np.random.Generator) -> tuple[str, ...]:
        if POLICY_ROLE[split] == "unseen":
            return ("down",)
        return (("left", "right", "up")[int(rng.integers(3))],)

    return Family("half", "rectangle", 0.125, (-80.0, 80.0), subtasks, sequence, lambda subtask, rng: (subtask,))


def _tshirt_family() -> Family:
    subtasks = {
        "left_sleeve": SubTask("left_sleeve", "unseen", (Move("left_sleeve_tip", "left_sleeve_target", 1.0),)),
        "right_sleeve": SubTask("right_sleeve", "seen", (Move("right_sleeve_tip", "right_sleeve_target", 1.0),)),
        "hem_to_shoulders": SubTask("hem_to_shoulders", "oracle", (
            Move("bottom_left", "left_shoulder", 1.1), Move("bottom_right", "right_shoulder", 1.1)), two_handed=True),
    }
    every = ("left_sleeve", "right_sleeve", "hem_to_shoulders")
    return Family("tshirt", "tshirt", 0.125, (-40.0, 40.0), subtasks, lambda split, rng: every,
                  lambda subtask, rng: every)


# A slower carry: a leg laid onto the other leg at 0.4 m/s sprang out over that leg's edge or stopped
# short of it, and 3 mm of noise passed 43 of 50 unseen-tasks episodes (right leg); at 0.3 m/s 47 of
# 50 (left leg: seen 47 -> 49, unseen instructions 46 -> 48). At 0.25 m/s 42. More cloth-on-cloth friction (1.5) also steadied the fold, but the landing leg's
# edge then tucked under the other leg (3-9 % of it in the oracle's own fold, against 0-1 %).
# The waist-to-hem fold keeps 0.4 m/s: at 0.3 its loop stood 48-76 mm high instead of 41-67 (picker,
# instances 0-3); at 0.5 its corners slid on by up to 50 mm where they had stopped within 2-8 mm (arm,
# instances 0, 4 and 5 of 0-7). The slower leg fold lands less exactly on the other leg (docs/simulation.md, fold fidelity).
# The leg fold's arc rises to 0.8 of the fold radius. After a half circle a hump stood up to 33 mm high
# along the folded leg when the grippers opened; as it fell, the hem end of the leg slid on by 44-50 mm,
# off the other leg onto the table. After the lower arc the grasped corners end at most 13 mm from
# their place points once settled (oracle, arm mode, instances 0-7). At 0.7 the fold pressed 12 % of a
# leg into the other. The waist-to-hem fold keeps its half circle: its corners still slide on by up to
# 50 mm, but at 0.6-0.8 it dragged the cloth it should leave by 17-22 mm (mean, picker mode).
# The towel's triangle fold keeps its half circle too: at 0.8 or 0.6 it was no better.
_LEG_FOLD_CARRY = PrimitiveConfig(carry_speed_m_s=0.3, apex_scale=0.8)


def _trousers_family() -> Family:
    # After a leg fold the moved leg lies on top, so the waist-to-hem fold picks that leg's keypoints:
    # a gripper coming from above grasps the top layer.
    subtasks = {
        "left_fold": SubTask("left_fold", "seen", (
            Move("waist_left", "waist_right", 1.0), Move("left_hem_outer", "right_hem_outer", 1.0)), two_handed=True,
            primitive=_LEG_FOLD_CARRY),
        "right_fold": SubTask("right_fold", "unseen", (
            Move("waist_right", "waist_left", 1.0), Move("right_hem_outer", "left_hem_outer", 1.0)), two_handed=True,
            primitive=_LEG_FOLD_CARRY),
        "waist_to_hem__left": SubTask("waist_to_hem", "oracle", (
            Move("waist_left", "left_hem_outer", 1.0), Move("waist_centre", "left_hem_inner", 1.0)), two_handed=True),
        "waist_to_hem__right": SubTask("waist_to_hem", "oracle", (
            Move("waist_right", "right_hem_outer", 1.0), Move("waist_centre", "right_hem_inner", 1.0)),
            two_handed=True),
    }

    def sequence(split: str, rng: np.random.Generator) -> tuple[str, ...]:
        side = "right" if POLICY_ROLE[split] == "unseen" else "left"
        return (f"{side}_fold", f"waist_to_hem__{side}")

    def containing(subtask: str, rng: np.random.Generator) -> tuple[str, ...]:
        side = subtask.split("_")[0] if subtask.endswith("_fold") else subtask.rsplit("__", 1)[-1]
        return (f"{side}_fold", f"waist_to_hem__{side}")

    return Family("trousers", "trousers", 0.15, (-40.0, 40.0), subtasks, sequence, containing)


_MIRROR_HALF = {"left": "right", "right": "left", "up": "down", "down": "up"}
_MIRROR_SIDE = {"left_sleeve": "right_sleeve", "right_sleeve": "left_sleeve",
                "left_fold": "right_fold", "right_fold": "left_fold"}


def mirrored_subtask(family: str, subtask: str) -> str:
    """The sub-task of the same family that mirrors `subtask`: the diagonally opposite corner, the other
    diagonal pair, the opposite half, the other sleeve or leg (the `mirror` probe policy performs it)."""
    if family == "corner":
        return OPPOSITE_CORNER[subtask]
    if family == "triangle":
        first, second = subtask.split("__")
        return f"{OPPOSITE_CORNER[first]}__{OPPOSITE_CORNER[second]}"
    if family == "half":
        return _MIRROR_HALF[subtask]
    if subtask in _MIRROR_SIDE:
        return _MIRROR_SIDE[subtask]
    raise ValueError(f"sub-task {subtask!r} of {family!r} has no mirror (the oracle always performs it)")


FAMILIES: dict[str, Family] = {f.id: f for f in (
    _corner_family(), _triangle_family(), _half_family(), _tshirt_family(), _trousers_family())}


def get_family(family: str) -> Family:
    return FAMILIES[check_name(family, FAMILY_IDS, "family")]
