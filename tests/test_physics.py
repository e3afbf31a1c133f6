"""Physical sanity of every family's oracle episode, determinism of every registered task, instability.

Bounds (also in docs/simulation.md):
- no folded layer passes through another: after every move at most 5 % of the flap (measured 0-1 %
  over 3 instances of each family) lies less than one vertex radius above the surface of the layer
  beneath, interpolated over that layer's triangles; without self-collision it is 47-93 %;
- edge strain |l/l0 - 1| stays below 20 % during every carry (measured 2-18 %, the most in a two-handed
  trouser-leg fold, at the held vertices) and 10 % at rest after the episode;
- nothing sinks through the table: every vertex centre stays above -radius (its sphere touches the top);
- each hand's picked keypoint is within 1 cm of its place point when the grippers open;
- once the cloth has settled, within 1 cm for corner, half and trousers and within today's values for the others;
- no MuJoCo warning in any step.
"""
from __future__ import annotations

import numpy as np
import pytest

import tasks  # noqa: F401  (chooses the headless GL backend before mujoco loads)
from tasks import suite
from tasks.env import FoldingEnv, TaskSpec
from tasks.families import FAMILY_IDS
from tasks.fidelity import ideal_fold, silhouette_agreement
from tasks.metrics import edge_strain, layer_penetration
from tasks.primitive import (InvalidActionError, PickPlace, PrimitiveConfig, UnstableSimulationError, check_stable,
                             execute, hands_of)
from tasks.scene import MODES, ClothMaterial, Scene, SceneConfig

CARRY_STRAIN_BOUND = 0.20
PENETRATION_BOUND = 0.05
REST_STRAIN_BOUND = 0.10
LANDING_BOUND_M = 0.01


def flap_penetration(env: FoldingEnv, before: np.ndarray, after: np.ndarray) -> float:
    """`layer_penetration` of one move of this env's cloth, with its mesh and vertex radius."""
    return layer_penetration(before, after, env.cloth.triangles, env.cloth.spacing, env.scene_config.material.radius_m)


class ReleaseProbe:
    """Records where the grasped vertex is at the moment the gripper opens."""

    def __init__(self, env: FoldingEnv):
        import mujoco
        self.env, self.at_release, self._step = env, [], mujoco.mj_step
        self._was_active, self._held = False, []

    def __enter__(self):
        import mujoco
        probe = self

        def step(model, data):
            scene = probe.env.scene
            held = [hand.eq_ids[0] for hand in scene.hands if data.eq_active[hand.eq_ids[0]]]
            if probe._was_active and not held:
                probe.at_release.append([data.xpos[model.eq_obj2id[eq]].copy() for eq in probe._held])
            probe._was_active, probe._held = bool(held), held
            probe._step(model, data)
        mujoco.mj_step = step
        return self

    def __exit__(self, *exc):
        import mujoco
        mujoco.mj_step = self._step


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("family", FAMILY_IDS)
def test_every_scene_compiles_and_steps_without_warnings(family, mode):
    import mujoco
    env = FoldingEnv(TaskSpec(family, 0, "seen", mode))
    timestep = env.reset()
    for _ in range(100):
        mujoco.mj_step(env.scene.model, env.scene.data)
    assert env.failure is None and timestep.observation.mask.any()
    assert all(w.number == 0 for w in env.scene.data.warning)
    env.close()


@pytest.fixture(scope="module", params=FAMILY_IDS)
def oracle_episode(request):
    env = FoldingEnv(TaskSpec(request.param, instance=1, split="seen", mode="picker"))
    timestep = env.reset()
    moves = []
    with ReleaseProbe(env) as probe:
        while not timestep.last():
            before = env.cloth_positions()
            action = env.oracle_action()
            timestep = env.step(action)
            moves.append((before, env.cloth_positions(), action))
    yield env, moves, probe.at_release
    env.close()


def test_oracle_episode_is_stable(oracle_episode):
    env, moves, _ = oracle_episode
    assert env.failure is None
    assert all(w.number == 0 for w in env.scene.data.warning), [w.number for w in env.scene.data.warning]
    assert len(moves) == len(env.plan)


def test_no_layer_passes_through_another(oracle_episode):
    env, moves, _ = oracle_episode
    fractions = [flap_penetration(env, before, after) for before, after, _ in moves]
    assert max(fractions) <= PENETRATION_BOUND, fractions


def test_the_short_sleeve_stays_on_top_of_the_body():
    # Arm mode, instance 1: at 250 vertices 30 % of this left sleeve ended under the body's edge, its tip
    # on the table; at the T-shirt's 200 none of it does.
    env = FoldingEnv(TaskSpec("tshirt", instance=1, split="seen", mode="arm"), render_observations=False)
    env.reset()
    assert env.current().subtask.id == "left_sleeve"
    before = env.cloth_positions()
    env.step(env.oracle_action())
    fraction = flap_penetration(env, before, env.cloth_positions())
    assert fraction <= PENETRATION_BOUND, fraction
    env.close()


def test_edge_strain_bounded(oracle_episode):
    env, moves, _ = oracle_episode
    carry = [record.report.max_edge_strain for record in env.history]
    assert max(carry) < CARRY_STRAIN_BOUND, carry
    rest = edge_strain(moves[-1][1], env.cloth.edges(), env.cloth.rest_lengths())
    assert rest.max() < REST_STRAIN_BOUND


def test_nothing_sinks_through_the_table(oracle_episode):
    env, moves, _ = oracle_episode
    radius = env.scene_config.material.radius_m
    assert min(after[:, 2].min() for _, after, _ in moves) > -radius


def test_picked_keypoint_reaches_its_target(oracle_episode):
    env, moves, at_release = oracle_episode
    assert len(at_release) == len(moves)
    for (_, _, action), released in zip(moves, at_release):
        places = [hand.place for hand in hands_of(action)]
        assert len(released) == len(places)
        for point in released:   # each hand's vertex at its own place (which hand took which is the scene's)
            assert min(np.linalg.norm(point[:2] - place[:2]) for place in places) < LANDING_BOUND_M


# Where each hand's grasped vertex lies once the cloth has settled, top-down from its place point. Issue #6
# asks for 1 cm in every family. Picker mode, instance 1: corner 2.3 mm, half 0.8 (16.2 before its lower
# arc), trousers 3.5 (46.1 before the leg fold's lower arc; in arm mode the waist-to-hem fold's corners
# still slide on by up to 50 mm). The triangle's and T-shirt's bounds guard today's values (19.6 and
# 12.3 mm; the triangle's 15.2 when it carried at 0.4 m/s, the T-shirt's 18.2 at 250 vertices; docs/simulation.md
# "What is still not crisp") until their slides are fixed.
SETTLED_OFFSET_BOUND_M = {"corner": 0.01, "triangle": 0.025, "half": 0.01, "tshirt": 0.02, "trousers": 0.01}


def test_picked_vertex_stays_near_its_place_point_after_settling(oracle_episode):
    env, moves, _ = oracle_episode
    offsets = [offset for record in env.history for offset in record.report.settled_offsets_m]
    assert len(offsets) == sum(len(hands_of(action)) for _, _, action in moves)
    assert max(offsets) < SETTLED_OFFSET_BOUND_M[env.spec.family], offsets


@pytest.mark.parametrize("side", (1.0, -1.0))
def test_a_corner_placed_to_the_side_stays_where_it_was_placed(side):
    # On the regular grid a corner placed 3 cm to the side of its target slid back to within 1.3 mm of the
    # oracle's corner (the crease snapped to a straight line of edges), so no rule could fail the fold.
    # Measured on the symmetric irregular towel (arm mode, instance 1): 0.3-0.4 mm from its place, 30 mm from the oracle's.
    env = FoldingEnv(TaskSpec("corner", 1, "seen", "arm"), render_observations=False)
    env.reset()
    action = env.oracle_action()
    start = env.save_state()
    corner = int(np.argmin(np.linalg.norm(env.cloth_positions()[:, :2] - action.pick[:2], axis=1)))
    execute(env.scene, action, env.primitive_for(env.current().subtask))
    oracle_corner = env.cloth_positions()[corner, :2].copy()
    env.restore_state(start)
    direction = (action.place - action.pick)[:2] / np.linalg.norm((action.place - action.pick)[:2])
    place = action.place + side * 0.03 * np.array([-direction[1], direction[0], 0.0])
    execute(env.scene, PickPlace(action.pick, place), env.primitive_for(env.current().subtask))
    landed = env.cloth_positions()[corner, :2]
    assert np.linalg.norm(landed - place[:2]) < 0.01 and np.linalg.norm(landed - oracle_corner) > 0.02
    env.close()


def test_layer_penetration_interpolates_the_layer_beneath():
    # A base triangle on the table and one flap vertex over its interior, far from every base vertex:
    # the nearest-vertex comparison of regular meshes would not see it at all.
    triangles = np.array([[0, 1, 2], [3, 4, 5]])
    before = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0],
                       [0.3, 0.3, 0.0], [0.31, 0.3, 0.0], [0.3, 0.31, 0.0]])
    after = before.copy()
    after[3:, :2] = [[0.03, 0.03], [0.2, 0.2], [0.03, 0.2]]     # the flap's vertices moved > 3 spacings
    for z, expected in ((0.006, 0.0), (0.002, 1 / 3)):
        after[3, 2] = z            # over the base triangle's interior, 6 mm or 2 mm above it
        assert layer_penetration(before, after, triangles, 0.02, 0.003) == pytest.approx(expected)


def test_layer_penetration_ignores_a_base_triangle_seen_edge_on():
    # A base triangle standing up (a crease loop) has no area seen from above: a flap vertex over its
    # line is not inside it, and measuring it raises no division warning.
    triangles = np.array([[0, 1, 2], [3, 4, 5]])
    before = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.05, 0.0, 0.05],
                       [0.3, 0.3, 0.0], [0.31, 0.3, 0.0], [0.3, 0.31, 0.0]])
    after = before.copy()
    after[3:] = [[0.05, 0.0, 0.001], [0.2, 0.2, 0.001], [0.05, 0.2, 0.001]]
    with np.errstate(all="raise"):
        assert layer_penetration(before, after, triangles, 0.02, 0.003) == 0.0


def test_the_towel_scene_has_half_the_material_stiffness():
    # The mesh's young_scale reaches the compiled shell: its in-plane stiffness is half the full one's.
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"), render_observations=False)
    env.reset()
    cloth = env.cloth
    full = Scene(cloth.vertices, cloth.triangles, "picker", bending_scale=cloth.bending_scale).model
    np.testing.assert_allclose(env.scene.model.flex_stiffness, 0.5 * full.flex_stiffness, rtol=1e-12)
    env.close()


def test_self_collision_is_what_keeps_layers_apart():
    # The penetration check must be able to fail: without self-collision the folded corner sinks in.
    env = FoldingEnv(TaskSpec("corner", 1, "seen", "picker"),
                     scene_config=SceneConfig(material=ClothMaterial(self_collision=False)))
    env.reset()
    before = env.cloth_positions()
    env.step(env.oracle_action())
    # 47 % of the flap below the base without self-collision (0 % with it), against a bound of 5 %.
    assert flap_penetration(env, before, env.cloth_positions()) > 0.3
    env.close()


def _first_move_state(name: str) -> np.ndarray:
    env = suite.load(name, instance=2, mode="picker", seed=7)
    env.reset()
    env.step(env.oracle_action())
    state = env.cloth_positions()
    env.close()
    return state


@pytest.mark.parametrize("name", suite.names())
def test_same_spec_gives_bit_identical_states(name):
    first, second = _first_move_state(name), _first_move_state(name)
    assert first.tobytes() == second.tobytes()


def test_instances_and_streams_differ():
    a = FoldingEnv(TaskSpec("tshirt", 0)).cloth.vertices
    b = FoldingEnv(TaskSpec("tshirt", 1)).cloth.vertices
    c = FoldingEnv(TaskSpec("tshirt", 0, stream="train")).cloth.vertices
    assert not np.array_equal(a, b) and not np.array_equal(a, c)


def test_unstable_simulation_is_a_failed_episode_not_a_crash():
    # A 40 ms step with a cloth 500 000 times stiffer diverges without a MuJoCo warning (4.0.1 and 4.1.0 alike):
    # the cloth sinks through the table during the reset. We report it instead of folding a broken state.
    env = FoldingEnv(TaskSpec("half", 0, "seen", "picker"),
                     scene_config=SceneConfig(timestep_s=0.04, material=ClothMaterial(young_pa=1e11)))
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(env.oracle_action())
    assert env.failure is not None and "unstable simulation" in env.failure and "through the table" in env.failure
    env.close()


def test_a_simulator_warning_is_reported_as_unstable():
    import mujoco
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"))
    env.reset()
    before = [w.number for w in env.scene.data.warning]
    check_stable(env.scene, before)   # a settled cloth: nothing to report
    env.scene.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number += 1
    with pytest.raises(UnstableSimulationError, match="unstable simulation: MuJoCo warning mjWARN_BADQACC"):
        check_stable(env.scene, before)
    env.close()


@pytest.mark.parametrize("pick, place, words", [
    ((0.0, 0.0, 0.0), (0.9, 0.0, 0.0), "outside the workspace"),
    ((np.nan, 0.0, 0.0), (0.0, 0.0, 0.0), "finite"),
    ((0.0, 0.0), (0.0, 0.0, 0.0), "3 finite numbers"),
])
def test_actions_outside_the_workspace_are_refused_and_change_nothing(pick, place, words):
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"))
    env.reset()
    before = env.cloth_positions()
    with pytest.raises(InvalidActionError, match=words):
        env.step(PickPlace(np.array(pick), np.array(place)))
    assert env.cloth_positions().tobytes() == before.tobytes() and env.step_index == 0
    env.close()


def test_arm_mode_episode_folds_like_the_picker():
    env = FoldingEnv(TaskSpec("corner", 1, "seen", "arm"))
    timestep = env.reset()
    with ReleaseProbe(env) as probe:
        action = env.oracle_action()
        before = env.cloth_positions()
        env.step(action)
    assert env.failure is None
    assert np.linalg.norm(probe.at_release[0][0][:2] - action.validated().place[:2]) < LANDING_BOUND_M
    assert flap_penetration(env, before, env.cloth_positions()) <= PENETRATION_BOUND
    env.close()


def test_oracle_sees_a_vertex_pressed_into_the_table_on_the_table_top():
    import mujoco
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"))
    env.reset()
    vertex = env.cloth.keypoints[env.plan[0].moves[0].pick]
    body = env.scene.vertex_body_ids[vertex]
    # Slide joints are relative to the compiled rest position: push this vertex just below the table top.
    z_joint = env.scene.model.jnt_qposadr[env.scene.model.body_jntadr[body]] + 2
    env.scene.data.qpos[z_joint] -= env.cloth_positions()[vertex, 2] + 0.001
    mujoco.mj_forward(env.scene.model, env.scene.data)
    assert env.cloth_positions()[vertex, 2] < 0
    action = env.oracle_action().validated()   # would raise InvalidActionError for z < 0
    assert action.pick[2] == 0.0
    env.close()


def test_the_oracle_stops_short_only_of_a_target_on_the_outline():
    from tasks.env import PLACE_MARGIN_M
    from tasks.families import Move

    towel = FoldingEnv(TaskSpec("triangle", 0, "seen", "picker"), render_observations=False)
    tshirt = FoldingEnv(TaskSpec("tshirt", 0, "seen", "picker"), render_observations=False)
    for env, move in ((towel, Move("top_left", "bottom_right", 1.0)),
                      (tshirt, Move("left_sleeve_tip", "left_sleeve_target", 1.0))):
        env.reset()
        keypoints = env.keypoint_positions()
        action = env.action_for(move)
        short = np.linalg.norm(action.place[:2] - keypoints[move.target][:2])
        on_outline = env.cloth.keypoints[move.target] in env.cloth.outline_vertices()
        # A towel corner put on the opposite corner is on a cliff; a sleeve's target, on the body, is not.
        assert short == pytest.approx(PLACE_MARGIN_M if on_outline else 0.0, abs=1e-9)
        assert on_outline == (env is towel)
        env.close()


# ---------------------------------------------------------------------------------------------------
# Fold fidelity: the oracle's folds against the ideal (paper) folds of the flat mesh (tasks.fidelity)
# ---------------------------------------------------------------------------------------------------
# Measured on instance 1 of each family (picker mode) and on instances 0 and 1 in docs/simulation.md's table;
# bounds leave a margin for other instances. Multi-layer folds are the weak spot: the towel's second
# diagonal fold ends as a 5 cm tent over 4 layers, and folding a stack drags the layer beneath.
SILHOUETTE_IOU = {"corner": 0.8, "triangle": 0.8, "half": 0.75, "tshirt": 0.75, "trousers": 0.65}
STAY_MEAN_BOUND_M = 0.016      # mean displacement of the cloth beyond the fold line (more than 2 spacings)
# Above the ideal stack of `layers` x 2 radii. The trousers' waist-to-hem loop is the tallest: its top at
# 42-64 mm over instances 0-3 (picker), 41-67 mm before the leg fold carried at 0.3 m/s.
STACK_ALLOWANCE_M = 0.045


def _subtasks(env: FoldingEnv):
    return [p.subtask for p in env.plan if p.move_index == 0]


def test_final_silhouette_matches_the_ideal_fold(oracle_episode):
    env, moves, _ = oracle_episode
    ideal, _ = ideal_fold(moves[0][0], env.cloth.keypoints, env.spec.family, _subtasks(env), env.cloth.spacing)
    iou, area = silhouette_agreement(moves[-1][1], ideal, env.cloth.triangles)
    assert iou >= SILHOUETTE_IOU[env.spec.family] and 0.85 <= area <= 1.2, (iou, area)


def test_the_cloth_beyond_the_fold_line_stays_put(oracle_episode):
    env, moves, _ = oracle_episode
    for before, after, action in moves:
        hand = hands_of(action)[0]
        normal = hand.place[:2] - hand.pick[:2]
        beyond = (before[:, :2] - 0.5 * (hand.pick[:2] + hand.place[:2])) @ normal > 2 * env.cloth.spacing * np.linalg.norm(normal)
        if beyond.any():
            assert np.linalg.norm(after[beyond] - before[beyond], axis=1).mean() < STAY_MEAN_BOUND_M


def test_stack_height_is_bounded_by_the_number_of_layers(oracle_episode):
    env, moves, _ = oracle_episode
    _, layers = ideal_fold(moves[0][0], env.cloth.keypoints, env.spec.family, _subtasks(env), env.cloth.spacing)
    radius = env.scene_config.material.radius_m
    assert moves[-1][1][:, 2].max() < 2 * radius * layers.max() + STACK_ALLOWANCE_M


def test_ideal_fold_of_a_half_fold_is_half_the_cloth_in_two_layers():
    env = FoldingEnv(TaskSpec("half", 0, "seen", "picker"))
    flat = env.cloth.vertices
    ideal, layers = ideal_fold(flat, env.cloth.keypoints, "half", _subtasks(env), env.cloth.spacing)
    from tasks.metrics import top_down_mask
    area = top_down_mask(ideal, env.cloth.triangles).sum() / top_down_mask(flat, env.cloth.triangles).sum()
    assert area == pytest.approx(0.5, abs=0.05) and layers.max() == 2


def test_a_subtask_carries_at_its_own_speed_unless_the_env_is_told_otherwise():
    half = FoldingEnv(TaskSpec("half", 0, "seen", "picker"))
    assert {half.primitive_for(step.subtask).carry_speed_m_s for step in half.plan} == {0.25}
    trousers = FoldingEnv(TaskSpec("trousers", 0, "seen", "picker"))
    assert [trousers.primitive_for(step.subtask).carry_speed_m_s for step in trousers.plan] == [0.3, 0.4]
    assert {half.primitive_for(step.subtask).apex_scale for step in half.plan} == {0.8}
    assert [trousers.primitive_for(step.subtask).apex_scale for step in trousers.plan] == [0.8, 1.0]
    for towel in ("corner", "triangle"):
        env = FoldingEnv(TaskSpec(towel, 0, "seen", "picker"))
        assert {env.primitive_for(step.subtask) for step in env.plan} == {PrimitiveConfig(carry_speed_m_s=0.5)}
    tshirt = FoldingEnv(TaskSpec("tshirt", 0, "seen", "picker"))
    assert {tshirt.primitive_for(step.subtask) for step in tshirt.plan} == {PrimitiveConfig()}
    chosen = PrimitiveConfig(carry_speed_m_s=0.5)
    told = FoldingEnv(TaskSpec("half", 0, "seen", "picker"), primitive_config=chosen)
    assert all(told.primitive_for(step.subtask) is chosen for step in told.plan)


@pytest.mark.parametrize("apex_scale", (1.0, 0.6))
def test_the_carry_rises_to_its_apex_scale_of_the_fold_radius(apex_scale):
    from tasks.primitive import fold_radius
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"), render_observations=False)
    env.reset()
    action = env.oracle_action()
    gripper = env.scene.hands[0].body_id
    heights = []
    config = PrimitiveConfig(apex_scale=apex_scale)
    execute(env.scene, action, config, lambda k: heights.append(env.scene.data.xpos[gripper, 2]))
    # The apex lies over the middle of the carry, where the rise from the pick to the release height (the
    # place plus the clearance; nothing lies beneath this corner's place) is half done.
    midway = 0.5 * (action.pick[2] + action.place[2] + config.place_clearance_m)
    expected = apex_scale * fold_radius(action.pick, action.place)
    env.close()
    assert max(heights) - midway == pytest.approx(expected, abs=0.002)


def test_cloth_on_table_and_cloth_on_cloth_have_their_own_friction():
    import mujoco
    config = SceneConfig(table_friction=0.7, material=ClothMaterial(friction=1.3))
    env = FoldingEnv(TaskSpec("corner", 0, "seen", "picker"), scene_config=config, render_observations=False)
    env.reset()
    env.step(env.oracle_action())   # a folded corner: cloth on cloth as well as on the table
    data, table = env.scene.data, mujoco.mj_name2id(env.scene.model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    n = data.ncon
    friction, geoms, flexes = data.contact.friction[:n, 0], data.contact.geom[:n], data.contact.flex[:n]
    on_table = (geoms == table).any(axis=1)
    on_cloth = (flexes >= 0).all(axis=1)
    assert on_table.any() and on_cloth.any()
    assert set(friction[on_table]) == {0.7} and set(friction[on_cloth]) == {1.3}
    env.close()
