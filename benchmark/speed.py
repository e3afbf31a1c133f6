"""`bench speed`: median wall-clock seconds per pick-and-place and per episode, and physics steps per second.

One process, one core: the numbers are what one worker of `bench run` costs. Compare medians and ratios
from the same run; these machines are noisy.
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from tasks.families import FAMILY_IDS


def run_speed(families=FAMILY_IDS, modes=("picker", "arm"), instances: int = 2, repeats: int = 1) -> list[dict]:
    from tasks.env import FoldingEnv, TaskSpec

    rows = []
    for mode in modes:
        for family in families:
            action_s, episode_s, steps, sim_wall = [], [], 0, 0.0
            for instance in range(instances):
                for _ in range(repeats):
                    env = FoldingEnv(TaskSpec(family, instance, "seen", mode))
                    started = time.perf_counter()
                    timestep = env.reset()
                    while not timestep.last():
                        timestep = env.step(env.oracle_action())
                    episode_s.append(time.perf_counter() - started)
                    for record in env.history:
                        action_s.append(record.report.wall_s)
                        steps += record.report.sim_steps
                        sim_wall += record.report.wall_s
                    env.close()
            rows.append({"family": family, "mode": mode, "actions": len(action_s),
                         "median_action_s": statistics.median(action_s),
                         "median_episode_s": statistics.median(episode_s),
                         "steps_per_s": steps / sim_wall if sim_wall else 0.0,
                         "vertices": len(env.cloth.vertices)})
    return rows


def format_speed(rows: list[dict]) -> str:
    lines = [f"{'mode':<8}{'family':<10}{'vertices':>9}{'actions':>9}{'action s (median)':>19}"
             f"{'episode s (median)':>20}{'steps/s':>9}"]
    for row in rows:
        lines.append(f"{row['mode']:<8}{row['family']:<10}{row['vertices']:>9}{row['actions']:>9}"
                     f"{row['median_action_s']:>19.3f}{row['median_episode_s']:>20.2f}{row['steps_per_s']:>9.0f}")
    by_mode: dict[str, dict[str, float]] = {}
    for row in rows:
        by_mode.setdefault(row["mode"], {})[row["family"]] = row["median_action_s"]
    for mode, medians in by_mode.items():
        towel = medians.get("corner")
        if towel:
            ratios = ", ".join(f"{f} {medians[f] / towel:.2f}x" for f in ("tshirt", "trousers") if f in medians)
            if ratios:
                lines.append(f"{mode}: garment action time relative to the towel corner fold: {ratios}")
    return "\n".join(lines)


def _oracle_episode(spec) -> float:
    """One oracle episode from reset to the last move, with an observation after every move as a
    demonstration records them, in a worker; returns its wall-clock seconds."""
    from tasks.env import oracle_rollout

    started = time.perf_counter()
    _, failure = oracle_rollout(spec, render_observations=True)
    if failure is not None:
        raise RuntimeError(f"oracle episode {spec} failed: {failure}")
    return time.perf_counter() - started


def run_throughput(workers=(1, 2), families=FAMILY_IDS, mode: str = "arm", instances: int = 4) -> list[dict]:
    """Oracle episodes per minute (what demonstration collection runs) with each worker count, over the
    same episodes (every family x `instances`, seen split), worker start-up included.

    Worker counts are measured one after the other in this call, so their ratio is the scaling on this
    machine at this moment.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from benchmark.run.executors import pin_threads
    from tasks.env import TaskSpec

    specs = [TaskSpec(family, instance, "seen", mode) for family in families for instance in range(instances)]
    rows = []
    for count in workers:
        started = time.perf_counter()
        with ProcessPoolExecutor(count, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=pin_threads) as pool:
            episode_s = list(pool.map(_oracle_episode, specs))
        wall = time.perf_counter() - started
        rows.append({"workers": count, "mode": mode, "episodes": len(specs), "wall_s": wall,
                     "episodes_per_min": 60.0 * len(specs) / wall, "median_episode_s": statistics.median(episode_s)})
    return rows


def format_throughput(rows: list[dict]) -> str:
    lines = [f"{'workers':>8}{'mode':>7}{'episodes':>10}{'wall s':>9}{'episodes/min':>14}{'episode s (median)':>20}"]
    for row in rows:
        lines.append(f"{row['workers']:>8}{row['mode']:>7}{row['episodes']:>10}{row['wall_s']:>9.1f}"
                     f"{row['episodes_per_min']:>14.1f}{row['median_episode_s']:>20.2f}")
    base = next((row for row in rows if row["workers"] == 1), None)
    if base:
        for row in rows:
            if row is not base:
                lines.append(f"{row['workers']} workers: {row['episodes_per_min'] / base['episodes_per_min']:.2f}x "
                             f"the throughput of one")
    return "\n".join(lines)


# -- pytest-benchmark results (benchmarks/, `tox -e speed`) ------------------------------------------------
REFERENCE_BENCHMARK = "test_reference_workload"


def benchmark_file(path: str | Path) -> Path:
    """A pytest-benchmark JSON file, or the newest one under a storage folder."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.rglob("*.json"), key=lambda p: p.name)
        if not found:
            raise FileNotFoundError(f"no pytest-benchmark JSON file under {path}")
        return found[-1]
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pytest-benchmark JSON file")
    return path


def benchmark_ratios(path: str | Path) -> tuple[str, dict[str, tuple[float, float]]]:
    """(cpu, {benchmark: (median seconds, median / the reference workload's median)})."""
    data = json.loads(benchmark_file(path).read_text())
    medians = {b["name"]: float(b["stats"]["median"]) for b in data["benchmarks"]}
    if REFERENCE_BENCHMARK not in medians:
        raise ValueError(f"{path} has no {REFERENCE_BENCHMARK}: ratios need the reference measured in the same run")
    reference = medians[REFERENCE_BENCHMARK]
    cpu = data.get("machine_info", {}).get("cpu", {}).get("brand_raw", "unknown CPU")
    return cpu, {name: (median, median / reference) for name, median in medians.items()}


def format_benchmark_comparison(baseline: str | Path, new: str | Path) -> str:
    """Each benchmark's median and its ratio to the reference workload, now and in the baseline. Timing
    is reported, never judged: a ratio that doubled is worth a look, not a failed build."""
    old_cpu, old = benchmark_ratios(baseline)
    new_cpu, now = benchmark_ratios(new)
    lines = [f"speed: now ({new_cpu}) against {benchmark_file(baseline)} ({old_cpu}); "
             f"ratio = median / median of {REFERENCE_BENCHMARK} in the same run",
             f"{'benchmark':<42}{'median now':>12}{'ratio now':>11}{'ratio then':>12}{'change':>9}"]
    for name in sorted(now, key=lambda n: now[n][1]):
        median, ratio = now[name]
        then = old.get(name)
        change = f"{ratio / then[1]:.2f}x" if then else "new"
        then_text = f"{then[1]:.2f}" if then else "-"
        lines.append(f"{name:<42}{1000 * median:>10.2f}ms{ratio:>11.2f}{then_text:>12}{change:>9}")
    for name in sorted(set(old) - set(now)):
        lines.append(f"{name:<42}{'not run':>12}")
    return "\n".join(lines)
