"""Success metrics: mean particle error and top-down mask IoU against the oracle's reference rollout.

The rule (also in the README): an episode is scored on its FINAL cloth state only, and only if the
policy executed at least one move. It succeeds when the mean distance between corresponding vertices of
the achieved cloth and of the oracle's own rollout from the same initial state is below 0.0125 m
(twice SoftGym's particle radius, as in the paper). The mask IoU of the two top-down silhouettes is
reported beside it, with success at IoU > 0.9 (the paper's real-robot metric).
"""
from __future__ import annotations

import numpy as np

SUCCESS_ERROR_M = 0.0125
SUCCESS_IOU = 0.9
MASK_RESOLUTION_M = 0.002
MASK_HALF_EXTENT_M = 0.40


def mean_particle_error(achieved: np.ndarray, reference: np.ndarray) -> float:
    """Mean Euclidean distance (m) between corresponding vertices of two cloth states (N, 3)."""
    achieved, reference = np.asarray(achieved), np.asarray(reference)
    if achieved.shape != reference.shape:
        raise ValueError(f"cloth states differ in shape: {achieved.shape} vs {reference.shape}")
    return float(np.linalg.norm(achieved - reference, axis=1).mean())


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
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(area) < 1e-14:
            continue
        w1 = ((gx - a[0]) * (c[1] - a[1]) - (gy - a[1]) * (c[0] - a[0])) / area
        w2 = ((b[0] - a[0]) * (gy - a[1]) - (b[1] - a[1]) * (gx - a[0])) / area
        inside = (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
        mask[lo[1]:hi[1], lo[0]:hi[0]] |= inside
    return mask


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def edge_strain(vertices: np.ndarray, edges: np.ndarray, rest_lengths: np.ndarray) -> np.ndarray:
    """Relative stretch |l / l0 - 1| of every mesh edge."""
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return np.abs(lengths / rest_lengths - 1.0)


def layer_penetration(before: np.ndarray, after: np.ndarray, spacing_m: float, min_separation_m: float) -> float:
    """Fraction of the folded flap that ended up *below* the layer it was laid on, after one move.

    The flap is what moved more than three grid spacings (the vertices right at the crease, where the layers
    necessarily meet, are left out), the base what moved less than half of one. A flap
    vertex overlapping a base vertex in the top-down view (closer than half a spacing) must lie at least
    `min_separation_m` (a vertex radius) above it: self-collision keeps layers two radii apart, and
    without it the flap sinks into or below the base (25-50 % below, REFERENCE section 6).
    """
    displacement = np.linalg.norm(after[:, :2] - before[:, :2], axis=1)
    flap = np.nonzero(displacement > 3 * spacing_m)[0]
    base = np.nonzero(displacement < 0.5 * spacing_m)[0]
    if len(flap) == 0 or len(base) == 0:
        return 0.0
    gaps = np.linalg.norm(after[flap, None, :2] - after[None, base, :2], axis=2)
    below = (gaps < 0.5 * spacing_m) & (after[flap, None, 2] < after[None, base, 2] + min_separation_m)
    return float(below.any(axis=1).mean())
