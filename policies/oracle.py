"""The scripted expert: picks the sub-task's keypoint and places it per docs/reference.md §1."""
from __future__ import annotations

from policies.base import Policy, PolicyOutput


class OraclePolicy(Policy):
    name = "oracle"
    privileged = True

    def act(self, observation, env=None) -> PolicyOutput:
        if env is None:
            raise ValueError("the oracle reads the true cloth state: pass the environment to act()")
        return PolicyOutput(env.oracle_action(), done=1.0 if env.current().last_of_subtask else 0.0)
