"""Scheduling the tasks of a run: oracle references first, episodes as their reference lands, isolated
retries after a crash, and claims so that several processes can share one run folder.

Crash handling: a worker process that dies takes its pool down with every episode in flight, and which
of them killed it is unknown. Those episodes are retried one at a time (isolated), so a second death is
attributed exactly: that episode is recorded as failed "worker died twice" and the run goes on.

Sharing a run folder: before an episode is submitted it is claimed in the store (benchmark.run.store);
an episode another live process holds, or has finished, is left to it. A second `bench run` on the same
folder, on this machine or another one sharing the folder, therefore adds workers to the evaluation
instead of repeating it.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from benchmark.run.episode import POLICY_FAILURE_KINDS, failed_record
from benchmark.run.executors import Executor, Task, WorkerDied
from benchmark.run.options import RunStopped
from benchmark.run.plan import EpisodeKey, Job
from benchmark.run.progress import Progress
from benchmark.run.store import Claimant, Reference, ReferenceCache, Store
from tasks.instructions import Instruction

WORKER_DIED_TWICE = "worker died twice"


@dataclass
class Tally:
    episodes: int = 0          # episodes finished (and stored) by this invocation
    actions: int = 0           # moves executed in them, by either actor
    policy_failures: int = 0


class Scheduler:
    """Feeds tasks to an executor and stores what comes back. References are computed first (each once);
    an episode becomes ready when its reference lands. After a worker death the suspects run one at a
    time, and nothing else runs beside them, until they are cleared or recorded as failed."""

    def __init__(self, store: Store, executor: Executor, progress: Progress, claimant: Claimant,
                 custom: tuple[Instruction, ...] | None, max_failures: int, cache: ReferenceCache | None = None,
                 invocation: Callable[[], tuple[int, float]] | None = None):
        """`invocation()` gives this invocation's row in the store and its wall seconds so far, which every
        stored episode updates (so a killed run's throughput still counts it)."""
        self.store, self.executor, self.progress, self.claimant = store, executor, progress, claimant
        self.custom, self.max_failures, self.cache, self.invocation = custom, max_failures, cache, invocation
        self.tally = Tally()
        self.stored: set[EpisodeKey] = set()      # episodes this process stored, or saw stored by others
        self.references: dict[str, Reference] = {}
        self.waiting: dict[str, list[Job]] = {}
        self.ready: deque[Task] = deque()
        self.suspects: deque[Task] = deque()
        self.deaths: dict[str, int] = {}
        self.isolated: str | None = None      # ident of the task running alone, if any
        self.stop_message: str | None = None
        self.held_elsewhere: dict[str, str] = {}   # episode ident -> the claim holder, for this pass

    def run(self, jobs: list[Job]) -> None:
        """One pass over `jobs` (the unfinished episodes); those another process holds are skipped and
        listed in `held_elsewhere`."""
        self.held_elsewhere = {}
        for job in jobs:
            if job.reference_key in self.references:
                self.ready.append(self._episode_task(job))
                continue
            if job.reference_key not in self.waiting:
                stored = self.store.get_reference(job.reference_key)
                if stored is None and self.cache is not None:
                    stored = self.cache.get(job.reference_key)
                    if stored is not None:
                        self.store.put_reference(job.reference_key, stored)
                if stored is not None:
                    self.references[job.reference_key] = stored
                    self.ready.append(self._episode_task(job))
                    continue
                self.waiting[job.reference_key] = []
                self.ready.append(Task("reference", job.spec, job.reference_key, plan=job.plan))
            self.waiting[job.reference_key].append(job)
        # Once stopping, only what is already in flight is collected (and stored).
        while (self.stop_message is None and (self.ready or self.suspects)) or self.executor.in_flight():
            self._submit()
            if self.executor.in_flight():
                for task, outcome in self.executor.next_done():
                    self._handle(task, outcome)
            self.store.refresh_claims(self.claimant)

    def _episode_task(self, job: Job) -> Task:
        return Task("episode", job.spec, job.reference_key, self.references[job.reference_key],
                    job.record_path, job.index, job.plan)

    def _claimed(self, task: Task) -> bool:
        """References are never claimed (a duplicate is harmless and identical); an episode is run only
        by the process that claims it."""
        if task.kind != "episode":
            return True
        holder = self.store.claim(task.spec, self.claimant)
        if holder is not None:
            self.held_elsewhere[task.ident] = holder
        return holder is None

    def _submit(self) -> None:
        if self.isolated is not None:
            return
        if self.suspects:
            # Suspects of a crash run alone, so that a second death has exactly one possible culprit.
            if not self.executor.in_flight():
                task = self.suspects.popleft()
                self.isolated = task.ident
                self.executor.submit(task)
            return
        while self.ready and self.stop_message is None and self.executor.in_flight() < self.executor.capacity:
            task = self.ready.popleft()
            if self._claimed(task):
                self.executor.submit(task)

    def _handle(self, task: Task, outcome: Any) -> None:
        if self.isolated == task.ident:
            self.isolated = None
        if isinstance(outcome, WorkerDied):
            self.deaths[task.ident] = self.deaths.get(task.ident, 0) + 1
            if self.deaths[task.ident] < 2:
                self.suspects.append(task)
                return
            if task.kind == "reference":
                # The oracle's rollout never calls the policy: this is the machine (memory?), not a result.
                raise RunStopped(f"the worker computing the oracle reference {task.key} died twice; "
                                 f"stopping (finished episodes are kept in {self.store.path})")
            record = failed_record(task.spec, task.reference, self.custom, "worker",
                                   f"{WORKER_DIED_TWICE} while running this episode", WORKER_DIED_TWICE, task.plan)
            self._episode_done(record, kind="worker")
            return
        if task.kind == "reference":
            self._reference_done(task, outcome)
        else:
            self._episode_done(outcome, outcome["failure_kind"])

    def _reference_done(self, task: Task, reference: Reference) -> None:
        self.store.put_reference(task.key, reference)
        if self.cache is not None:
            self.cache.put(task.key, reference)
        self.references[task.key] = reference
        # Unlocked episodes go first: results land early, and in-process runs interleave ref/episode.
        self.ready.extendleft(self._episode_task(job) for job in reversed(self.waiting.pop(task.key)))

    def _episode_done(self, record: dict, kind: str | None) -> None:
        particles = record.pop("final_particles")
        invocation = None if self.invocation is None else self.invocation()
        if not self.store.put_episode(record, particles, self.claimant, invocation):
            return   # another process took over a claim of ours that looked stale, and finished first
        self.stored.add((record["family"], record["split"], int(record["instance"]), int(record["seed"])))
        self.tally.episodes += 1
        self.tally.actions += int(record["moves_done"])
        self.progress.episode(record)
        if kind in POLICY_FAILURE_KINDS:
            self.tally.policy_failures += 1
            if self.tally.policy_failures > self.max_failures and self.stop_message is None:
                self.stop_message = (
                    f"stopping: {self.tally.policy_failures} policy/action failures in this run exceed "
                    f"--max-failures {self.max_failures} (last: {record['failure_reason']}); "
                    f"finished episodes are kept in {self.store.path}")
                self.ready.clear()
                self.suspects.clear()
