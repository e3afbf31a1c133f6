"""The regression suite (benchmark/regress.py): its coverage, and that the check passes when nothing
changed and fails when behaviour changes (a probe's offset, a changed friction, one perturbed weight)."""
from __future__ import annotations

import inspect
import io
import json
import platform
from pathlib import Path

import pytest
import torch

from benchmark.regress import SUITE, Case, SuitePolicy, compare, regress, run_suite, suite_policies
from benchmark.validate import PROBES
from policies.registry import packaged_checkpoint
from policies.shared.hardware import cpu_kind, same_cpu_kind, vector_width
from tasks.env import FoldingEnv, TaskSpec, plan_episode
from tasks.families import subtask_roles
from tasks.instructions import load_instruction_file
from tasks.names import FAMILY_IDS, MODES, SPLITS

TINY = (Case("arm", "picker", (("corner", "seen", 0),)),)   # one episode: the checks below, not the suite


def _planned(case: Case):
    if case.instructions is not None:
        from benchmark.regress import BASELINE_DIR

        custom = load_instruction_file(BASELINE_DIR / case.instructions)
        for family in sorted({i.family for i in custom}):
            yield family, plan_episode(TaskSpec(family, 0, "custom", case.mode, 0), custom)
        return
    for family, split, instance in case.episodes:
        yield family, plan_episode(TaskSpec(family, instance, split, case.mode, 0), None)


def test_the_suite_covers_every_subtask_both_hands_every_split_and_both_modes() -> None:
    executed, hands, splits, modes = set(), set(), set(), set()
    for case in SUITE:
        for family, plan in _planned(case):
            for step in plan:
                if step.actor == "policy":
                    executed.add((family, step.subtask.id))
                    hands.add(step.subtask.two_handed)
            modes.add(case.mode)
        splits |= {e[1] for e in case.episodes or ()} | ({"custom"} if case.instructions else set())
    wanted = {(f, s) for f in FAMILY_IDS for s, role in subtask_roles(f).items() if role != "oracle"}
    assert wanted <= executed
    assert hands == {True, False} and set(MODES) <= modes and set(SPLITS) | {"custom"} <= splits


def test_the_suite_guards_the_oracle_every_probe_and_every_packaged_checkpoint() -> None:
    labels = {p.label for p in suite_policies()}
    assert "oracle" in labels and {SuitePolicy(p.policy, p.options).label for p in PROBES} <= labels
    for name in ("ours", "ours-nograph"):
        entry = next(p for p in suite_policies() if p.policy == name)
        assert entry.checkpoint == packaged_checkpoint(name)


def _row(success: str = "1", final: str = "3.0000", moves: str = "1.0000 2.0000") -> dict[str, str]:
    return {"case": "arm", "family": "corner", "split": "seen", "instance": "0", "success": success,
            "paper_success": "1", "final_error_mm": final, "move_errors_mm": moves, "failure": ""}


def test_compare_names_each_moved_episode_and_what_moved() -> None:
    assert compare("p", [_row()], [_row(final="3.0004")]) == []          # within the tolerance
    moved = compare("p", [_row()], [_row(success="0", moves="1.0000 9.5000")])
    assert [(m.episode, m.what, m.before, m.after) for m in moved] == [
        ("arm corner/seen/0", "success", "1", "0"), ("arm corner/seen/0", "move errors (mm)", "1.0000 2.0000",
                                                      "1.0000 9.5000")]
    assert [m.what for m in compare("p", [_row()], [])] == ["missing"]


def _regress(tmp: Path, name: str, policy: SuitePolicy, **kwargs) -> tuple[int, str]:
    out = io.StringIO()
    code = regress(policies=[policy], workers=1, runs_root=str(tmp / name), baseline_dir=tmp / "baseline",
                   stdout=out, suite=TINY, **kwargs)
    return code, out.getvalue()


def test_the_check_passes_when_nothing_changed_and_fails_when_friction_changes(tmp_path: Path, monkeypatch) -> None:
    noisy = SuitePolicy("noisy-oracle", (("sigma_mm", "3"),))
    assert _regress(tmp_path, "a", noisy, update=True)[0] == 0
    code, text = _regress(tmp_path, "b", noisy)           # recomputed from scratch: bit-identical
    assert code == 0 and "as in the baseline" in text
    material = inspect.signature(FoldingEnv).parameters["scene_config"].default.material
    monkeypatch.setitem(material.__dict__, "friction", 0.5)
    code, text = _regress(tmp_path, "c", noisy)
    assert code == 1 and "REGRESSION" in text and "corner/seen/0" in text
    assert "bench regress --update --policies 'noisy-oracle sigma_mm=3'" in text and "bench show" in text
    # The same difference against a baseline made on another kind of CPU is reported, not failed.
    index = tmp_path / "baseline" / "baseline.json"
    entries = json.loads(index.read_text())
    entries[noisy.label]["cpu"] = "x86_64 another CPU"
    index.write_text(json.dumps(entries))
    code, text = _regress(tmp_path, "c", noisy)
    assert code == 0 and "expected" in text and "another CPU" in text
    # One model name at another vector width is another kind too (AVX-512 and AVX2 EPYCs simulate apart).
    if vector_width():
        entries[noisy.label]["cpu"] = f"{cpu_kind().rpartition(' [')[0]} [another-width]"
        index.write_text(json.dumps(entries))
        code, text = _regress(tmp_path, "c", noisy)
        assert code == 0 and "expected" in text and "another-width" in text


def test_a_cpu_kind_is_machine_model_and_vector_width() -> None:
    assert vector_width(frozenset({"sse4_2", "avx2", "avx512f"})) == "avx512"
    assert vector_width(frozenset({"sse4_2", "avx2", "fma"})) == "avx2" and vector_width(frozenset({"asimd"})) == ""
    assert same_cpu_kind("x86_64 AMD EPYC [avx2]", "x86_64 AMD EPYC [avx2]")
    assert not same_cpu_kind("x86_64 AMD EPYC [avx512]", "x86_64 AMD EPYC [avx2]")
    assert not same_cpu_kind("x86_64 AMD EPYC [avx2]", "x86_64 Intel(R) Xeon(R) Processor [avx2]")
    # a baseline written before the width was recorded matches on machine and model
    assert same_cpu_kind("x86_64 Intel(R) Xeon(R) Processor", "x86_64 Intel(R) Xeon(R) Processor [avx512]")
    assert cpu_kind().startswith(platform.machine())


def test_the_check_fails_for_another_offset_and_for_a_perturbed_weight(tmp_path: Path) -> None:
    runs = str(tmp_path / "runs")
    rows = {mm: run_suite(SuitePolicy("offset", (("offset_mm", mm),)), runs, 1, suite=TINY) for mm in ("30", "20")}
    assert compare("offset", rows["30"], rows["20"])
    original = packaged_checkpoint("ours-nograph")
    payload = torch.load(original, weights_only=True)
    weight = payload["state_dict"]["place_head.out.3.bias"]   # the place told its pick: (logit, offset u, offset v)
    weight[1] += 0.5                                     # half a patch: the place moves by 8 pixels
    perturbed = tmp_path / "perturbed.pt"
    torch.save(payload, perturbed)
    before = run_suite(SuitePolicy("ours-nograph", checkpoint=original), runs, 1, suite=TINY)
    after = run_suite(SuitePolicy("ours-nograph", checkpoint=str(perturbed)), runs, 1, suite=TINY)
    moved = compare("ours-nograph", before, after)
    assert moved and {m.what for m in moved} & {"move errors (mm)", "final error (mm)"}


def test_a_policy_without_a_baseline_or_with_a_new_checkpoint_fails_with_the_command_to_make_one(
        tmp_path: Path) -> None:
    code, text = _regress(tmp_path, "a", SuitePolicy("noop"))
    assert code == 1 and "NO BASELINE" in text and "bench regress --update --policies 'noop'" in text
    assert _regress(tmp_path, "a", SuitePolicy("noop"), update=True)[0] == 0
    index = tmp_path / "baseline" / "baseline.json"
    entries = json.loads(index.read_text())
    entries["noop"]["checkpoint_sha256"] = "0" * 64
    index.write_text(json.dumps(entries))
    code, text = _regress(tmp_path, "a", SuitePolicy("noop"))
    assert code == 1 and "checkpoint changed" in text


def test_the_committed_baselines_cover_the_suite() -> None:
    from benchmark.regress import BASELINE_DIR, read_baseline

    for policy in suite_policies():
        entry, rows = read_baseline(policy, BASELINE_DIR)
        assert entry is not None, f"no baseline for {policy.label}: bench regress --update --policies '{policy.label}'"
        assert len(rows) == entry["episodes"] > 0


@pytest.mark.parametrize("episodes, message", [
    ((("towel", "seen", 0),), "unknown family 'towel'"),
    ((("corner", "unseen", 0),), "unknown split 'unseen'"),
    ((("corner", "seen", -1),), "the instance must be an integer >= 0"),
    ((("corner", "seen", 0), ("corner", "seen", 0)), "names an episode twice"),
    ((), "the episode selection is empty"),
])
def test_a_bad_episode_selection_is_a_clear_error(episodes, message: str, tmp_path: Path) -> None:
    from benchmark.run.options import RunError, RunOptions
    from benchmark.run.runner import prepare

    with pytest.raises(RunError, match=message):
        prepare(RunOptions(policy="oracle", episodes=episodes, runs_root=str(tmp_path)))
