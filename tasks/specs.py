"""dm_env specs of the folding environment: what an observation holds and what an action is, as arrays.

An action is one environment step: a pick-and-place for one hand, or one for each of the two hands at
once (a two-handed step, as the paper's two pickers). As arrays (what a generic dm_env agent produces,
see :func:`action_spec`)::

    {"pick_place": float64 (2, 2, 3)   [hand, (pick, place), (x, y, z)] in world metres
     "two_handed": int64 ()            0: hand 0 acts alone (the second hand's rows are ignored), 1: both}

``FoldingEnv.step`` also takes the same thing as a ``tasks.primitive.PickPlace`` or ``TwoHanded`` (the
convenient form, which can also set the carry's lift), or a (2, 3) array [pick, place] for one hand.

An observation is an :class:`Observation` (a named tuple, also ``tasks.env.Observation``) whose structure :func:`observation_spec`
mirrors field by field; the visible point cloud has as many rows as the camera sees cloth pixels.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from dm_env import specs

from tasks.camera import CameraInfo
from tasks.primitive import Action, InvalidActionError, PickPlace, TwoHanded
from tasks.scene import MAX_ACTION_HEIGHT_M, WORKSPACE_HALF_M

HANDS = 2


class Observation(NamedTuple):
    """What a policy sees. No labels: the family, sub-task and step index stay inside the environment
    (a privileged policy reads them from the environment it is given), so a learned policy can only
    know what to do from the instruction text and the images. A named tuple: a nested structure of
    arrays that :func:`observation_spec` describes (``observation._replace(instruction=...)`` copies it)."""
    depth: np.ndarray            # (H, W) float32, metres along the optical axis
    mask: np.ndarray             # (H, W) bool, cloth pixels
    points: np.ndarray           # (M, 3) visible cloth points in world metres, back-projected from depth
    camera: CameraInfo
    instruction: str


class RowsArray(specs.Array):
    """An array of shape (M, *row) for any M >= 0 (``shape`` shows M as -1): the visible point cloud."""

    def __init__(self, row_shape: tuple[int, ...], dtype: Any, name: str | None = None):
        super().__init__((-1, *row_shape), dtype, name)

    def validate(self, value: Any) -> np.ndarray:
        value = np.asarray(value)
        if value.ndim != len(self.shape) or value.shape[1:] != self.shape[1:]:
            self._fail_validation(f"Expected shape (M, {', '.join(map(str, self.shape[1:]))}) but found {value.shape}.")
        if value.dtype != self.dtype:
            self._fail_validation(f"Expected dtype {self.dtype} but found {value.dtype}.")
        return value

    def generate_value(self) -> np.ndarray:
        return np.zeros((0, *self.shape[1:]), dtype=self.dtype)


def _action_bounds() -> tuple[np.ndarray, np.ndarray]:
    low = np.broadcast_to(np.array([-WORKSPACE_HALF_M, -WORKSPACE_HALF_M, 0.0]), (HANDS, 2, 3)).copy()
    high = np.broadcast_to(np.array([WORKSPACE_HALF_M, WORKSPACE_HALF_M, MAX_ACTION_HEIGHT_M]), (HANDS, 2, 3)).copy()
    return low, high


def action_spec() -> dict[str, specs.Array]:
    """Bounds are the workspace that PickPlace.validated accepts (|x|, |y| <= 0.36 m, 0 <= z <= 0.3 m)."""
    low, high = _action_bounds()
    return {"pick_place": specs.BoundedArray((HANDS, 2, 3), np.float64, low, high, "pick_place"),
            "two_handed": specs.DiscreteArray(2, np.int64, "two_handed")}


def observation_spec(image_size: int) -> Any:
    """The structure of Observation, one spec per field."""
    scalar = specs.Array((), np.float64)
    return Observation(
        depth=specs.Array((image_size, image_size), np.float32, "depth"),   # metres along the optical axis
        mask=specs.Array((image_size, image_size), bool, "mask"),            # cloth pixels
        points=RowsArray((3,), np.float64, "points"),                        # visible cloth points, world metres
        camera=CameraInfo(width=specs.Array((), np.int64, "width"), height_px=specs.Array((), np.int64, "height_px"),
                          fovy_deg=specs.Array((), np.float64, "fovy_deg"), position=(scalar, scalar, scalar)),
        instruction=specs.StringArray((), name="instruction"),
    )


def to_action(action: Any) -> Action:
    """The step's action from any accepted form (see the module docstring); InvalidActionError otherwise.
    Bounds are checked later, by PickPlace.validated, with the message naming the point."""
    if isinstance(action, (PickPlace, TwoHanded)):
        return action
    if isinstance(action, Mapping):
        if set(action) != {"pick_place", "two_handed"}:
            raise InvalidActionError(f"an action dict needs exactly the keys 'pick_place' and 'two_handed', "
                                     f"got {sorted(map(str, action))}")
        rows = np.asarray(action["pick_place"], dtype=np.float64)
        if rows.shape != (HANDS, 2, 3):
            raise InvalidActionError(f"'pick_place' must have shape (2, 2, 3) [hand, (pick, place), xyz], "
                                     f"got {rows.shape}")
        two_handed = np.asarray(action["two_handed"])
        if two_handed.shape != () or two_handed.item() not in (0, 1):
            raise InvalidActionError(f"'two_handed' must be 0 or 1, got {action['two_handed']!r}")
        hands = [PickPlace(rows[h, 0].copy(), rows[h, 1].copy()) for h in range(HANDS)]
        return TwoHanded(*hands) if two_handed.item() == 1 else hands[0]
    try:
        rows = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        rows = None
    if rows is not None and rows.shape == (2, 3):
        return PickPlace(rows[0].copy(), rows[1].copy())
    raise InvalidActionError(f"unusable action {action!r}: expected a PickPlace, a TwoHanded, a dict matching "
                             "action_spec() or a (2, 3) array [pick, place]")
