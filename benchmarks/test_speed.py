"""Speed benchmarks (pytest-benchmark), run by `tox -e speed` and CI, never failing on timing.

What a run of the benchmark costs, piece by piece: one physics step, one oracle pick-and-place per family
(arm mode, from the same saved state every round), rendering an observation, building the visible graph,
and each learned policy's `act`. These machines are noisy, so `bench speed --compare` reports every
median as a ratio to `test_reference_workload` (fixed numpy work) measured in the same run, next to the
same ratio in the committed results (reports/speed/).
"""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from policies.registry import load_policy, packaged_checkpoint
from policies.shared.graph import visible_graph
from tasks.env import FoldingEnv, TaskSpec
from tasks.names import FAMILY_IDS
from tasks.primitive import execute


def test_reference_workload(benchmark) -> None:
    """The yardstick: single-threaded numpy work whose cost moves with the machine, not with this code."""
    values = np.random.Generator(np.random.PCG64(0)).standard_normal(200_000)
    benchmark(np.sort, values)


@pytest.fixture(scope="module")
def towel() -> FoldingEnv:
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "arm"))
    env.reset()
    yield env
    env.close()


def test_simulation_step(benchmark, towel: FoldingEnv) -> None:
    benchmark(mujoco.mj_step, towel.scene.model, towel.scene.data)


@pytest.mark.parametrize("family", FAMILY_IDS)
def test_oracle_pick_and_place(benchmark, family: str) -> None:
    env = FoldingEnv(TaskSpec(family, 0, "seen", "arm"))
    try:
        env.reset()
        start, action, primitive = env.save_state(), env.oracle_action(), env.primitive_for(env.current().subtask)
        benchmark.pedantic(execute, args=(env.scene, action, primitive), setup=lambda: env.restore_state(start),
                           rounds=3)
    finally:
        env.close()


def test_observation_rendering(benchmark, towel: FoldingEnv) -> None:
    benchmark(towel.observation)


def test_visible_graph(benchmark, towel: FoldingEnv) -> None:
    benchmark(visible_graph, towel.observation().points, 100)


@pytest.mark.parametrize("name", ["ours", "ours-nograph"])
def test_learned_policy_act(benchmark, towel: FoldingEnv, name: str) -> None:
    policy = load_policy(name, packaged_checkpoint(name))
    policy.reset(0)
    observation = towel.observation()
    policy.act(observation)             # the instruction's text embedding is cached after the first call
    benchmark(policy.act, observation)
