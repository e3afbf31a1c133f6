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
    invocations(id, started_utc, wall_s, episodes, actions, executor, workers, host, pid)
        one row per `bench run`, updated with every episode it stores, so that a run killed and resumed
        still counts every invocation's episodes and time (throughput, and a resume audit trail)
    claims(family, split, instance, seed, owner, host, pid, heartbeat) PRIMARY KEY (family, split, instance, seed)
        the episodes a `bench run` process is computing right now; several processes (on one machine or
        several sharing the folder) evaluate one run together by claiming episodes. A claim whose
        heartbeat is older than CLAIM_STALE_S, or whose process on this host is gone, is taken over.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import sqlite3
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

STORE_FILENAME = "results.sqlite"
# A claim not refreshed for this long belongs to a process that died (or lost the folder): taken over.
# The scheduler refreshes its claims every time an episode or reference finishes; the longest episode
# (trousers, arm mode) takes about a minute.
CLAIM_STALE_S = 600.0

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
    workers INTEGER NOT NULL,
    host TEXT NOT NULL DEFAULT '',
    pid INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS claims (
    family TEXT NOT NULL,
    split TEXT NOT NULL,
    instance INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    owner TEXT NOT NULL,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    heartbeat REAL NOT NULL,
    PRIMARY KEY (family, split, instance, seed)
);
"""


class ConfigMismatchError(ValueError):
    """The run folder holds results of another configuration."""


class StoreError(ValueError):
    """The store file cannot be used (not an SQLite database, unreadable); the message names the file."""


@dataclass(frozen=True)
class Claimant:
    """One `bench run` process, as its claims name it: a unique owner id, its host and process id."""
    owner: str
    host: str
    pid: int

    @classmethod
    def this_process(cls) -> "Claimant":
        return cls(uuid.uuid4().hex, socket.gethostname(), os.getpid())

    def describe(self) -> str:
        return f"process {self.pid} on {self.host}"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # it exists, under another user
        return True
    return True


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


def read_finished(run_dir: str | Path, particles: bool = False) -> list[tuple[dict, np.ndarray | None]]:
    """(record, final particles or None) of every finished episode of a run folder, read-only (no claim,
    no config check: for readers such as `bench regress` and the report's episode browser), in key order."""
    path = Path(run_dir) / STORE_FILENAME
    if not path.is_file():
        return []
    columns = "record_json, particles, particles_shape" if particles else "record_json, NULL, NULL"
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
        rows = db.execute(f"SELECT {columns} FROM episodes ORDER BY family, split, instance, seed").fetchall()
    return [(json.loads(text), None if blob is None else _from_blob(blob, shape)) for text, blob, shape in rows]


def read_run_config(run_dir: str | Path) -> dict:
    """A run folder's stored configuration plus its hash under "_hash" ({} when there is no store)."""
    path = Path(run_dir) / STORE_FILENAME
    if not path.is_file():
        return {}
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
        row = db.execute("SELECT config_json, config_hash FROM run WHERE id = 1").fetchone()
    return {} if row is None else {**json.loads(row[0]), "_hash": row[1]}


class Store:
    """Results of one run folder. Within one `bench run` only the parent process writes to it; several
    `bench run` processes may share it, each computing the episodes it claims."""

    def __init__(self, run_dir: str | Path, config: Mapping[str, Any], versions: Mapping[str, str]):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / STORE_FILENAME
        self.config = json.loads(canonical_json(config))   # normalised: tuples become lists, as when read back
        self.config_hash = config_hash(self.config)
        # isolation_level=None: we open and commit transactions explicitly, one per episode.
        self._db = None
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")   # a commit survives power loss, not only SIGKILL
            self._db.executescript(_SCHEMA)
            self._migrate()
        except sqlite3.DatabaseError as error:
            self.close()
            raise StoreError(f"{self.path}: not a usable results store ({error})") from None
        self._check_config(dict(versions))

    def _migrate(self) -> None:
        """Stores written before claims existed lack the invocation's host and pid columns."""
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(invocations)")}
        for name, kind in (("host", "TEXT NOT NULL DEFAULT ''"), ("pid", "INTEGER NOT NULL DEFAULT 0")):
            if name not in columns:
                self._db.execute(f"ALTER TABLE invocations ADD COLUMN {name} {kind}")

    def _check_config(self, versions: dict[str, str]) -> None:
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

    def put_episode(self, record: Mapping[str, Any], particles: np.ndarray, claimant: Claimant | None = None,
                    invocation: tuple[int, float] | None = None) -> bool:
        """Commits one finished episode (record without particles, particles as a float64 blob), releases
        its claim and adds it to the invocation (id, wall seconds so far) in the same transaction. False,
        storing nothing, when another process stored the episode first (after taking over a claim of
        ours that looked stale: the result is the same, episodes being deterministic)."""
        key = (record["family"], record["split"], int(record["instance"]), int(record["seed"]))
        blob, shape = _to_blob(particles)
        with self._transaction():
            if self._db.execute("SELECT 1 FROM episodes WHERE family = ? AND split = ? AND instance = ? AND seed = ?",
                                key).fetchone() is not None:
                if claimant is None:   # a single writer finishing a key twice is a scheduling bug: loud
                    raise sqlite3.IntegrityError(f"episode {key} is already stored in {self.path}")
                return False
            self._db.execute("INSERT INTO episodes VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             (*key, canonical_json(dict(record)), blob, shape, _now()))
            self._db.execute("DELETE FROM claims WHERE family = ? AND split = ? AND instance = ? AND seed = ?", key)
            if invocation is not None:
                ident, wall_s = invocation
                self._db.execute("UPDATE invocations SET episodes = episodes + 1, actions = actions + ?, wall_s = ? "
                                 "WHERE id = ?", (int(record["moves_done"]), wall_s, ident))
        return True

    # -- claims: several processes on one run folder ------------------------------------------------
    def claim(self, spec: Any, claimant: Claimant, stale_s: float = CLAIM_STALE_S) -> str | None:
        """Claims the episode of `spec` for `claimant`: None when claimed (or already its own), else who
        holds it ("finished", or the holder's process and host)."""
        key = (spec.family, spec.split, int(spec.instance), int(spec.seed))
        where = "family = ? AND split = ? AND instance = ? AND seed = ?"
        now = time.time()
        with self._transaction():
            if self._db.execute(f"SELECT 1 FROM episodes WHERE {where}", key).fetchone() is not None:
                return "finished"
            row = self._db.execute(f"SELECT owner, host, pid, heartbeat FROM claims WHERE {where}", key).fetchone()
            if row is not None and row[0] != claimant.owner:
                owner, host, pid, heartbeat = row
                gone = host == claimant.host and not _process_alive(int(pid))
                if not gone and now - heartbeat < stale_s:
                    return Claimant(owner, host, int(pid)).describe()
            self._db.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             (*key, claimant.owner, claimant.host, claimant.pid, now))
        return None

    def refresh_claims(self, claimant: Claimant) -> None:
        with self._transaction():
            self._db.execute("UPDATE claims SET heartbeat = ? WHERE owner = ?", (time.time(), claimant.owner))

    def release_claims(self, claimant: Claimant) -> None:
        with self._transaction():
            self._db.execute("DELETE FROM claims WHERE owner = ?", (claimant.owner,))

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
    def start_invocation(self, started_utc: str, executor: str, workers: int, claimant: Claimant) -> int:
        """A row for this `bench run`, counted up by put_episode: a kill loses none of its episodes."""
        with self._transaction():
            cursor = self._db.execute(
                "INSERT INTO invocations (started_utc, wall_s, episodes, actions, executor, workers, host, pid) "
                "VALUES (?, 0, 0, 0, ?, ?, ?, ?)", (started_utc, executor, workers, claimant.host, claimant.pid))
        return int(cursor.lastrowid)

    def end_invocation(self, ident: int, wall_s: float) -> None:
        """The invocation's final wall time; one that stored no episode is removed (it computed nothing)."""
        with self._transaction():
            self._db.execute("UPDATE invocations SET wall_s = ? WHERE id = ? AND episodes > 0", (wall_s, ident))
            self._db.execute("DELETE FROM invocations WHERE id = ? AND episodes = 0", (ident,))

    def invocations(self) -> list[dict]:
        """The invocations that stored episodes, oldest first."""
        rows = self._db.execute("SELECT started_utc, wall_s, episodes, actions, executor, workers, host, pid "
                                "FROM invocations WHERE episodes > 0 ORDER BY id").fetchall()
        keys = ("started_utc", "wall_s", "episodes", "actions", "executor", "workers", "host", "pid")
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
    code and package versions: entries are stored under `simulator_version`, so a change to tasks/ or to
    the MuJoCo, dm_control or numpy version invalidates them (they stay in the file, unused). Several runs
    may read and write at once: WAL, and INSERT OR IGNORE of a deterministic value, so a race between two
    writers stores the same bytes once.
    """

    def __init__(self, path: str | Path, simulator_version: str):
        self.path = Path(path)
        self.simulator_version = simulator_version
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, isolation_level=None, timeout=60.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute('CREATE TABLE IF NOT EXISTS "references" (key TEXT NOT NULL, simulator TEXT NOT NULL, '
                             'states BLOB NOT NULL, states_shape TEXT NOT NULL, failure TEXT, created_utc TEXT NOT NULL, '
                             'PRIMARY KEY (key, simulator))')
        except (OSError, sqlite3.DatabaseError) as error:
            raise StoreError(f"{self.path}: not a usable reference cache ({error})") from None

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
