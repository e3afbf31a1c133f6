"""The success rule tells a good fold from a bad one: small, fast versions of `bench validate`.

A rule that a do-nothing policy passes, or that rejects the oracle with sub-pixel noise, fails here.
Also: what a policy may see, the policy options, and the simulator branch the rule is built on.
"""
from __future__ import annotations


import numpy as np
import pytest

import tasks  # noqa: F401  (chooses the headless GL backend before mujoco loads)
from benchmark.cli import main
from benchmark.run.episode import compute_reference, run_episode
from policies.base import Policy, PolicyOutput
from policies.registry import PolicyLoadError, load_policy
from tasks.env import FoldingEnv, Observation, TaskSpec
from tasks.metrics import MOVE_RULE, move_score

SPECS = {
    "corner-seen": TaskSpec("corner", 0, "seen", "picker"),
    "corner-unseen-tasks": TaskSpec("corner", 0, "unseen-tasks", "picker"),
    "tshirt-seen": TaskSpec("tshirt", 0, "seen", "picker"),
}


@pytest.fixture(scope="module")
def references():
    return {name: compute_reference(spec) for name, spec in SPECS.items()}


def _episode(name, policy_name, references, **options):
    policy = load_policy(policy_name, options={k: str(v) for k, v in options.items()})
    return run_episode(SPECS[name], policy, references[name])


# ---------------------------------------------------------------------------------------------------
# The rule on made-up cloth states
# ---------------------------------------------------------------------------------------------------
def _states():
    rng = np.random.default_rng(3)
    before = rng.uniform(-0.15, 0.15, (100, 3))
    oracle = before.copy()
    oracle[:20, 0] += 0.08           # the move folds 20 vertices 8 cm over
    return before, oracle


def test_rule_passes_the_oracle_and_small_errors():
    before, oracle = _states()
    assert move_score(before, oracle, oracle, [19]).success
    assert move_score(before, oracle + [0.003, 0.0, 0.0], oracle, [19]).success


def test_rule_fails_doing_nothing_and_folding_elsewhere():
    before, oracle = _states()
    nothing = move_score(before, before, oracle, [19])
    assert not nothing.success and nothing.moved_vertices == 20 and nothing.moved_error_m == pytest.approx(0.08)
    off = oracle.copy()
    off[:20, 0] += 0.03              # the fold landed 3 cm away
    assert not move_score(before, off, oracle, [19]).success
    dragged = oracle.copy()
    dragged[20:, 1] += 0.02          # the right part moved, but the rest of the cloth was dragged 2 cm
    assert not move_score(before, dragged, oracle, [19]).success


def test_the_picked_keypoint_is_recorded_and_required():
    # Recorded for analysis, not judged: a flap whose corner tipped 3 cm over an edge while the rest of it
    # lies within 1 cm of the oracle's (tasks.metrics explains why rule v1 has no keypoint bound).
    before, oracle = _states()
    tipped = oracle.copy()
    tipped[:20, 1] += np.linspace(0.0, 0.02, 20)
    tipped[19, 1] += 0.01
    scored = move_score(before, tipped, oracle, [19])
    assert scored.success and scored.keypoint_error_m == pytest.approx(0.03)
    with pytest.raises(ValueError, match="picks"):
        move_score(before, oracle, oracle, [])


def test_rule_thresholds_are_recorded_with_its_name():
    described = MOVE_RULE.describe()
    assert described["name"] == MOVE_RULE.name and described["moved_error_m"] == MOVE_RULE.moved_error_m
    assert str(int(1000 * MOVE_RULE.moved_error_m * 10) / 10).rstrip("0").rstrip(".") in described["text"]


# ---------------------------------------------------------------------------------------------------
# Probe policies on real episodes (picker mode, a few instances)
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name", ["corner-seen", "tshirt-seen"])
def test_sub_pixel_noise_passes(name, references):
    record = _episode(name, "noisy-oracle", references, sigma_mm=1.5)
    assert record["failure_reason"] is None
    assert record["success"], record["move_scores"]
    # The first policy move starts where the reference is (only oracle moves before it); the later ones
    # start from the noisy cloth and are branched.
    assert [m["counterfactual"] for m in record["move_scores"]] == ["reference"] + ["branch"] * (len(record["move_scores"]) - 1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["corner-seen", "tshirt-seen"])
def test_the_default_action_space_can_express_the_oracle(name, references):
    record = _episode(name, "ceiling", references, action_space="offset")
    assert record["failure_reason"] is None and record["success"], record["move_scores"]


def test_a_ceiling_probe_quantises_to_its_action_space():
    from policies.probes import Ceiling

    patch = Ceiling("patch", patch_px=16)
    assert patch._pixel(np.array([3.0, 17.2])).tolist() == [7.5, 23.5]
    assert Ceiling("node")._pixel(np.array([3.4, 17.6])).tolist() == [3.0, 18.0]
    assert Ceiling("offset")._pixel(np.array([3.4, 17.6])).tolist() == [3.4, 17.6]
    with pytest.raises(ValueError, match="action_space must be one of offset, node, patch"):
        Ceiling("heatmap")


@pytest.mark.slow
def test_reading_the_reference_scores_what_branching_would(references, monkeypatch):
    import benchmark.run.episode as episode_module

    read = _episode("corner-seen", "noisy-oracle", references, sigma_mm=3)
    episode_init = episode_module._Episode.__init__

    def off_the_path(self, *args):   # as if an earlier move had differed: every move is branched
        episode_init(self, *args)
        self.on_reference_path = False
    monkeypatch.setattr(episode_module._Episode, "__init__", off_the_path)
    branched = _episode("corner-seen", "noisy-oracle", references, sigma_mm=3)
    scores = lambda record: [(m["step"], m["moved_error_m"], m["rest_error_m"], m["keypoint_error_m"], m["success"])
                             for m in record["move_scores"]]
    assert read["move_scores"][0]["counterfactual"] == "reference"
    assert all(m["counterfactual"] == "branch" for m in branched["move_scores"])
    assert scores(read) == scores(branched)


@pytest.mark.slow
def test_the_oracle_passes_without_branching(references):
    record = _episode("corner-seen", "oracle", references)
    assert record["success"] and record["paper_success"]
    assert all(m["counterfactual"] == "identical action" and m["moved_error_m"] == 0.0 for m in record["move_scores"])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["corner-seen", "corner-unseen-tasks", "tshirt-seen"])
def test_doing_nothing_fails(name, references):
    # Under the paper's final-state rule, doing nothing passed corner unseen-tasks (8.8 mm < 12.5 mm).
    record = _episode(name, "noop", references)
    assert record["failure_reason"] is None and record["policy_acted"]
    assert not record["success"]


@pytest.mark.slow
@pytest.mark.parametrize("probe, options", [("skip", {}), ("mirror", {}), ("offset", {"offset_mm": 30})])
def test_wrong_folds_fail(probe, options, references):
    record = _episode("corner-seen", probe, references, **options)
    assert record["failure_reason"] is None
    assert not record["success"], record["move_scores"]


# ---------------------------------------------------------------------------------------------------
# The branch the rule stands on
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spec", [TaskSpec("corner", 2, "unseen-tasks", "picker"), TaskSpec("half", 1, "seen", "arm"),
                                  TaskSpec("trousers", 0, "seen", "arm")])
def test_on_the_oracle_s_path_the_branch_is_the_reference_s_next_state(spec):
    # benchmark.run.episode reads the oracle's move from the reference, without branching, while every
    # earlier move of the episode was the oracle's own: that must be what the branch would give, bit for bit.
    reference = compute_reference(spec)
    env = FoldingEnv(spec, render_observations=True)   # as episodes run: observations rendered
    env.reset()
    while env.actor() == "oracle":
        env.step(env.oracle_action())
    branched, failure = env.oracle_branch(env.save_state(), env.current())
    assert failure is None and branched.tobytes() == reference.states[env.step_index].tobytes()
    env.close()


@pytest.mark.parametrize("family, mode", [("corner", "picker"), ("corner", "arm"), ("half", "arm")])
def test_oracle_branch_is_the_move_itself_and_leaves_no_trace(family, mode):
    # half: a two-handed first step, so both arms' IK warm starts must be saved and restored
    def run(branch: bool) -> tuple[list[np.ndarray], np.ndarray]:
        env = FoldingEnv(TaskSpec(family, 1, "seen", mode))
        env.reset()
        branched = []
        for _ in range(2):
            if branch:
                branched.append(env.oracle_branch(env.save_state(), env.current())[0])
            env.step(env.oracle_action())
            if branch:
                assert branched[-1].tobytes() == env.cloth_positions().tobytes()
        final = env.cloth_positions()
        env.close()
        return branched, final

    _, plain = run(False)
    _, with_branches = run(True)
    assert plain.tobytes() == with_branches.tobytes()


# ---------------------------------------------------------------------------------------------------
# Honest inputs
# ---------------------------------------------------------------------------------------------------
def test_observation_holds_no_labels():
    assert set(Observation._fields) == {"depth", "mask", "points", "camera", "instruction"}


class _Spy(Policy):
    name = "spy"
    seen: list = []

    def act(self, observation, env=None) -> PolicyOutput:
        _Spy.seen.append(env)
        from policies.probes import empty_table_action
        return PolicyOutput(empty_table_action(observation.points))


def test_a_policy_that_is_not_privileged_never_gets_the_environment(references):
    _Spy.seen = []
    run_episode(SPECS["corner-unseen-tasks"], _Spy(), references["corner-unseen-tasks"])
    assert _Spy.seen == [None]


# ---------------------------------------------------------------------------------------------------
# Policy options
# ---------------------------------------------------------------------------------------------------
def test_policy_options_are_typed_by_the_constructor():
    assert load_policy("noisy-oracle", options={"sigma_mm": "2"}).sigma_m == pytest.approx(0.002)
    assert load_policy("skip", options={"move": "1"}).move == 1


@pytest.mark.parametrize("family", ["corner", "half"])
def test_offset_places_farther_along_the_move_or_short_of_it(family):
    # half: a two-handed step, both hands shifted by the same amount along the first hand's move
    env = FoldingEnv(TaskSpec(family, 0, "seen", "picker"), render_observations=False)
    env.reset()
    oracle = env.oracle_action()
    policy = load_policy("offset", options={"offset_mm": "30"})
    signs = set()
    for seed in range(8):
        policy.reset(seed)
        action = policy.act(None, env).action
        pairs = [(action, oracle)] if family == "corner" else list(zip(action.hands, oracle.hands))
        first = pairs[0][1]
        unit = (first.place - first.pick)[:2] / np.linalg.norm((first.place - first.pick)[:2])
        for shifted, planned in pairs:
            assert np.array_equal(shifted.pick, planned.pick)
            shift = (shifted.place - planned.place)[:2]
            assert abs(float(shift @ unit)) == pytest.approx(0.03)   # all of it along the move
            signs.add(round(float(shift @ unit) / 0.03))
    env.close()
    assert signs == {-1, 1}
    with pytest.raises(PolicyLoadError, match="'offset': direction must be one of along, random"):
        load_policy("offset", options={"direction": "sideways"})


def test_unknown_or_malformed_policy_options_are_refused_with_what_is_accepted():
    with pytest.raises(PolicyLoadError, match=r"no option 'sigma'.*sigma_mm \(default 3.0\)"):
        load_policy("noisy-oracle", options={"sigma": "2"})
    with pytest.raises(PolicyLoadError, match="expected a float"):
        load_policy("noisy-oracle", options={"sigma_mm": "wide"})


def test_bench_run_refuses_a_bad_policy_arg(capsys, tmp_path):
    code = main(["run", "--policy", "noop", "--policy-arg", "colour=red", "--families", "corner",
                 "--instances", "1", "--mode", "picker", "--out", str(tmp_path / "run")])
    assert code == 2 and "no option 'colour'" in capsys.readouterr().err
    code = main(["run", "--policy", "noop", "--policy-arg", "colour", "--out", str(tmp_path / "run")])
    assert code == 2 and "KEY=VALUE" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_validate_writes_its_table_and_rebuilds_it_without_simulating(tmp_path, capsys):
    common = ["validate", "--families", "corner", "--splits", "seen", "--instances", "1", "--mode", "picker",
              "--workers", "1", "--runs-root", str(tmp_path / "runs")]
    main([*common, "--out", str(tmp_path / "first")])
    first = (tmp_path / "first" / "validity.md").read_text(encoding="utf-8")
    for probe in ("noisy-oracle sigma_mm=1.5", "noisy-oracle sigma_mm=3", "noop", "skip", "mirror",
                  "offset offset_mm=30 direction=along", "ceiling action_space=offset",
                  "ceiling action_space=node nodes=100", "ceiling action_space=patch"):
        assert f"| {probe} |" in first
    assert "| ceiling action_space=patch | measured |" in first
    assert "this command " in first and " min." in first
    capsys.readouterr()
    main([*common, "--out", str(tmp_path / "again"), "--tables-only"])
    assert "computed now" not in capsys.readouterr().out   # nothing was simulated
    again = (tmp_path / "again" / "validity.md").read_text(encoding="utf-8")
    assert "this command rebuilt the tables from the finished runs." in again
    # The cells are the same numbers, read back from the runs.
    cells = lambda text: [line for line in text.splitlines() if line.startswith("| ") and "corner" in line]
    assert cells(again) == cells(first)


def test_a_move_that_displaces_nothing_is_judged_on_the_whole_cloth():
    before, _ = _states()
    touch_up = before + [0.004, 0.0, 0.0]          # the oracle's move shifts everything by 4 mm only
    assert move_score(before, before, touch_up, [0]).success
    assert not move_score(before, before + [0.03, 0.0, 0.0], touch_up, [0]).success


def test_an_impossible_oracle_action_is_not_the_policy_s_and_does_not_crash_the_episode():
    # A random policy dragged the cloth so that the oracle's next pick lay at x = 0.37 m: comparing the
    # two actions raised and stopped the whole run. Now the comparison says "different", and the branch
    # records the oracle's failure.
    from benchmark.run.episode import _same_action
    from tasks.primitive import PickPlace
    inside = PickPlace(np.array([0.1, 0.0, 0.0]), np.array([0.2, 0.0, 0.0]))
    outside = PickPlace(np.array([0.37, 0.0, 0.0]), np.array([0.2, 0.0, 0.0]))
    assert _same_action(inside, inside) and not _same_action(inside, outside)
