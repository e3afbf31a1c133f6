"""The benchmark's vocabulary: every name a run, a store or a report may use, defined once.

This module imports nothing (not even numpy), so that the command line can print its help and check
its arguments without loading the simulator. Everything else — tasks.families, tasks.instructions,
tasks.env, benchmark/ — takes its names from here: a new family, split or mode means editing this file
(and, for a family, adding its definition to tasks/families.py and its phrasings to
tasks/instructions.py; tests/test_instructions.py checks that they agree).
"""
from __future__ import annotations

#: The five task families, in the order rows, tables and seeds use (a family's index keys its seeds).
FAMILY_IDS: tuple[str, ...] = ("corner", "triangle", "half", "tshirt", "trousers")

#: The paper's three evaluation splits (Table I counts instructions for these).
SPLITS: tuple[str, ...] = ("seen", "unseen-instructions", "unseen-tasks")
#: The split of an episode evaluated on a user's own instruction file (`bench run --instructions FILE`).
CUSTOM_SPLIT = "custom"
#: Every split an episode, a stored record or a summary row may carry, in the order tables list them.
#: The order is part of the seeds (benchmark.run.episode.policy_seed): append, never reorder.
EPISODE_SPLITS: tuple[str, ...] = SPLITS + (CUSTOM_SPLIT,)

#: How the robot is simulated: two Kinova arms with IK, or two floating grippers.
MODES: tuple[str, ...] = ("arm", "picker")

#: Seed streams of task instances; evaluation and training never share a cloth.
STREAMS: tuple[str, ...] = ("eval", "train")

#: Who may execute a sub-task: the policy in some splits ("seen", "unseen"), or always the oracle.
ROLES: tuple[str, ...] = ("seen", "unseen", "oracle")
#: Who executes a planned step.
ACTORS: tuple[str, ...] = ("policy", "oracle")

#: Which role of sub-task the policy executes in each standard split (docs/reference.md §2): the seen
#: sub-tasks in `seen` and `unseen-instructions`, only the unseen ones in `unseen-tasks`. The oracle
#: executes everything else.
POLICY_ROLE: dict[str, str] = {"seen": "seen", "unseen-instructions": "seen", "unseen-tasks": "unseen"}

#: The square cloth's corners, named as seen in the top-down image, and their diagonal opposites.
CORNERS: tuple[str, ...] = ("top_left", "top_right", "bottom_left", "bottom_right")
OPPOSITE_CORNER: dict[str, str] = {"top_left": "bottom_right", "bottom_right": "top_left",
                                   "top_right": "bottom_left", "bottom_left": "top_right"}


def check_name(value: object, accepted: tuple[str, ...], what: str) -> str:
    """`value` if it is one of `accepted`, else a ValueError that lists the accepted names."""
    if value not in accepted:
        raise ValueError(f"unknown {what} {value!r}; accepted: {', '.join(accepted)}")
    return value  # type: ignore[return-value]
