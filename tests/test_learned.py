"""The learned policies' pipeline: demonstrations (write, verify, resume, corruption), consistent
augmentation, the network's losses and decoding, training (deterministic, resumable), checkpoints
(round trip, corrupt or mismatched files), `bench predict`, and one `bench run` episode of a trained model.

A small collection (three picker-mode demonstrations each of the corner and half folds) is made once per
session; the training runs here last one or two epochs, to test the mechanics, not the accuracy.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark.cli import main
from policies.base import PolicyLoadError
from policies.learned.ours.configuration import OursConfig
from policies.learned.ours.modeling import OursModel, read_checkpoint
from policies.shared.blocks import choose_points, point_loss
from policies.shared.hardware import native_bf16
from training.demos import DemoFileError, collect, demo_path, read_demonstrations, verify
from training.loop import uses_bf16
from training.samples import PlaneTransform, augmentations, split_samples, view, world_turn

TINY = OursConfig(use_graph=False, dim=32, depth=1, heads=2, nodes=16)


@pytest.fixture(scope="session")
def demos(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demos")
    collect(out, 3, ("corner", "half"), mode="picker", workers=2, quiet=True)
    return out


def test_a_collection_reads_back_verified_and_resumes(demos: Path, tmp_path: Path) -> None:
    assert verify(demos, ("corner", "half")) == {"corner": 3, "half": 3}
    demo = next(read_demonstrations(demo_path(demos, "half")))
    steps = demo.steps
    assert demo.depth_m.shape == (steps + 1, 224, 224) and demo.particles.shape[0] == steps + 1
    # The half fold's first step is two-handed: both hands' picks are the oracle's keypoints.
    assert demo.two_handed[0] and np.isfinite(demo.pick[0]).all() and (demo.grasped_vertex[0] >= 0).all()
    assert set(demo.actor) <= {"policy", "oracle"} and demo.done[-1]
    assert np.allclose(demo.pick_px[0], demo.camera.world_to_pixel(demo.pick[0]))
    # An interrupted demonstration (not marked complete) is rewritten by the next collection.
    import h5py
    import shutil

    copy = tmp_path / "demos"
    shutil.copytree(demos, copy)
    with h5py.File(demo_path(copy, "corner"), "a") as handle:
        handle["data/demo_2"].attrs["complete"] = False
    with pytest.raises(DemoFileError, match="demo_2: incomplete"):
        verify(copy, ("corner",))
    collect(copy, 3, ("corner",), mode="picker", workers=1, quiet=True)
    assert verify(copy, ("corner",)) == {"corner": 3}


def test_altered_and_truncated_files_are_reported_with_path_and_index(demos: Path, tmp_path: Path) -> None:
    import h5py
    import shutil

    altered = tmp_path / "altered"
    shutil.copytree(demos, altered)
    with h5py.File(demo_path(altered, "half"), "a") as handle:
        handle["data/demo_1/pick"][0, 0, 0] += 0.01
    with pytest.raises(DemoFileError, match=r"half\.hdf5 demonstration demo_1: .*checksum"):
        verify(altered, ("half",))
    truncated = tmp_path / "truncated"
    truncated.mkdir()
    data = demo_path(demos, "corner").read_bytes()
    demo_path(truncated, "corner").write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFileError, match=r"corner\.hdf5: not a readable HDF5 file"):
        verify(truncated, ("corner",))


def test_augmentation_moves_image_and_targets_together(demos: Path) -> None:
    train, _ = split_samples(read_demonstrations(demo_path(demos, "corner")), every=3)
    sample = train[0]
    transform = PlaneTransform(np.radians(8.0), (5.0, -3.0), (224 - 1) / 2)
    moved = view(sample, transform)
    # The pixel under the target keeps its content: the warped mask at the moved pick equals the original's.
    for original, new in ((sample.pick_px[0], moved.pick_px[0]), (sample.place_px[0], moved.place_px[0])):
        u, v = np.rint(original).astype(int)
        nu, nv = np.rint(new).astype(int)
        assert abs(float(moved.depth[nv, nu]) - float(sample.depth[v, u])) < 0.004
    assert abs(int(moved.mask.sum()) - int(sample.mask.sum())) < 0.03 * sample.mask.sum()


def test_a_world_turn_moves_pixels_as_turning_the_cloth_moves_them(demos: Path) -> None:
    sample = split_samples(read_demonstrations(demo_path(demos, "half")), every=3)[0][0]
    camera, particles = sample.camera, sample.particles
    angle = np.radians(30.0)
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    turned = particles.copy()
    turned[:, :2] = (particles[:, :2] - camera.position[:2]) @ turn.T + camera.position[:2]
    transform = world_turn(30.0, (0.0, 0.0), (camera.width - 1) / 2)
    assert np.abs(transform.apply(camera.world_to_pixel(particles)) - camera.world_to_pixel(turned)).max() < 1e-4


def test_pose_range_views_stay_in_the_family_s_range_and_are_seeded(demos: Path) -> None:
    from tasks.families import get_family

    train, _ = split_samples(list(read_demonstrations(demo_path(demos, "half"))), every=3)
    views = augmentations(train, 8, seed=0)
    low, high = get_family("half").rotation_deg
    for sample, transforms in zip(train, views):
        assert transforms[0].angle_rad == 0.0 and transforms[0].shift_px == (0.0, 0.0)
        poses = [sample.rotation_deg - np.degrees(t.angle_rad) for t in transforms]
        assert all(low <= pose <= high for pose in poses)
        assert max(poses) - min(poses) > 40.0      # spread over the range, not a few small turns
    assert views == augmentations(train, 8, seed=0) and views != augmentations(train, 8, seed=1)
    assert abs(augmentations(train, 3, seed=0, rotation="small")[0][1].angle_rad) <= np.radians(10.0)
    with pytest.raises(ValueError, match="unknown rotation augmentation 'huge'; accepted: pose-range, small"):
        augmentations(train, 3, seed=0, rotation="huge")


def test_the_oracle_s_rule_on_the_recorded_particles_gives_the_recorded_action(demos: Path) -> None:
    """What makes relabelling sound: the oracle's action is a function of the particles a demonstration keeps."""
    from tasks.cloth import ClothMesh
    from tasks.env import scripted_pick_place
    from tasks.families import get_family

    for family_id in ("corner", "half"):
        family = get_family(family_id)
        for demo in read_demonstrations(demo_path(demos, family_id)):
            outline = ClothMesh(family.cloth_kind, demo.rest_positions, demo.triangles, demo.keypoints, 0.0).outline_vertices()
            for t in demo.policy_steps():
                subtask = family.subtasks[demo.subtask[t]]
                k = demo.subtask[:t].count(subtask.id)
                keypoints = {name: demo.particles[t][i].astype(np.float64) for name, i in demo.keypoints.items()}
                for hand, move in enumerate(subtask.steps[k]):
                    action = scripted_pick_place(keypoints, move, demo.keypoints[move.target] in outline)
                    assert np.abs(action.pick - demo.pick[t][hand]).max() < 1e-6
                    assert np.abs(action.place - demo.place[t][hand]).max() < 1e-6


def test_relabelled_samples_are_the_other_seen_subtasks_a_state_admits(demos: Path) -> None:
    from tasks.families import get_family
    from tasks.instructions import instructions_for
    from training.samples import relabelled_samples, samples_of

    for demo in read_demonstrations(demo_path(demos, "half")):
        own, extra = samples_of(demo), relabelled_samples(demo)
        # From the flat cloth every other seen direction ("down" is the unseen one); after the corners, none.
        assert sorted(s.subtask for s in extra) == sorted({"left", "right", "up"} - {demo.subtask[0]})
        for sample in extra:
            assert sample.relabelled and sample.step == 0 and sample.two_handed and not sample.completes
            assert np.array_equal(sample.depth, own[0].depth) and sample.after_depth is None
            assert sample.instruction in {i.text for i in instructions_for("half", sample.subtask, "seen")}
            corners = [demo.keypoints[m.pick] for m in get_family("half").subtasks[sample.subtask].steps[0]]
            assert np.abs(sample.pick_px - demo.camera.world_to_pixel(demo.particles[0][corners])).max() < 1e-3
        assert [s.instruction for s in extra] == [s.instruction for s in relabelled_samples(demo)]
    for demo in read_demonstrations(demo_path(demos, "corner")):
        for sample in relabelled_samples(demo):
            # never a corner this episode has begun or done, nor the unseen bottom-right
            assert sample.subtask not in demo.subtask[:sample.step + 1] and sample.subtask != "bottom_right"
    train, validation = split_samples(read_demonstrations(demo_path(demos, "half")), every=3, relabel=True)
    assert any(s.relabelled for s in train) and not any(s.relabelled for s in validation)


def test_oracle_states_add_the_states_before_the_oracle_s_unseen_subtasks(demos: Path) -> None:
    from types import SimpleNamespace

    from tasks.names import CORNERS
    from training.samples import cross_family_samples, relabelled_samples, relabelled_states

    # The T-shirt's flat state (before the oracle's unseen left sleeve) is added, its hem fold's is not;
    # the trousers' only oracle step is the finishing waist fold.
    tshirt = SimpleNamespace(family="tshirt", actor=["oracle", "policy", "oracle"],
                             subtask=["left_sleeve", "right_sleeve", "hem_to_shoulders"])
    assert relabelled_states(tshirt) == [1] and relabelled_states(tshirt, oracle_states=True) == [0, 1]
    trousers = SimpleNamespace(family="trousers", actor=["policy", "oracle"], subtask=["left_fold", "waist_to_hem"])
    assert relabelled_states(trousers, oracle_states=True) == [0]
    added = 0
    for demo in read_demonstrations(demo_path(demos, "corner")):
        oracle_step = demo.actor.index("oracle")
        assert demo.subtask[oracle_step] == "bottom_right"
        plain, more = relabelled_samples(demo), relabelled_samples(demo, oracle_states=True)
        assert [(s.step, s.subtask) for s in plain] == [(s.step, s.subtask) for s in more if s.step != oracle_step]
        at_oracle = [s for s in more if s.step == oracle_step]
        # the seen corners not yet begun, never the unseen bottom-right one the oracle is about to fold
        assert sorted(s.subtask for s in at_oracle) == sorted(set(CORNERS) - set(demo.subtask[:oracle_step + 1]))
        assert all(s.relabelled and s.after_depth is None for s in at_oracle)
        added += len(at_oracle)
        assert {s.step for s in cross_family_samples(demo, oracle_states=True)} <= {oracle_step, *demo.policy_steps()}
    assert added
    assert not any(s.step not in d.policy_steps() for d in read_demonstrations(demo_path(demos, "half"))
                   for s in relabelled_samples(d, oracle_states=True))
    with pytest.raises(ValueError, match="--relabel, --cross-family or --midway"):
        split_samples(read_demonstrations(demo_path(demos, "half")), every=3, oracle_states=True)


def test_cross_family_samples_are_the_other_towel_family_s_first_folds_of_unmoved_corners(demos: Path) -> None:
    from tasks.families import get_family
    from tasks.instructions import instructions_for
    from tasks.names import OPPOSITE_CORNER
    from training.ours import paraphrases
    from training.samples import UNMOVED_M, cross_family_samples, samples_of

    triangle = get_family("triangle")
    found = 0
    for demo in read_demonstrations(demo_path(demos, "corner")):
        own = {s.step: s for s in samples_of(demo)}
        extra = cross_family_samples(demo)
        assert [s.instruction for s in extra] == [s.instruction for s in cross_family_samples(demo)]
        for sample in extra:
            found += 1
            subtask = triangle.subtasks[sample.subtask]
            corner = subtask.steps[0][0].pick
            assert sample.subtask_family == sample.instruction_family == "triangle" and subtask.role == "seen"
            assert sample.relabelled and not sample.completes and not sample.two_handed and sample.after_depth is None
            assert sample.instruction in {i.text for i in instructions_for("triangle", sample.subtask, "seen")}
            assert np.array_equal(sample.depth, own[sample.step].depth)
            # The corner and the one it is laid on lie where they lay before the first fold ...
            for name in (corner, OPPOSITE_CORNER[corner]):
                index = demo.keypoints[name]
                assert np.linalg.norm(demo.particles[sample.step][index] - demo.particles[0][index]) <= UNMOVED_M
            # ... so the bottom-right corner is never laid on the centre (the corner fold's unseen task).
            centre_px = demo.camera.world_to_pixel(demo.particles[sample.step][demo.keypoints["centre"]][None])[0]
            assert np.linalg.norm(sample.place_px[0] - centre_px) > 40
        # A variant reads another seen phrasing of the triangle's sub-task.
        for sample, texts in zip(extra, paraphrases(extra, 4, seed=0)):
            assert {*texts} <= {i.text for i in instructions_for("triangle", sample.subtask, "seen")}
    assert found
    # No other family folds the half fold's rectangle.
    assert not any(cross_family_samples(d) for d in read_demonstrations(demo_path(demos, "half")))
    train, validation = split_samples(read_demonstrations(demo_path(demos, "corner")), every=3, cross_family=True)
    assert any(s.subtask_family for s in train) and not any(s.subtask_family for s in validation)


@pytest.fixture(scope="session")
def triangle_demos(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("triangle_demos")
    collect(out, 2, ("triangle",), mode="picker", workers=2, quiet=True)
    return out


def test_midway_samples_label_the_state_after_a_first_diagonal_with_both_free_corners(
        triangle_demos: Path, demos: Path) -> None:
    from tasks.families import get_family
    from tasks.instructions import instructions_for
    from tasks.names import OPPOSITE_CORNER
    from training.samples import UNMOVED_M, midway_samples, samples_of

    triangle = get_family("triangle")
    for demo in read_demonstrations(demo_path(triangle_demos, "triangle")):
        own = {s.step: s for s in samples_of(demo)}
        first, second = own[demo.policy_steps()[0]], own[demo.policy_steps()[1]]
        assert (first.subtask_step, second.subtask_step) == (0, 1)
        folded = triangle.subtasks[first.subtask].steps[0][0].pick
        extra = midway_samples(demo)
        assert [s.instruction for s in extra] == [s.instruction for s in midway_samples(demo)]
        # Only the state before the second diagonal, labelled with both corners still free, each named first
        # by a seen triangle (the unseen pair's words never appear).
        assert {s.step for s in extra} == {second.step}
        free = set(OPPOSITE_CORNER) - {folded, OPPOSITE_CORNER[folded]}
        assert {triangle.subtasks[s.subtask].steps[0][0].pick for s in extra} == free
        for sample in extra:
            subtask = triangle.subtasks[sample.subtask]
            assert subtask.role == "seen" and sample.subtask != first.subtask and sample.subtask_family is None
            assert sample.relabelled and not sample.completes and sample.after_depth is None and sample.subtask_step == 0
            assert sample.instruction in {i.text for i in instructions_for("triangle", sample.subtask, "seen")}
            assert np.array_equal(sample.depth, second.depth)
            corner = subtask.steps[0][0].pick
            assert sample.grasped_vertex[0] == demo.keypoints[corner]
            for name in (corner, OPPOSITE_CORNER[corner]):
                index = demo.keypoints[name]
                assert np.linalg.norm(demo.particles[sample.step][index] - demo.particles[0][index]) <= UNMOVED_M
    # One-step sub-tasks have no midway states.
    assert not any(midway_samples(d) for d in read_demonstrations(demo_path(demos, "corner")))
    train, validation = split_samples(read_demonstrations(demo_path(triangle_demos, "triangle")), every=2,
                                      midway=True)
    plain, _ = split_samples(read_demonstrations(demo_path(triangle_demos, "triangle")), every=2)
    assert len(train) == len(plain) + 2 and len(validation) == 2


def test_clause_samples_name_each_diagonal_alone_with_a_seen_first_clause(triangle_demos: Path, demos: Path) -> None:
    from tasks.families import get_family
    from tasks.instructions import instructions_for
    from training.ours import paraphrases
    from training.samples import clause_samples, first_clause, samples_of

    assert first_clause("Fold the top right corner to the bottom left corner, then fold the top left corner to "
                        "the bottom right corner.") == "Fold the top right corner to the bottom left corner."
    assert first_clause("Bring the top right corner onto the bottom left corner and then the top left corner onto "
                        "the bottom right corner.") == "Bring the top right corner onto the bottom left corner."
    assert first_clause("Fold the cloth diagonally from the top right. Then fold it diagonally from the top left") == (
        "Fold the cloth diagonally from the top right.")
    assert first_clause("Fold the bottom left corner to the centre.") == "Fold the bottom left corner to the centre."
    triangle = get_family("triangle")
    first_clauses = {first_clause(i.text) for s in triangle.subtasks.values() if s.role == "seen"
                     for i in instructions_for("triangle", s.id, "seen")}
    for demo in read_demonstrations(demo_path(triangle_demos, "triangle")):
        own = samples_of(demo)
        alone = clause_samples(own)
        assert [s.instruction for s in alone] == [s.instruction for s in clause_samples(own)]   # deterministic
        assert len(alone) == len(own) == 2
        for sample, clause in zip(own, alone):
            move = triangle.subtasks[sample.subtask].steps[sample.subtask_step]
            # The same state and action, read as the move alone: a seen sub-task that begins with it.
            assert triangle.subtasks[clause.subtask].steps[0] == move and triangle.subtasks[clause.subtask].role == "seen"
            assert clause.instruction in first_clauses and "then" not in clause.instruction.lower()
            assert np.array_equal(clause.pick_px, sample.pick_px, equal_nan=True) and np.array_equal(clause.depth, sample.depth)
            assert clause.single_move and clause.relabelled and clause.subtask_step == 0 and clause.after_depth is None
        # Paraphrased, a move named alone stays a first clause.
        for texts in paraphrases(alone, 6, seed=0):
            assert all(t in first_clauses for t in texts)
    # One-step sub-tasks are named alone already.
    assert not any(clause_samples(samples_of(d)) for d in read_demonstrations(demo_path(demos, "corner")))
    train, _ = split_samples(read_demonstrations(demo_path(triangle_demos, "triangle")), every=2, clauses=True)
    plain, _ = split_samples(read_demonstrations(demo_path(triangle_demos, "triangle")), every=2)
    assert len(train) == 2 * len(plain)


def test_graspable_landmarks_are_the_seen_picks_and_each_pick_is_one_of_the_visible(demos: Path) -> None:
    from training.samples import graspable_landmarks, relabelled_samples, samples_of

    # The towel's four corners (the bottom-right one from the triangle fold's picks); never a keypoint
    # that only an unseen sub-task picks.
    assert graspable_landmarks("square") == ("bottom_left", "bottom_right", "top_left", "top_right")
    assert graspable_landmarks("tshirt") == ("right_sleeve_tip",)
    assert graspable_landmarks("trousers") == ("left_hem_outer", "waist_left")
    for family in ("corner", "half"):
        for demo in read_demonstrations(demo_path(demos, family)):
            for sample in samples_of(demo) + relabelled_samples(demo):
                for hand in range(2 if sample.two_handed else 1):
                    assert np.linalg.norm(sample.landmark_px - sample.pick_px[hand], axis=1).min() < 0.5
    # A turned view turns the landmarks with the image.
    sample = samples_of(next(iter(read_demonstrations(demo_path(demos, "corner")))))[0]
    turn = PlaneTransform(np.radians(20.0), (3.0, -2.0), 111.5)
    assert np.allclose(view(sample, turn).landmark_px, turn.apply(sample.landmark_px))


def test_the_landmark_loss_teaches_offsets_that_reach_the_nearest_landmark() -> None:
    from policies.shared.blocks import landmark_offset_loss

    anchors = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [200.0, 200.0]]])
    valid = torch.ones(1, 3, dtype=torch.bool)
    landmarks, present = torch.tensor([[[2.0, 1.0], [9.0, 1.0]]]), torch.tensor([[True, True]])
    reaching = torch.tensor([[[[2.0, 1.0], [-1.0, 1.0], [50.0, 50.0]]]]).expand(1, 2, 3, 2)
    assert float(landmark_offset_loss(reaching, anchors, valid, landmarks, present, 6.0, 16.0)) < 1e-6
    # Far candidates do not count; near ones pointing elsewhere do; without landmarks there is nothing to learn.
    assert float(landmark_offset_loss(torch.zeros(1, 2, 3, 2), anchors, valid, landmarks, present, 6.0, 16.0)) > 0.01
    assert float(landmark_offset_loss(torch.zeros(1, 2, 3, 2), anchors, valid, landmarks, ~present, 6.0, 16.0)) == 0.0


def test_paraphrases_are_seen_phrasings_of_the_same_subtask_and_seeded(demos: Path) -> None:
    from tasks.instructions import instructions_for
    from training.ours import paraphrases

    train, _ = split_samples(read_demonstrations(demo_path(demos, "corner")), every=3)
    texts = paraphrases(train, 8, seed=0)
    assert texts == paraphrases(train, 8, seed=0) and texts != paraphrases(train, 8, seed=1)
    for sample, variants in zip(train, texts):
        assert variants[0] == sample.instruction
        seen = {i.text for i in instructions_for("corner", sample.subtask, "seen")}
        unseen = {i.text for i in instructions_for("corner", sample.subtask, "unseen-instructions")}
        assert set(variants) <= seen and not set(variants) & unseen
    assert len({t for variants in texts for t in variants[1:]}) > len(train)   # new phrasings, not copies


def test_the_chosen_point_is_the_best_candidate_plus_its_offset() -> None:
    logits = torch.tensor([[[0.0, 3.0, 1.0]]])
    offsets = torch.tensor([[[[9.0, 9.0], [1.5, -2.0], [7.0, 7.0]]]])
    anchors = torch.tensor([[[0.0, 0.0], [10.0, 20.0], [30.0, 30.0]]])
    valid = torch.tensor([[True, True, True]])
    assert choose_points(logits, offsets, anchors, valid).tolist() == [[[11.5, 18.0]]]
    valid = torch.tensor([[True, False, True]])
    assert choose_points(logits, offsets, anchors, valid).tolist() == [[[37.0, 37.0]]]
    # The loss is lowest when the logits and the offset both point at the target.
    target = torch.tensor([[[11.5, 18.0]]])
    good = point_loss(logits, offsets, anchors, torch.ones(1, 3, dtype=torch.bool), target, 6.0, 16.0)
    worse = point_loss(logits, offsets + 4.0, anchors, torch.ones(1, 3, dtype=torch.bool), target, 6.0, 16.0)
    assert float(good) < float(worse)


def test_a_two_handed_loss_keeps_the_oracle_s_hand_order_unless_told_either() -> None:
    from training.ours import action_loss

    torch.manual_seed(0)
    model = OursModel(TINY).eval()
    batch = {"image": torch.rand(2, 2, 224, 224), "text": torch.rand(2, 32, 384), "text_mask": torch.ones(2, 32, dtype=torch.bool)}
    out = model(**batch)
    pick, place = torch.rand(2, 2, 2) * 224, torch.rand(2, 2, 2) * 224
    hands = torch.tensor([2, 2])
    straight, _ = action_loss(out, pick, place, hands, TINY, "either")
    swapped, _ = action_loss(out, pick.flip(1), place.flip(1), hands, TINY, "either")
    assert torch.allclose(straight, swapped)
    # In the oracle's order the two heads have their own targets: swapping the labels changes the loss,
    # and "either" is the smaller of the two orders.
    ordered, _ = action_loss(out, pick, place, hands, TINY)
    reordered, _ = action_loss(out, pick.flip(1), place.flip(1), hands, TINY)
    assert not torch.allclose(ordered, reordered)
    assert straight <= torch.minimum(ordered, reordered) + 1e-6


def _random_batch() -> dict[str, torch.Tensor]:
    """One observation of random numbers in the shapes TINY reads (an image, 32 text tokens, all kept)."""
    return {"image": torch.rand(1, 2, 224, 224), "text": torch.rand(1, 32, 384), "text_mask": torch.ones(1, 32, dtype=torch.bool)}


def test_the_place_is_told_its_hand_s_pick() -> None:
    from dataclasses import replace

    torch.manual_seed(0)
    model = OursModel(replace(TINY, place_given_pick=True)).eval()
    batch = _random_batch()
    with torch.inference_mode():
        own = model(**batch)
        chosen = choose_points(own["pick_logits"], own["pick_offsets"], own["pick_anchors"], own["pick_valid"])
        # By default the place is conditioned on the network's own pick: the same as being told it.
        told = model(**batch, pick_px=chosen)
        assert torch.equal(own["place_logits"], told["place_logits"])
        # Another pick for hand 0 moves hand 0's place scores and leaves hand 1's.
        moved = model(**batch, pick_px=chosen + torch.tensor([[[60.0, -40.0], [0.0, 0.0]]]))
        # Without offsets (the paper's action space) the place is scored again for the pick actually made.
        node_picks, node_places = model.choose(own, pick_offset=False)
        again = model(**batch, pick_px=node_picks)
        assert torch.equal(node_places, choose_points(again["place_logits"], again["place_offsets"],
                                                      again["place_anchors"], again["place_valid"]))
    assert not torch.allclose(moved["place_logits"][:, 0], own["place_logits"][:, 0])
    assert torch.equal(moved["place_logits"][:, 1], own["place_logits"][:, 1])
    assert torch.equal(moved["pick_logits"], own["pick_logits"])
    # Checkpoints written before the option read as without it.
    assert OursConfig.from_dict({k: v for k, v in TINY.to_dict().items() if k != "place_given_pick"}).place_given_pick is False


def test_a_place_toward_a_target_is_gamma_of_the_way_from_the_pick_whose_position_it_is_not_told() -> None:
    from dataclasses import replace

    from training.ours import action_loss

    torch.manual_seed(0)
    model = OursModel(replace(TINY, place_toward_target=True)).eval()
    batch = _random_batch()
    with torch.inference_mode():
        out = model(**batch)
        picks, places = model.choose(out)
        targets = choose_points(out["place_logits"], out["place_offsets"], out["place_anchors"], out["place_valid"])
        # Untrained, gamma starts at 1: the place is the target.
        assert torch.allclose(out["place_gamma"], torch.ones(1, 2))
        assert torch.allclose(places, targets)
        # The target knows what was picked, not where: the paper's argmax pick (no offset) moves the place
        # along, and being told a point nearest the same candidate changes nothing.
        node_picks, node_places = model.choose(out, pick_offset=False)
        assert torch.allclose(node_places, targets)
        assert torch.equal(model(**batch, pick_px=node_picks + 0.5)["place_logits"], out["place_logits"])
        # Told another candidate for hand 0, hand 0's target scores change and hand 1's do not.
        other = model(**batch, pick_px=node_picks + torch.tensor([[[48.0, 0.0], [0.0, 0.0]]]))
        assert not torch.allclose(other["place_logits"][:, 0], out["place_logits"][:, 0])
        assert torch.equal(other["place_logits"][:, 1], out["place_logits"][:, 1])
        out["place_gamma"] = torch.full((1, 2), 0.9)
        _, short = model.choose(out)
        assert torch.allclose(short, picks + 0.9 * (targets - picks))
    # The loss teaches the target the oracle aimed at: the pick plus the way to the place over gamma.
    model.train()
    out = model(**batch)
    pick, target = torch.tensor([[[20.0, 30.0], [0.0, 0.0]]]), torch.tensor([[[120.0, 110.0], [0.0, 0.0]]])
    gamma = torch.tensor([[0.9, 1.0]])
    place = pick + gamma[..., None] * (target - pick)
    loss, _ = action_loss(out, pick, place, torch.tensor([1]), model.config, place_gamma=gamma)
    loss.backward()
    assert model.place_head.gamma[1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="pass place_gamma"):
        action_loss(out, pick, place, torch.tensor([1]), model.config)
    with pytest.raises(ValueError, match="two kinds of place head"):
        replace(TINY, place_toward_target=True, place_given_pick=True)
    assert OursConfig.from_dict({k: v for k, v in TINY.to_dict().items() if k != "place_toward_target"}).place_toward_target is False


def test_the_targets_recovered_from_the_oracle_s_gamma_are_its_target_keypoints(demos: Path) -> None:
    from tasks.families import get_family
    from training.samples import step_gammas

    train, _ = split_samples([d for f in sorted(demos.glob("*.hdf5")) for d in read_demonstrations(f)], every=3)
    demo = {d.instance: d for d in read_demonstrations(demos / "corner.hdf5")}
    corner = [s for s in train if s.family == "corner"]
    assert corner and all(step_gammas(s).tolist() == [0.9, 1.0] for s in corner)
    for sample in corner:   # every corner goes 0.9 of the way to one point: the centre, whichever corner it is
        target_px = sample.pick_px[0] + (sample.place_px[0] - sample.pick_px[0]) / 0.9
        centre = demo[sample.instance].particles[sample.step][demo[sample.instance].keypoints["centre"]]
        assert np.linalg.norm(target_px - sample.camera.world_to_pixel(centre[None].astype(np.float64))[0]) < 1.0
    half = [s for s in train if s.family == "half"]
    steps = get_family("half").subtasks[half[0].subtask].steps
    assert step_gammas(half[0]).tolist() == [m.gamma for m in steps[half[0].subtask_step]] + [1.0] * (2 - len(steps[half[0].subtask_step]))


@pytest.mark.parametrize("option, reader, reads, unread", [("pick_reads_text", "pick_reader", "pick_logits", "place_logits"),
                                                           ("place_reads_text", "place_reader", "place_logits", "pick_logits")])
def test_a_text_reader_starts_as_nothing_and_reads_only_the_kept_words(option: str, reader: str, reads: str,
                                                                        unread: str) -> None:
    from dataclasses import replace

    from policies.learned.ours.modeling import build_model

    torch.manual_seed(0)
    plain = OursModel(TINY).eval()
    reading = replace(TINY, **{option: True})
    added = build_model({"config": TINY.to_dict(), "state_dict": plain.state_dict()}, config=reading,
                        fresh=(reader,)).eval()
    batch = _random_batch()
    batch["text_mask"][:, 12:] = False
    with torch.inference_mode():
        # A reader added to a trained network leaves its outputs as they were (its projection starts at zero).
        before, after = plain(**batch), added(**batch)
        assert all(torch.equal(before[k], after[k]) for k in ("pick_logits", "pick_offsets", "place_logits"))
        torch.nn.init.normal_(getattr(added, reader).out.weight, std=0.5)
        read = added(**batch)
        assert not torch.allclose(read[reads], before[reads])
        assert torch.equal(read[unread], before[unread])   # the other head does not read through it
        # Words masked out change nothing.
        batch["text"][:, 12:] += 1.0
        assert torch.equal(added(**batch)[reads], read[reads])
    # And it can be dropped again; checkpoints written before the option read as without it.
    dropped = build_model({"config": reading.to_dict(), "state_dict": added.state_dict()}, config=TINY,
                          fresh=(reader,))
    assert not hasattr(dropped, reader)
    assert OursConfig.from_dict({k: v for k, v in TINY.to_dict().items() if k != option}).to_dict()[option] is False


def test_clause_labels_mark_the_words_of_the_step_due() -> None:
    from policies.shared.text import load_text_encoder
    from tasks.instructions import instructions_for
    from training.ours import clause_labels
    from training.rewording import reword

    encoder = load_text_encoder("minilm")
    text = "Fold the top left corner to the bottom right corner, then fold the top right corner to the bottom left corner."
    words = encoder._tokenizer.convert_ids_to_tokens(encoder._tokenizer(text)["input_ids"])
    first, second = clause_labels(text, 0, 2, encoder), clause_labels(text, 1, 2, encoder)
    then = words.index("then")
    assert first[1:then].tolist() == [1.0] * (then - 1) and first[then:len(words) - 1].tolist() == [0.0] * (len(words) - 1 - then)
    assert np.array_equal(second[1:len(words) - 1], 1.0 - first[1:len(words) - 1])
    for labels in (first, second):   # the special tokens always count; padding never
        assert labels[0] == labels[len(words) - 1] == 1.0 and (labels[len(words):] == -1.0).all()
    single = clause_labels("Fold the corner at the top left to the centre.", 0, 1, encoder)
    assert set(single.tolist()) == {1.0, -1.0} and (single == 1.0).sum() == encoder.encode("Fold the corner at the top left to the centre.").mask.sum()
    assert (clause_labels("Fold the towel twice.", 0, 2, encoder) == -1.0).all()   # no "then": unknown
    # Every seen phrasing of a two-step sub-task, reworded or not, has both clauses labelled.
    rng = np.random.Generator(np.random.PCG64(3))
    for phrasing in instructions_for("triangle", "bottom_left__bottom_right", "seen"):
        for sentence in (phrasing.text, reword(phrasing.text, rng, particles=True)):
            labels = clause_labels(sentence, 0, 2, encoder)
            assert (labels == 0.0).sum() >= 5 and (labels[1:] == 1.0).sum() >= 6, sentence


def _reading_pair(option: str, fresh: str) -> tuple[OursModel, OursModel]:
    """A TINY model whose readers read (their outputs drawn non-zero, seed 0), and the same weights with
    `option` switched on and its module `fresh` new, both in eval mode."""
    from dataclasses import replace

    from policies.learned.ours.modeling import build_model

    reading = replace(TINY, pick_reads_text=True, place_reads_text=True)
    torch.manual_seed(0)
    plain = OursModel(reading).eval()
    for reader in (plain.pick_reader, plain.place_reader):
        torch.nn.init.normal_(reader.out.weight, std=0.5)
    changed = build_model({"config": reading.to_dict(), "state_dict": plain.state_dict()},
                          config=replace(reading, **{option: True}), fresh=(fresh,)).eval()
    return plain, changed


def test_active_words_start_as_nothing_and_leave_out_the_words_they_mark() -> None:
    from dataclasses import replace

    from policies.shared.blocks import TextReader

    plain, weighing = _reading_pair("active_words", "active_words")
    batch = _random_batch()
    batch["text_mask"][:, 12:] = False
    with torch.inference_mode():
        before, after = plain(**batch), weighing(**batch)
        assert after["active_words"].shape == (1, 32) and "active_words" not in before
        # Equal logits at the start: the readers read as they did.
        assert all(torch.allclose(before[k], after[k], atol=1e-5) for k in ("pick_logits", "place_logits"))
        # A word weighed at -30 is as good as left out.
        reader = TextReader(32, 2)
        torch.nn.init.normal_(reader.out.weight, std=0.5)
        candidates, text = torch.randn(1, 5, 32), torch.randn(1, 8, 32)
        kept = torch.zeros(1, 8, dtype=torch.bool)
        logits = torch.full((1, 8), 3.0)
        logits[:, 5:] = -30.0
        dropped = kept.clone()
        dropped[:, 5:] = True
        assert torch.allclose(reader(candidates, text, kept, logits), reader(candidates, text, dropped), atol=1e-5)
        assert torch.allclose(reader(candidates, text, kept, torch.zeros(1, 8)), reader(candidates, text, kept), atol=1e-5)
    with pytest.raises(ValueError, match="give --pick-reads-text or --place-reads-text too"):
        replace(TINY, active_words=True)


def test_the_move_index_starts_as_nothing_and_the_policy_counts_its_moves_per_instruction() -> None:
    from dataclasses import replace

    from policies.base import PolicyOutput
    from policies.learned.ours.configuration import OursPolicy
    from tasks.primitive import PickPlace

    plain, told = _reading_pair("move_index", "move_embed")
    batch = {"image": torch.rand(2, 2, 224, 224), "text": torch.rand(2, 32, 384), "text_mask": torch.ones(2, 32, dtype=torch.bool)}
    moves = torch.tensor([0, 1])
    with torch.inference_mode():
        before, after = plain(**batch), told(**batch, moves_made=moves)
        # At zero the count changes nothing: a fine-tuning with it starts where its checkpoint was.
        assert all(torch.allclose(before[k], after[k], atol=1e-5) for k in ("pick_logits", "place_logits"))
        torch.nn.init.normal_(told.move_embed.weight)
        first, second = told(**batch, moves_made=torch.zeros(2, dtype=torch.long)), told(**batch, moves_made=moves)
        # Learned, it changes what the readers take from the words for the rows whose count differs only.
        assert torch.equal(first["pick_logits"][0], second["pick_logits"][0])
        assert not torch.allclose(first["pick_logits"][1], second["pick_logits"][1], atol=1e-3)
        # Counts past the embedding's last row read as that row ("2 or more").
        two, many = told(**batch, moves_made=torch.tensor([2, 2])), told(**batch, moves_made=torch.tensor([7, 3]))
        assert torch.equal(two["pick_logits"], many["pick_logits"])
    with pytest.raises(ValueError, match="give --pick-reads-text or --place-reads-text too"):
        replace(TINY, move_index=True)

    class Seen:   # what the policy reads of an observation here: the instruction
        def __init__(self, instruction: str):
            self.instruction = instruction

    counts = []

    class Recording:
        def act(self, observation, pick_offset, vertex_height, moves_made):
            counts.append(moves_made)
            return PolicyOutput(PickPlace(np.zeros(3), np.zeros(3)))

    policy = OursPolicy()
    policy._runtime = Recording()
    policy.reset(0)
    for instruction in ("fold A, then B", "fold A, then B", "fold C", "fold A, then B"):
        policy.act(Seen(instruction))
    policy.reset(1)
    policy.act(Seen("fold C"))
    assert counts == [0, 1, 0, 0, 0]


def test_a_pick_that_sees_patches_takes_the_patch_under_each_node_and_starts_afresh() -> None:
    from dataclasses import replace

    from policies.learned.ours.modeling import build_model, patch_at
    from policies.shared.edge_gnn import EdgeGNN
    from training.ours import SWITCHABLE_HEADS

    graph = OursConfig(dim=32, depth=1, heads=2, nodes=3, gnn_width=8)
    tokens = torch.randn(2, 14 * 14, 32)
    # At a patch's centre pixel its own token, halfway between two centres their mean, past the edge the edge's.
    uv = torch.tensor([[[7.5, 7.5], [23.5, 7.5], [15.5, 7.5], [0.0, 0.0]]]).expand(2, -1, -1)
    sampled = patch_at(tokens, uv, graph)
    assert torch.allclose(sampled[:, 0], tokens[:, 0], atol=1e-6) and torch.allclose(sampled[:, 1], tokens[:, 1], atol=1e-6)
    assert torch.allclose(sampled[:, 2], (tokens[:, 0] + tokens[:, 1]) / 2, atol=1e-6)
    assert torch.allclose(sampled[:, 3], tokens[:, 0], atol=1e-6)

    torch.manual_seed(0)
    gnn = EdgeGNN(hidden=8, layers=1)
    plain = OursModel(graph, gnn).eval()
    seeing = build_model({"config": graph.to_dict(), "state_dict": plain.state_dict(), "gnn_config": gnn.config},
                         config=replace(graph, pick_sees_patches=True), fresh=SWITCHABLE_HEADS["pick_sees_patches"]).eval()
    assert not torch.equal(seeing.pick_head.logits.weight, plain.pick_head.logits.weight)   # learned anew
    assert torch.equal(seeing.encoder.blocks[0].mlp[0].weight, plain.encoder.blocks[0].mlp[0].weight)
    # After the encoder (decoded from its last block): a change to patch (0, 0) moves the pick of the node
    # on it, not of nodes two patches away; without the option it moves no pick.
    node_uv = torch.tensor([[[7.5, 7.5], [39.5, 7.5], [7.5, 39.5]]])
    text_end, image_end = 1 + graph.text_tokens, 2 + graph.text_tokens + 14 * 14
    sequence = torch.randn(1, image_end + 1 + 3, 32)
    padding = torch.zeros(1, sequence.shape[1], dtype=torch.bool)
    changed = sequence.clone()
    changed[0, text_end + 1] += 1.0
    with torch.inference_mode():
        for model, moves in ((seeing, [True, False, False]), (plain, [False, False, False])):
            args = (node_uv, torch.ones(1, 3, dtype=torch.bool))
            before = model.decode(sequence, padding, *args, first_block=1)["pick_logits"]
            after = model.decode(changed, padding, *args, first_block=1)["pick_logits"]
            assert [not torch.equal(before[0, :, k], after[0, :, k]) for k in range(3)] == moves   # (B, hands, nodes)
    with pytest.raises(ValueError, match="ours-nograph's pick candidates are the patches already"):
        replace(TINY, pick_sees_patches=True)


def _train(demos: Path, out: Path, epochs: int = 1) -> dict:
    """A tiny training with the place told its pick (the packaged checkpoints, in tests/test_golden.py, cover
    the place without it)."""
    from training.ours import train_ours

    return train_ours(str(demos), str(out), use_graph=False, config_name="cpu", epochs=epochs, variants=1,
                      batch_size=8, threads=1, holdout_every=3, place_given_pick=True, quiet=True)


@pytest.fixture(scope="session")
def checkpoint(demos: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "ours-nograph.pt"
    _train(demos, out)
    return out


def test_training_is_deterministic_and_the_checkpoint_says_what_it_was_trained_on(
        demos: Path, checkpoint: Path, tmp_path: Path) -> None:
    again = tmp_path / "again.pt"
    _train(demos, again)
    first, second = read_checkpoint(checkpoint), read_checkpoint(again)
    assert all(torch.equal(first["state_dict"][k], second["state_dict"][k]) for k in first["state_dict"])
    meta = first["metadata"]
    assert meta["demos"] == {"corner": 3, "half": 3} and meta["text_encoder_name"] == "all-minilm-l6-v2"
    assert meta["simulator"].startswith("tasks.") and len(meta["dataset_hash"]) == 16
    assert {"pick_within_1cm", "place_error_mm_median", "success_accuracy"} <= set(meta["validation"])
    assert checkpoint.with_suffix(".png").is_file() and checkpoint.with_suffix(".log.jsonl").is_file()
    assert meta["loop"]["bf16"] is uses_bf16("auto")     # float32 where this CPU would emulate bf16


def test_a_graph_policy_records_its_edge_gnn_and_classifier_for_the_report(demos: Path, tmp_path: Path) -> None:
    from policies.registry import load_policy
    from training.edge_gnn import train_edge_gnn
    from training.ours import train_ours

    gnn = train_edge_gnn(demos, tmp_path / "edge_gnn.pt", epochs=1, nodes=100, threads=1, quiet=True, layers=2)
    meta = train_ours(str(demos), str(tmp_path / "ours.pt"), use_graph=True, gnn_path=str(tmp_path / "edge_gnn.pt"),
                      epochs=1, variants=1, batch_size=8, threads=1, holdout_every=3, quiet=True)
    # The frozen GNN is measured on the demonstrations it held out itself, so its training's figures recur.
    record = meta["gnn_validation"]
    assert record["precision"] == pytest.approx(gnn["val_precision"]) and record["recall"] == pytest.approx(gnn["val_recall"])
    assert record["graphs"] == gnn["val_graphs"] and record["dataset_hash"] == gnn["dataset_hash"]
    info = load_policy("ours", str(tmp_path / "ours.pt")).info()
    assert info.edge_gnn == {k: record[k] for k in ("precision", "recall", "graphs", "edges")}
    assert info.success_classifier == {"accuracy": pytest.approx(meta["validation"]["success_accuracy"]),
                                       "examples": meta["validation"]["success_examples"]}


def test_the_phrasing_probe_reads_held_out_states_with_each_splits_sentences(demos: Path, checkpoint: Path) -> None:
    from tasks.instructions import instructions_for
    from training.phrasing_probe import PHRASINGS_PER_SUBTASK, _rephrased, probe

    _, held_out = split_samples(read_demonstrations(demo_path(demos, "corner")), every=3)
    for split in ("seen", "unseen-instructions"):
        rephrased = _rephrased(held_out, split)
        for sample in held_out:
            texts = [s.instruction for s in rephrased if s.step == sample.step and s.instance == sample.instance]
            pool = {i.text for i in instructions_for("corner", sample.subtask, split)}
            assert len(set(texts)) == min(len(pool), PHRASINGS_PER_SUBTASK) and set(texts) <= pool
    rates = probe(str(checkpoint), str(demos), threads=1, holdout_every=3)
    assert set(rates) == {"seen", "unseen-instructions"}
    assert all(set(r) == {"corner", "half"} and all(0.0 <= v <= 1.0 for v in r.values()) for r in rates.values())


def test_precision_auto_takes_bf16_only_where_the_cpu_computes_it() -> None:
    assert native_bf16(frozenset({"avx2", "fma", "avx512f", "avx512_bf16"}))
    assert native_bf16(frozenset({"amx_bf16", "amx_tile"})) and native_bf16(frozenset({"asimd", "bf16"}))
    assert not native_bf16(frozenset({"avx2", "fma", "avx512f"})) and not native_bf16(frozenset())
    assert uses_bf16("bf16") and not uses_bf16("float32") and uses_bf16("auto") is native_bf16()
    with pytest.raises(ValueError, match="unknown precision 'fp8'; accepted: auto, bf16, float32"):
        uses_bf16("fp8")


def test_an_interrupted_training_resumes_to_the_same_weights(demos: Path, checkpoint: Path, tmp_path: Path,
                                                             monkeypatch) -> None:
    import training.ours as ours
    from training.loop import TrainingInterrupted

    out = tmp_path / "resumed.pt"
    real = ours.action_loss
    calls = {"n": 0}

    def interrupt_in_second_epoch(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:       # 10 training samples in batches of 8: the first batch of the second epoch
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ours, "action_loss", interrupt_in_second_epoch)
    with pytest.raises(TrainingInterrupted, match="1 of 2 epochs are saved"):
        _train(demos, out, epochs=2)
    monkeypatch.setattr(ours, "action_loss", real)
    _train(demos, out, epochs=2)
    uninterrupted = tmp_path / "straight.pt"
    _train(demos, uninterrupted, epochs=2)
    a, b = read_checkpoint(out)["state_dict"], read_checkpoint(uninterrupted)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_relabelled_training_keeps_relabelled_steps_out_of_the_success_classifier(demos: Path, tmp_path: Path) -> None:
    from training.ours import train_ours

    meta = train_ours(str(demos), str(tmp_path / "r.pt"), use_graph=False, epochs=1, variants=1, batch_size=8,
                      threads=1, holdout_every=3, relabel=True, quiet=True)
    assert meta["relabelled_samples"] > 0 and meta["training_samples"] > meta["relabelled_samples"]
    assert meta["validation"]["success_examples"] > 0


def test_the_network_split_at_a_block_is_the_whole_network() -> None:
    torch.manual_seed(0)
    model = OursModel(OursConfig(dim=32, depth=3, heads=2, nodes=16, gnn_width=8)).eval()
    inputs = {"image": torch.randn(2, 2, 224, 224), "text": torch.randn(2, 32, 384),
              "text_mask": torch.ones(2, 32, dtype=torch.bool), "node_features": torch.randn(2, 16, 8),
              "node_uv": torch.rand(2, 16, 2) * 224, "node_valid": torch.ones(2, 16, dtype=torch.bool)}
    whole = model(**inputs)
    tokens, padding = model.embed(**inputs, blocks=2)
    split = model.decode(tokens, padding, inputs["node_uv"], inputs["node_valid"], first_block=2)
    assert all(torch.equal(whole[k], split[k]) for k in ("pick_logits", "pick_offsets", "place_logits", "pooled"))


def test_a_fine_tuning_trains_only_the_last_blocks_and_the_heads(demos: Path, checkpoint: Path, tmp_path: Path) -> None:
    from policies.learned.ours.modeling import file_sha256
    from training.ours import train_ours

    out = tmp_path / "fine.pt"
    meta = train_ours(str(demos), str(out), use_graph=False, epochs=1, variants=1, batch_size=8, threads=1,
                      holdout_every=3, place_given_pick=True, lr=1e-3, init=str(checkpoint), train_blocks=1, quiet=True)
    before, after = read_checkpoint(checkpoint)["state_dict"], read_checkpoint(out)["state_dict"]
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("encoder.blocks.3.") for k in changed) and any(k.startswith("place_head.") for k in changed)
    trained = ("encoder.blocks.3.", "encoder.norm.", "pick_head.", "place_head.", "two_handed.", "success.", "completes.")
    assert all(k.startswith(trained) for k in changed), sorted(changed)
    assert meta["init"]["sha256"] == file_sha256(checkpoint) and meta["train_blocks"] == 1
    # The heads alone, with a place head of the other kind (not told its pick) and text readers before the
    # pick and the place, all starting afresh and all trained.
    heads = tmp_path / "heads.pt"
    meta = train_ours(str(demos), str(heads), use_graph=False, epochs=1, variants=1, batch_size=8, threads=1,
                      holdout_every=3, init=str(checkpoint), train_blocks=0, pick_reads_text=True, place_reads_text=True,
                      active_words=True, move_index=True, quiet=True)
    payload = read_checkpoint(heads)
    assert payload["config"]["place_given_pick"] is False and "place_head.out.1.weight" not in payload["state_dict"]
    for reader in ("pick", "place"):
        assert payload["config"][f"{reader}_reads_text"] is True
        assert payload["state_dict"][f"{reader}_reader.out.weight"].abs().sum() > 0
    # The words' weights learned from their clause labels (one-step folds here: every word is due).
    assert payload["config"]["active_words"] is True and payload["state_dict"]["active_words.logit.weight"].abs().sum() > 0
    assert meta["validation"]["active_words_accuracy"] == 1.0
    # The moves' embedding: the rows of moves made learned, the third's (no sub-task here has three steps) not.
    told = payload["state_dict"]["move_embed.weight"]
    assert payload["config"]["move_index"] is True and told[0].abs().sum() > 0 and not told[2].any()
    assert all(torch.equal(before[k], payload["state_dict"][k]) for k in before if k.startswith("encoder.blocks."))
    # A fine-tuning of that fine-tuning records the whole chain; its place, toward a target, starts afresh.
    again = train_ours(str(demos), str(tmp_path / "again.pt"), use_graph=False, epochs=1, variants=1, batch_size=8,
                       threads=1, holdout_every=3, init=str(heads), train_blocks=0, place_toward_target=True, quiet=True)
    assert again["init"]["sha256"] == file_sha256(heads) and again["init"]["init"]["sha256"] == file_sha256(checkpoint)
    toward = read_checkpoint(tmp_path / "again.pt")
    assert toward["config"]["place_toward_target"] is True and "place_head.logits.weight" not in toward["state_dict"]
    assert toward["state_dict"]["place_head.gamma.1.weight"].abs().sum() > 0


def test_a_fine_tuning_refuses_what_it_cannot_start_from(demos: Path, checkpoint: Path, tmp_path: Path, capsys) -> None:
    base = ["train", "--data", str(demos), "--out", str(tmp_path / "x.pt"), "--holdout-every", "3", "--quiet"]
    assert main([*base, "--policy", "ours-nograph", "--train-blocks", "1"]) == 2
    assert "--train-blocks fine-tunes a trained network: give it one with --init CHECKPOINT" in capsys.readouterr().err
    assert main([*base, "--policy", "ours-nograph", "--init", str(checkpoint), "--config", "paper"]) == 2
    assert "holds another network: depth 4 (asked 8), dim 256 (asked 512)" in capsys.readouterr().err
    assert main([*base, "--policy", "ours-nograph", "--init", str(checkpoint), "--train-blocks", "5"]) == 2
    assert "--train-blocks must be between 0 (the heads alone) and the encoder's depth 4, got 5" in capsys.readouterr().err
    assert main([*base, "--policy", "ours", "--init", str(checkpoint), "--gnn", str(checkpoint)]) == 2
    assert "--init brings its checkpoint's edge GNN: leave out --gnn" in capsys.readouterr().err
    assert main([*base, "--policy", "ours-nograph", "--pick-sees-patches"]) == 2
    assert "(bench train --pick-sees-patches) gives graph nodes their patch: it is for ours" in capsys.readouterr().err
    assert main([*base, "--policy", "ours-nograph", "--init", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt not found" in capsys.readouterr().err


def test_bad_checkpoints_are_clear_errors(checkpoint: Path, tmp_path: Path) -> None:
    from policies.registry import load_policy

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(checkpoint.read_bytes()[:1000])
    with pytest.raises(PolicyLoadError, match="truncated or corrupt"):
        load_policy("ours-nograph", str(truncated))
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(PolicyLoadError, match="expected 'langfold-ours-1'"):
        load_policy("ours-nograph", str(foreign))
    with pytest.raises(PolicyLoadError, match="without graph tokens: load it as ours-nograph"):
        load_policy("ours", str(checkpoint))


def test_a_loaded_checkpoint_acts_as_it_did_when_saved(checkpoint: Path) -> None:
    from policies.registry import load_policy
    from tasks import suite

    env = suite.load("corner/seen", mode="picker")
    try:
        observation = env.reset().observation
    finally:
        env.close()
    first = load_policy("ours-nograph", str(checkpoint)).act(observation)
    second = load_policy("ours-nograph", str(checkpoint)).act(observation)
    assert np.array_equal(first.action.pick if hasattr(first.action, "pick") else first.action.first.pick,
                          second.action.pick if hasattr(second.action, "pick") else second.action.first.pick)
    assert 0.0 <= first.done <= 1.0
    # With vertex_height the same pixels are acted on one collision radius lower where they see cloth.
    from policies.shared.observation import CLOTH_SURFACE_ABOVE_VERTEX_M

    surface = load_policy("ours-nograph", str(checkpoint))._runtime.predict(observation)
    lowered = load_policy("ours-nograph", str(checkpoint), {"vertex_height": "true"})._runtime.predict(observation)
    assert np.array_equal(surface.pick_px, lowered.pick_px) and np.array_equal(surface.place_px, lowered.place_px)
    camera = observation.camera
    for px, high, low in ((surface.pick_px[0], surface.pick[0], lowered.pick[0]),
                          (surface.place_px[0], surface.place[0], lowered.place[0])):
        col, row = np.clip(np.rint(px).astype(int), 0, camera.width - 1)
        on_cloth = observation.mask[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3].any()
        drop = CLOTH_SURFACE_ABOVE_VERTEX_M if on_cloth else 0.0
        assert np.allclose(low, high - [0.0, 0.0, min(drop, high[2])])


def test_bench_predict_on_a_rendered_depth_png(checkpoint: Path, tmp_path: Path, capsys) -> None:
    from PIL import Image

    from benchmark.predict import save_depth_png
    from tasks import suite

    env = suite.load("corner/seen", mode="picker")
    try:
        observation = env.reset().observation
    finally:
        env.close()
    depth_file, picture = tmp_path / "depth.png", tmp_path / "action.png"
    save_depth_png(depth_file, observation.depth)
    code = main(["predict", "--policy", "ours-nograph", "--checkpoint", str(checkpoint), "--depth", str(depth_file),
                 "--instruction", "fold the top left corner to the centre", "--out", str(picture)])
    assert code == 0
    printed = capsys.readouterr().out
    result = json.loads(printed[:printed.rindex("}") + 1])
    assert result["table_depth_m"] == pytest.approx(0.8, abs=0.002)
    assert result["cloth_pixels"] == pytest.approx(int(observation.mask.sum()), rel=0.01)
    hand = result["hands"][0]
    # The printed pixels are those of the given image: the world point projects back onto them.
    assert np.allclose(observation.camera.world_to_pixel(np.asarray(hand["pick_m"])), hand["pick_px"], atol=0.2)
    assert Image.open(picture).size[0] >= 224
    assert main(["predict", "--policy", "oracle", "--depth", str(depth_file), "--instruction", "x",
                 "--out", str(picture)]) == 2
    assert "true cloth state" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_run_evaluates_a_trained_checkpoint(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = main(["run", "--policy", "ours-nograph", "--checkpoint", str(checkpoint), "--families", "corner",
                 "--splits", "seen", "--instances", "1", "--mode", "picker", "--workers", "1", "--out", str(out),
                 "--reference-cache", "none", "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == "ours-nograph" and summary["rows"][0]["episodes"] == 1
    assert summary["text_encoder"] == "all-minilm-l6-v2" and summary["demos"] == 3   # collected per family
    assert summary["capacity"]["params_total"] > 0


def test_capacity_of_a_preset_needs_no_checkpoint(capsys) -> None:
    assert main(["capacity", "--policy", "ours-nograph", "--config", "cpu", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    measured = json.loads(printed[printed.index("{"):])
    assert measured["params_total"] > 1_000_000 and measured["flops"] == 2 * measured["macs"] > 0
    assert main(["capacity", "--policy", "oracle", "--config", "cpu"]) == 2
    assert "has no network presets" in capsys.readouterr().err
    assert main(["capacity", "--policy", "ours", "--config", "huge"]) == 2
    assert "accepted: cpu, paper" in capsys.readouterr().err


def test_bench_train_and_collect_refuse_bad_input_with_what_is_accepted(demos: Path, tmp_path: Path, capsys) -> None:
    assert main(["train", "--policy", "cliport", "--out", str(tmp_path / "x.pt")]) == 2
    assert "accepted: edge-gnn, ours, ours-nograph" in capsys.readouterr().err
    assert main(["train", "--policy", "ours", "--data", str(demos), "--out", str(tmp_path / "x.pt"),
                 "--holdout-every", "3", "--quiet"]) == 2
    assert "needs the trained edge GNN: pass --gnn FILE" in capsys.readouterr().err
    assert main(["train", "--policy", "ours-nograph", "--data", str(tmp_path / "nothing"), "--out",
                 str(tmp_path / "x.pt")]) == 2
    assert "no demonstration files" in capsys.readouterr().err
    assert main(["train", "--policy", "ours-nograph", "--data", str(demos), "--out", str(tmp_path / "x.pt"),
                 "--holdout-every", "3", "--place-given-pick", "--hand-order", "either", "--quiet"]) == 2
    assert "--hand-order either swaps the hands" in capsys.readouterr().err
    assert main(["collect", "--demos", "0", "--out", str(tmp_path)]) == 2
    assert "--demos must be >= 1" in capsys.readouterr().err
