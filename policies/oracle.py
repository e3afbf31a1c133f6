"""The scripted expert: picks the sub-task's keypoint and places it per REFERENCE section 1."""
from __future__ import annotations

from policies.base import Policy, PolicyOutput


class OraclePolicy(Policy):
    name = "oracle"
    privileged = True

    def act(self, observation, env=None) -> PolicyOutput:
        if env is None:
            raise ValueError("the oracle reads the true cloth state: pass the environment to act()")
        last_move_of_subtask = env.current().move_index == len(env.current().subtask.moves) - 1
        return PolicyOutput(env.oracle_action(), done=1.0 if last_move_of_subtask else 0.0)
