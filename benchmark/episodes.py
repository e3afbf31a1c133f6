"""The episodes of a run as the HTML report's browser shows them, and their pictures.

A run's store keeps every episode's record (instructions, actions, move scores, failure) and its final
cloth, not images. The pictures are made here by replaying the recorded actions in the simulator, which
repeats bit for bit on one kind of CPU: before and after each move, and for each policy move the
oracle's own move from the same state (what the move rule compares with). The replay's final cloth is
checked against the stored one, and an episode whose replay differs (another CPU) says so.

Pictures are PNG files named by the hash of their bytes, so a picture two episodes share (every
policy's first observation of the same instance, the oracle's moves) is written once; `index.json`
beside them remembers which episode has which pictures, so a second report replays nothing.
"""
from __future__ import annotations

import hashlib
import io
import json
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.run.store import read_finished, read_run_config

IMAGES = "episodes"              # the folder beside index.html
DEPTH_RANGE_M = 0.05             # the depth pictures span the table and the 5 cm above it


def episode_entry(run_id: str, label: str, record: dict) -> dict[str, Any]:
    """What the browser lists and filters on for one episode (no pictures yet)."""
    def mm(value: float | None) -> float | None:
        return None if value is None else round(1000.0 * value, 2)

    moves = [{"step": m["step"], "subtask": m["subtask"], "error_mm": mm(m.get("moved_error_m")),
              "keypoint_error_mm": mm(m.get("keypoint_error_m")), "success": bool(m["success"]),
              "counterfactual": m.get("counterfactual")} for m in record["move_scores"]]
    return {"id": f"{run_id}/{record['family']}/{record['split']}/{record['instance']}/{record['seed']}",
            "run": run_id, "policy": label, "family": record["family"], "split": record["split"],
            "instance": record["instance"], "mode": record["mode"], "success": bool(record["success"]),
            "paper_success": bool(record["paper_success"]), "failure": record["failure_category"] or "",
            "failure_reason": record["failure_reason"] or "", "final_error_mm": mm(record["final_error_m"]),
            "instructions": list(dict.fromkeys(record["instructions"])), "moves": moves,
            "steps": [{"step": a["step"], "actor": a["actor"], "instruction": a["instruction"], "grasped": grasped}
                      for a, grasped in zip(record["actions"], grasped_keypoints(record))],
            "scored": record["policy_moves_planned"] > 0}


def grasped_keypoints(record: dict) -> list[list[dict[str, Any]]]:
    """Per recorded step, each grasped vertex's nearest named keypoint on the flat cloth and how far it is
    (mm): the words for what a hand took ("right_sleeve_tip, 4 mm"), so a fold of the wrong part reads as
    such without a picture. Needs no simulation: the instance's mesh is drawn from its seed."""
    from tasks.env import TaskSpec, draw_cloth

    spec = TaskSpec(record["family"], record["instance"], record["split"], record["mode"], record["seed"],
                    stream=record["stream"])
    cloth, _, _ = draw_cloth(spec)
    names = list(cloth.keypoints)
    keypoints = cloth.vertices[[cloth.keypoints[name] for name in names]]
    steps = []
    for action in record["actions"]:
        grasped = []
        for vertex in action["grasped_vertices"]:
            distances = np.linalg.norm(keypoints - cloth.vertices[int(vertex)], axis=1)
            nearest = int(np.argmin(distances))
            grasped.append({"vertex": int(vertex), "keypoint": names[nearest],
                            "distance_mm": round(1000.0 * float(distances[nearest]), 1)})
        steps.append(grasped)
    return steps


def _depth_png(depth: np.ndarray, table_m: float) -> bytes:
    from PIL import Image

    from benchmark.show import depth_to_image

    buffer = io.BytesIO()
    Image.fromarray(depth_to_image(depth, table_m - DEPTH_RANGE_M, table_m)).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def _action_of(step: dict):
    from tasks.primitive import PickPlace, TwoHanded

    hands = [PickPlace(np.asarray(h["pick"]), np.asarray(h["place"]), h["lift_m"]) for h in step["hands"]]
    return hands[0] if len(hands) == 1 else TwoHanded(*hands)


def replay_depths(record: dict, custom_instructions=None) -> tuple[list[dict[str, np.ndarray | None]], np.ndarray]:
    """Replays an episode's recorded actions: per executed step the depth before, after and (policy steps)
    after the oracle's move from the same state; and the final cloth."""
    from tasks.env import FoldingEnv, TaskSpec
    from tasks.primitive import InvalidActionError, UnstableSimulationError, execute

    spec = TaskSpec(record["family"], record["instance"], record["split"], record["mode"], record["seed"],
                    stream=record["stream"])
    env = FoldingEnv(spec, custom_instructions=custom_instructions)
    steps = []
    try:
        timestep = env.reset()
        for step in record["actions"]:
            before, oracle = timestep.observation.depth, None
            if step["actor"] == "policy":
                state = env.save_state()
                try:
                    execute(env.scene, env.oracle_action(), env.primitive_for(env.current().subtask))
                    oracle = env.scene.render_depth()
                except (UnstableSimulationError, InvalidActionError):
                    oracle = None
                finally:
                    env.restore_state(state)
            action = env.oracle_action() if step["actor"] == "oracle" else _action_of(step)
            timestep = env.step(action)
            if timestep.observation is None:   # the simulation failed: the record ends here too
                break
            steps.append({"before": before, "after": timestep.observation.depth, "oracle": oracle})
        return steps, env.cloth_positions()
    finally:
        env.close()


class PictureStore:
    """PNG files under `out/episodes/` named by content, and the index of which episode has which."""

    def __init__(self, out_dir: Path):
        self.root = Path(out_dir) / IMAGES
        self.root.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / "index.json"
        self.index: dict[str, Any] = json.loads(self.index_path.read_text()) if self.index_path.exists() else {}

    def put(self, png: bytes) -> str:
        name = f"{hashlib.sha256(png).hexdigest()[:16]}.png"
        path = self.root / name
        if not path.exists():
            path.write_bytes(png)
        return f"{IMAGES}/{name}"

    def copy(self, source: Path) -> str:
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:16]
        target = self.root / f"{digest}{source.suffix}"
        if not target.exists():
            shutil.copyfile(source, target)
        return f"{IMAGES}/{target.name}"

    def save(self) -> None:
        self.index_path.write_text(json.dumps(self.index, sort_keys=True) + "\n")

    def weight_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.iterdir() if p.is_file())


def add_pictures(entry: dict, record: dict, final: np.ndarray, run_key: str, run_dir: Path, store: PictureStore,
                 table_m: float, custom_instructions=None) -> None:
    """Puts the episode's pictures (replayed once, then from the index) and its GIF into `entry`."""
    key = f"{run_key}/{entry['id'].split('/', 1)[1]}"
    if key not in store.index:
        depths, replayed = replay_depths(record, custom_instructions)
        pictures = [{k: None if d is None else store.put(_depth_png(d, table_m)) for k, d in step.items()}
                    for step in depths]
        exact = final.size == replayed.size and np.array_equal(final, replayed.reshape(final.shape))
        store.index[key] = {"pictures": pictures, "replay_exact": bool(exact),
                            "replay_max_mm": None if final.size != replayed.size else
                            round(float(np.abs(final - replayed.reshape(final.shape)).max()) * 1000.0, 3)}
    entry.update(store.index[key])
    if record["failure_kind"] == "simulation":
        # The move whose simulation failed has no stored action, so the replay stops before it and its end
        # cannot be compared with the run's final cloth (taken after the failure).
        entry.update(replay_exact=None, replay_max_mm=None)
    gif = run_dir / "videos" / f"{record['family']}-{record['split']}-{record['instance']:03d}-seed{record['seed']}.gif"
    entry["gif"] = store.copy(gif) if gif.is_file() else None


def browser_episodes(runs: Iterable[Any], out_dir: Path, images: str = "all",
                     progress: Callable[[int, int], None] | None = None,
                     per_cell: int | None = None) -> tuple[list[dict], int]:
    """Every episode of every run for the browser, with pictures for all, the failed ones, or none, and at
    most `per_cell` pictured episodes per run, family and split (the first in run order), so that a
    report over probes built to fail stays small; returns the entries and what the pictures weigh (bytes)."""
    if per_cell is not None and per_cell < 1:
        raise ValueError(f"per_cell must be at least 1 (or None for no limit), got {per_cell}")
    from tasks.instructions import load_instruction_file
    from tasks.scene import SceneConfig

    table_m = SceneConfig().camera_height_m
    store = PictureStore(out_dir) if images != "none" else None
    work = []
    for run in runs:
        config = read_run_config(run.path)
        instructions = (config.get("instructions") or {}).get("path")
        custom = load_instruction_file(instructions) if instructions and Path(instructions).is_file() else None
        for record, final in read_finished(run.path, particles=True):
            work.append((run, config.get("_hash", run.path.name), record, final, custom))
    entries, pictured = [], {}
    for done, (run, run_key, record, final, custom) in enumerate(work, start=1):
        entry = episode_entry(run.run_id, run.label or run.policy, record)
        cell = (run.run_id, record["family"], record["split"])
        wanted = images == "all" or (images == "failed" and not entry["success"] and entry["scored"])
        if wanted and (per_cell is None or pictured.get(cell, 0) < per_cell):
            pictured[cell] = pictured.get(cell, 0) + 1
            add_pictures(entry, record, final, run_key, run.path, store, table_m, custom)
            store.save()   # a report stopped halfway keeps the pictures it made
        entries.append(entry)
        if progress is not None:
            progress(done, len(work))
    if store is None:
        return entries, 0
    store.save()
    return entries, store.weight_bytes()
