"""Training the edge GNN of the graph branch (policies.shared.edge_gnn) on oracle demonstrations.

Data. Every stored observation of every demonstration (oracle and policy steps and the final cloth) gives
one visible graph: the point cloud of its depth and mask (tasks.camera.visible_point_cloud), voxelised and
farthest-point sampled to K nodes (policies.shared.graph.visible_graph). Each node is matched to the cloth,
and an edge is labelled positive when its two matched points are close ON THE CLOTH: nearer than the
edge radius R in the flat, unposed cloth (`rest_positions`). Two folded layers that touch are negatives.

Matching (`labels=`):

- ``"surface"`` (the default): the nearest point of the current mesh surface (``particles[t]`` and the
  triangles), carried to the flat cloth by its barycentric coordinates. On a flat cloth every radius edge
  is then positive, as it should be (measured: 100 % on the initial states of /tmp/dtest).
- ``"particle"``: the nearest vertex of ``particles[t]`` (VCD's matching). With a mesh spacing of about
  21 mm, snapping both ends to vertices moves their flat distance by up to ~15 mm each, so 13-33 % of
  the radius edges of a FLAT cloth came out negative: label noise the network cannot learn away.

Split: held out by demonstration, every 10th instance of each family (instance % 10 == 0) is validation.

The graphs are built once and cached next to the output (``<out stem>.graphs-<dataset hash>-K<K>-<labels>
.npz``), since farthest-point sampling and matching cost ~20 ms a graph.

Training: BCE with logits (a pos_weight n_neg / n_pos when one class has more than twice the other's
edges) through the shared loop (training.loop) with plain Adam at a constant learning rate, batch 16,
float32, validated every epoch; the initial weights come from the seed under torch.random.fork_rng (no
global random state is touched). The loop writes the state ``<out stem>.state.pt`` and the log ``<out
stem>.log.jsonl`` (train loss and the validation precision / recall at probability 0.5) every epoch;
rerunning the same call resumes from the last completed epoch, rerunning with more epochs extends the
training, and Ctrl-C raises training.loop.TrainingInterrupted. At the end `out_path` is written
(EdgeGNN.save, metadata with the validation metrics and the dataset hash).
"""
from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policies.shared.graph import RADIUS_M, VOXEL_M, VisibleGraph, visible_graph
from tasks.camera import visible_point_cloud
from training.demos import Demonstration, dataset_files, dataset_hash, read_demonstrations

CACHE_FORMAT = "langfold-edge-gnn-graphs-1"
LABELS = ("surface", "particle")
VALIDATION_EVERY = 10
BATCH = 16
LR = 1e-4


def is_validation(instance: int) -> bool:
    """Held out by demonstration: every 10th instance of each family."""
    return int(instance) % VALIDATION_EVERY == 0


# -- labels ------------------------------------------------------------------------------------------

def closest_surface_points(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point (M, 3), the nearest point of the triangle mesh: (triangle index (M,), barycentric
    coordinates (M, 3), distance (M,))."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    p = points[:, None, :]
    ab, ac = b - a, c - a
    ap = p - a
    d00 = np.einsum("fi,fi->f", ab, ab)
    d01 = np.einsum("fi,fi->f", ab, ac)
    d11 = np.einsum("fi,fi->f", ac, ac)
    d20 = np.einsum("mfi,fi->mf", ap, ab)
    d21 = np.einsum("mfi,fi->mf", ap, ac)
    denominator = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-18, d00 * d11 - d01 * d01, 1e-18)
    v = (d11 * d20 - d01 * d21) / denominator
    w = (d00 * d21 - d01 * d20) / denominator
    bary = np.stack([1.0 - v - w, v, w], axis=-1)
    inside = (bary >= 0.0).all(axis=-1)
    projected = a + v[..., None] * ab + w[..., None] * ac
    best = np.where(inside, np.linalg.norm(p - projected, axis=-1), np.inf)
    best_bary = np.where(inside[..., None], bary, 0.0)
    for i, j, start, end in ((0, 1, a, b), (1, 2, b, c), (2, 0, c, a)):   # else the nearest point of an edge
        segment = end - start
        t = np.clip(np.einsum("mfi,fi->mf", p - start, segment) / np.einsum("fi,fi->f", segment, segment), 0.0, 1.0)
        distance = np.linalg.norm(p - (start + t[..., None] * segment), axis=-1)
        on_edge = np.zeros_like(bary)
        on_edge[..., i], on_edge[..., j] = 1.0 - t, t
        better = distance < best
        best = np.where(better, distance, best)
        best_bary = np.where(better[..., None], on_edge, best_bary)
    nearest = np.argmin(best, axis=1)
    rows = np.arange(len(points))
    return nearest, best_bary[rows, nearest], best[rows, nearest]


def node_rest_positions(graph: VisibleGraph, particles: np.ndarray, rest_positions: np.ndarray,
                        triangles: np.ndarray, labels: str = "surface") -> np.ndarray:
    """(K, 3) where each valid node lies on the flat cloth (zeros in empty slots), by `labels` matching."""
    if labels not in LABELS:
        raise ValueError(f"unknown labels {labels!r}; accepted: {', '.join(LABELS)}")
    nodes = graph.positions[graph.valid]
    rest = np.asarray(rest_positions, dtype=np.float64)
    out = np.zeros((len(graph.valid), 3))
    if len(nodes) == 0:
        return out
    if labels == "particle":
        current = np.asarray(particles, dtype=np.float64)
        nearest = np.argmin(np.linalg.norm(nodes[:, None, :] - current[None, :, :], axis=2), axis=1)
        out[graph.valid] = rest[nearest]
    else:
        triangle, bary, _ = closest_surface_points(nodes, particles, triangles)
        corners = rest[np.asarray(triangles)[triangle]]            # (M, 3 corners, 3)
        out[graph.valid] = np.einsum("mc,mci->mi", bary, corners)
    return out


def edge_labels(graph: VisibleGraph, particles: np.ndarray, rest_positions: np.ndarray, triangles: np.ndarray,
                labels: str = "surface", radius_m: float = RADIUS_M) -> np.ndarray:
    """(E,) bool: the edge's matched points are nearer than `radius_m` on the flat cloth."""
    rest = node_rest_positions(graph, particles, rest_positions, triangles, labels)
    edges = np.asarray(graph.edges, dtype=np.int64).reshape(-1, 2)
    return np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1) < radius_m


# -- the graph set -----------------------------------------------------------------------------------

@dataclass
class GraphSet:
    """Labelled graphs in flat arrays (G graphs of K slots; edges concatenated, `edge_offsets` (G+1,))."""
    positions: np.ndarray      # (G, K, 3) float32
    valid: np.ndarray          # (G, K) bool
    edges: np.ndarray          # (sumE, 2) int32, local node slots
    edge_features: np.ndarray  # (sumE, 4) float32
    labels: np.ndarray         # (sumE,) bool
    edge_offsets: np.ndarray   # (G+1,) int64
    family: np.ndarray         # (G,) str
    instance: np.ndarray       # (G,) int64
    step: np.ndarray           # (G,) int64, the observation index in its demonstration

    def __len__(self) -> int:
        return len(self.valid)

    @property
    def validation(self) -> np.ndarray:
        return np.array([is_validation(i) for i in self.instance], dtype=bool)

    def graph(self, index: int) -> VisibleGraph:
        lo, hi = self.edge_offsets[index], self.edge_offsets[index + 1]
        return VisibleGraph(self.positions[index], self.valid[index], self.edges[lo:hi], self.edge_features[lo:hi])

    def edge_labels(self, indices: Sequence[int]) -> np.ndarray:
        return np.concatenate([self.labels[self.edge_offsets[i]:self.edge_offsets[i + 1]] for i in indices])

    def save(self, path: Path, key: dict[str, Any]) -> None:
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "wb") as handle:
            np.savez(handle, key=json.dumps(key, sort_keys=True), positions=self.positions, valid=self.valid,
                     edges=self.edges, edge_features=self.edge_features, labels=self.labels,
                     edge_offsets=self.edge_offsets, family=self.family, instance=self.instance, step=self.step)
        os.replace(temporary, path)

    @classmethod
    def load(cls, path: Path, key: dict[str, Any]) -> GraphSet | None:
        """The cached set, or None when the file is unreadable or was built for another key."""
        try:
            with np.load(path, allow_pickle=False) as data:
                if json.loads(str(data["key"])) != key:
                    return None
                return cls(**{name: data[name] for name in ("positions", "valid", "edges", "edge_features", "labels",
                                                             "edge_offsets", "family", "instance", "step")})
        except (OSError, ValueError, KeyError, EOFError):
            return None


def demonstration_graphs(demo: Demonstration, nodes: int, labels: str = "surface"
                         ) -> list[tuple[VisibleGraph, np.ndarray]]:
    """The labelled visible graph of each of the demonstration's T+1 observations."""
    out = []
    for t in range(len(demo.depth_m)):
        points = visible_point_cloud(demo.camera, demo.depth_m[t], demo.mask[t])
        graph = visible_graph(points, nodes=nodes)
        out.append((graph, edge_labels(graph, demo.particles[t], demo.rest_positions, demo.triangles, labels)))
    return out


def build_graph_set(files: Sequence[Path], nodes: int, labels: str = "surface", quiet: bool = False) -> GraphSet:
    from tqdm import tqdm

    rows: dict[str, list] = {k: [] for k in ("positions", "valid", "edges", "edge_features", "labels", "family",
                                             "instance", "step")}
    bar = tqdm(desc="edge GNN graphs", unit="demo", disable=quiet)
    for path in files:
        for demo in read_demonstrations(path):
            for t, (graph, label) in enumerate(demonstration_graphs(demo, nodes, labels)):
                rows["positions"].append(graph.positions.astype(np.float32))
                rows["valid"].append(graph.valid)
                rows["edges"].append(graph.edges.astype(np.int32).reshape(-1, 2))
                rows["edge_features"].append(graph.edge_features.astype(np.float32).reshape(-1, 4))
                rows["labels"].append(label)
                rows["family"].append(demo.family)
                rows["instance"].append(demo.instance)
                rows["step"].append(t)
            bar.update(1)
    bar.close()
    if not rows["valid"]:
        raise ValueError(f"no demonstrations in {', '.join(map(str, files))}")
    counts = np.array([len(e) for e in rows["edges"]], dtype=np.int64)
    return GraphSet(np.stack(rows["positions"]), np.stack(rows["valid"]), np.concatenate(rows["edges"]),
                    np.concatenate(rows["edge_features"]), np.concatenate(rows["labels"]).astype(bool),
                    np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), np.asarray(rows["family"]),
                    np.asarray(rows["instance"], dtype=np.int64), np.asarray(rows["step"], dtype=np.int64))


def graph_set(data_dir: str | os.PathLike, cache_dir: str | os.PathLike, stem: str, nodes: int,
              labels: str = "surface", quiet: bool = False) -> tuple[GraphSet, str]:
    """The labelled graphs of a demonstration folder and its dataset hash, cached in `cache_dir`."""
    files = dataset_files(data_dir)
    digest = dataset_hash(files)
    key = {"format": CACHE_FORMAT, "dataset_hash": digest, "nodes": int(nodes), "labels": labels,
           "voxel_m": VOXEL_M, "radius_m": RADIUS_M, "validation_every": VALIDATION_EVERY}
    path = Path(cache_dir) / f"{stem}.graphs-{digest}-K{nodes}-{labels}.npz"
    cached = GraphSet.load(path, key) if path.exists() else None
    if cached is not None:
        return cached, digest
    graphs = build_graph_set(files, nodes, labels, quiet)
    path.parent.mkdir(parents=True, exist_ok=True)
    graphs.save(path, key)
    return graphs, digest


# -- training ----------------------------------------------------------------------------------------

def _batches(graphs: GraphSet, indices: Sequence[int]):
    from policies.shared.edge_gnn import graph_batch
    import torch

    batch = graph_batch([graphs.graph(i) for i in indices])
    return batch, torch.as_tensor(graphs.edge_labels(indices), dtype=torch.float32)


def _metrics(model, graphs: GraphSet, indices: np.ndarray, pos_weight: float = 1.0, batch_size: int = 32
             ) -> dict[str, float]:
    """Edge precision, recall (positives at probability 0.5), negative recall, accuracy, BCE over `indices`."""
    import torch

    tp = fp = fn = tn = 0
    loss_sum = 0.0
    weight = torch.tensor(pos_weight)
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(indices), batch_size):
            batch, target = _batches(graphs, indices[start:start + batch_size])
            logits = model(batch)
            loss_sum += float(torch.nn.functional.binary_cross_entropy_with_logits(
                logits, target, pos_weight=weight, reduction="sum"))
            predicted, truth = logits > 0, target > 0.5
            tp += int((predicted & truth).sum())
            fp += int((predicted & ~truth).sum())
            fn += int((~predicted & truth).sum())
            tn += int((~predicted & ~truth).sum())
    edges = tp + fp + fn + tn
    return {"precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1),
            "negative_recall": tn / max(tn + fp, 1), "accuracy": (tp + tn) / max(edges, 1),
            "loss": loss_sum / max(edges, 1), "edges": edges, "graphs": int(len(indices))}


def train_edge_gnn(data_dir: str | os.PathLike, out_path: str | os.PathLike, epochs: int, nodes: int = 100,
                   threads: int = 2, seed: int = 0, quiet: bool = False, lr: float = LR, batch_size: int = BATCH,
                   labels: str = "surface", layers: int = 10, hidden: int = 128) -> dict[str, Any]:
    """Trains (or resumes training of) the edge GNN on the demonstrations of `data_dir` for `epochs` epochs in
    all and writes `out_path`. Returns the final metrics: epoch, train_loss, the validation precision,
    recall, negative_recall, accuracy, loss, edges and graphs, pos_weight, dataset_hash and seconds (of this
    call). Ctrl-C raises training.loop.TrainingInterrupted; rerunning resumes."""
    import torch

    from policies.shared.edge_gnn import EdgeGNN
    from training.loop import LoopConfig, train

    if labels not in LABELS:
        raise ValueError(f"unknown labels {labels!r}; accepted: {', '.join(LABELS)}")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch_size must be >= 1, got {epochs} and {batch_size}")
    out_path = Path(out_path)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    started = time.perf_counter()
    try:
        graphs, digest = graph_set(data_dir, out_path.parent, out_path.stem, nodes, labels, quiet)
        validation = graphs.validation
        train_idx, val_idx = np.flatnonzero(~validation), np.flatnonzero(validation)
        if len(train_idx) == 0 or len(val_idx) == 0:
            raise ValueError(f"{data_dir}: {len(train_idx)} training and {len(val_idx)} validation graphs; the "
                             f"split holds out instances with instance % {VALIDATION_EVERY} == 0, so each needs some")
        train_labels = graphs.edge_labels(train_idx)
        positives = int(train_labels.sum())
        positive_fraction = positives / max(len(train_labels), 1)
        ratio = (len(train_labels) - positives) / max(positives, 1)
        pos_weight = ratio if (ratio > 2.0 or ratio < 0.5) else 1.0
        if not quiet:
            print(f"edge GNN: {len(train_idx)} training graphs, {len(val_idx)} validation graphs, "
                  f"{len(train_labels)} training edges, {positive_fraction:.1%} positive, "
                  f"pos_weight {pos_weight:.3f}", file=sys.stderr)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = EdgeGNN(hidden=hidden, layers=layers, nodes=nodes)
        weight = torch.tensor(pos_weight)

        def loss_fn(batch: torch.Tensor):
            inputs, target = _batches(graphs, train_idx[batch.numpy()])
            return torch.nn.functional.binary_cross_entropy_with_logits(model(inputs), target, pos_weight=weight), {}

        loop = LoopConfig(epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=0.0, warmup_steps=0, decay=False,
                          grad_clip=None, seed=seed, bf16=False, validate_every=1)        # plain Adam, float32
        identity = {"dataset_hash": digest, "nodes": int(nodes), "labels": labels, "layers": int(layers),
                    "hidden": int(hidden)}
        log = train(model, len(train_idx), loss_fn, lambda: _metrics(model, graphs, val_idx, pos_weight), loop,
                    out_path.with_suffix(".state.pt"), out_path.with_suffix(".log.jsonl"), identity, quiet)
        last, metrics = log[-1], log[-1]["validation"]
        model.save(out_path, metadata={
            "dataset_hash": digest, "epochs": last["epoch"], "labels": labels, "seed": int(seed), "lr": float(lr),
            "batch_size": int(batch_size), "pos_weight": float(pos_weight), "train_graphs": int(len(train_idx)),
            "val_graphs": int(len(val_idx)), "train_positive_fraction": positive_fraction,
            "val_precision": metrics["precision"], "val_recall": metrics["recall"],
            "val_negative_recall": metrics["negative_recall"], "train_loss": last["loss"],
            "validation": f"instance % {VALIDATION_EVERY} == 0"})
        return {"epoch": last["epoch"], "train_loss": last["loss"], **{f"val_{k}": v for k, v in metrics.items()},
                "pos_weight": pos_weight, "dataset_hash": digest, "train_graphs": int(len(train_idx)),
                "train_edges": int(len(train_labels)), "train_positive_fraction": positive_fraction,
                "checkpoint": str(out_path), "seconds": round(time.perf_counter() - started, 2)}
    finally:
        torch.set_num_threads(previous_threads)


def evaluate_edge_gnn(checkpoint: str | os.PathLike, data_dir: str | os.PathLike, threads: int | None = None
                      ) -> dict[str, Any]:
    """Edge precision and recall (probability 0.5) of a checkpoint on the held-out demonstrations of
    `data_dir`, labelled as it was trained; also negative_recall, accuracy, and whether the data is its own."""
    from policies.shared.edge_gnn import load_edge_gnn

    checkpoint = Path(checkpoint)
    model = load_edge_gnn(checkpoint)
    metrics = held_out_edge_metrics(model, data_dir, checkpoint.parent, checkpoint.stem, threads)
    return {**metrics, "trained_on_this_data": metrics["dataset_hash"] == model.metadata.get("dataset_hash")}


def held_out_edge_metrics(model, data_dir: str | os.PathLike, cache_dir: str | os.PathLike, stem: str,
                          threads: int | None = None) -> dict[str, Any]:
    """Edge precision, recall (probability 0.5), negative_recall and accuracy of an edge GNN `model` on the
    held-out demonstrations of `data_dir` (is_validation), labelled as the model's metadata says it was
    trained ("surface" where it says nothing); the graphs are cached in `cache_dir` under `stem`."""
    import torch

    labels = str(getattr(model, "metadata", {}).get("labels", "surface"))
    previous_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        graphs, digest = graph_set(data_dir, cache_dir, stem, model.config["nodes"], labels, quiet=True)
        metrics = _metrics(model, graphs, np.flatnonzero(graphs.validation))
    finally:
        torch.set_num_threads(previous_threads)
    return {"precision": metrics["precision"], "recall": metrics["recall"], "edges": metrics["edges"],
            "graphs": metrics["graphs"], "negative_recall": metrics["negative_recall"],
            "accuracy": metrics["accuracy"], "labels": labels, "dataset_hash": digest}
