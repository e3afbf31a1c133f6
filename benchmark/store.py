"""Crash-safe results store of one evaluation run: ``<run>/results.sqlite``.

One SQLite file in WAL mode; every finished episode is committed in its own transaction, so killing
the run (even with SIGKILL) loses at most the episodes that were still running. The run's configuration
is written on first open; opening the folder later with a different configuration is refused, naming
the keys that differ, so that results of two configurations never mix in one folder.

Schema::

    run(id = 1, config_json, config_hash, versions_json, created_utc)
    episodes(family, split, instance, seed, record_json, particles, particles_shape, finished_utc)
        PRIMARY KEY (family, split, instance, seed)
    references(key PRIMARY KEY, states, states_shape, failure, created_utc)
        the oracle's own rollout: float64 states after every move, shape (moves, N, 3)
    invocations(id, started_utc, wall_s, episodes, actions, executor, workers)
        one row per `bench run` that computed anything (throughput, and a resume audit trail)
"""
from __future__ import annotations

import hashlib
import json
import sqlite3
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

STORE_FILENAME = "results.sqlite"

EpisodeKey = tuple[str, str, int, int]   # (family, split, instance, seed)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS run (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    config_json TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    versions_json TEXT NOT NULL,
    created_utc TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS episodes (
    family TEXT NOT NULL,
    split TEXT NOT NULL,
    instance INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    record_json TEXT NOT NULL,
    particles BLOB NOT NULL,
    particles_shape TEXT NOT NULL,
    finished_utc TEXT NOT NULL,
    PRIMARY KEY (family, split, instance, seed)
);
CREATE TABLE IF NOT EXISTS "references" (
    key TEXT PRIMARY KEY,
    states BLOB NOT NULL,
    states_shape TEXT NOT NULL,
    failure TEXT,
    created_utc TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS invocations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_utc TEXT NOT NULL,
    wall_s REAL NOT NULL,
    episodes INTEGER NOT NULL,
    actions INTEGER NOT NULL,
    executor TEXT NOT NULL,
    workers INTEGER NOT NULL
);
"""


class ConfigMismatchError(ValueError):
    """The run folder holds results of another configuration."""


def canonical_json(value: Any) -> str:
    """The one serialisation used for hashing and storing: sorted keys, no NaN (it is not JSON)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def config_hash(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _to_blob(array: np.ndarray) -> tuple[bytes, str]:
    array = np.ascontiguousarray(array, dtype="<f8")   # fixed byte order: files move between machines
    return array.tobytes(), json.dumps(list(array.shape))


def _from_blob(blob: bytes, shape_json: str) -> np.ndarray:
    return np.frombuffer(blob, dtype="<f8").reshape(json.loads(shape_json)).astype(np.float64)


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ, with both values, for the refusal message."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for key in sorted(set(old) | set(new)):
            name = f"{prefix}{key}"
            if key not in old:
                out.append(f"{name}: (absent) -> {new[key]!r}")
            elif key not in new:
                out.append(f"{name}: {old[key]!r} -> (absent)")
            else:
                out.extend(_differences(old[key], new[key], name + "."))
        return out
    return [] if old == new else [f"{prefix.rstrip('.') or '(config)'}: {old!r} -> {new!r}"]


@dataclass(frozen=True)
class Reference:
    states: list[np.ndarray]   # cloth state after every oracle move that completed
    failure: str | None        # why the oracle's rollout stopped early, if it did


class Store:
    """Results of one run folder. Only one process (the runner's parent) writes to it."""

    def __init__(self, run_dir: str | Path, config: Mapping[str, Any], versions: Mapping[str, str]):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / STORE_FILENAME
        self.config = json.loads(canonical_json(config))   # normalised: tuples become lists, as when read back
        self.config_hash = config_hash(self.config)
        # isolation_level=None: we open and commit transactions explicitly, one per episode.
        self._db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")   # a commit survives power loss, not only SIGKILL
        self._db.executescript(_SCHEMA)
        self._claim(dict(versions))

    def _claim(self, versions: dict[str, str]) -> None:
        row = self._db.execute("SELECT config_json FROM run WHERE id = 1").fetchone()
        if row is None:
            with self._transaction():
                self._db.execute("INSERT INTO run VALUES (1, ?, ?, ?, ?)",
                                 (canonical_json(self.config), self.config_hash, canonical_json(versions), _now()))
            return
        stored = json.loads(row[0])
        differences = _differences(stored, self.config)
        if differences:
            self.close()
            raise ConfigMismatchError(
                f"{self.run_dir} holds results of a different configuration; differing keys "
                f"(stored -> requested):\n  " + "\n  ".join(differences) +
                "\nuse another --out folder, or rerun with the stored configuration to resume")

    def _transaction(self):
        return _Transaction(self._db)

    # -- episodes --------------------------------------------------------------------------------
    def finished_keys(self) -> set[EpisodeKey]:
        rows = self._db.execute("SELECT family, split, instance, seed FROM episodes")
        return {(f, s, int(i), int(seed)) for f, s, i, seed in rows}

    def put_episode(self, record: Mapping[str, Any], particles: np.ndarray) -> None:
        """Commits one finished episode (record without particles, particles as a float64 blob)."""
        key = (record["family"], record["split"], int(record["instance"]), int(record["seed"]))
        blob, shape = _to_blob(particles)
        with self._transaction():
            # INSERT, not REPLACE: a key finished twice would be a scheduling bug, and must be loud.
            self._db.execute("INSERT INTO episodes VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             (*key, canonical_json(dict(record)), blob, shape, _now()))

    def records(self) -> Iterator[dict]:
        """Every stored episode record (no particles), in key order."""
        rows = self._db.execute("SELECT record_json FROM episodes ORDER BY family, split, instance, seed")
        for (text,) in rows.fetchall():
            yield json.loads(text)

    # -- references ------------------------------------------------------------------------------
    def put_reference(self, key: str, reference: Reference) -> None:
        states = np.asarray(reference.states, dtype=np.float64)
        if states.size == 0:
            states = states.reshape(0, 0, 3)
        blob, shape = _to_blob(states)
        with self._transaction():
            self._db.execute('INSERT OR REPLACE INTO "references" VALUES (?, ?, ?, ?, ?)',
                             (key, blob, shape, reference.failure, _now()))

    def get_reference(self, key: str) -> Reference | None:
        row = self._db.execute('SELECT states, states_shape, failure FROM "references" WHERE key = ?',
                               (key,)).fetchone()
        if row is None:
            return None
        return Reference(list(_from_blob(row[0], row[1])), row[2])

    # -- invocations -----------------------------------------------------------------------------
    def add_invocation(self, started_utc: str, wall_s: float, episodes: int, actions: int,
                       executor: str, workers: int) -> None:
        with self._transaction():
            self._db.execute("INSERT INTO invocations (started_utc, wall_s, episodes, actions, executor, workers) "
                             "VALUES (?, ?, ?, ?, ?, ?)", (started_utc, wall_s, episodes, actions, executor, workers))

    def invocations(self) -> list[dict]:
        rows = self._db.execute("SELECT started_utc, wall_s, episodes, actions, executor, workers "
                                "FROM invocations ORDER BY id").fetchall()
        keys = ("started_utc", "wall_s", "episodes", "actions", "executor", "workers")
        return [dict(zip(keys, row)) for row in rows]

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ReferenceCache:
    """Oracle rollouts shared by every run on this machine (default ``runs/references.sqlite``).

    A reference depends only on the initial state and the moves (its key says so) and on the simulator's
    code: entries are stored under `simulator_version`, so a change to tasks/ invalidates them (they stay
    in the file, unused). Several runs may read and write at once: WAL, and INSERT OR IGNORE of a
    deterministic value, so a race between two writers stores the same bytes once.
    """

    def __init__(self, path: str | Path, simulator_version: str):
        self.path = Path(path)
        self.simulator_version = simulator_version
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, isolation_level=None, timeout=60.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute('CREATE TABLE IF NOT EXISTS "references" (key TEXT NOT NULL, simulator TEXT NOT NULL, '
                         'states BLOB NOT NULL, states_shape TEXT NOT NULL, failure TEXT, created_utc TEXT NOT NULL, '
                         'PRIMARY KEY (key, simulator))')

    def get(self, key: str) -> Reference | None:
        row = self._db.execute('SELECT states, states_shape, failure FROM "references" WHERE key = ? AND simulator = ?',
                               (key, self.simulator_version)).fetchone()
        return None if row is None else Reference(list(_from_blob(row[0], row[1])), row[2])

    def put(self, key: str, reference: Reference) -> None:
        states = np.asarray(reference.states, dtype=np.float64)
        blob, shape = _to_blob(states.reshape(0, 0, 3) if states.size == 0 else states)
        with _Transaction(self._db):
            self._db.execute('INSERT OR IGNORE INTO "references" VALUES (?, ?, ?, ?, ?, ?)',
                             (key, self.simulator_version, blob, shape, reference.failure, _now()))

    def close(self) -> None:
        self._db.close()


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT, rolled back on error (sqlite3's implicit transactions are off)."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb) -> None:
        self._db.execute("ROLLBACK" if exc_type is not None else "COMMIT")
