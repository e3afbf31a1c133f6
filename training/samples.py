"""Training samples from demonstrations, and their augmentation: what every image-based policy learns from.

A sample is one policy step of a demonstration: the observation before it (depth, mask, camera), the
instruction, each hand's pick and place in pixels, whether both hands acted, whether the step completed
its sub-task, the observation after it (for the success classifier), and the pixels of the graspable
landmarks visible on the cloth (`graspable_landmarks`: what the pick offsets learn to snap to).

Augmentation is a rotation and shift of the image plane about its centre, applied to everything at once:
the depth image and mask are resampled (nearest pixel, so no depth is invented across an edge), the
targets' pixels move with them, and a policy that builds a graph builds it from the augmented depth, so
image, graph and labels always agree (the paper's public code rotated the image only).

Two rotation schemes (`ROTATIONS`):
- "pose-range" (default): each sample's views turn its cloth to other poses the family can draw
  (tasks.families: e.g. -80..80 degrees for the half fold's rectangle), never beyond. Position words are
  meant in the cloth's own frame, so "the left edge" of a rectangle turned 70 degrees lies near the image's
  bottom; seeing every demonstrated state at many poses teaches that, where 100 demonstrations alone
  show each sub-task at a few poses. Turning beyond the range would make labels contradict each other
  (a rectangle turned 100 degrees looks like one turned -80 whose "left" is the other edge).
- "small": the same few image turns of up to 10 degrees for every sample (the earlier checkpoints).
"""
from __future__ import annotations

import functools
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from tasks.camera import CameraInfo, visible_point_cloud
from training.demos import Demonstration

if TYPE_CHECKING:
    from tasks.families import SubTask

VALIDATION_EVERY = 10      # by default instances i with i % 10 == 9 are held out, in every family


@dataclass(frozen=True)
class Sample:
    family: str
    instance: int
    step: int
    camera: CameraInfo
    depth: np.ndarray          # (H, W) float32 metres, before the step
    mask: np.ndarray           # (H, W) bool
    after_depth: np.ndarray | None   # the observation after the step (None: relabelled, never observed)
    after_mask: np.ndarray | None
    instruction: str
    rotation_deg: float        # the cloth's pose (training.demos.Demonstration)
    subtask: str               # the sub-task the instruction names (tasks.instructions)
    pick_px: np.ndarray        # (2, 2) per hand (u, v); hand 1 NaN when one-handed
    place_px: np.ndarray
    two_handed: bool
    completes: bool            # the step completes its sub-task
    particles: np.ndarray      # (N, 3) the true cloth before the step (to check which vertex a pick takes)
    grasped_vertex: np.ndarray  # (2,) the oracle's vertices
    relabelled: bool = False    # another seen sub-task's oracle action from this state (relabelled_samples)
    landmark_px: np.ndarray | None = None   # (M, 2) the visible graspable landmarks (graspable_landmarks)
    subtask_family: str | None = None   # the family `subtask` belongs to, where not the cloth's (cross_family_samples)
    subtask_step: int = 0       # which of its sub-task's steps this is (0: the first; the triangle's second diagonal: 1)
    single_move: bool = False   # the instruction is the first clause alone of `subtask`'s phrasings (clause_samples)

    @property
    def instruction_family(self) -> str:
        """The family whose sub-task the instruction names (its phrasings are that family's)."""
        return self.subtask_family or self.family


def step_gammas(sample: Sample) -> np.ndarray:
    """(2,) each hand's gamma in the oracle's move of this sample's step: the fraction of the way from the
    pick to its target keypoint where it puts it down (tasks.families.Move); 1 for a hand that does not act."""
    from tasks.families import get_family

    moves = get_family(sample.instruction_family).subtasks[sample.subtask].steps[sample.subtask_step]
    gammas = np.ones(2)
    gammas[:len(moves)] = [move.gamma for move in moves]
    return gammas


# A keypoint is covered when every pixel around it sees cloth more than this above it: the flat cloth is
# rendered 3-4 mm above its vertices, a layer folded over it another 6 mm or more.
LANDMARK_COVER_M = 0.006


@functools.cache   # read for every training sample; the families do not change
def graspable_landmarks(cloth_kind: str) -> tuple[str, ...]:
    """The keypoints some seen sub-task picks, over every family folding this kind of cloth (the corner
    fold's towel learns the bottom-right corner from the triangle fold's picks). Only seen sub-tasks count,
    so no keypoint that only an unseen task picks (the T-shirt's left sleeve tip) is taught as graspable."""
    from tasks.families import get_family
    from tasks.names import FAMILY_IDS

    names = []
    for family in map(get_family, FAMILY_IDS):
        if family.cloth_kind == cloth_kind:
            names += [move.pick for subtask in family.subtasks.values() if subtask.role == "seen" for move in subtask.moves]
    return tuple(sorted(set(names)))


def visible_landmarks_px(demo: Demonstration, step: int) -> np.ndarray:
    """(M, 2) pixels of the graspable landmarks on the cloth's top surface before `step`: where a gripper
    coming from above can take them (a pick near one is meant to take it exactly, whatever the words)."""
    from tasks.families import get_family

    names = graspable_landmarks(get_family(demo.family).cloth_kind)
    points = demo.particles[step][[demo.keypoints[n] for n in names]].astype(np.float64)
    return demo.camera.world_to_pixel(points)[on_top(demo, step, points)]


def on_top(demo: Demonstration, step: int, points: np.ndarray) -> np.ndarray:
    """(M,) whether each cloth point (world metres) lies on the top surface before `step`: not covered,
    i.e. some pixel around it sees no cloth more than LANDMARK_COVER_M above it."""
    camera, depth = demo.camera, demo.depth_m[step]
    uv = camera.world_to_pixel(points)
    around = np.arange(-1, 2)
    cols = np.clip(np.rint(uv[:, 0]).astype(int)[:, None, None] + around[None, None, :], 0, camera.width - 1)
    rows = np.clip(np.rint(uv[:, 1]).astype(int)[:, None, None] + around[None, :, None], 0, camera.height_px - 1)
    lowest_surface_depth = depth[rows, cols].reshape(len(points), -1).max(axis=1)   # a corner's pixel may be the table's
    return lowest_surface_depth >= camera.position[2] - points[:, 2] - LANDMARK_COVER_M


def is_validation(instance: int, every: int = VALIDATION_EVERY) -> bool:
    return instance % every == every - 1


def samples_of(demo: Demonstration) -> list[Sample]:
    return [Sample(demo.family, demo.instance, t, demo.camera, demo.depth_m[t], demo.mask[t], demo.depth_m[t + 1],
                   demo.mask[t + 1], demo.instruction[t], demo.rotation_deg, demo.subtask[t], demo.pick_px[t], demo.place_px[t], bool(demo.two_handed[t]),
                   bool(demo.done[t]), demo.particles[t], demo.grasped_vertex[t], landmark_px=visible_landmarks_px(demo, t),
                   subtask_step=demo.subtask[:t].count(demo.subtask[t]))
            for t in demo.policy_steps()]


def relabelled_states(demo: Demonstration, oracle_states: bool = False) -> list[int]:
    """The steps whose preceding states relabelling labels: the policy's, and with `oracle_states` also
    those where the oracle does an unseen sub-task. These are the states an unseen-task episode gives the
    policy, and no seen step starts from them: the T-shirt's unseen task starts from the flat T-shirt, while
    every seen T-shirt sample shows the left sleeve folded already (the oracle folds it first). The
    oracle's finishing folds (role "oracle": the T-shirt's hem, the trousers' waist) are left out; every
    seen sub-task has begun by then."""
    from tasks.families import get_family

    subtasks = get_family(demo.family).subtasks
    return [t for t, (actor, name) in enumerate(zip(demo.actor, demo.subtask))
            if actor == "policy" or (oracle_states and name in subtasks and subtasks[name].role == "unseen")]


def relabelled_samples(demo: Demonstration, oracle_states: bool = False) -> list[Sample]:
    """The demonstration's states labelled with what the oracle would do for other seen sub-tasks.

    A state before step k of sub-task S is also the state before step k of every seen sub-task S' whose
    first k steps are S's and that the episode has not done yet: the two triangles that start with the same
    diagonal fold, any other half-fold direction from the flat cloth, another corner still to fold. Without
    these, one image shows one answer, and a network can learn the second triangle fold from the image alone
    (it did: the shipped `ours` picked the same corner whichever the sentence named in 77 % of such states).
    One sample per distinct action, labelled by the oracle's own rule (tasks.env.scripted_pick_place) on the
    demonstration's particles, read with one seen phrasing of S' (drawn by a generator seeded by the
    instance and step). Only seen sub-tasks and seen phrasings, so no evaluated split leaks in; there is no
    observation after a relabelled step, so the success classifier never sees one. `oracle_states`: the
    states before the oracle's unseen sub-tasks too (relabelled_states)."""
    from tasks.families import get_family

    family = get_family(demo.family)
    outline = _outline(demo)
    out = []
    for t in relabelled_states(demo, oracle_states):
        current = family.subtasks[demo.subtask[t]]
        k = sum(name == current.id for name in demo.subtask[:t])
        started = set(demo.subtask[:t]) | {current.id}
        actions = {current.steps[k]}
        for other in sorted(family.subtasks.values(), key=lambda s: s.id):
            if (other.role != "seen" or other.id in started or other.two_handed != current.two_handed
                    or len(other.steps) <= k or other.steps[:k] != current.steps[:k] or other.steps[k] in actions):
                continue
            actions.add(other.steps[k])
            out.append(_oracle_label(demo, t, outline, demo.family, other, k, len(out)))
    return out


# A keypoint within this of where it lay before the first fold has not been folded (flaps move 10 cm+).
UNMOVED_M = 0.01


def cross_family_samples(demo: Demonstration, oracle_states: bool = False) -> list[Sample]:
    """The demonstration's states labelled with the first fold of the seen sub-tasks of the *other* families
    folding the same cloth, where that fold's keypoints have not moved yet: a corner-fold state, its bottom-
    right corner and top-left corner still where they lay, is also the state before "fold the bottom right
    corner to the top left corner, then ..." (a seen triangle). Within one family a corner's words go with
    few states (the corner fold's seen sub-tasks never name the bottom-right corner); across the two towel
    families every corner is named in both kinds of state. Only seen sub-tasks and their seen phrasings,
    labelled by the oracle's rule on the demonstration's particles, so no evaluated split leaks in (the
    corner fold's unseen task, the bottom-right corner to the centre, is never an action here: a triangle
    fold puts it on the far corner, which must not have moved). No observation after, as relabelled_samples;
    `oracle_states` as there."""
    from tasks.families import get_family
    from tasks.names import FAMILY_IDS

    cloth_kind = get_family(demo.family).cloth_kind
    outline = _outline(demo)
    out: list[Sample] = []
    for other_family in FAMILY_IDS:
        if other_family != demo.family and get_family(other_family).cloth_kind == cloth_kind:
            for t in relabelled_states(demo, oracle_states):
                _label_unmoved_first_folds(demo, t, other_family, set(), outline, out)
    return out


def midway_samples(demo: Demonstration, oracle_states: bool = False) -> list[Sample]:
    """The states midway through a sub-task (before its second step or later) labelled with the first fold of
    the family's other seen sub-tasks not yet begun, where that fold's keypoints have not moved: after the
    triangle's first diagonal, top right onto bottom left, the bottom-right corner and the top-left corner
    still lie where they lay, so the state is also the one before "fold the bottom right corner to the top
    left corner, then ..." (a seen triangle). Without these, every label after a given first fold is the one
    seen second fold that shares it, and the network answers from the image: after an exact first fold
    (`vertex_height`) the shipped `ours` took that corner, not the named one, in 38 of 50 unseen-task
    episodes (docs/learned_policies.md). With them the same state shows two corners, each with the words that name it
    first; the rule the seen labels then share is "the first corner named that has not been folded". Only
    seen sub-tasks, seen phrasings and the oracle's rule, as cross_family_samples (the states before a
    sub-task's first step are relabelled_samples' already); `oracle_states` as there."""
    outline = _outline(demo)
    out: list[Sample] = []
    for t in relabelled_states(demo, oracle_states):
        if demo.subtask[t] in demo.subtask[:t]:   # a later step of the current sub-task
            _label_unmoved_first_folds(demo, t, demo.family, set(demo.subtask[:t + 1]), outline, out)
    return out


def _label_unmoved_first_folds(demo: Demonstration, t: int, family_id: str, begun: set[str],
                               outline: frozenset[int], out: list[Sample]) -> None:
    """Appends to `out` the state before step `t` labelled with the first fold of each seen sub-task of
    `family_id` not in `begun` whose keypoints lie within UNMOVED_M of where they lay before the first
    fold and whose picks are on the top surface (one sample per distinct fold)."""
    from tasks.families import get_family

    start = demo.particles[0]
    actions = set()
    for subtask in sorted(get_family(family_id).subtasks.values(), key=lambda s: s.id):
        step = subtask.steps[0]
        if subtask.role != "seen" or subtask.id in begun or step in actions:
            continue
        names = {n for move in step for n in (move.pick, move.target)}
        moved = max(np.linalg.norm(demo.particles[t][demo.keypoints[n]] - start[demo.keypoints[n]]) for n in names)
        picks = demo.particles[t][[demo.keypoints[move.pick] for move in step]].astype(np.float64)
        if moved > UNMOVED_M or not on_top(demo, t, picks).all():
            continue
        actions.add(step)
        out.append(_oracle_label(demo, t, outline, family_id, subtask, 0, len(out)))


def _outline(demo: Demonstration) -> frozenset[int]:
    from tasks.cloth import ClothMesh
    from tasks.families import get_family

    kind = get_family(demo.family).cloth_kind
    return ClothMesh(kind, demo.rest_positions, demo.triangles, demo.keypoints, 0.0).outline_vertices()


def _oracle_label(demo: Demonstration, t: int, outline: frozenset[int], family: str, subtask: SubTask, k: int,
                  draw: int) -> Sample:
    """The state before step `t` labelled with step `k` of `family`'s `subtask` (the oracle's rule on the
    particles), read with one of its seen phrasings drawn by a generator seeded by instance, step and `draw`."""
    from tasks.env import scripted_pick_place
    from tasks.instructions import instructions_for

    keypoints = {name: demo.particles[t][index].astype(np.float64) for name, index in demo.keypoints.items()}
    moves = subtask.steps[k]
    pick, place = np.full((2, 3), np.nan), np.full((2, 3), np.nan)
    vertex = np.full(2, -1, dtype=np.int32)
    for hand, move in enumerate(moves):
        action = scripted_pick_place(keypoints, move, demo.keypoints[move.target] in outline)
        pick[hand], place[hand], vertex[hand] = action.pick, action.place, demo.keypoints[move.pick]
    phrasings = instructions_for(family, subtask.id, "seen")
    rng = np.random.default_rng([demo.instance, t, draw])
    return Sample(demo.family, demo.instance, t, demo.camera, demo.depth_m[t], demo.mask[t], None, None,
                  phrasings[int(rng.integers(len(phrasings)))].text, demo.rotation_deg, subtask.id,
                  demo.camera.world_to_pixel(pick), demo.camera.world_to_pixel(place), len(moves) == 2,
                  k == len(subtask.steps) - 1, demo.particles[t], vertex, relabelled=True,
                  landmark_px=visible_landmarks_px(demo, t), subtask_family=None if family == demo.family else family,
                  subtask_step=k)


# What joins a two-step sub-task's clauses in its seen phrasings and their rewordings (training.rewording.JOINERS).
_JOINER = re.compile(r"(?:[,;.]\s*|\s+)(?:and\s+)?then\b", flags=re.IGNORECASE)


def first_clause(text: str) -> str:
    """The first clause of a two-step phrasing as a sentence of its own ("Fold the bottom right corner to the
    top left corner, then ..." -> "Fold the bottom right corner to the top left corner."); `text` itself
    when nothing joins a second clause to it."""
    joiner = _JOINER.search(text)
    return text if joiner is None else text[:joiner.start()].rstrip(" ,;") + "."


def clause_samples(samples: Sequence[Sample]) -> list[Sample]:
    """Every sample whose label is one step of a sub-task of several (the triangle's diagonals), labelled
    the same but read as that move alone: the first clause of a seen phrasing of a seen sub-task that
    begins with this move ("Fold the bottom right corner to the top left corner."). A seen two-step
    phrasing names each corner inside a long sentence that the corner fold's short ones never resemble, so
    the words for the bottom-right corner went with the triangle's sentences only and the corner fold's
    unseen task ("fold the bottom right corner to the centre") read as its seen bottom-left corner; a
    clause alone is a short sentence of the corner fold's shape naming that corner. Only seen moves, each
    described by a seen phrasing's own clause: no evaluated split's instruction is written. No observation
    after (as relabelled_samples)."""
    from tasks.families import get_family
    from tasks.instructions import instructions_for

    out = []
    for sample in samples:
        family = get_family(sample.instruction_family)
        subtask = family.subtasks[sample.subtask]
        if len(subtask.steps) < 2 or sample.single_move:
            continue
        move = subtask.steps[sample.subtask_step]
        starting = [s for s in sorted(family.subtasks.values(), key=lambda s: s.id) if s.role == "seen" and s.steps[0] == move]
        if not starting:
            continue
        phrasings = instructions_for(family.id, starting[0].id, "seen")
        rng = np.random.default_rng([sample.instance, sample.step, sample.subtask_step, 17])
        text = first_clause(phrasings[int(rng.integers(len(phrasings)))].text)
        out.append(replace(sample, instruction=text, subtask=starting[0].id, subtask_step=0, completes=True,
                                       after_depth=None, after_mask=None, relabelled=True, single_move=True))
    return out


def split_samples(demos: Iterable[Demonstration], every: int = VALIDATION_EVERY, relabel: bool = False,
                  cross_family: bool = False, oracle_states: bool = False,
                  midway: bool = False, clauses: bool = False) -> tuple[list[Sample], list[Sample]]:
    """(training, validation) samples, every `every`-th instance held out, so no cloth is in both; with
    `relabel`, the training samples also hold `relabelled_samples`, with `cross_family` the
    `cross_family_samples`, with `midway` the `midway_samples`, all from the oracle's states too with
    `oracle_states` (validation stays the oracle's own steps); with `clauses`, the `clause_samples` of all
    of those."""
    if oracle_states and not (relabel or cross_family or midway):
        raise ValueError("oracle states are relabelled: give --relabel, --cross-family or --midway too")
    train, validation = [], []
    for demo in demos:
        if is_validation(demo.instance, every):
            validation.extend(samples_of(demo))
        else:
            train.extend(samples_of(demo) + (relabelled_samples(demo, oracle_states) if relabel else [])
                         + (cross_family_samples(demo, oracle_states) if cross_family else [])
                         + (midway_samples(demo, oracle_states) if midway else []))
    if clauses:
        train += clause_samples(train)
    if not train or not validation:
        raise ValueError(f"{len(train)} training and {len(validation)} validation samples: every {every}th "
                         f"instance is held out, so each family needs at least {every} demonstrations")
    return train, validation


@dataclass(frozen=True)
class PlaneTransform:
    """uv' = R(angle) (uv - centre) + centre + shift, in pixels (image coordinates)."""
    angle_rad: float
    shift_px: tuple[float, float]
    centre_px: float

    def apply(self, uv: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        rotation = np.array([[c, -s], [s, c]])
        return (np.asarray(uv) - self.centre_px) @ rotation.T + self.centre_px + np.asarray(self.shift_px)

    def warp(self, image: np.ndarray, fill: float) -> np.ndarray:
        """The image as seen after the transform (each output pixel takes its source's nearest pixel)."""
        size = image.shape[0]
        v, u = np.mgrid[0:size, 0:size].astype(np.float64)
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        du, dv = u - self.centre_px - self.shift_px[0], v - self.centre_px - self.shift_px[1]
        source_u = np.rint(c * du + s * dv + self.centre_px).astype(int)     # the inverse rotation
        source_v = np.rint(-s * du + c * dv + self.centre_px).astype(int)
        inside = (source_u >= 0) & (source_u < size) & (source_v >= 0) & (source_v < size)
        out = np.full_like(image, fill)
        out[inside] = image[source_v[inside], source_u[inside]]
        return out


def world_turn(delta_deg: float, shift_px: tuple[float, float], centre_px: float) -> PlaneTransform:
    """The image transform of turning the scene by delta_deg about the camera's axis (counter-clockwise seen
    from above): the image's v axis points along -y (tasks.camera), so the image turns the other way."""
    return PlaneTransform(float(-np.radians(delta_deg)), shift_px, centre_px)


def draw_transform(rng: np.random.Generator, size: int, max_angle_deg: float, max_shift_px: float) -> PlaneTransform:
    return PlaneTransform(float(np.radians(rng.uniform(-max_angle_deg, max_angle_deg))),
                          (float(rng.uniform(-max_shift_px, max_shift_px)), float(rng.uniform(-max_shift_px, max_shift_px))),
                          (size - 1) / 2)


@dataclass(frozen=True)
class View:
    """One (possibly augmented) observation and its targets; it reads as an observation
    (policies.shared.observation.image_input takes it)."""
    depth: np.ndarray
    mask: np.ndarray
    camera: CameraInfo
    pick_px: np.ndarray
    place_px: np.ndarray
    landmark_px: np.ndarray | None = None

    @property
    def points(self) -> np.ndarray:
        return visible_point_cloud(self.camera, self.depth, self.mask)


def view(sample: Sample, transform: PlaneTransform | None = None, after: bool = False) -> View:
    depth, mask = (sample.after_depth, sample.after_mask) if after else (sample.depth, sample.mask)
    if transform is None or (transform.angle_rad == 0.0 and transform.shift_px == (0.0, 0.0)):
        return View(depth, mask, sample.camera, sample.pick_px, sample.place_px, sample.landmark_px)
    table = float(sample.camera.position[2])
    landmarks = None if sample.landmark_px is None else transform.apply(sample.landmark_px).reshape(-1, 2)
    return View(transform.warp(depth, table), transform.warp(mask, False), sample.camera,
                transform.apply(sample.pick_px), transform.apply(sample.place_px), landmarks)


ROTATIONS = ("pose-range", "small")


def transforms_for(count: int, seed: int, size: int, max_angle_deg: float = 10.0,
                   max_shift_px: float = 8.0) -> Sequence[PlaneTransform]:
    """`count` transforms, the first the identity, drawn from their own seeded generator."""
    rng = np.random.Generator(np.random.PCG64(seed))
    return [PlaneTransform(0.0, (0.0, 0.0), (size - 1) / 2)] + [
        draw_transform(rng, size, max_angle_deg, max_shift_px) for _ in range(count - 1)]


def pose_range_transforms(sample: Sample, count: int, rng: np.random.Generator, size: int,
                          max_shift_px: float = 8.0) -> list[PlaneTransform]:
    """`count` transforms of one sample, the first the identity; the others turn its cloth to a pose drawn
    uniformly from the family's rotation range (so the turn is never the same for two samples)."""
    from tasks.families import get_family

    low, high = get_family(sample.family).rotation_deg
    centre = (size - 1) / 2
    out = [PlaneTransform(0.0, (0.0, 0.0), centre)]
    for _ in range(count - 1):
        pose = float(rng.uniform(low, high))
        shift = (float(rng.uniform(-max_shift_px, max_shift_px)), float(rng.uniform(-max_shift_px, max_shift_px)))
        out.append(world_turn(pose - sample.rotation_deg, shift, centre))
    return out


def augmentations(samples: Sequence[Sample], count: int, seed: int, rotation: str = "pose-range") -> list[list[PlaneTransform]]:
    """Every sample's `count` views (the first: none) under a rotation scheme of `ROTATIONS`."""
    if rotation not in ROTATIONS:
        raise ValueError(f"unknown rotation augmentation {rotation!r}; accepted: {', '.join(ROTATIONS)}")
    if not samples:
        return []
    size = samples[0].depth.shape[0]
    if rotation == "small":
        return [list(transforms_for(count, seed, size))] * len(samples)
    rng = np.random.Generator(np.random.PCG64([seed, 11]))
    return [pose_range_transforms(sample, count, rng, size) for sample in samples]
