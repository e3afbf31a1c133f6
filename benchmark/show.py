"""`bench show`: the oracle episode of one instance as an animated picture, plus its depth frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np

FRAME_EVERY_STEPS = 8


def depth_to_image(depth: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Depth (m) as an 8-bit picture: near is bright, the table dark."""
    scaled = np.clip((far_m - depth) / max(far_m - near_m, 1e-6), 0.0, 1.0)
    return (255 * scaled).astype(np.uint8)


def show(family: str, instance: int, split: str = "seen", mode: str = "arm", out: str | Path = "fold.gif") -> list[Path]:
    """Runs the oracle on one instance and writes `out` (GIF) and `<out stem>_depth_<k>.png` per move."""
    from PIL import Image

    from tasks.env import FoldingEnv, TaskSpec

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    env = FoldingEnv(TaskSpec(family, instance, split, mode))
    frames: list[np.ndarray] = []
    depths: list[np.ndarray] = []

    def grab(step: int) -> None:
        if step % FRAME_EVERY_STEPS == 0:
            frames.append(env.scene.render_rgb())

    try:
        timestep = env.reset()
        env.on_sim_step = grab
        depths.append(timestep.observation.depth)
        frames.append(env.scene.render_rgb())
        while not timestep.last():
            timestep = env.step(env.oracle_action())
            depths.append(timestep.observation.depth)
        frames.extend([env.scene.render_rgb()] * 10)   # linger on the result
    finally:
        env.close()
    pictures = [Image.fromarray(frame) for frame in frames]
    pictures[0].save(out, save_all=True, append_images=pictures[1:], duration=60, loop=0)
    written = [out]
    table = env.scene_config.camera_height_m
    for k, depth in enumerate(depths):
        path = out.with_name(f"{out.stem}_depth_{k}.png")
        Image.fromarray(depth_to_image(depth, table - 0.05, table)).save(path)
        written.append(path)
    if env.failure:
        raise RuntimeError(f"the oracle episode failed: {env.failure} (pictures written up to that point)")
    return written


def final_folds(out: str | Path, instance: int = 0, mode: str = "arm", families: tuple[str, ...] | None = None) -> Path:
    """One picture for people: every family's flat cloth and the oracle's final fold (side camera, robot
    drawn), and the top-down depth of the final fold as a policy sees it, a column per family."""
    from PIL import Image

    from tasks.env import FoldingEnv, TaskSpec
    from tasks.names import FAMILY_IDS

    columns = []
    for family in families or FAMILY_IDS:
        env = FoldingEnv(TaskSpec(family, instance, "seen", mode))
        try:
            timestep = env.reset()
            flat = env.scene.render_rgb(size=240)
            while not timestep.last():
                timestep = env.step(env.oracle_action())
            if env.failure:
                raise RuntimeError(f"the oracle episode of {family} failed: {env.failure}")
            folded = env.scene.render_rgb(size=240)
            table = env.scene_config.camera_height_m
            depth = depth_to_image(timestep.observation.depth, table - 0.05, table)
            depth = np.asarray(Image.fromarray(depth).resize((240, 240))).astype(np.uint8)
        finally:
            env.close()
        columns.append(np.concatenate([flat, folded, np.repeat(depth[:, :, None], 3, axis=2)], axis=0))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(columns, axis=1)).save(out)
    return out
