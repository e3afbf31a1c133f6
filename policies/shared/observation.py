"""An observation (tasks.env.Observation) as the arrays a network takes.

The depth image becomes a height map above the table (metres; 0 on the bare table), so that the input
does not depend on the camera height, resized to the network's image size by averaging blocks of pixels
(or by picking the nearest pixel when the sizes do not divide).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks.scene import ClothMaterial


@dataclass(frozen=True)
class ImageInput:
    heights: np.ndarray    # (S, S) float32, metres above the table
    mask: np.ndarray       # (S, S) float32, 1 on cloth pixels


def _resize(image: np.ndarray, size: int, reduce: str) -> np.ndarray:
    height, width = image.shape
    if height == width == size:
        return image
    if height % size == 0 and width % size == 0:
        blocks = image.reshape(size, height // size, size, width // size)
        return blocks.max(axis=(1, 3)) if reduce == "max" else blocks.mean(axis=(1, 3))
    rows = np.minimum(((np.arange(size) + 0.5) * height / size).astype(int), height - 1)
    cols = np.minimum(((np.arange(size) + 0.5) * width / size).astype(int), width - 1)
    return image[np.ix_(rows, cols)]


def image_input(observation: Any, size: int | None = None) -> ImageInput:
    """The observation's height map and cloth mask at `size` x `size` pixels (None: as observed)."""
    depth = np.asarray(observation.depth, dtype=np.float64)
    camera_z = float(observation.camera.position[2])
    mask = np.asarray(observation.mask, dtype=bool)
    # A top-down camera sees the point at depth d at height camera_z - d above the table plane z = 0.
    heights = np.where(mask, np.clip(camera_z - depth, 0.0, None), 0.0)
    size = size or depth.shape[0]
    return ImageInput(_resize(heights, size, "mean").astype(np.float32),
                      _resize(mask.astype(np.float64), size, "max").astype(np.float32))


# The camera sees the cloth's collision surface, one collision radius above the vertices (the simulated
# cloth is a sheet of vertices with that radius); the oracle grasps and puts down at the vertices.
CLOTH_SURFACE_ABOVE_VERTEX_M = ClothMaterial().radius_m


def lift_pixel(uv: np.ndarray, depth: np.ndarray, mask: np.ndarray, camera: Any,
               window_px: int = 2, below_surface_m: float = 0.0) -> np.ndarray:
    """The world point seen at a (continuous) pixel of the camera image: on the highest cloth within
    `window_px` of it (a gripper coming down meets the top layer), or on the table when there is none.
    On cloth, `below_surface_m` lowers the point under the seen surface (never below the table): a
    learned policy with `vertex_height` acts CLOTH_SURFACE_ABOVE_VERTEX_M below it, at the height of the
    vertices, as the oracle does (docs/learned_policies.md, "At the vertices' height")."""
    col, row = int(np.clip(np.rint(uv[0]), 0, camera.width - 1)), int(np.clip(np.rint(uv[1]), 0, camera.height_px - 1))
    rows = slice(max(row - window_px, 0), row + window_px + 1)
    cols = slice(max(col - window_px, 0), col + window_px + 1)
    near = np.where(mask[rows, cols], depth[rows, cols], np.inf)
    on_cloth = bool(np.isfinite(near).any())
    distance = float(near.min()) if on_cloth else float(depth[row, col])
    point = camera.pixel_to_world(np.asarray(uv, dtype=np.float64), distance)
    if on_cloth and below_surface_m:
        point[2] = max(point[2] - below_surface_m, 0.0)
    return point


def as_tensor(array: np.ndarray, device: str = "cpu"):
    """A float32 torch tensor of `array` (torch is imported here, not by the module)."""
    import torch

    return torch.as_tensor(np.ascontiguousarray(array), dtype=torch.float32, device=device)
