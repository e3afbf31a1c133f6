"""Oracle demonstrations: collected on the `train` seed stream, stored one HDF5 file per family.

No evaluated cloth is ever demonstrated: instances come from the `train` stream (tasks.env.STREAMS),
with the training pose randomisation (a shift of up to 2 cm on top of the family's rotation). Each
demonstration is the oracle's rollout of the `seen` split's plan, so the steps the policy learns from
(``actor == "policy"``) are seen sub-tasks with seen instructions; the oracle's other steps (a corner
fold's unseen corner, a garment's oracle-only folds) are stored for the states they lead to, marked
``actor == "oracle"``, and never used as labels.

Layout (one group per demonstration, as robomimic and LIBERO lay theirs out)::

    <family>.hdf5
      attrs: format, family, mode, seed, stream, simulator (tasks/ hash and MuJoCo version), image_size
      data/demo_<instance>                      attrs: instance, rotation_deg, shift_m, steps, sha256, complete
        rest_positions   (N, 3) float32   the flat cloth's vertices (metres), before its pose
        triangles        (F, 3) int32     the mesh (its edges are the cloth's true connectivity)
        keypoints        attrs: name -> vertex index
        camera           attrs: width, height, fovy_deg, position; dataset intrinsics (3, 3)
        obs/depth_mm     (T+1, H, W) uint16  top-down depth, millimetres (lossless at 1 mm; gzip)
        obs/mask         (T+1, H, W) bool    cloth pixels
        obs/particles    (T+1, N, 3) float32 true vertex positions (metres)
        instruction, subtask, actor   (T,) UTF-8 strings
        two_handed       (T,) bool
        pick, place      (T, 2, 3) float64  world points per hand; hand 1 is NaN when one-handed
        pick_px, place_px (T, 2, 2) float64 (u, v) pixels of those points in the depth image
        grasped_vertex   (T, 2) int32       the vertex each hand took (-1: none / hand unused)
        done             (T,) bool          the step completes its sub-task (the instruction is done after it)

Observation t is what the camera saw before step t; observation T is the final cloth. A demonstration is
written in one go and marked ``complete`` last, with a SHA-256 of its arrays, so an interrupted
collection resumes by skipping complete demonstrations and rewriting the rest, and :func:`verify`
reports any truncated or altered one by its path and index.
"""
from __future__ import annotations

import hashlib
import multiprocessing
import os
import sys
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tasks.camera import CameraInfo
from tasks.env import FoldingEnv, TaskSpec
from tasks.names import FAMILY_IDS, MODES, check_name
from tasks.primitive import TwoHanded

FORMAT = "langfold-demos-1"
HANDS = 2
_ARRAYS = ("rest_positions", "triangles", "obs/depth_mm", "obs/mask", "obs/particles", "two_handed", "pick",
           "place", "pick_px", "place_px", "grasped_vertex", "done")
_STRINGS = ("instruction", "subtask", "actor")


class DemoFileError(ValueError):
    """A demonstration file that cannot be used: missing, truncated, altered or of another format."""


@dataclass(frozen=True)
class Demonstration:
    """One demonstration as arrays (the layout of the module docstring), read back from its file."""
    family: str
    instance: int
    rotation_deg: float          # the cloth's pose: a turn about the vertical, counter-clockwise seen from above
    rest_positions: np.ndarray
    triangles: np.ndarray
    keypoints: dict[str, int]
    camera: CameraInfo
    depth_m: np.ndarray          # (T+1, H, W) float32 metres
    mask: np.ndarray             # (T+1, H, W) bool
    particles: np.ndarray        # (T+1, N, 3)
    instruction: tuple[str, ...]
    subtask: tuple[str, ...]
    actor: tuple[str, ...]
    two_handed: np.ndarray
    pick: np.ndarray
    place: np.ndarray
    pick_px: np.ndarray
    place_px: np.ndarray
    grasped_vertex: np.ndarray
    done: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.instruction)

    def policy_steps(self) -> list[int]:
        """The steps a policy learns from: those the seen split gives the policy."""
        return [t for t, actor in enumerate(self.actor) if actor == "policy"]


def demo_spec(family: str, instance: int, mode: str = "arm", seed: int = 0) -> TaskSpec:
    return TaskSpec(family, instance, split="seen", mode=mode, seed=seed, stream="train")


def record_demonstration(spec: TaskSpec) -> dict[str, Any]:
    """The oracle's rollout of `spec` with every observation, as the arrays of one demonstration group.
    Raises RuntimeError if the simulation went unstable (no demonstration of a broken fold is kept)."""
    env = FoldingEnv(spec)
    try:
        timestep = env.reset()
        observations = [timestep.observation]
        particles = [env.cloth_positions().astype(np.float32)]
        rows: dict[str, list] = {k: [] for k in ("instruction", "subtask", "actor", "two_handed", "pick", "place",
                                                 "grasped_vertex", "done")}
        while not timestep.last():
            planned = env.current()
            action = env.oracle_action()
            before = env.cloth_positions()
            hands = action.hands if isinstance(action, TwoHanded) else (action,)
            timestep = env.step(action)
            if env.failure is not None:
                raise RuntimeError(f"{spec}: the oracle's demonstration went unstable: {env.failure}")
            pick = np.full((HANDS, 3), np.nan)
            place = np.full((HANDS, 3), np.nan)
            grasped = np.full(HANDS, -1, dtype=np.int32)
            taken = list(env.history[-1].report.grasped_vertices)
            for h, hand in enumerate(hands):
                pick[h], place[h] = hand.pick, hand.place
                if taken:   # the primitive assigns hands by reach: match its vertices to the picks by position
                    nearest = min(taken, key=lambda v: np.linalg.norm(before[v] - hand.pick))
                    grasped[h] = nearest
                    taken.remove(nearest)
            rows["instruction"].append(planned.instruction)
            rows["subtask"].append(planned.subtask.id)
            rows["actor"].append(planned.actor)
            rows["two_handed"].append(len(hands) == 2)
            rows["pick"].append(pick)
            rows["place"].append(place)
            rows["grasped_vertex"].append(grasped)
            rows["done"].append(planned.last_of_subtask)
            observations.append(timestep.observation)
            particles.append(env.cloth_positions().astype(np.float32))
        camera = observations[0].camera
        pick, place = np.asarray(rows["pick"]), np.asarray(rows["place"])
        return {
            "instance": int(spec.instance), "rotation_deg": env.rotation_deg, "shift_m": np.asarray(env.shift_m),
            "keypoints": dict(env.cloth.keypoints), "camera": camera,
            "rest_positions": _rest_positions(spec).astype(np.float32),
            "triangles": np.asarray(env.cloth.triangles, dtype=np.int32),
            "obs/depth_mm": np.stack([np.rint(o.depth * 1000.0) for o in observations]).astype(np.uint16),
            "obs/mask": np.stack([o.mask for o in observations]),
            "obs/particles": np.stack(particles),
            "instruction": rows["instruction"], "subtask": rows["subtask"], "actor": rows["actor"],
            "two_handed": np.asarray(rows["two_handed"], dtype=bool), "pick": pick, "place": place,
            "pick_px": camera.world_to_pixel(pick), "place_px": camera.world_to_pixel(place),
            "grasped_vertex": np.asarray(rows["grasped_vertex"], dtype=np.int32),
            "done": np.asarray(rows["done"], dtype=bool),
        }
    finally:
        env.close()


def _rest_positions(spec: TaskSpec) -> np.ndarray:
    """The cloth's flat, unposed vertices: distances on it are distances along the cloth."""
    from tasks.cloth import make_cloth
    from tasks.families import get_family

    return make_cloth(get_family(spec.family).cloth_kind, spec.rng(0)).vertices


def _digest(values: dict[str, Any]) -> str:
    digest = hashlib.sha256()
    for key in _ARRAYS:
        array = np.ascontiguousarray(values[key])
        digest.update(key.encode() + str(array.dtype).encode() + str(array.shape).encode() + array.tobytes())
    for key in _STRINGS:
        digest.update(key.encode() + "\0".join(values[key]).encode())
    return digest.hexdigest()


def _write(group, values: dict[str, Any]) -> None:
    import h5py

    for key in _ARRAYS:
        array = np.asarray(values[key])
        big = key.startswith("obs/")
        group.create_dataset(key, data=array, compression="gzip" if big else None,
                             compression_opts=4 if big else None, chunks=(1, *array.shape[1:]) if big else None)
    strings = h5py.string_dtype("utf-8")
    for key in _STRINGS:
        group.create_dataset(key, data=np.asarray(values[key], dtype=object), dtype=strings)
    camera: CameraInfo = values["camera"]
    cam = group.create_group("camera")
    cam.attrs.update({"width": camera.width, "height": camera.height_px, "fovy_deg": camera.fovy_deg,
                      "position": np.asarray(camera.position)})
    cam.create_dataset("intrinsics", data=camera.intrinsics)
    group.create_group("keypoints").attrs.update(values["keypoints"])
    group.attrs.update({"instance": values["instance"], "rotation_deg": values["rotation_deg"],
                        "shift_m": values["shift_m"], "steps": len(values["instruction"])})
    group.attrs["sha256"] = _digest(values)
    group.attrs["complete"] = True      # last: a group without it was interrupted and is rewritten


def _simulator() -> str:
    import mujoco

    from tasks import __path__ as tasks_path
    digest = hashlib.sha256()
    for path in sorted(Path(tasks_path[0]).rglob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    return f"tasks.{digest.hexdigest()[:12]}+mujoco.{mujoco.__version__}"


def demo_path(directory: str | os.PathLike, family: str) -> Path:
    return Path(directory) / f"{family}.hdf5"


def _open_for_collection(path: Path, family: str, mode: str, seed: int):
    import h5py

    attrs = {"format": FORMAT, "family": family, "mode": mode, "seed": seed, "stream": "train",
             "simulator": _simulator()}
    if path.exists():
        try:
            handle = h5py.File(path, "a")
        except OSError as error:
            raise DemoFileError(f"{path}: not a readable HDF5 file ({error}); move it away to collect afresh") from None
        for key in ("format", "family", "mode", "seed"):
            if handle.attrs.get(key) != attrs[key]:
                handle.close()
                raise DemoFileError(f"{path}: collected with {key}={handle.attrs.get(key)!r}, this collection has "
                                    f"{attrs[key]!r}; use another --out folder")
        if handle.attrs.get("simulator") != attrs["simulator"]:
            print(f"warning: {path} was started with simulator {handle.attrs.get('simulator')}, this is "
                  f"{attrs['simulator']}: new demonstrations come from another simulator version", file=sys.stderr)
        return handle
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = h5py.File(path, "w")
    handle.attrs.update(attrs)
    handle.create_group("data")
    return handle


def _worker_init() -> None:
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[variable] = "1"


def collect(out: str | os.PathLike, demos: int, families: Sequence[str] = FAMILY_IDS, mode: str = "arm",
            seed: int = 0, workers: int | None = None, quiet: bool = False) -> list[Path]:
    """Collects instances 0..demos-1 of the train stream for each family (resuming: finished demonstrations
    are kept), with `workers` processes (default: every core). Returns the files written."""
    from tqdm import tqdm

    check_name(mode, MODES, "mode")
    for family in families:
        check_name(family, FAMILY_IDS, "family")
    if demos < 1:
        raise ValueError(f"--demos must be >= 1, got {demos}")
    workers = workers or os.cpu_count() or 1
    handles = {f: _open_for_collection(demo_path(out, f), f, mode, seed) for f in families}
    try:
        todo = []
        for family, handle in handles.items():
            data = handle["data"]
            for instance in range(demos):
                name = f"demo_{instance}"
                if name in data and data[name].attrs.get("complete", False):
                    continue
                if name in data:
                    del data[name]          # interrupted while being written
                todo.append(demo_spec(family, instance, mode, seed))
        done = len(families) * demos - len(todo)
        bar = tqdm(total=len(families) * demos, initial=done, desc="demonstrations", unit="demo", disable=quiet)
        context = multiprocessing.get_context("spawn")   # MuJoCo's GL contexts do not survive a fork
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init) as pool:
            for spec, values in zip(todo, pool.map(record_demonstration, todo)):
                handle = handles[spec.family]
                _write(handle["data"].create_group(f"demo_{spec.instance}"), values)
                handle.flush()
                bar.update(1)
        bar.close()
    finally:
        for handle in handles.values():
            handle.close()
    return [demo_path(out, f) for f in families]


def _open_for_reading(path: str | os.PathLike):
    import h5py

    path = Path(path)
    if not path.exists():
        raise DemoFileError(f"{path}: no such demonstration file (collect it with `bench collect --out {path.parent}`)")
    try:
        handle = h5py.File(path, "r")
    except OSError as error:
        raise DemoFileError(f"{path}: not a readable HDF5 file, truncated or corrupt ({error})") from None
    if handle.attrs.get("format") != FORMAT:
        handle.close()
        raise DemoFileError(f"{path}: format {handle.attrs.get('format')!r}, expected {FORMAT!r}")
    return handle


def _read_group(path: Path, family: str, name: str, group) -> Demonstration:
    where = f"{path} demonstration {name}"
    if not group.attrs.get("complete", False):
        raise DemoFileError(f"{where}: incomplete (the collection was interrupted; rerun `bench collect` to finish it)")
    try:
        values: dict[str, Any] = {key: group[key][()] for key in _ARRAYS}
        for key in _STRINGS:
            values[key] = [s.decode() if isinstance(s, bytes) else str(s) for s in group[key][()]]
        cam = group["camera"].attrs
        camera = CameraInfo(int(cam["width"]), int(cam["height"]), float(cam["fovy_deg"]),
                            tuple(float(x) for x in cam["position"]))
        keypoints = {k: int(v) for k, v in group["keypoints"].attrs.items()}
    except (KeyError, OSError, ValueError) as error:
        raise DemoFileError(f"{where}: unreadable ({error})") from None
    if _digest(values) != group.attrs.get("sha256"):
        raise DemoFileError(f"{where}: its arrays do not match their checksum (altered or corrupt)")
    return Demonstration(
        family=family, instance=int(group.attrs["instance"]), rotation_deg=float(group.attrs["rotation_deg"]),
        rest_positions=values["rest_positions"],
        triangles=values["triangles"], keypoints=keypoints, camera=camera,
        depth_m=values["obs/depth_mm"].astype(np.float32) / 1000.0, mask=values["obs/mask"],
        particles=values["obs/particles"], instruction=tuple(values["instruction"]),
        subtask=tuple(values["subtask"]), actor=tuple(values["actor"]), two_handed=values["two_handed"],
        pick=values["pick"], place=values["place"], pick_px=values["pick_px"], place_px=values["place_px"],
        grasped_vertex=values["grasped_vertex"], done=values["done"])


def _demo_names(data) -> list[str]:
    return sorted(data, key=lambda name: int(name.rpartition("_")[2]))


def read_demonstrations(path: str | os.PathLike, limit: int | None = None) -> Iterator[Demonstration]:
    """The complete, verified demonstrations of one file, in instance order (the first `limit`).
    Raises DemoFileError, naming the file and demonstration, for anything truncated or altered."""
    path = Path(path)
    handle = _open_for_reading(path)
    try:
        family = str(handle.attrs["family"])
        for name in _demo_names(handle["data"])[:limit]:
            yield _read_group(path, family, name, handle["data"][name])
    finally:
        handle.close()


def dataset_files(directory: str | os.PathLike, families: Sequence[str] = FAMILY_IDS) -> list[Path]:
    """The demonstration files of a collection folder, one per family that has one."""
    files = [demo_path(directory, f) for f in families if demo_path(directory, f).exists()]
    if not files:
        raise DemoFileError(f"{directory}: no demonstration files (<family>.hdf5); collect them with "
                            f"`bench collect --demos 100 --out {directory}`")
    return files


def dataset_hash(files: Sequence[Path]) -> str:
    """A digest of the demonstrations' checksums: what a checkpoint records of the data it was trained on."""
    digest = hashlib.sha256()
    for path in files:
        handle = _open_for_reading(path)
        try:
            for name in _demo_names(handle["data"]):
                digest.update(f"{handle.attrs['family']}/{name}/{handle['data'][name].attrs.get('sha256')}".encode())
        finally:
            handle.close()
    return digest.hexdigest()[:16]


def verify(directory: str | os.PathLike, families: Sequence[str] = FAMILY_IDS) -> dict[str, int]:
    """Reads back every demonstration of a folder: the number per family, or DemoFileError for the first bad one."""
    return {Path(path).stem: sum(1 for _ in read_demonstrations(path)) for path in dataset_files(directory, families)}
