"""Executors for `bench run`: where tasks (oracle references and scored episodes) are computed.

Every executor has the same small interface (:class:`Executor`): ``capacity`` (how many tasks it runs
at once), ``submit(task)``, ``in_flight()``, ``next_done()`` (blocks until at least one task is done
and returns ``(task, outcome)`` pairs) and ``close()``. An outcome is the task's result, or
:class:`WorkerDied` when the process running it died. Retrying is the scheduler's business
(benchmark.run.scheduler), never the executor's.

- :class:`InProcessExecutor` (``--workers 1``): in this process, with the policy already loaded.
- :class:`ProcessExecutor` (``--workers N``): N spawned processes. A dead worker breaks the whole pool;
  every task that was in flight comes back as :class:`WorkerDied` and the pool is replaced.
- :class:`RayExecutor` (``--executor ray``): the same tasks as Ray tasks, without Ray's own retries.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from benchmark.run.episode import compute_reference, run_episode
from benchmark.run.options import RAY_MISSING, RunError, RunStopped
from benchmark.run.store import Reference
from tasks.env import PlannedStep, TaskSpec
from tasks.instructions import Instruction

@dataclass(frozen=True)
class Task:
    """What a worker executes: an oracle reference rollout, or one episode scored against one."""
    kind: str                  # "reference" | "episode"
    spec: TaskSpec
    key: str                   # reference key
    reference: Reference | None = None
    record_path: str | None = None
    job_index: int = -1
    plan: tuple[PlannedStep, ...] | None = None   # planned once by benchmark.run.plan; None: plan here

    @property
    def ident(self) -> str:
        return self.key if self.kind == "reference" else f"episode/{self.job_index}"


class WorkerDied(Exception):
    """Outcome of a task whose worker process died while the task was in flight."""


# ---------------------------------------------------------------------------------------------------
# Workers: one policy per process, loaded once
# ---------------------------------------------------------------------------------------------------
# Per-process worker state. A module global is the only way a ProcessPoolExecutor initializer can hand
# objects to later tasks in the same process; it holds the loaded policy, never random state.
_WORKER: dict[str, Any] = {}


def pin_threads() -> None:
    """One intra-op thread per worker: parallelism comes from the workers, and a fixed thread count keeps
    float reductions (hence results) identical whatever the number of workers."""
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[variable] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


PolicyOptions = tuple[tuple[str, str], ...]   # --policy-arg KEY=VALUE pairs, hashable for the worker key


def exit_with_parent(poll_s: float = 1.0) -> None:
    """Ends this worker process within `poll_s` of its parent's death. A `bench run` killed by SIGTERM or
    SIGKILL cannot shut its pool down, and its workers would otherwise finish (and lose) the episodes they
    hold, taking the cores a resumed run needs."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(policy_name: str, checkpoint: str | None, custom: tuple[Instruction, ...] | None,
                 options: PolicyOptions = ()) -> None:
    exit_with_parent()
    pin_threads()
    _WORKER.clear()
    _WORKER["key"] = (policy_name, checkpoint, custom, options)
    _WORKER["custom"] = custom
    try:
        from policies.registry import load_policy
        _WORKER["policy"] = load_policy(policy_name, checkpoint, dict(options))
    except Exception as error:  # noqa: BLE001 - reported by the first task (an initializer error would
        _WORKER["error"] = f"{type(error).__name__}: {error}"   # break the pool and look like a crash)


def execute_task(task: Task, policy: Any = None, custom: tuple[Instruction, ...] | None = None) -> Any:
    """Runs one task, with the given policy or the worker's own."""
    if policy is None:
        custom = _WORKER.get("custom")
    if task.kind == "reference":
        return compute_reference(task.spec, custom, task.plan)
    if policy is None:
        if "error" in _WORKER:
            raise RuntimeError(f"the worker could not load the policy: {_WORKER['error']}")
        policy = _WORKER["policy"]
    return run_episode(task.spec, policy, task.reference, custom, task.record_path, task.plan)


def _worker_error() -> str | None:
    return _WORKER.get("error")


def _ray_execute(task: Task, policy_name: str, checkpoint: str | None, custom: tuple[Instruction, ...] | None,
                 options: PolicyOptions = ()) -> Any:
    # Ray reuses worker processes: load the policy on a process's first task only.
    if _WORKER.get("key") != (policy_name, checkpoint, custom, options):
        _init_worker(policy_name, checkpoint, custom, options)
    return execute_task(task)


# ---------------------------------------------------------------------------------------------------
# Executors: submit tasks, collect (task, outcome) pairs
# ---------------------------------------------------------------------------------------------------
class Executor(Protocol):
    capacity: int                                # tasks it runs at once

    def submit(self, task: Task) -> None: ...

    def in_flight(self) -> int: ...              # submitted and not yet returned by next_done

    def next_done(self) -> list[tuple[Task, Any]]: ...   # blocks; at least one pair

    def close(self) -> None: ...


class InProcessExecutor:
    """`--workers 1`: runs tasks in this process (no crash isolation, easiest to debug)."""
    capacity = 1

    def __init__(self, policy: Any, custom: tuple[Instruction, ...] | None):
        pin_threads()
        self._policy, self._custom, self._queue = policy, custom, deque()

    def submit(self, task: Task) -> None:
        self._queue.append(task)

    def in_flight(self) -> int:
        return len(self._queue)

    def next_done(self) -> list[tuple[Task, Any]]:
        task = self._queue.popleft()
        return [(task, execute_task(task, self._policy, self._custom))]

    def close(self) -> None:
        self._queue.clear()


class ProcessExecutor:
    """`--workers N`: N spawned processes; a dead worker breaks the pool, which is then replaced."""

    def __init__(self, workers: int, policy_name: str, checkpoint: str | None, custom: tuple[Instruction, ...] | None,
                 options: PolicyOptions = ()):
        self.capacity = workers
        self._initargs = (policy_name, checkpoint, custom, options)
        self._futures: dict[Any, Task] = {}
        self._waiting: list[Task] = []   # submitted after the pool broke, before next_done saw it: not yet run
        self._pool = self._new_pool()
        self._check_startup()

    def _check_startup(self) -> None:
        """One worker must start and load the policy, or every task would look like a crash of its own."""
        from concurrent.futures.process import BrokenProcessPool

        try:
            error = self._pool.submit(_worker_error).result()
        except BrokenProcessPool:
            self._pool.shutdown(wait=True, cancel_futures=True)
            raise RunStopped("worker processes die on start-up (see their output above); "
                               "try --workers 1 to run in this process") from None
        if error is not None:
            self.close()
            raise RunStopped(f"the worker could not load the policy: {error}")

    def _new_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        # spawn, not fork: MuJoCo's GL contexts and threads do not survive a fork.
        return ProcessPoolExecutor(self.capacity, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=self._initargs)

    def submit(self, task: Task) -> None:
        from concurrent.futures.process import BrokenProcessPool

        try:
            self._futures[self._pool.submit(execute_task, task)] = task
        except BrokenProcessPool:
            # A worker died after the last result was read: the broken pool's own tasks report it from
            # next_done, which replaces the pool; this task never ran, so it waits for the new one.
            self._waiting.append(task)

    def in_flight(self) -> int:
        return len(self._futures) + len(self._waiting)

    def _replace_pool(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = self._new_pool()
        waiting, self._waiting = self._waiting, []
        for task in waiting:
            self.submit(task)

    def next_done(self) -> list[tuple[Task, Any]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        if not self._futures:    # only tasks that met a broken pool are left: give them a new one
            self._replace_pool()
        done, _ = wait(self._futures, return_when=FIRST_COMPLETED)
        future = next(iter(done))
        task = self._futures.pop(future)
        try:
            return [(task, future.result())]
        except BrokenProcessPool:
            # Every unfinished task of the broken pool fails the same way; the culprit is one of them.
            outcomes: list[tuple[Task, Any]] = [(task, WorkerDied())]
            for other, other_task in self._futures.items():
                finished = other.done() and not other.cancelled() and other.exception() is None
                outcomes.append((other_task, other.result() if finished else WorkerDied()))
            self._futures.clear()
            self._replace_pool()
            return outcomes

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """`--executor ray`: the same tasks as Ray tasks (ray is optional and imported only here)."""

    def __init__(self, address: str | None, workers: int | None, policy_name: str, checkpoint: str | None,
                 custom: tuple[Instruction, ...] | None, options: PolicyOptions = ()):
        try:
            import ray
        except ImportError:
            raise RunError(RAY_MISSING) from None
        self._ray = ray
        # Local workers must import what the driver imports (e.g. a policy given as package.module:Class).
        path = os.pathsep.join(p for p in sys.path if p and Path(p).is_dir())
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True,
                 runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
        self.capacity = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        # max_retries=0: retries are ours (once, then "worker died twice"), as with local processes.
        self._remote = ray.remote(max_retries=0, num_cpus=1)(_ray_execute)
        self._args = (policy_name, checkpoint, custom, options)
        self._refs: dict[Any, Task] = {}

    def submit(self, task: Task) -> None:
        self._refs[self._remote.remote(task, *self._args)] = task

    def in_flight(self) -> int:
        return len(self._refs)

    def next_done(self) -> list[tuple[Task, Any]]:
        from ray.exceptions import RayTaskError, WorkerCrashedError

        ready, _ = self._ray.wait(list(self._refs), num_returns=1)
        task = self._refs.pop(ready[0])
        try:
            return [(task, self._ray.get(ready[0]))]
        except WorkerCrashedError:
            return [(task, WorkerDied())]
        except RayTaskError as error:   # an exception inside the task (a harness bug, or no policy there)
            raise RunStopped(f"{task.ident} failed on a Ray worker: {error}") from None

    def close(self) -> None:
        for ref in self._refs:
            self._ray.cancel(ref, force=True)
        self._refs.clear()
        self._ray.shutdown()


def make_executor(kind: str, workers: int | None, policy_name: str, checkpoint: str | None, policy: Any,
                  custom: tuple[Instruction, ...] | None, ray_address: str | None = None,
                  options: PolicyOptions = ()) -> Executor:
    """The executor for ``--executor kind --workers workers`` (None: every core, or Ray's CPUs)."""
    if kind == "ray":
        return RayExecutor(ray_address, workers, policy_name, checkpoint, custom, options)
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        return InProcessExecutor(policy, custom)
    return ProcessExecutor(workers, policy_name, checkpoint, custom, options)
