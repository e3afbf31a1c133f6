"""The top-down depth camera: intrinsics, pose, pixel <-> world conversion, visible point clouds.

Pixel convention: ``(u, v)`` with u the column (rightwards) and v the row (downwards) of the image,
pixel centres at integer coordinates. The camera looks straight down from `height` above the table,
image up = world +y, image right = world +x.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class CameraInfo(NamedTuple):
    """Intrinsics and pose of the top-down camera. A named tuple, so that an observation holding it is a
    nested structure of arrays and numbers that dm_env specs describe (tasks.specs)."""
    width: int
    height_px: int
    fovy_deg: float
    position: tuple[float, float, float]   # world position of the optical centre, metres

    @property
    def focal_px(self) -> float:
        return 0.5 * self.height_px / np.tan(np.radians(self.fovy_deg) / 2)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K (pixels)."""
        f = self.focal_px
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height_px - 1) / 2], [0.0, 0.0, 1.0]])

    @property
    def world_from_camera(self) -> np.ndarray:
        """4x4 pose of the camera in the world, OpenCV axes (x right, y down, z forward = world -z)."""
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
        pose[:3, 3] = self.position
        return pose

    def pixel_to_world(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Back-projects pixels (..., 2) with depths (...) along the optical axis to world points (..., 3)."""
        uv = np.asarray(uv, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        k = self.intrinsics
        x_cam = (uv[..., 0] - k[0, 2]) / k[0, 0] * depth
        y_cam = (uv[..., 1] - k[1, 2]) / k[1, 1] * depth
        cx, cy, cz = self.position
        return np.stack([cx + x_cam, cy - y_cam, cz - depth], axis=-1)

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Projects world points (..., 3) to continuous pixel coordinates (..., 2)."""
        points = np.asarray(points, dtype=np.float64)
        k = self.intrinsics
        cx, cy, cz = self.position
        depth = cz - points[..., 2]
        u = (points[..., 0] - cx) / depth * k[0, 0] + k[0, 2]
        v = -(points[..., 1] - cy) / depth * k[1, 1] + k[1, 2]
        return np.stack([u, v], axis=-1)

    def pixel_on_table(self, uv: np.ndarray, depth_image: np.ndarray) -> np.ndarray:
        """World point seen at pixel(s) uv (rounded to the nearest pixel) of a depth image."""
        uv = np.asarray(uv, dtype=np.float64)
        cols = np.clip(np.rint(uv[..., 0]).astype(int), 0, self.width - 1)
        rows = np.clip(np.rint(uv[..., 1]).astype(int), 0, self.height_px - 1)
        return self.pixel_to_world(uv, depth_image[rows, cols])


def cloth_mask(depth: np.ndarray, table_depth: float, min_height_m: float = 1e-3) -> np.ndarray:
    """Pixels where something stands more than `min_height_m` above the table (the robot is not rendered)."""
    return depth < table_depth - min_height_m


def visible_point_cloud(camera: CameraInfo, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """World points (M, 3) of the masked pixels, in row-major pixel order."""
    rows, cols = np.nonzero(mask)
    uv = np.stack([cols, rows], axis=-1).astype(np.float64)
    return camera.pixel_to_world(uv, depth[rows, cols])
