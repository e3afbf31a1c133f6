"""The policy contract (policies/base.py) over every registered policy, the configuration hash that covers
only the evaluated policy's code, and the shared pieces of learned policies (policies/shared/)."""
from __future__ import annotations

import numpy as np
import pytest

from benchmark.run.provenance import policy_code
from policies.base import Policy, PolicyInfo, PolicyLoadError, module_files
from policies.registry import available, load_policy, packaged_checkpoint, resolve
from policies.shared.graph import visible_graph, voxel_centres
from policies.shared.observation import CLOTH_SURFACE_ABOVE_VERTEX_M, image_input, lift_pixel


@pytest.mark.parametrize("name", available())
def test_every_registered_policy_keeps_the_contract(name: str) -> None:
    cls = resolve(name)
    assert isinstance(cls, type) and issubclass(cls, Policy)
    assert isinstance(cls.name, str) and cls.name and isinstance(cls.privileged, bool)
    assert isinstance(cls.needs_checkpoint, bool)
    for module in cls.source_modules():
        assert module_files(module), f"{name}: source module {module} has no files"
    if cls.needs_checkpoint:
        if packaged_checkpoint(name) is None:
            with pytest.raises(PolicyLoadError, match="needs --checkpoint"):
                load_policy(name)
            return
        policy = load_policy(name)          # the checkpoint it ships with
        assert policy.info().demos and policy.info().text_encoder
        assert hasattr(policy.torch_module(), "parameters")
        return
    policy = load_policy(name)
    assert isinstance(policy.info(), PolicyInfo)
    assert policy.torch_module() is None or hasattr(policy.torch_module(), "parameters")
    with pytest.raises(PolicyLoadError, match="takes no checkpoint"):
        cls.from_checkpoint("model.pt")


def test_the_configuration_covers_only_the_policy_s_own_code() -> None:
    oracle, noisy = policy_code(resolve("oracle")), policy_code(resolve("noisy-oracle"))
    assert set(oracle) == {"policies.oracle", "policies.base"}
    assert set(noisy) == {"policies.probes", "policies.base"}
    assert oracle["policies.base"] == noisy["policies.base"]


def test_a_learned_package_is_hashed_as_a_whole() -> None:
    class Learned(Policy):
        needs_checkpoint = True
        shared_modules = ("policies.shared.graph",)
    Learned.__module__ = "policies.learned.ours.configuration"
    assert Learned.source_modules() == ("policies.learned.ours", "policies.base", "policies.shared.graph")


@pytest.fixture(scope="module")
def observation():
    from tasks import suite
    from tasks.scene import SceneConfig

    env = suite.load("corner/seen", mode="picker", scene_config=SceneConfig(image_size=64))
    try:
        yield env.reset().observation
    finally:
        env.close()


def test_image_input_is_the_height_above_the_table(observation) -> None:
    full = image_input(observation)
    assert full.heights.shape == (64, 64) and full.heights.dtype == np.float32
    assert np.all(full.heights[~observation.mask] == 0.0)
    # A flat towel lies a few millimetres above the table.
    assert 0.0 < np.median(full.heights[observation.mask]) < 0.01
    half = image_input(observation, 32)
    assert half.heights.shape == half.mask.shape == (32, 32)
    assert half.mask.sum() >= full.mask.sum() / 4


def test_a_cloth_pixel_lifts_to_the_seen_surface_or_to_the_vertices_and_a_table_pixel_to_the_table() -> None:
    from tasks import suite

    env = suite.load("corner/seen", mode="picker")
    try:
        observation = env.reset().observation
        centre = env.keypoint_positions()["centre"]
    finally:
        env.close()
    camera, depth, mask = observation.camera, observation.depth, observation.mask
    uv = camera.world_to_pixel(centre[None])[0]
    surface = lift_pixel(uv, depth, mask, camera)
    vertex = lift_pixel(uv, depth, mask, camera, below_surface_m=CLOTH_SURFACE_ABOVE_VERTEX_M)
    # The camera sees the flat towel one collision radius above its vertices; lowered, the point is theirs.
    assert abs(surface[2] - centre[2] - CLOTH_SURFACE_ABOVE_VERTEX_M) < 1e-3
    assert abs(vertex[2] - centre[2]) < 1e-3 and np.allclose(vertex[:2], surface[:2])
    corner = np.array([1.0, 1.0])
    table = lift_pixel(corner, depth, mask, camera, below_surface_m=CLOTH_SURFACE_ABOVE_VERTEX_M)
    assert not mask[:4, :4].any() and abs(table[2]) < 1e-3
    assert np.array_equal(table, lift_pixel(corner, depth, mask, camera))


def test_visible_graph_of_a_real_point_cloud(observation) -> None:
    graph = visible_graph(observation.points, nodes=100)
    assert graph.positions.shape == (100, 3) and graph.node_count == 100
    assert len(graph.edges) and np.all(graph.edge_features[:, 3] < 0.045)
    senders, receivers = graph.edges.T
    assert np.allclose(graph.edge_features[:, :3], graph.positions[receivers] - graph.positions[senders])
    # Both directions of every edge, no self-loops.
    pairs = {tuple(e) for e in graph.edges.tolist()}
    assert all((r, s) in pairs for s, r in pairs) and not any(s == r for s, r in pairs)


def test_fewer_voxels_than_nodes_leaves_slots_empty_instead_of_duplicating() -> None:
    points = np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0], [0.05, 0.0, 0.0], [0.02, 0.0, 0.0]])
    assert len(voxel_centres(points)) == 3
    graph = visible_graph(points, nodes=8)
    assert graph.node_count == 3 and not graph.valid[3:].any()
    assert len(np.unique(graph.positions[graph.valid], axis=0)) == 3
