"""Fold fidelity: how close a simulated fold comes to the ideal fold of the flat mesh.

The ideal fold of a sub-task reflects the part of the cloth on the picked side of the fold line (the
perpendicular bisector of pick and place, seen from above) across that line, as a crisp paper fold
would. A two-handed step (the half fold's corners, the garments' pairs) is one fold.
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

# A sub-task's steps each fold the ideal cloth once, along the line of the step's first move (both
# moves of a two-handed step share it), except in the half fold, whose corner step (gamma 0.9) only
# prepares the fold along its middle step's line.
PREPARING_STEPS = {"half": (0,)}


def fold_steps(family: str, subtask: SubTask) -> tuple[int, ...]:
    """Indices of the sub-task's steps that each fold the ideal cloth once."""
    skip = PREPARING_STEPS.get(family, ())
    return tuple(k for k in range(len(subtask.steps)) if k not in skip)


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


def ideal_fold(vertices: np.ndarray, keypoints: dict[str, int], family: str, subtasks: Sequence[SubTask],
               spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Ideal positions (N, 3; xy, z = 0) after folding `subtasks` in order, and the number of layers (N,)
    of the stack at each vertex: 1 on the flat cloth, a folded flap adds its own to what it lands on."""
    points = np.array(vertices, dtype=np.float64)
    points[:, 2] = 0.0
    layers = np.ones(len(points), dtype=np.int64)
    for subtask in subtasks:
        for index in fold_steps(family, subtask):
            move = subtask.steps[index][0]
            pick, target = points[keypoints[move.pick]], points[keypoints[move.target]]
            place = pick + move.gamma * (target - pick)
            flap = (points[:, :2] - 0.5 * (pick[:2] + place[:2])) @ (place[:2] - pick[:2]) < 0
            points = reflect_across_bisector(points, pick, place)
            if flap.any() and (~flap).any():
                gaps = np.linalg.norm(points[flap, None, :2] - points[None, ~flap, :2], axis=2)
                beneath = np.where(gaps < spacing_m, layers[~flap][None, :], 0).max(axis=1)
                flap_layers = layers[flap] + beneath
                stack = np.where(gaps < spacing_m, flap_layers[:, None], 0).max(axis=0)
                layers[~flap] = np.maximum(layers[~flap], stack)
                layers[flap] = flap_layers
    return points, layers


def silhouette_agreement(achieved: np.ndarray, ideal: np.ndarray, triangles: np.ndarray) -> tuple[float, float]:
    """(IoU, area of achieved / area of ideal) of the two top-down silhouettes."""
    from tasks.metrics import mask_iou, top_down_mask

    a, b = top_down_mask(achieved, triangles), top_down_mask(ideal, triangles)
    return mask_iou(a, b), float(a.sum()) / max(float(b.sum()), 1.0)
