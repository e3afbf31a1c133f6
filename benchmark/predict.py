"""`bench predict`: one action of a policy for a depth image from a real (or any) top-down camera.

The image is reprojected into the benchmark's own camera (224 px, 48 degrees, looking straight down from
the same height), so that a policy sees what it was trained on: each pixel of the virtual camera takes
the depth of the real pixel on the same ray (pinhole intrinsics fx, fy, cx, cy; nearest pixel). The
table is the plane at the camera's height below it (`table_depth_m`, by default the depth most of the
image shows). The action comes back as world points (metres, in the table frame under the camera: x to
the image's right, y to its top, z up from the table) and as pixels of the given image, and is drawn.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks.camera import CameraInfo, cloth_mask, visible_point_cloud
from tasks.primitive import TwoHanded
from tasks.scene import SceneConfig
from tasks.specs import Observation


class PredictError(ValueError):
    """An unusable depth file or camera description."""


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def parse(cls, text: str) -> "Intrinsics":
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) != 4 or min(values[:2]) <= 0:
            raise PredictError(f"--intrinsics takes fx,fy,cx,cy in pixels (fx, fy > 0), got {text!r}")
        return cls(*values)

    @classmethod
    def of(cls, camera: CameraInfo) -> "Intrinsics":
        k = camera.intrinsics
        return cls(k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def read_depth(path: str | Path) -> np.ndarray:
    """Depth in metres from a .npy array (metres, float) or a 16-bit PNG (millimetres)."""
    path = Path(path)
    if not path.is_file():
        raise PredictError(f"depth file {path} not found")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False).astype(np.float64)
        except (ValueError, OSError) as error:
            raise PredictError(f"{path}: not a NumPy array file ({error})") from None
    elif path.suffix.lower() == ".png":
        from PIL import Image

        try:
            image = np.asarray(Image.open(path))
        except OSError as error:
            raise PredictError(f"{path}: not a readable PNG ({error})") from None
        if image.dtype != np.uint16:
            raise PredictError(f"{path}: a depth PNG must be 16-bit millimetres, this one is {image.dtype}")
        depth = image.astype(np.float64) / 1000.0
    else:
        raise PredictError(f"{path}: accepted depth files are .npy (metres) and 16-bit .png (millimetres)")
    if depth.ndim != 2 or min(depth.shape) < 8:
        raise PredictError(f"{path}: a depth image must be a 2-D array of at least 8 x 8 pixels, got {depth.shape}")
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if not len(valid):
        raise PredictError(f"{path}: no valid depth (every pixel is zero, negative or not a number)")
    return np.where(np.isfinite(depth) & (depth > 0), depth, valid.max())


def save_depth_png(path: str | Path, depth_m: np.ndarray) -> None:
    """A depth image as a 16-bit PNG in millimetres (what `read_depth` reads back)."""
    from PIL import Image

    Image.fromarray(np.clip(np.rint(np.asarray(depth_m) * 1000.0), 0, 65535).astype(np.uint16)).save(path)


def observation_from_depth(depth: np.ndarray, instruction: str, intrinsics: Intrinsics | None = None,
                           table_depth_m: float | None = None) -> tuple[Observation, Intrinsics]:
    """The benchmark camera's observation of the scene in `depth` (and the intrinsics it was read with)."""
    config = SceneConfig()
    if table_depth_m is None:
        # The table fills most of a folding scene's view: its depth is the most common one.
        table_depth_m = float(np.median(depth[depth >= np.percentile(depth, 50)]))
    if not 0.05 < table_depth_m < 10.0:
        raise PredictError(f"the table's depth must be between 0.05 and 10 m, got {table_depth_m:.3f} m")
    camera = CameraInfo(config.image_size, config.image_size, config.camera_fovy_deg, (0.0, 0.0, table_depth_m))
    real = intrinsics or Intrinsics.of(CameraInfo(depth.shape[1], depth.shape[0], config.camera_fovy_deg,
                                                  camera.position))
    virtual = Intrinsics.of(camera)
    grid = np.arange(config.image_size, dtype=np.float64)
    cols = np.rint(real.fx / virtual.fx * (grid - virtual.cx) + real.cx).astype(int)
    rows = np.rint(real.fy / virtual.fy * (grid - virtual.cy) + real.cy).astype(int)
    inside = (rows[:, None] >= 0) & (rows[:, None] < depth.shape[0]) & (cols[None] >= 0) & (cols[None] < depth.shape[1])
    seen = np.full((config.image_size, config.image_size), table_depth_m)
    seen[inside] = depth[np.clip(rows, 0, depth.shape[0] - 1)[:, None], np.clip(cols, 0, depth.shape[1] - 1)[None]][inside]
    seen = seen.astype(np.float32)
    mask = cloth_mask(seen, table_depth_m)
    return Observation(seen, mask, visible_point_cloud(camera, seen, mask), camera, instruction), real


def to_real_pixels(points: np.ndarray, camera: CameraInfo, real: Intrinsics) -> np.ndarray:
    virtual = Intrinsics.of(camera)
    uv = camera.world_to_pixel(points)
    return np.stack([real.fx / virtual.fx * (uv[..., 0] - virtual.cx) + real.cx,
                     real.fy / virtual.fy * (uv[..., 1] - virtual.cy) + real.cy], axis=-1)


def predict(policy, depth: np.ndarray, instruction: str, intrinsics: Intrinsics | None = None,
            table_depth_m: float | None = None) -> dict:
    """The policy's action for one depth image, as world points and as pixels of that image."""
    if policy.privileged:
        raise PredictError(f"policy {policy.name!r} reads the simulator's true cloth state: it cannot act on a "
                           "depth image alone")
    observation, real = observation_from_depth(depth, instruction, intrinsics, table_depth_m)
    policy.reset(0)
    output = policy.act(observation)
    hands = output.action.hands if isinstance(output.action, TwoHanded) else (output.action,)
    rows = []
    for hand in hands:
        pick, place = np.asarray(hand.pick, dtype=np.float64), np.asarray(hand.place, dtype=np.float64)
        rows.append({"pick_m": pick.round(4).tolist(), "place_m": place.round(4).tolist(),
                     "pick_px": to_real_pixels(pick, observation.camera, real).round(1).tolist(),
                     "place_px": to_real_pixels(place, observation.camera, real).round(1).tolist()})
    return {"instruction": instruction, "two_handed": len(hands) == 2, "done": output.done, "hands": rows,
            "table_depth_m": round(float(observation.camera.position[2]), 4), "cloth_pixels": int(observation.mask.sum())}


def draw(depth: np.ndarray, result: dict, path: str | Path) -> None:
    """The depth image in grey (near is light) with each hand's pick (circle) and place (arrow head)."""
    from PIL import Image, ImageDraw

    near, far = np.percentile(depth, 1), np.percentile(depth, 99)
    grey = np.clip((far - depth) / max(far - near, 1e-6), 0.0, 1.0)
    image = Image.fromarray((grey * 200 + 30).astype(np.uint8)).convert("RGB")
    scale = max(1, 512 // max(depth.shape))
    image = image.resize((depth.shape[1] * scale, depth.shape[0] * scale), Image.NEAREST)
    pen = ImageDraw.Draw(image)
    for colour, hand in zip(((230, 60, 40), (40, 120, 230)), result["hands"]):
        (pu, pv), (qu, qv) = (np.asarray(hand["pick_px"]) + 0.5) * scale, (np.asarray(hand["place_px"]) + 0.5) * scale
        pen.line([(pu, pv), (qu, qv)], fill=colour, width=2)
        pen.ellipse([pu - 6, pv - 6, pu + 6, pv + 6], outline=colour, width=3)
        pen.rectangle([qu - 4, qv - 4, qu + 4, qv + 4], fill=colour)
    pen.text((6, 6), result["instruction"][:70], fill=(255, 255, 0))
    image.save(path)

