"""The evaluation harness end to end: `bench run` / `bench report` through `benchmark.cli.main`.

Kept small on purpose (picker mode, family corner, one split, 1-2 instances): every episode is a real
simulation of a few seconds. The policies below are deliberately broken and are loaded by import path
(`tests.test_harness:NaNPolicy`), also inside spawned worker processes and Ray workers.
"""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from benchmark.cli import main
from benchmark.run.episode import policy_seed, without_wall_times
from benchmark.run.store import STORE_FILENAME
from policies.base import Policy, PolicyOutput
from policies.random_policy import RandomPolicy
from tasks.env import TaskSpec
from tasks.metrics import SUCCESS_ERROR_M
from tasks.primitive import PickPlace

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--families", "corner", "--splits", "seen", "--mode", "picker", "--seed", "0"]


# ---------------------------------------------------------------------------------------------------
# Broken policies
# ---------------------------------------------------------------------------------------------------
class NaNPolicy(Policy):
    """A learned policy whose network diverged: a torch layer with NaN weights (plain NaN without torch).
    Having a torch module, it also exercises the capacity measurement of `bench run` and `bench capacity`."""
    name = "nan"

    def __init__(self) -> None:
        try:
            import torch
        except ImportError:
            self._net = None
            return
        self._net = torch.nn.Linear(4, 6)          # 30 parameters, 2 * 4 * 6 = 48 FLOPs per action
        with torch.no_grad():
            self._net.weight.fill_(float("nan"))
            self._net.bias.zero_()

    def torch_module(self):
        return self._net

    def act(self, observation, env=None) -> PolicyOutput:
        if self._net is None:
            values = np.full(6, np.nan)
        else:
            import torch
            depth = torch.as_tensor(observation.depth, dtype=torch.float32)
            features = torch.stack([depth.mean(), depth.std(), depth.min(), depth.max()])[None]
            with torch.inference_mode():
                values = self._net(features)[0].double().numpy()
        return PolicyOutput(PickPlace(values[:3], values[3:]))


class RaisingPolicy(Policy):
    name = "raising"

    def act(self, observation, env=None) -> PolicyOutput:
        raise RuntimeError("the network exploded")


class OffTablePolicy(Policy):
    """Picks beyond the workspace edge (|x| <= 0.36 m): the environment refuses the action."""
    name = "off-table"

    def act(self, observation, env=None) -> PolicyOutput:
        return PolicyOutput(PickPlace(np.array([0.5, 0.0, 0.0]), np.zeros(3)))


class DyingPolicy(RandomPolicy):
    """Kills its worker process (as a segfaulting extension would) in episodes that start with the top-left
    corner (corner instance 0, not 1); elsewhere it is the random policy. Privileged only to know that."""
    name = "dying"
    privileged = True

    def act(self, observation, env=None) -> PolicyOutput:
        if env.step_index == 0 and env.current().subtask.id == "top_left":
            os._exit(3)
        return super().act(observation, env)


# ---------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------
def bench(*args: str) -> int:
    return main([str(a) for a in args])


def stored(run_dir: Path) -> dict[tuple, tuple[dict, bytes]]:
    """Every stored episode: key -> (record, particle blob), read straight from the SQLite file."""
    with sqlite3.connect(run_dir / STORE_FILENAME) as db:
        rows = db.execute("SELECT family, split, instance, seed, record_json, particles FROM episodes").fetchall()
    return {tuple(row[:4]): (json.loads(row[4]), row[5]) for row in rows}


def comparable(run_dir: Path) -> dict[tuple, tuple[dict, bytes]]:
    return {key: (without_wall_times(record), blob) for key, (record, blob) in stored(run_dir).items()}


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def jsonl_records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("oracle") / "run"
    assert bench("run", "--policy", "oracle", *SMALL, "--instances", 1, "--workers", 1, "--quiet",
                 "--record", 1, "--out", out) == 0
    return out


@pytest.fixture(scope="module")
def random_run(tmp_path_factory) -> Path:
    """The baseline that other executors, worker counts and a killed-and-resumed run must reproduce."""
    out = tmp_path_factory.mktemp("random") / "run"
    assert bench("run", "--policy", "random", *SMALL, "--instances", 2, "--workers", 1, "--quiet", "--out", out) == 0
    return out


# ---------------------------------------------------------------------------------------------------
# End to end
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_oracle_scores_100_percent(oracle_run: Path) -> None:
    (record, _), = stored(oracle_run).values()
    assert record["policy_acted"] and record["policy_steps"] == record["policy_moves_planned"] > 0
    assert record["failure_reason"] is None and record["final_error_m"] < SUCCESS_ERROR_M
    assert record["success"] and record["iou_success"] and record["final_iou"] > 0.9
    assert len(record["actions"]) == record["moves_planned"] == len(record["step_errors_m"])
    assert record["instructions"] == [a["instruction"] for a in record["actions"] if a["actor"] == "policy"]
    assert record["policy_seed"] == policy_seed(TaskSpec("corner", 0, "seen", "picker", 0))
    row, = summary(oracle_run)["rows"]
    assert (row["family"], row["split"], row["episodes"], row["successes"]) == ("corner", "seen", 1, 1)
    # Every scored move is counted under the sentence structure of the instruction it was given.
    from tasks.instructions import template_of
    given = {a["step"]: a["instruction"] for a in record["actions"] if a["actor"] == "policy"}
    structures = Counter(template_of("corner", "seen", given[m["step"]]) for m in record["move_scores"])
    by_template = summary(oracle_run)["templates"]
    assert {r["template"]: (r["moves"], r["passed"]) for r in by_template} == {t: (n, n) for t, n in structures.items()}
    assert sum(structures.values()) == record["policy_steps"] and None not in structures
    gif, = (oracle_run / "videos").glob("*.gif")
    from PIL import Image
    assert Image.open(gif).n_frames == record["moves_planned"] + 1   # after reset and after every move


@pytest.mark.slow
def test_random_scores_below_half(random_run: Path) -> None:
    row, = summary(random_run)["rows"]
    assert row["episodes"] == 2 and row["success_rate"] < 0.5
    assert summary(random_run)["throughput"]["actions_per_min"] > 0


@pytest.mark.slow
def test_report_builds_files(oracle_run: Path, tmp_path: Path, capsys) -> None:
    assert bench("report", oracle_run, "--out", tmp_path / "reports") == 0
    names = {p.name for p in (tmp_path / "reports").iterdir()}
    assert {"README.md", "table1.md", "table2.md", "table3.md", "table2.tex"} <= names
    assert "oracle" in (tmp_path / "reports" / "table2.md").read_text()


@pytest.mark.slow
def test_report_pictures_at_most_n_failed_episodes_per_cell(random_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "reports"
    assert bench("report", random_run, "--out", out, "--images", "failed", "--images-per-cell", 1) == 0
    page = (out / "index.html").read_text()
    data = page[page.index('<script id="episode-data" type="application/json">'):]
    entries = json.loads(data[data.index(">") + 1:data.index("</script>")])
    cells = {(e["family"], e["split"]) for e in entries}
    pictured = [(e["family"], e["split"]) for e in entries if e.get("pictures")]
    assert len(entries) == 2 * len(cells) and not any(e["success"] for e in entries)   # every one failed
    assert sorted(pictured) == sorted(cells)                                          # one pictured per cell
    assert bench("report", random_run, "--out", out, "--images-per-cell", 0) == 2
    assert "--images-per-cell: expected a whole number of at least 1, got '0'" in capsys.readouterr().err


@pytest.mark.slow
def test_custom_instructions_give_a_summary_and_a_report(tmp_path: Path) -> None:
    texts = ["Bring the upper left corner to the middle.", "Fold the top right corner onto the centre."]
    path = tmp_path / "instructions.jsonl"
    path.write_text("".join(json.dumps({"family": "corner", "subtask": subtask, "text": text}) + "\n"
                            for subtask, text in zip(("top_left", "top_right"), texts)))
    out = tmp_path / "run"
    assert bench("run", "--policy", "oracle", "--instructions", path, "--mode", "picker", "--instances", 1,
                 "--workers", 1, "--quiet", "--out", out) == 0
    (record, _), = stored(out).values()
    assert record["split"] == "custom" and record["instructions"] and set(record["instructions"]) <= set(texts)
    rows = summary(out)["rows"]
    assert [(r["family"], r["split"], r["episodes"], r["successes"]) for r in rows] == [("corner", "custom", 1, 1)]
    assert all(r["success_rate"] == 1.0 for r in rows)
    assert bench("report", out, "--out", tmp_path / "reports") == 0
    assert "| oracle† [R1] | — | picker | 100.0 |" in (tmp_path / "reports" / "table2.md").read_text()


# ---------------------------------------------------------------------------------------------------
# Resume, crash safety, configuration guard
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_rerun_recomputes_nothing(oracle_run: Path, capsys) -> None:
    before = stored(oracle_run)
    capsys.readouterr()
    assert bench("run", "--policy", "oracle", *SMALL, "--instances", 1, "--workers", 1, "--jsonl",
                 "--out", oracle_run) == 0
    assert jsonl_records(capsys.readouterr().out) == []     # one line per episode computed: none
    assert stored(oracle_run) == before
    with sqlite3.connect(oracle_run / STORE_FILENAME) as db:
        assert db.execute("SELECT SUM(episodes) FROM invocations").fetchone()[0] == 1


def _wait_for_a_row(run_dir: Path, table: str, process: subprocess.Popen, timeout_s: float = 120) -> None:
    """Returns once the run folder's store has a row in `table`, the process ended, or the time is up."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and process.poll() is None:
        try:
            with sqlite3.connect(run_dir / STORE_FILENAME, timeout=1) as db:
                if db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] >= 1:
                    return
        except sqlite3.OperationalError:   # the file or table does not exist yet
            pass
        time.sleep(0.05)


def _kill_after_the_first_episode(out: Path, instances: int, workers: int, before_kill=lambda pid: None):
    """Starts a random-policy run into `out` and SIGKILLs it once it has stored an episode; returns what
    `before_kill(pid)` returned, called just before the kill."""
    command = [sys.executable, "-m", "benchmark.cli", "run", "--policy", "random", *SMALL, "--instances",
               str(instances), "--workers", str(workers), "--quiet", "--out", str(out)]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for_a_row(out, "episodes", process)
        assert process.poll() is None, f"the run ended before it could be killed: {process.stderr.read()!r}"
        seen = before_kill(process.pid)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        return seen
    finally:
        if process.poll() is None:
            process.kill()


@pytest.mark.slow
def test_sigkill_then_resume_gives_every_episode_once(random_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    _kill_after_the_first_episode(out, instances=2, workers=1)
    assert len(stored(out)) == 1
    assert bench("run", "--policy", "random", *SMALL, "--instances", 2, "--workers", 1, "--quiet", "--out", out) == 0
    assert comparable(out) == comparable(random_run)
    # The killed invocation's episode and time count in the throughput as well as the resumed one's.
    with sqlite3.connect(out / STORE_FILENAME) as db:
        invocations = db.execute("SELECT episodes, wall_s FROM invocations ORDER BY id").fetchall()
    assert [episodes for episodes, _ in invocations] == [1, 1] and all(wall > 0 for _, wall in invocations)
    assert summary(out)["throughput"]["wall_s"] >= sum(wall for _, wall in invocations) - 1e-6


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status   # a zombie has exited; only its parent's reaping is left


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads the process tree from Linux's /proc")
def test_the_workers_of_a_killed_run_stop_with_it(tmp_path: Path) -> None:
    def workers_of(pid: int) -> list[int]:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        return [int(child) for child in children if "spawn_main" in Path(f"/proc/{child}/cmdline").read_text()]

    workers = _kill_after_the_first_episode(tmp_path / "run", instances=3, workers=2, before_kill=workers_of)
    assert workers, "the run had no worker processes"
    deadline = time.monotonic() + 5   # a worker polls its parent every second
    while time.monotonic() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in workers)


def test_different_config_is_refused(oracle_run: Path, capsys) -> None:
    assert bench("run", "--policy", "oracle", *SMALL, "--instances", 1, "--seed", 7, "--out", oracle_run) == 2
    error = capsys.readouterr().err
    assert "seed: 0 -> 7" in error and "different configuration" in error


# ---------------------------------------------------------------------------------------------------
# Executors
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_two_workers_give_the_same_records(random_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert bench("run", "--policy", "random", *SMALL, "--instances", 2, "--workers", 2, "--quiet", "--out", out) == 0
    assert comparable(out) == comparable(random_run)


@pytest.mark.slow
def test_ray_gives_the_same_records(random_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "run"
    assert bench("run", "--policy", "random", *SMALL, "--instances", 2, "--workers", 2, "--executor", "ray",
                 "--quiet", "--out", out) == 0
    assert comparable(out) == comparable(random_run)


@pytest.mark.slow
def test_dead_worker_is_replaced_retried_once_and_recorded(random_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert bench("run", "--policy", "tests.test_harness:DyingPolicy", *SMALL, "--instances", 2, "--workers", 2,
                 "--quiet", "--out", out) == 0
    records = comparable(out)
    killer, _ = records[("corner", "seen", 0, 0)]
    assert killer["failure_category"] == "worker died twice" and killer["failure_kind"] == "worker"
    assert not killer["success"] and killer["moves_done"] == 0
    # The other episode, possibly in flight when the pool broke, is retried and matches an undisturbed run.
    assert records[("corner", "seen", 1, 0)] == comparable(random_run)[("corner", "seen", 1, 0)]
    row, = summary(out)["rows"]
    assert row["failed_episodes"] == 1 and row["failure_reasons"] == {"worker died twice": 1}


def test_a_task_submitted_to_a_pool_that_just_broke_waits_for_the_new_pool(monkeypatch) -> None:
    """The race CI once met: a worker dies after the last result was read, and the next submit finds the
    pool broken. That task never ran, so it must reach the replacement pool, not crash the run."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    from benchmark.run import executors

    class BrokenPool:
        def __init__(self, running: list[Future]):
            self.running = running

        def submit(self, fn, task):
            raise BrokenProcessPool("a child process terminated abruptly")

        def shutdown(self, wait: bool, cancel_futures: bool) -> None:
            pass

    class WorkingPool(BrokenPool):
        def submit(self, fn, task):
            future = Future()
            future.set_result(f"ran {task}")
            return future

    died = Future()
    died.set_exception(BrokenProcessPool("a child process terminated abruptly"))
    executor = executors.ProcessExecutor.__new__(executors.ProcessExecutor)
    executor.capacity, executor._waiting = 2, []
    executor._futures, executor._pool = {died: "in flight"}, BrokenPool([died])
    monkeypatch.setattr(executor, "_new_pool", lambda: WorkingPool([]))
    executor.submit("next")                                  # meets the broken pool
    assert executor.in_flight() == 2
    outcomes = executor.next_done()                          # the broken pool's task reports the death
    assert [(task, type(result).__name__) for task, result in outcomes] == [("in flight", "WorkerDied")]
    assert executor.in_flight() == 1 and executor.next_done() == [("next", "ran next")]
    # With nothing left in the broken pool, a waiting task still gets a new one.
    executor._pool = BrokenPool([])
    executor.submit("last")
    assert executor.next_done() == [("last", "ran last")]


# ---------------------------------------------------------------------------------------------------
# Bad input: exit code 2, the accepted values in the message, no traceback
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "expected"), [
    (["--policy", "no-such-policy"], "accepted: ceiling, mirror, noisy-oracle, noop, offset, oracle, ours, ours-nograph, random, skip"),
    (["--policy", "oracle", "--families", "corner,napkin"], "'napkin'; accepted: corner, triangle, half, tshirt"),
    (["--policy", "oracle", "--splits", "seen,unseen"], "'unseen'; accepted: seen, unseen-instructions, unseen-tasks"),
    (["--policy", "oracle", "--mode", "hand"], "accepted: arm, picker"),
    (["--policy", "tests.test_harness:NoSuchPolicy"], "cannot import policy"),
    (["--policy", "oracle", "--families", ""], "unknown family (none given); accepted: corner"),
])
def test_bad_names_exit_2(args: list[str], expected: str, tmp_path: Path, capsys) -> None:
    assert bench("run", *args, "--out", tmp_path / "run") == 2
    error = capsys.readouterr().err
    assert expected in error and "Traceback" not in error
    assert not (tmp_path / "run").exists()   # refused before anything was written


def test_missing_checkpoint_exit_2(tmp_path: Path, capsys) -> None:
    assert bench("run", "--policy", "random", "--checkpoint", tmp_path / "missing.pt", "--out", tmp_path / "run") == 2
    assert "missing.pt' not found" in capsys.readouterr().err


def test_corrupt_instruction_file_names_the_line(tmp_path: Path, capsys) -> None:
    path = tmp_path / "instructions.jsonl"
    path.write_text('{"family": "corner", "subtask": "top_left", "text": "Fold the top left corner in."}\n'
                    '{"family": "corner", "subtask": "top_left", "text": \n')
    assert bench("run", "--policy", "oracle", "--instructions", path, "--out", tmp_path / "run") == 2
    error = capsys.readouterr().err
    assert f"{path}:2: invalid JSON" in error and "Traceback" not in error


def test_cli_import_is_light() -> None:
    code = ("import sys, benchmark.cli; heavy = [m for m in ('torch', 'mujoco', 'ray', 'dm_control') "
            "if m in sys.modules]; print(heavy)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert result.stdout.strip() == "[]"


def test_every_family_is_defined_and_phrased() -> None:
    """A family named in tasks/names.py has a definition (tasks/families.py) and instructions."""
    from tasks.families import FAMILIES
    from tasks.instructions import TABLE_I_COUNTS
    from tasks.names import FAMILY_IDS
    assert tuple(FAMILIES) == FAMILY_IDS == tuple(TABLE_I_COUNTS)


# ---------------------------------------------------------------------------------------------------
# Broken policies: the episode fails with its reason, the run goes on, the summary counts them
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_nan_policy_fails_episodes_and_max_failures_stops(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    args = ["run", "--policy", "tests.test_harness:NaNPolicy", *SMALL, "--instances", 2, "--workers", 1,
            "--out", out]
    assert bench(*args, "--quiet", "--max-failures", 0) == 1      # stops after the first failure
    assert "--max-failures 0" in capsys.readouterr().err
    assert len(stored(out)) == 1
    assert bench(*args, "--jsonl") == 0                            # resumes: the second episode runs too
    new, = jsonl_records(capsys.readouterr().out)
    assert new["instance"] == 1 and "final_particles" not in new
    for record, _ in stored(out).values():
        assert record["failure_kind"] == "policy" and not record["success"]
        assert record["failure_reason"].startswith("policy returned a non-finite action")
    row, = summary(out)["rows"]
    assert row["episodes"] == 2 and row["failed_episodes"] == 2 and row["failure_reasons"] == {"non-finite action": 2}
    capacity = summary(out)["capacity"]
    if NaNPolicy().torch_module() is None:
        assert capacity is None
    else:
        assert (capacity["params_total"], capacity["flops"], capacity["macs"]) == (30, 48, 24)


def test_capacity_command(capsys) -> None:
    assert bench("capacity", "--policy", "random") == 0
    assert "no learned parameters" in capsys.readouterr().out
    pytest.importorskip("torch")
    assert bench("capacity", "--policy", "tests.test_harness:NaNPolicy", "--threads", 1) == 0
    capacity = json.loads(capsys.readouterr().out)
    assert (capacity["params_total"], capacity["flops"], capacity["threads"]) == (30, 48, 1)


@pytest.mark.slow
@pytest.mark.parametrize(("policy", "kind", "reason", "category"), [
    ("RaisingPolicy", "policy", "policy raised RuntimeError: the network exploded", "policy raised RuntimeError"),
    ("OffTablePolicy", "action", "invalid action: pick point [0.5, 0.0, 0.0] is outside the workspace",
     "invalid action"),
])
def test_failing_policy_is_recorded(policy: str, kind: str, reason: str, category: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert bench("run", "--policy", f"tests.test_harness:{policy}", *SMALL, "--instances", 1, "--workers", 1,
                 "--quiet", "--out", out) == 0
    (record, _), = stored(out).values()
    assert record["failure_kind"] == kind and record["failure_reason"].startswith(reason)
    assert not record["success"] and not record["policy_acted"]
    row, = summary(out)["rows"]
    assert row["failed_episodes"] == 1 and row["failure_reasons"] == {category: 1}


# ---------------------------------------------------------------------------------------------------
# Rough edges: each a one-line message naming the path and the problem, exit 2, no traceback
# ---------------------------------------------------------------------------------------------------
class BrokenInitPolicy(Policy):
    name = "broken-init"

    def __init__(self) -> None:
        raise OSError("no GPU here")


def one_line_error(capsys, *parts: str) -> None:
    error = capsys.readouterr().err.strip()
    assert "Traceback" not in error and "\n" not in error, error
    for part in parts:
        assert part in error, (part, error)


def test_run_out_is_a_file(tmp_path: Path, capsys) -> None:
    target = tmp_path / "a-file"
    target.write_text("not a folder")
    assert bench("run", "--policy", "oracle", *SMALL, "--instances", 1, "--out", target) == 2
    one_line_error(capsys, str(target), "is a file, not a folder")
    assert target.read_text() == "not a folder"


def test_run_folder_whose_store_is_not_a_database(tmp_path: Path, capsys) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / STORE_FILENAME).write_bytes(b"these are not the bytes of an SQLite file" * 100)
    assert bench("run", "--policy", "oracle", *SMALL, "--instances", 1, "--out", run_dir) == 2
    one_line_error(capsys, str(run_dir / STORE_FILENAME), "not a usable results store")


def test_report_out_is_a_file(oracle_run: Path, tmp_path: Path, capsys) -> None:
    target = tmp_path / "report.md"
    target.write_text("mine")
    assert bench("report", oracle_run, "--out", target) == 2
    one_line_error(capsys, str(target), "is a file, not a folder")


def test_summary_with_bytes_that_are_not_utf8(oracle_run: Path, tmp_path: Path, capsys) -> None:
    run_dir = tmp_path / "copy"
    run_dir.mkdir()
    (run_dir / "summary.json").write_bytes((oracle_run / "summary.json").read_bytes().replace(b'"oracle"', b'"or\xffacle"', 1))
    assert bench("report", run_dir, "--out", tmp_path / "reports") == 2
    one_line_error(capsys, str(run_dir / "summary.json"), "not UTF-8")


def test_policy_that_cannot_be_created_names_no_checkpoint(tmp_path: Path, capsys) -> None:
    assert bench("run", "--policy", "tests.test_harness:BrokenInitPolicy", *SMALL, "--out", tmp_path / "run") == 2
    error = capsys.readouterr().err
    assert "cannot create policy 'tests.test_harness:BrokenInitPolicy' (no options): OSError: no GPU here" in error
    assert "checkpoint" not in error


@pytest.mark.slow
def test_two_runs_on_one_folder_share_the_work(random_run: Path, tmp_path: Path) -> None:
    """A second `bench run` on a folder that a first one is filling claims what is left instead of
    repeating it: every episode is computed once, both finish, and the records are the usual ones."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "benchmark.cli", "run", "--policy", "random", *SMALL, "--instances", "2",
               "--workers", "1", "--quiet", "--out", str(out)]
    first = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_a_row(out, "claims", first)
        second = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
        first_out, first_err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0 and second.returncode == 0, (first_err, second.stderr)
    computed = [int(line.split(" computed now")[0].rsplit(" ", 1)[-1])
                for line in (first_out + second.stdout).splitlines() if "computed now" in line]
    assert len(computed) == 2 and sum(computed) == 2, computed
    assert comparable(out) == comparable(random_run)
    with sqlite3.connect(out / STORE_FILENAME) as db:
        assert db.execute("SELECT COUNT(*) FROM claims").fetchone()[0] == 0
        assert db.execute("SELECT SUM(episodes) FROM invocations").fetchone()[0] == 2


def test_the_reference_cache_keys_on_the_simulator_packages(monkeypatch):
    from benchmark.run import provenance
    now = provenance.simulator_version()
    assert "mujoco." in now and "dm_control." in now
    versions = dict(provenance.simulator_packages(), mujoco="9.9.9")
    monkeypatch.setattr(provenance, "simulator_packages", lambda: versions)
    assert provenance.simulator_version() != now
