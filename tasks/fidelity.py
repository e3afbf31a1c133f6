"""Fold fidelity: how close a simulated fold comes to the ideal fold of the flat mesh.

The ideal fold of a sub-task reflects the part of the cloth on the picked side of the fold line (the
perpendicular bisector of pick and place, seen from above) across that line, as a crisp paper fold
would. A sub-task performed with two single-arm moves where the paper uses two pickers at once (the
half fold's corners, the garments' pairs) is one fold: `FOLD_MOVE` names the move whose line it is.
The ideal of a whole episode applies the sub-tasks' folds in order to the flat mesh, with the
keypoints read from the ideal state itself, exactly as the oracle reads them from the simulated one.

What tests compare (tests/test_fidelity.py): the top-down silhouettes (IoU and area ratio), the picked
keypoint against its place point, the part of the cloth a move is not meant to move, and the height of
the stack against the number of layers the ideal fold has there.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tasks.families import SubTask

# Which move's fold line a sub-task's ideal fold uses; sub-tasks not listed fold once per move.
# A two-picker move performed as two single-arm moves folds along one line; the half fold's corner moves
# (gamma 0.9) only prepare the fold along its middle move's line.
FOLD_MOVE = {"half": 2, "tshirt/hem_to_shoulders": 0, "trousers": 0}


def fold_lines(family: str, subtask: SubTask) -> tuple[int, ...]:
    """Indices of the sub-task's moves that each fold the ideal cloth once."""
    index = FOLD_MOVE.get(f"{family}/{subtask.id}", FOLD_MOVE.get(family))
    if index is None or family == "tshirt" and subtask.id != "hem_to_shoulders":
        return tuple(range(len(subtask.moves)))
    return (index,)


def reflect_across_bisector(points: np.ndarray, pick: np.ndarray, place: np.ndarray) -> np.ndarray:
    """The points on the pick's side of the bisector of pick and place, mirrored across it (xy only)."""
    points = np.array(points, dtype=np.float64)
    normal = np.asarray(place[:2], dtype=np.float64) - np.asarray(pick[:2], dtype=np.float64)
    length = np.linalg.norm(normal)
    if length < 1e-9:
        return points
    normal /= length
    midpoint = 0.5 * (np.asarray(pick[:2]) + np.asarray(place[:2]))
    signed = (points[:, :2] - midpoint) @ normal      # < 0 on the pick's side
    flap = signed < 0
    points[flap, :2] -= 2.0 * signed[flap, None] * normal
    return points


def ideal_fold(vertices: np.ndarray, keypoints: dict[str, int], family: str,
               subtasks: Sequence[SubTask]) -> tuple[np.ndarray, np.ndarray]:
    """Ideal xy positions (N, 3; z is the layer index) after folding `subtasks` in order, and the number
    of layers (N,) each vertex ends up in: the base layer is 1, each fold over it adds one."""
    points = np.array(vertices, dtype=np.float64)
    points[:, 2] = 0.0
    layers = np.ones(len(points), dtype=np.int64)
    for subtask in subtasks:
        for index in fold_lines(family, subtask):
            move = subtask.moves[index]
            pick, target = points[keypoints[move.pick]], points[keypoints[move.target]]
            place = pick + move.gamma * (target - pick)
            normal = place[:2] - pick[:2]
            flap = (points[:, :2] - 0.5 * (pick[:2] + place[:2])) @ normal < 0
            points = reflect_across_bisector(points, pick, place)
            # A folded layer lands on top of everything: its layer count becomes the stack's plus its own.
            layers[flap] = layers[flap] + layers[~flap].max(initial=0) if (~flap).any() else layers[flap]
    return points, layers


def silhouette_agreement(achieved: np.ndarray, ideal: np.ndarray, triangles: np.ndarray) -> tuple[float, float]:
    """(IoU, area of achieved / area of ideal) of the two top-down silhouettes."""
    from tasks.metrics import mask_iou, top_down_mask

    a, b = top_down_mask(achieved, triangles), top_down_mask(ideal, triangles)
    return mask_iou(a, b), float(a.sum()) / max(float(b.sum()), 1.0)
