"""The environment's dm_env specs describe what it really returns and accepts: dm_env's own conformance
suite over every registered task, and the action forms `step` takes.

Picker mode and a 32 px depth image keep it quick: the specs do not depend on either, and the actions
the suite draws from action_spec (every coordinate at its lower bound: a pick-and-place on the bare
table's corner) need no arm."""
from __future__ import annotations

import unittest

import dm_env
import numpy as np
import pytest
from dm_env import test_utils

from tasks import suite
from tasks.env import FoldingEnv
from tasks.primitive import InvalidActionError, PickPlace, TwoHanded
from tasks.scene import SceneConfig
from tasks.specs import to_action

SMALL = SceneConfig(image_size=32)


def _conformance_case(name: str) -> type:
    class Conformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
        def make_object_under_test(self):
            return suite.load(name, instance=0, mode="picker", scene_config=SMALL)

        def make_action_sequence(self):
            # One episode and one step more: the step after the last starts the next episode (FIRST).
            for _ in range(len(self.environment.plan) + 1):
                yield self.make_action()

    Conformance.__name__ = Conformance.__qualname__ = f"TestConformance_{name.replace('/', '_').replace('-', '_')}"
    return Conformance


for _name in suite.names():
    _case = _conformance_case(_name)
    globals()[_case.__name__] = _case
del _name, _case


def test_observation_spec_describes_every_field() -> None:
    env = suite.load("corner/seen", mode="picker", scene_config=SMALL)
    try:
        observation = env.reset().observation
        spec = env.observation_spec()
        assert spec._fields == observation._fields
        assert spec.points.validate(observation.points).shape[1] == 3 and len(observation.points) > 0
        assert spec.camera.width.validate(observation.camera.width) == 32
    finally:
        env.close()


def test_action_forms_agree() -> None:
    pick, place = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.1, 0.0])
    rows = np.zeros((2, 2, 3))
    rows[0] = pick, place
    rows[1] = place, pick
    one = to_action({"pick_place": rows, "two_handed": 0})
    both = to_action({"pick_place": rows, "two_handed": np.int64(1)})
    assert isinstance(one, PickPlace) and np.array_equal(one.pick, pick) and np.array_equal(one.place, place)
    assert isinstance(both, TwoHanded) and np.array_equal(both.second.pick, place)
    assert np.array_equal(to_action(np.stack([pick, place])).place, place)
    action = PickPlace(pick, place)
    assert to_action(action) is action


@pytest.mark.parametrize("bad", [{"pick_place": np.zeros((2, 3)), "two_handed": 0},
                                 {"pick_place": np.zeros((2, 2, 3)), "two_handed": 2},
                                 {"pick_place": np.zeros((2, 2, 3))}, "fold it", np.zeros(6)])
def test_malformed_actions_are_refused(bad) -> None:
    with pytest.raises(InvalidActionError):
        to_action(bad)


def test_step_on_a_fresh_environment_starts_an_episode() -> None:
    env = FoldingEnv(suite.spec("corner/seen", 0, "picker"), scene_config=SMALL)
    try:
        assert env.step(None).step_type is dm_env.StepType.FIRST
    finally:
        env.close()
