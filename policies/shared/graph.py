"""The visible connectivity graph of the paper's graph branch (docs/reference.md §3), from the point
cloud of an observation: voxel centres of the visible cloth, farthest-point sampled to at most K nodes,
and an edge between every two nodes closer than R, with features (dx, dy, dz, |d|).

The graph has a fixed size (K node slots with a validity mask) so that a batch of graphs needs no
scatter library. When the cloth has fewer voxels than K (a folded towel has about 144 at 12.5 mm) every
voxel is a node once and the other slots are empty: the paper's code duplicated points instead, which
gives a folded cloth's nodes a weight its flat state did not have.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VOXEL_M = 0.0125
NODES = 200
RADIUS_M = 0.045


@dataclass(frozen=True)
class VisibleGraph:
    positions: np.ndarray      # (K, 3) float64 node positions (world metres); empty slots are zero
    valid: np.ndarray          # (K,) bool, the slots that hold a node
    edges: np.ndarray          # (E, 2) int64 (sender, receiver), both directions, valid nodes only
    edge_features: np.ndarray  # (E, 4) float64 (dx, dy, dz, |d|) from sender to receiver

    @property
    def node_count(self) -> int:
        return int(self.valid.sum())


def voxel_centres(points: np.ndarray, voxel_m: float = VOXEL_M) -> np.ndarray:
    """The mean of the points in each occupied voxel, in the order of the voxels' integer coordinates."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points
    cells = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), points)
    return sums / counts[:, None]


def farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of `count` points (all of them when there are fewer), each the farthest from those chosen
    before; the first is the point nearest the centroid, so the result needs no random generator."""
    if len(points) <= count:
        return np.arange(len(points))
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen)


def visible_graph(points: np.ndarray, nodes: int = NODES, voxel_m: float = VOXEL_M,
                  radius_m: float = RADIUS_M) -> VisibleGraph:
    centres = voxel_centres(points, voxel_m)
    picked = centres[farthest_points(centres, nodes)]
    positions = np.zeros((nodes, 3))
    positions[:len(picked)] = picked
    valid = np.zeros(nodes, dtype=bool)
    valid[:len(picked)] = True
    offsets = picked[None, :, :] - picked[:, None, :]          # [sender, receiver]
    lengths = np.linalg.norm(offsets, axis=2)
    senders, receivers = np.nonzero((lengths < radius_m) & ~np.eye(len(picked), dtype=bool))
    features = np.concatenate([offsets[senders, receivers], lengths[senders, receivers, None]], axis=1)
    return VisibleGraph(positions, valid, np.stack([senders, receivers], axis=1).astype(np.int64),
                        features.reshape(-1, 4))
