"""The policy interface every registered policy implements.

A policy is reset at the start of each episode with the episode's seed, then asked for one
pick-and-place per move it has to execute:

    class MyPolicy(Policy):
        name = "my-policy"
        def act(self, observation, env=None):
            pick = observation.points[len(observation.points) // 2]       # any visible cloth point
            return PolicyOutput(PickPlace(pick, pick + [0.05, 0.0, 0.0]), done=0.0)

`observation` is a `tasks.env.Observation` (depth image, cloth mask, visible point cloud, camera,
instruction text). Only *privileged* policies (the oracle) also receive the environment, to read the
true cloth state; learned policies never do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.primitive import PickPlace


@dataclass(frozen=True)
class PolicyOutput:
    action: PickPlace
    done: float = 0.0      # the policy's estimate that the instruction is complete after this action (0..1)


class Policy:
    name: str = "policy"
    privileged: bool = False   # True: act() receives the environment (ground truth); for the oracle only

    def reset(self, seed: int) -> None:
        """Called at the start of every episode; `seed` is derived from the episode, for stochastic policies."""

    def act(self, observation, env=None) -> PolicyOutput:
        raise NotImplementedError

    def torch_module(self):
        """The torch.nn.Module behind a learned policy (for capacity measurement), or None."""
        return None


def episode_rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(seed))
