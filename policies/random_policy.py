"""A lower bound: picks a random visible cloth point and drops it at a random point nearby."""
from __future__ import annotations

import numpy as np

from policies.base import Policy, PolicyOutput, episode_rng
from tasks.primitive import PickPlace
from tasks.scene import WORKSPACE_HALF_M


class RandomPolicy(Policy):
    name = "random"
    max_displacement_m = 0.25

    def __init__(self) -> None:
        self._rng = episode_rng(0)

    def reset(self, seed: int) -> None:
        self._rng = episode_rng(seed)

    def act(self, observation, env=None) -> PolicyOutput:
        points = observation.points
        if len(points) == 0:
            pick = np.array([0.0, 0.0, 0.0])
        else:
            pick = points[int(self._rng.integers(len(points)))]
        offset = self._rng.uniform(-self.max_displacement_m, self.max_displacement_m, 2)
        place = np.array([*np.clip(pick[:2] + offset, -WORKSPACE_HALF_M, WORKSPACE_HALF_M), 0.0])
        return PolicyOutput(PickPlace(pick, place), done=float(self._rng.uniform()))
