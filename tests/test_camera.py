"""Pixel <-> world conversion, the cloth mask and the visible point cloud agree with the true cloth."""
from __future__ import annotations

import numpy as np
import pytest

import tasks  # noqa: F401  (headless GL backend before mujoco loads)
from tasks.camera import CameraInfo
from tasks.env import FoldingEnv, TaskSpec


def test_pixel_world_round_trip():
    camera = CameraInfo(224, 224, 48.0, (0.0, 0.0, 0.8))
    uv = np.array([[0.0, 0.0], [111.5, 111.5], [223.0, 17.0]])
    world = camera.pixel_to_world(uv, np.array([0.8, 0.75, 0.79]))
    np.testing.assert_allclose(camera.world_to_pixel(world), uv, atol=1e-9)
    # The optical centre looks straight down at the world origin; image up is world +y.
    np.testing.assert_allclose(world[1], [0.0, 0.0, 0.05], atol=1e-12)
    assert world[0, 1] > 0 and world[0, 0] < 0


@pytest.fixture(scope="module")
def observation_and_cloth():
    env = FoldingEnv(TaskSpec("tshirt", 0, "seen", "picker"))
    timestep = env.reset()
    yield timestep.observation, env.cloth_positions()
    env.close()


def test_depth_sees_the_cloth_where_it_is(observation_and_cloth):
    observation, vertices = observation_and_cloth
    camera = observation.camera
    pixels = np.rint(camera.world_to_pixel(vertices)).astype(int)
    inside = (pixels >= 0).all(axis=1) & (pixels < camera.width).all(axis=1)
    assert inside.all(), "the whole cloth is in view"
    # Vertices on the outline round to a pixel just outside the silhouette about half of the time.
    assert observation.mask[pixels[:, 1], pixels[:, 0]].mean() > 0.85
    seen = camera.pixel_on_table(pixels, observation.depth)
    # Back-projected depth lands within a pixel (about 3 mm) plus the cloth's thickness of the vertex.
    assert np.median(np.linalg.norm(seen - vertices, axis=1)) < 0.006


def test_visible_point_cloud_is_the_cloth_surface(observation_and_cloth):
    observation, vertices = observation_and_cloth
    points = observation.points
    assert len(points) == observation.mask.sum() > 1000
    assert np.all(np.abs(points[:, 2]) < 0.02)
    lo, hi = vertices[:, :2].min(axis=0) - 0.01, vertices[:, :2].max(axis=0) + 0.01
    assert np.all((points[:, :2] >= lo) & (points[:, :2] <= hi))
    assert observation.depth.dtype == np.float32 and observation.depth.shape == (224, 224)


@pytest.mark.parametrize("mode", ["arm", "picker"])
def test_images_are_mujoco_renderer_s_bit_for_bit(mode):
    # tasks.render shares one GL context per process; what it draws must not change because of that.
    import mujoco

    from tasks.scene import ROBOT_GEOM_GROUP

    env = FoldingEnv(TaskSpec("corner", 0, "seen", mode))
    env.reset()
    env.step(env.oracle_action())
    scene = env.scene
    try:
        for camera, size, depth, robot in (("top", 224, True, 0), ("side", 320, False, 1)):
            option = mujoco.MjvOption()
            option.geomgroup[ROBOT_GEOM_GROUP] = robot
            with mujoco.Renderer(scene.model, size, size) as reference:
                if depth:
                    reference.enable_depth_rendering()
                reference.update_scene(scene.data, camera=camera, scene_option=option)
                expected = reference.render()
            ours = scene.render_depth() if depth else scene.render_rgb(camera, size)
            assert ours.dtype == expected.dtype and np.array_equal(ours, expected), camera
    finally:
        env.close()
