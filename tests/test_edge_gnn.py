"""The edge GNN of the graph branch (policies/shared/edge_gnn.py) and its training (training/edge_gnn.py).

Networks here are small (hidden 32, 2 layers) so that the file runs in seconds; the data is a real reset
observation of the corner task and synthetic folded towels (a corner flap reflected over a line, rendered
to depth analytically), written as demonstration files through training.demos' writer.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from policies.shared.edge_gnn import EdgeGNN, EdgeGNNCheckpointError, graph_batch, load_edge_gnn
from policies.shared.graph import VisibleGraph, visible_graph
from tasks.camera import CameraInfo, visible_point_cloud
from tasks.cloth import square_cloth
from training.edge_gnn import edge_labels, evaluate_edge_gnn, train_edge_gnn

CAMERA = CameraInfo(96, 96, 30.0, (0.0, 0.0, 1.0))
BASE_Z, FLAP_Z = 0.002, 0.008


def small(nodes: int = 60, seed: int = 0) -> EdgeGNN:
    torch.manual_seed(seed)
    return EdgeGNN(hidden=32, layers=2, nodes=nodes).eval()


def folded_towel(offset: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 0.30 m towel with its top-left corner folded over the line -x + y = offset: (rest vertices,
    triangles, folded vertices, depth image, mask) seen by CAMERA."""
    cloth = square_cloth(0.30)
    rest, triangles = cloth.vertices.copy(), cloth.triangles

    def side(xy):                                   # > offset: in the flap
        return (-xy[..., 0] + xy[..., 1]) / np.sqrt(2)

    def reflect(xy):
        normal = np.array([-1.0, 1.0]) / np.sqrt(2)
        return xy - 2 * (side(xy) - offset)[..., None] * normal

    folded = rest.copy()
    flap = side(rest[:, :2]) > offset
    folded[flap, :2] = reflect(rest[flap, :2])
    folded[:, 2] = np.where(flap, FLAP_Z, BASE_Z)
    rows, cols = np.mgrid[0:CAMERA.height_px, 0:CAMERA.width]
    table = CAMERA.pixel_to_world(np.stack([cols, rows], -1).astype(float), np.full(rows.shape, 1.0))[..., :2]
    inside = lambda xy: (np.abs(xy) <= 0.15).all(-1)
    on_flap = inside(reflect(table)) & (side(reflect(table)) > offset)
    on_base = inside(table) & (side(table) <= offset)
    depth = np.where(on_flap, 1.0 - FLAP_Z, np.where(on_base, 1.0 - BASE_Z, 1.0))
    return rest, triangles, folded, depth, on_flap | on_base


def labelled_graphs(offsets=(0.02, 0.05, 0.08, 0.11), nodes: int = 60) -> list[tuple[VisibleGraph, np.ndarray]]:
    out = []
    for offset in offsets:
        rest, triangles, folded, depth, mask = folded_towel(offset)
        graph = visible_graph(visible_point_cloud(CAMERA, depth, mask), nodes=nodes)
        out.append((graph, edge_labels(graph, folded, rest, triangles)))
    return out


def pad(graph: VisibleGraph, slots: int, junk: float = 7.0) -> VisibleGraph:
    """The same graph with `slots` node slots: its nodes scattered among empty slots holding junk positions."""
    count = len(graph.valid)
    rng = np.random.default_rng(1)
    where = np.sort(rng.choice(slots, count, replace=False))
    positions = np.full((slots, 3), junk)
    positions[where] = graph.positions
    valid = np.zeros(slots, dtype=bool)
    valid[where] = graph.valid
    return VisibleGraph(positions, valid, where[graph.edges], graph.edge_features)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: with every core busy (a collection, the other tests), two threads spin and run
    a hundred times slower."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def graphs():
    return labelled_graphs()


def test_labels_of_a_flat_reset_observation_are_all_positive():
    import tasks

    env = tasks.load("corner", instance=0, split="seen", mode="picker")
    try:
        observation = env.reset().observation
        particles, rest, triangles = env.cloth_positions(), env.cloth.vertices, env.cloth.triangles
    finally:
        env.close()
    graph = visible_graph(visible_point_cloud(observation.camera, observation.depth, observation.mask), nodes=100)
    assert graph.node_count == 100 and len(graph.edges) > 300
    surface = edge_labels(graph, particles, rest, triangles, "surface")
    particle = edge_labels(graph, particles, rest, triangles, "particle")
    assert surface.all()                       # a flat cloth: every radius edge is an edge on the cloth
    assert 0.5 < particle.mean() < 0.98        # snapping to vertices mislabels some (training/edge_gnn.py)


def test_folded_layers_that_touch_are_negatives(graphs):
    for graph, labels in graphs:
        assert 0.05 < (~labels).mean() < 0.6
        nodes = graph.positions
        flap = nodes[:, 2] > (BASE_Z + FLAP_Z) / 2
        across = flap[graph.edges[:, 0]] != flap[graph.edges[:, 1]]
        assert (~labels[~across]).mean() < 0.08        # within one layer: near on the cloth
        assert (~labels[across]).mean() > 0.5          # between the layers: mostly far on the cloth


def test_shapes_and_empty_slots(graphs):
    model = small()
    batch = graph_batch([g for g, _ in graphs])
    features, logits = model.node_features(batch), model(batch)
    assert features.shape == (len(graphs), 60, 32)
    assert logits.shape == (sum(len(g.edges) for g, _ in graphs),)
    empty = VisibleGraph(np.zeros((60, 3)), np.zeros(60, dtype=bool), np.zeros((0, 2), np.int64), np.zeros((0, 4)))
    few = visible_graph(np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]]), nodes=60)
    batch = graph_batch([empty, few])
    features = model.node_features(batch)
    assert torch.isfinite(features).all() and (features[0] == 0).all() and (features[1, 2:] == 0).all()
    assert model(batch).shape == (2,)
    with pytest.raises(ValueError, match="same node count"):
        graph_batch([empty, visible_graph(np.zeros((1, 3)), nodes=10)])


def test_padding_and_batching_leave_a_graphs_outputs_unchanged(graphs):
    model = small()
    graph = graphs[0][0]
    alone_features, alone_logits = model.node_features(graph_batch([graph]))[0], model(graph_batch([graph]))
    padded = pad(graph, 90)
    # the padded graph in a batch after another one: its edges are offset and concatenated
    batch = graph_batch([pad(graphs[1][0], 90), padded])
    features, logits = model.node_features(batch)[1], model(batch)[len(graphs[1][0].edges):]
    where = np.flatnonzero(padded.valid)
    torch.testing.assert_close(features[where], alone_features[graph.valid], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(logits, alone_logits, atol=1e-5, rtol=1e-5)
    assert (features[~torch.as_tensor(padded.valid)] == 0).all()


def test_permuting_node_slots_permutes_the_outputs(graphs):
    model = small()
    graph = graphs[2][0]
    permutation = np.random.default_rng(0).permutation(60)        # new slot i holds old slot permutation[i]
    inverse = np.argsort(permutation)
    permuted = VisibleGraph(graph.positions[permutation], graph.valid[permutation], inverse[graph.edges],
                            graph.edge_features)
    features = model.node_features(graph_batch([graph]))[0]
    torch.testing.assert_close(model.node_features(graph_batch([permuted]))[0], features[permutation],
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model(graph_batch([permuted])), model(graph_batch([graph])), atol=1e-5, rtol=1e-5)


def test_save_load_round_trip_is_bit_identical(graphs, tmp_path):
    model = small(seed=3)
    batch = graph_batch([g for g, _ in graphs])
    path = model.save(tmp_path / "gnn.pt", metadata={"val_precision": 0.5, "dataset_hash": "abc"})
    loaded = load_edge_gnn(path)
    assert loaded.config == model.config and loaded.metadata == {"val_precision": 0.5, "dataset_hash": "abc"}
    with torch.inference_mode():
        assert torch.equal(loaded(batch), model(batch))
        assert torch.equal(loaded.node_features(batch), model.node_features(batch))


def test_bad_checkpoints_give_a_clear_error(tmp_path):
    path = small().save(tmp_path / "gnn.pt")
    with pytest.raises(EdgeGNNCheckpointError, match="nodes=60.*nodes=100"):
        load_edge_gnn(path, nodes=100)
    with pytest.raises(EdgeGNNCheckpointError, match="no such"):
        load_edge_gnn(tmp_path / "missing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    mismatched = tmp_path / "mismatched.pt"
    state = torch.load(path, weights_only=True)
    state["config"]["layers"] = 3
    torch.save(state, mismatched)
    for bad, reason in ((truncated, "corrupt"), (garbage, "corrupt"), (other, "format"), (mismatched, "do not fit")):
        with pytest.raises(EdgeGNNCheckpointError, match=reason) as error:
            load_edge_gnn(bad)
        assert isinstance(error.value, ValueError) and str(bad) in str(error.value)


def test_a_tiny_training_run_lowers_the_loss(graphs):
    model = small(seed=1).train()
    batch = graph_batch([g for g, _ in graphs])
    target = torch.as_tensor(np.concatenate([labels for _, labels in graphs]), dtype=torch.float32)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(model(batch), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]


def write_demonstrations(directory, instances=4) -> None:
    """Synthetic corner folds in the demonstration file format: observation 0 flat, 1 folded."""
    from training.demos import _open_for_collection, _write

    handle = _open_for_collection(directory / "corner.hdf5", "corner", "picker", 0)
    try:
        for instance in range(instances):
            rest, triangles, folded, depth, mask = folded_towel(0.03 + 0.025 * instance)
            rows, cols = np.mgrid[0:CAMERA.height_px, 0:CAMERA.width]
            table = CAMERA.pixel_to_world(np.stack([cols, rows], -1).astype(float), np.ones(rows.shape))
            flat = (np.abs(table[..., :2]) <= 0.15).all(-1)
            flat_depth = np.where(flat, 1.0 - BASE_Z, 1.0)
            nan2 = np.full((1, 2, 3), np.nan)
            _write(handle["data"].create_group(f"demo_{instance}"), {
                "instance": instance, "rotation_deg": 0.0, "shift_m": np.zeros(2), "keypoints": {"centre": 112},
                "camera": CAMERA, "rest_positions": rest.astype(np.float32), "triangles": triangles.astype(np.int32),
                "obs/depth_mm": np.rint(np.stack([flat_depth, depth]) * 1000).astype(np.uint16),
                "obs/mask": np.stack([flat, mask]),
                "obs/particles": np.stack([rest + [0, 0, BASE_Z], folded]).astype(np.float32),
                "instruction": ["fold the corner"], "subtask": ["corner"], "actor": ["policy"],
                "two_handed": np.zeros(1, bool), "pick": nan2, "place": nan2, "pick_px": np.full((1, 2, 2), np.nan),
                "place_px": np.full((1, 2, 2), np.nan), "grasped_vertex": np.full((1, 2), -1, np.int32),
                "done": np.ones(1, bool)})
    finally:
        handle.close()


def test_training_writes_metrics_resumes_and_evaluates(tmp_path):
    data, out = tmp_path / "demos", tmp_path / "ckpt" / "edge_gnn.pt"
    write_demonstrations(data)
    kwargs = dict(nodes=60, threads=1, quiet=True, layers=2, hidden=32, lr=1e-3)
    first = train_edge_gnn(data, out, epochs=1, **kwargs)
    assert first["epoch"] == 1 and first["train_graphs"] == 6 and first["val_graphs"] == 2
    second = train_edge_gnn(data, out, epochs=3, **kwargs)          # continues from epoch 1
    assert second["epoch"] == 3
    log = [json.loads(line) for line in (tmp_path / "ckpt" / "edge_gnn.log.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in log] == [1, 2, 3]
    assert "loss" in log[-1] and {"precision", "recall"} <= set(log[-1]["validation"])
    assert log[-1]["loss"] == second["train_loss"] and log[-1]["validation"]["precision"] == second["val_precision"]
    again = train_edge_gnn(data, out, epochs=3, **kwargs)            # nothing left to do
    assert again["epoch"] == 3 and again["val_precision"] == second["val_precision"]
    model = load_edge_gnn(out, nodes=60)
    assert model.metadata["dataset_hash"] == second["dataset_hash"] and model.metadata["epochs"] == 3
    assert model.metadata["val_precision"] == second["val_precision"]
    assert model.metadata["val_recall"] == second["val_recall"]
    evaluated = evaluate_edge_gnn(out, data)
    assert evaluated["graphs"] == 2 and evaluated["edges"] == second["val_edges"]
    assert evaluated["precision"] == pytest.approx(second["val_precision"])
    assert evaluated["recall"] == pytest.approx(second["val_recall"])
    with pytest.raises(ValueError, match="another training"):
        train_edge_gnn(data, out, epochs=3, **dict(kwargs, seed=5))


def test_ctrl_c_keeps_the_last_epoch_and_a_rerun_finishes_as_if_uninterrupted(tmp_path, monkeypatch):
    import training.edge_gnn as module
    from training.loop import TrainingInterrupted

    data = tmp_path / "demos"
    write_demonstrations(data)
    kwargs = dict(epochs=2, nodes=60, threads=1, quiet=True, layers=2, hidden=32, lr=1e-3, batch_size=2)
    straight = train_edge_gnn(data, tmp_path / "a" / "gnn.pt", **kwargs)
    real_batches, calls = module._batches, []

    def interrupting(graphs, indices):
        calls.append(len(indices))
        if len(calls) == 5:    # epoch 2's first batch (3 training batches and 1 validation batch an epoch)
            raise KeyboardInterrupt
        return real_batches(graphs, indices)

    monkeypatch.setattr(module, "_batches", interrupting)
    with pytest.raises(TrainingInterrupted, match="1 of 2 epochs are saved"):
        train_edge_gnn(data, tmp_path / "b" / "gnn.pt", **kwargs)
    assert torch.load(tmp_path / "b" / "gnn.state.pt", weights_only=False)["epoch"] == 1
    assert not (tmp_path / "b" / "gnn.pt").exists()
    monkeypatch.setattr(module, "_batches", real_batches)
    resumed = train_edge_gnn(data, tmp_path / "b" / "gnn.pt", **kwargs)
    assert resumed["epoch"] == 2 and resumed["train_loss"] == straight["train_loss"]
    a, b = load_edge_gnn(tmp_path / "a" / "gnn.pt"), load_edge_gnn(tmp_path / "b" / "gnn.pt")
    assert a.metadata == b.metadata
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
