"""Success rules and the physical measures behind them.

Two rules score an episode; both are written into every summary.json (name, thresholds, text), and the
tables read them from there.

``move`` (the headline rule, `counterfactual-move-v1`, validated by the probe policies of `bench validate`):
every move the policy executed is compared with the oracle's move from the very state the policy acted on
(the simulator state is saved and the oracle's move run on a branch). The vertices that the oracle's move
displaces by more than `MOVE_RULE.moved_min_m` are the ones the move is meant to move; the move succeeds
when their mean distance from the oracle's result is below `moved_error_m` and the mean distance of all
the other vertices is below `rest_error_m` (a move that displaces nothing that far is judged on the rest
alone). The episode succeeds when the policy executed at least one move, nothing failed and every policy
move succeeded. Scoring each move from its own start state keeps the error of one move from growing
through the later moves (a 3 mm error in a towel's first diagonal fold became 20 mm after the second,
measured), and scoring the moved part keeps a move that folds a small corner from passing by doing nothing.

How far each picked keypoint ends from the oracle's is recorded with every move (`keypoint_error_m`) but
is not part of the rule. A bound on it (20 mm, rule v2) was tried over the full protocol of probes and
rejected: it failed noisy-oracle moves whose flap corner, laid on the edge of the layer beneath, tipped
over that edge or not (the keypoint 21-47 mm off, the flap's mean 3-9 mm), and on the irregular towel it
rejected no more 30 mm offsets (then in random directions, commit bd550cd) than the mean over the moved
part does (10 against 12 of 300 episodes).

``paper`` (the paper's rule, kept so our numbers compare with its tables): the mean distance between
corresponding vertices of the FINAL cloth and of the oracle's own rollout from the same initial state is
below 0.0125 m (twice SoftGym's particle radius), only if the policy executed at least one move.

The top-down mask IoU of the final cloth against the oracle's rollout is reported beside them, with
success at IoU > 0.9 (the paper's real-robot metric).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

SUCCESS_ERROR_M = 0.0125   # the paper's rule: final mean particle error
SUCCESS_IOU = 0.9
MASK_RESOLUTION_M = 0.002
MASK_HALF_EXTENT_M = 0.40
_DEGENERATE_AREA_M2 = 1e-14   # twice a triangle's area below which it covers nothing seen from above


def mean_particle_error(achieved: np.ndarray, reference: np.ndarray) -> float:
    """Mean Euclidean distance (m) between corresponding vertices of two cloth states (N, 3)."""
    achieved, reference = np.asarray(achieved), np.asarray(reference)
    if achieved.shape != reference.shape:
        raise ValueError(f"cloth states differ in shape: {achieved.shape} vs {reference.shape}")
    return float(np.linalg.norm(achieved - reference, axis=1).mean())


@dataclass(frozen=True)
class MoveRule:
    """The headline rule (see the module docstring); changing a threshold means renaming the rule."""
    name: str = "counterfactual-move-v1"
    moved_min_m: float = 0.01       # displaced more than this by the oracle's move: meant to move
    moved_error_m: float = 0.0125   # mean distance of those vertices from the oracle's result
    rest_error_m: float = 0.0125    # mean distance of every other vertex from the oracle's result

    def passes(self, moved_error_m: float, rest_error_m: float) -> bool:
        """One policy move passes; an episode passes when the policy acted, nothing failed and every
        policy move passed (benchmark.run.episode)."""
        return moved_error_m < self.moved_error_m and rest_error_m < self.rest_error_m

    def describe(self) -> dict:
        return {**asdict(self), "text": (
            f"each policy move vs the oracle's move from the same state: mean error of the vertices the "
            f"oracle moves > {1000 * self.moved_min_m:g} mm below {1000 * self.moved_error_m:g} mm, of the "
            f"others below {1000 * self.rest_error_m:g} mm; every policy move must pass")}


@dataclass(frozen=True)
class FinalErrorRule:
    """The paper's rule: the final cloth against the oracle's own full rollout, by mean particle error."""
    name: str = "paper-final"
    final_error_m: float = SUCCESS_ERROR_M

    def passes(self, final_error_m: float | None) -> bool:
        return final_error_m is not None and final_error_m < self.final_error_m

    def describe(self) -> dict:
        return {**asdict(self), "text": f"final mean particle error vs the oracle's full rollout below "
                                        f"{1000 * self.final_error_m:g} mm"}


@dataclass(frozen=True)
class IouRule:
    """The paper's real-robot metric: top-down silhouette IoU of the final cloth against that rollout."""
    name: str = "iou-final"
    iou: float = SUCCESS_IOU

    def passes(self, iou: float | None) -> bool:
        return iou is not None and iou > self.iou

    def describe(self) -> dict:
        return {**asdict(self), "text": f"final top-down mask IoU vs the oracle's full rollout above {self.iou:g}"}


MOVE_RULE = MoveRule()
PAPER_RULE = FinalErrorRule()
IOU_RULE = IouRule()
#: The rules every summary.json records (its "rules" object), by the key rows count them under.
RULES: dict[str, MoveRule | FinalErrorRule | IouRule] = {"success": MOVE_RULE, "paper": PAPER_RULE, "iou": IOU_RULE}


@dataclass(frozen=True)
class MoveScore:
    moved_vertices: int
    moved_error_m: float
    rest_error_m: float
    keypoint_error_m: float     # recorded, not judged (see the module docstring)
    success: bool


def move_score(before: np.ndarray, achieved: np.ndarray, oracle_after: np.ndarray,
               keypoints: Sequence[int], rule: MoveRule = MOVE_RULE) -> MoveScore:
    """Scores one move: `achieved` (the policy's result) against `oracle_after` (the oracle's result from
    the same state `before`); all (N, 3) vertex positions in metres. `keypoints`: the vertices the
    oracle's move picks (one per hand; at least one)."""
    before, achieved, oracle_after = (np.asarray(a, dtype=np.float64) for a in (before, achieved, oracle_after))
    if not before.shape == achieved.shape == oracle_after.shape:
        raise ValueError(f"cloth states differ in shape: {before.shape}, {achieved.shape}, {oracle_after.shape}")
    if len(keypoints) == 0:
        raise ValueError("move_score needs the vertices the oracle's move picks (one per hand), got none")
    meant = np.linalg.norm(oracle_after - before, axis=1) > rule.moved_min_m
    error = np.linalg.norm(achieved - oracle_after, axis=1)
    moved_error = float(error[meant].mean()) if meant.any() else 0.0
    rest_error = float(error[~meant].mean()) if (~meant).any() else 0.0
    keypoint_error = float(error[list(keypoints)].max())
    # A move the oracle makes without displacing anything by more than moved_min_m (the half fold's middle
    # step, after its corners) asks only that the cloth end where the oracle's ends: the rest criterion.
    return MoveScore(int(meant.sum()), moved_error, rest_error, keypoint_error,
                     rule.passes(moved_error, rest_error))


def _barycentric(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates (u, v) of 2-D `points` in the triangles (a, b, c), ``p = a + u (b - a) + v (c - a)``, and
    whether each triangle covers any area (a degenerate one gets u = v = 0 and covers = False). All
    arguments broadcast against each other, last axis x, y."""
    e1, e2, d = b - a, c - a, points - a
    det = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    covers = np.abs(det) > _DEGENERATE_AREA_M2
    det = np.where(covers, det, np.inf)
    u = (d[..., 0] * e2[..., 1] - d[..., 1] * e2[..., 0]) / det
    v = (e1[..., 0] * d[..., 1] - e1[..., 1] * d[..., 0]) / det
    return u, v, covers


def top_down_mask(vertices: np.ndarray, triangles: np.ndarray,
                  resolution_m: float = MASK_RESOLUTION_M, half_extent_m: float = MASK_HALF_EXTENT_M) -> np.ndarray:
    """Silhouette of the cloth seen from above on a fixed world grid, by rasterising its triangles.

    Rasterising the true mesh (instead of rendering) makes the mask exact and independent of the camera.
    """
    cells = int(round(2 * half_extent_m / resolution_m))
    mask = np.zeros((cells, cells), dtype=bool)
    centres = -half_extent_m + (np.arange(cells) + 0.5) * resolution_m
    xy = np.asarray(vertices)[:, :2]
    for tri in np.asarray(triangles):
        a, b, c = xy[tri]
        lo = np.floor((np.minimum(np.minimum(a, b), c) + half_extent_m) / resolution_m).astype(int)
        hi = np.ceil((np.maximum(np.maximum(a, b), c) + half_extent_m) / resolution_m).astype(int)
        lo, hi = np.clip(lo, 0, cells), np.clip(hi, 0, cells)
        if np.any(hi <= lo):
            continue
        gx, gy = np.meshgrid(centres[lo[0]:hi[0]], centres[lo[1]:hi[1]], indexing="xy")
        w1, w2, covers = _barycentric(np.stack([gx, gy], axis=-1), a, b, c)
        if covers:
            mask[lo[1]:hi[1], lo[0]:hi[0]] |= (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    return mask


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def edge_strain(vertices: np.ndarray, edges: np.ndarray, rest_lengths: np.ndarray) -> np.ndarray:
    """Relative stretch |l / l0 - 1| of every mesh edge."""
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return np.abs(lengths / rest_lengths - 1.0)


def layer_penetration(before: np.ndarray, after: np.ndarray, triangles: np.ndarray, spacing_m: float,
                      min_separation_m: float) -> float:
    """Fraction of the folded flap that ended up *below* the layer it was laid on, after one move.

    The flap is what moved more than three grid spacings (the vertices right at the crease, where the layers
    necessarily meet, are left out), the base what moved less than half of one (in 3-D). A flap vertex
    above a base triangle in the top-down view must lie at least `min_separation_m` (a vertex radius)
    above the base's surface there (interpolated over the triangle): self-collision keeps layers two
    radii apart, and without it the flap sinks into or below the base (47-93 % of the flap, measured over
    every family). Interpolating, rather than comparing with the nearest base vertex, measures irregular meshes,
    whose layers do not lie vertex over vertex, as it does regular ones.
    """
    displacement = np.linalg.norm(after[:, :2] - before[:, :2], axis=1)
    flap = np.nonzero(displacement > 3 * spacing_m)[0]
    # The base stayed where it was in 3-D: the loop of a crease rises in place (2.4 cm in a two-handed
    # half fold) and the flap beside it is lower, which is no penetration.
    still = np.linalg.norm(after - before, axis=1) < 0.5 * spacing_m
    base = np.asarray(triangles)[still[np.asarray(triangles)].all(axis=1)]
    if len(flap) == 0 or len(base) == 0:
        return 0.0
    a, b, c = (after[base[:, k]] for k in range(3))                      # (T, 3) each
    # (F, T): each flap vertex in each base triangle, seen from above. A base triangle seen edge-on
    # (a crease loop standing up) covers no area, so nothing lies above it.
    u, v, covers = _barycentric(after[flap, None, :2], a[None, :, :2], b[None, :, :2], c[None, :, :2])
    inside = covers & (u >= 0) & (v >= 0) & (u + v <= 1)
    surface = a[None, :, 2] + u * (b - a)[None, :, 2] + v * (c - a)[None, :, 2]
    below = inside & (after[flap, None, 2] < surface + min_separation_m)
    return float(below.any(axis=1).mean())
