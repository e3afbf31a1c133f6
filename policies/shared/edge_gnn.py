"""The edge GNN of the paper's graph branch (VCD, Lin et al. 2021; docs/reference.md §3, REFERENCE.md §3b).

It reads the visible connectivity graph (policies.shared.graph) and classifies each of its radius edges:
does it join two points that are close on the cloth (a mesh edge), or two layers that merely touch? The
policy keeps its encoder and processor, frozen, as node features (:meth:`EdgeGNN.node_features`).

Architecture (VCD's): node encoder MLP 3 -> 128 -> 128 -> 128 on the node positions centred on the mean of
the graph's valid nodes; edge encoder MLP 4 -> 128 -> 128 -> 128 on (dx, dy, dz, |d|); `layers` residual
message-passing blocks, each an edge MLP on [sender, receiver, edge, global] (512 in), a node MLP on [node,
sum of incoming edge messages, global] (384 in) and a global MLP on [global, mean of valid nodes, mean of
edges] (384 in); the global feature starts at zero; a 1-logit edge decoder MLP. Every MLP has two hidden
layers of `hidden` with ReLU; those of the encoders and processor end in a LayerNorm as GNS/VCD's do
(config `layer_norm`). Inputs are in units of the edge radius (metres / radius), so that they are of order 1.

Batching without a scatter library: every graph has the same K node slots (a validity mask), nodes are
flattened to (B*K, ...) and the edges of all graphs concatenated with their node indices offset by
K * graph (:func:`graph_batch`); sums use ``index_add_``. Invalid slots have no edges and take no part in
the means, so padding a graph with more empty slots or batching it with others leaves its outputs unchanged;
:meth:`EdgeGNN.node_features` returns zeros in invalid slots.

The first layer of the edge MLP is applied as the sum of its four column blocks (sender, receiver, edge,
global), with the node and global blocks applied once per node and graph and then gathered: the same
Linear(512, 128), a third of the work on a graph with ten edges per node.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from policies.shared.graph import RADIUS_M, VOXEL_M, VisibleGraph

FORMAT = "langfold-edge-gnn-1"
HIDDEN = 128
LAYERS = 10
NODES = 100


class EdgeGNNCheckpointError(ValueError):
    """An edge GNN checkpoint that cannot be used: missing, corrupt, of another format or another configuration."""


def _mlp(inputs: int, hidden: int, outputs: int, layer_norm: bool) -> nn.Sequential:
    modules: list[nn.Module] = [nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                nn.Linear(hidden, outputs)]
    if layer_norm:
        modules.append(nn.LayerNorm(outputs))
    return nn.Sequential(*modules)


def graph_batch(graphs: Sequence[VisibleGraph], device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Tensors of a batch of graphs with the same node count K:

    positions (B, K, 3) float32 metres; valid (B, K) bool; senders, receivers (E,) int64 indices into the
    flattened (B*K) node slots; edge_features (E, 4) float32; edge_graph (E,) int64 the graph of each edge;
    edge_counts (B,) int64. Edges are concatenated in graph order, each graph's in its own order.
    """
    if not graphs:
        raise ValueError("graph_batch needs at least one graph")
    nodes = len(graphs[0].valid)
    if any(len(g.valid) != nodes for g in graphs):
        sizes = sorted({len(g.valid) for g in graphs})
        raise ValueError(f"graphs of a batch must have the same node count; got {sizes}")
    counts = np.array([len(g.edges) for g in graphs], dtype=np.int64)
    offsets = np.repeat(np.arange(len(graphs), dtype=np.int64) * nodes, counts)
    edges = np.concatenate([np.asarray(g.edges, dtype=np.int64).reshape(-1, 2) for g in graphs]) + offsets[:, None]
    features = np.concatenate([np.asarray(g.edge_features, dtype=np.float32).reshape(-1, 4) for g in graphs])
    as_tensor = lambda array, dtype: torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)
    return {
        "positions": as_tensor(np.stack([g.positions for g in graphs]), torch.float32),
        "valid": as_tensor(np.stack([g.valid for g in graphs]), torch.bool),
        "senders": as_tensor(edges[:, 0], torch.int64),
        "receivers": as_tensor(edges[:, 1], torch.int64),
        "edge_features": as_tensor(features, torch.float32),
        "edge_graph": as_tensor(np.repeat(np.arange(len(graphs)), counts), torch.int64),
        "edge_counts": as_tensor(counts, torch.int64),
    }


class _Block(nn.Module):
    def __init__(self, hidden: int, layer_norm: bool):
        super().__init__()
        self.edge = _mlp(4 * hidden, hidden, hidden, layer_norm)
        self.node = _mlp(3 * hidden, hidden, hidden, layer_norm)
        self.glob = _mlp(3 * hidden, hidden, hidden, layer_norm)

    def forward(self, nodes, edges, glob, batch, node_mask, node_weight, edge_weight):
        """One residual block: node updates only in valid slots (node_mask), graph means over the valid nodes
        (node_weight: 1/n there, 0 elsewhere) and over the graph's edges (edge_weight: 1/e)."""
        hidden = nodes.shape[1]
        senders, receivers, edge_graph = batch["senders"], batch["receivers"], batch["edge_graph"]
        node_graph = batch["node_graph"]
        # Edge MLP on [sender, receiver, edge, global]: its first Linear(512) applied as four column blocks.
        first = self.edge[0]
        w_s, w_r, w_e, w_g = first.weight.split(hidden, dim=1)
        h = (nodes @ w_s.T)[senders] + (nodes @ w_r.T)[receivers] + edges @ w_e.T \
            + (glob @ w_g.T + first.bias)[edge_graph]
        messages = self.edge[1:](h)
        incoming = nodes.new_zeros(nodes.shape).index_add_(0, receivers, messages)
        nodes = (nodes + self.node(torch.cat([nodes, incoming, glob[node_graph]], dim=1))) * node_mask[:, None]
        edges = edges + messages
        node_mean = glob.new_zeros(glob.shape).index_add_(0, node_graph, nodes * node_weight[:, None])
        edge_mean = glob.new_zeros(glob.shape).index_add_(0, edge_graph, edges * edge_weight[:, None])
        glob = glob + self.glob(torch.cat([glob, node_mean, edge_mean], dim=1))
        return nodes, edges, glob


class EdgeGNN(nn.Module):
    """VCD's edge GNN (module docstring). `nodes`, `voxel_m` and `radius_m` describe the graphs it was trained
    on (policies.shared.graph.visible_graph's arguments) and travel in its checkpoint."""

    def __init__(self, hidden: int = HIDDEN, layers: int = LAYERS, nodes: int = NODES, voxel_m: float = VOXEL_M,
                 radius_m: float = RADIUS_M, layer_norm: bool = True):
        super().__init__()
        self.config = {"hidden": int(hidden), "layers": int(layers), "nodes": int(nodes), "voxel_m": float(voxel_m),
                       "radius_m": float(radius_m), "layer_norm": bool(layer_norm)}
        self.node_encoder = _mlp(3, hidden, hidden, layer_norm)
        self.edge_encoder = _mlp(4, hidden, hidden, layer_norm)
        self.blocks = nn.ModuleList(_Block(hidden, layer_norm) for _ in range(layers))
        self.edge_decoder = _mlp(hidden, hidden, 1, layer_norm=False)

    def _process(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        positions, valid = batch["positions"], batch["valid"]
        graphs, nodes = valid.shape
        weight = valid.to(positions.dtype)
        count = weight.sum(dim=1, keepdim=True)
        positions = torch.where(valid[..., None], positions, 0.0)    # whatever an empty slot holds
        centre = positions.sum(dim=1) / count.clamp(min=1.0)
        scale = 1.0 / self.config["radius_m"]
        centred = (positions - centre[:, None, :]) * weight[..., None] * scale
        edge_counts = batch["edge_counts"].to(positions.dtype)
        node_mask = weight.reshape(-1)
        node_weight = (weight / count.clamp(min=1.0)).reshape(-1)                     # 1/n on valid slots
        edge_weight = (1.0 / edge_counts.clamp(min=1.0))[batch["edge_graph"]]         # 1/e per edge
        h_nodes = self.node_encoder(centred.reshape(graphs * nodes, 3)) * node_mask[:, None]
        h_edges = self.edge_encoder(batch["edge_features"] * scale)
        glob = positions.new_zeros((graphs, self.config["hidden"]))
        batch = dict(batch, node_graph=torch.arange(graphs, device=positions.device).repeat_interleave(nodes))
        for block in self.blocks:
            h_nodes, h_edges, glob = block(h_nodes, h_edges, glob, batch, node_mask, node_weight, edge_weight)
        return h_nodes, h_edges, glob

    def node_features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, K, hidden): the encoder and processor's node outputs; zeros in invalid slots."""
        h_nodes, _, _ = self._process(batch)
        graphs, nodes = batch["valid"].shape
        return h_nodes.reshape(graphs, nodes, -1)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(E,) edge logits, in the order of the batch's edges (positive: the edge joins points near on the cloth)."""
        _, h_edges, _ = self._process(batch)
        return self.edge_decoder(h_edges).squeeze(-1)

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
        """Writes the weights, config and `metadata` (plain numbers and strings) atomically to `path`."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {"format": FORMAT, "config": dict(self.config), "metadata": dict(metadata or {}),
                 "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}}
        temporary = path.with_name(path.name + ".tmp")
        torch.save(state, temporary)
        os.replace(temporary, path)
        return path


def load_edge_gnn(path: str | os.PathLike, nodes: int | None = None, voxel_m: float | None = VOXEL_M,
                  radius_m: float | None = RADIUS_M) -> EdgeGNN:
    """The edge GNN saved at `path` (EdgeGNN.save), in eval mode, its metadata as `.metadata`. Checks that it
    was trained on graphs of `nodes` slots (None: any) built with `voxel_m` and `radius_m` (None: any).
    Raises EdgeGNNCheckpointError, naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise EdgeGNNCheckpointError(f"{path}: no such edge GNN checkpoint (train one with "
                                     f"training.edge_gnn.train_edge_gnn)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:   # zip, pickle and EOF errors of a truncated or foreign file
        raise EdgeGNNCheckpointError(f"{path}: not a readable torch checkpoint, truncated or corrupt "
                                     f"({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise EdgeGNNCheckpointError(f"{path}: format {found!r}, expected an edge GNN checkpoint {FORMAT!r}")
    config = state.get("config")
    if not isinstance(config, dict):
        raise EdgeGNNCheckpointError(f"{path}: the checkpoint has no config")
    for key, wanted in (("nodes", nodes), ("voxel_m", voxel_m), ("radius_m", radius_m)):
        if wanted is not None and not np.isclose(float(config.get(key, np.nan)), float(wanted)):
            raise EdgeGNNCheckpointError(f"{path}: trained on graphs with {key}={config.get(key)}, "
                                         f"these graphs have {key}={wanted}")
    try:
        model = EdgeGNN(**config)
        model.load_state_dict(state["state_dict"])
    except (TypeError, KeyError, RuntimeError) as error:
        raise EdgeGNNCheckpointError(f"{path}: its weights do not fit its config {config} "
                                     f"({type(error).__name__}: {str(error)[:200]})") from None
    model.metadata = dict(state.get("metadata") or {})
    return model.eval()
