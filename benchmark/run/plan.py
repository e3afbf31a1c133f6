"""The episode list of a run: one job per (family, split, instance), in a fixed order.

Each episode is planned here once (who executes which move with which instruction, tasks.env.plan_episode);
the plan travels with the job to the worker, which runs the episode and the oracle's reference rollout from
it instead of planning again.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from benchmark.run.episode import reference_key
from tasks.env import PlannedStep, TaskSpec, plan_episode
from tasks.instructions import Instruction

EpisodeKey = tuple[str, str, int, int]   # (family, split, instance, seed): the store's primary key


@dataclass(frozen=True)
class Job:
    index: int                 # position in the deterministic episode order
    spec: TaskSpec
    plan: tuple[PlannedStep, ...]
    reference_key: str
    record_path: str | None    # a GIF of this episode, for the first --record K episodes

    @property
    def key(self) -> EpisodeKey:
        return episode_key(self.spec)


def episode_key(spec: TaskSpec) -> EpisodeKey:
    return spec.family, spec.split, int(spec.instance), int(spec.seed)


def episode_jobs(run_dir: Path, families: tuple[str, ...], splits: tuple[str, ...], instances: int, seed: int,
                 mode: str, record: int, custom: tuple[Instruction, ...] | None,
                 episodes: tuple[tuple[str, str, int], ...] | None = None) -> list[Job]:
    """Every (family, split, instance) of families x splits x range(instances), or the given `episodes`."""
    if episodes is None:
        episodes = tuple((f, s, i) for f in families for s in splits for i in range(instances))
    jobs: list[Job] = []
    for family, split, instance in episodes:
        spec = TaskSpec(family, instance, split, mode, seed)
        index = len(jobs)
        video = None
        if index < record:
            video = str(run_dir / "videos" / f"{family}-{split}-{instance:03d}-seed{seed}.gif")
        plan = tuple(plan_episode(spec, custom))
        jobs.append(Job(index, spec, plan, reference_key(spec, plan), video))
    return jobs
