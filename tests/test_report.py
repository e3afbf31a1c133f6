"""Wilson intervals, summary rows, summary.json validation and the generated report files."""

from __future__ import annotations

import json
import random
import re
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from benchmark.run.capacity import Capacity
from benchmark.report.paper import PAPER_TABLE_II
from benchmark.report.build import build_reports
from benchmark.report.summary import (
    SummaryError,
    _CAPACITY_TYPES,
    load_summary,
    make_summary,
    summary_rows,
    template_rows,
    write_summary,
)
from benchmark.report.stats import wilson_interval
from tasks.names import FAMILY_IDS as FAMILIES, SPLITS

REPORT_COMMAND = "bench report runs/ours-100 runs/oracle --out reports/"


# ------------------------------------------------------------------ wilson_interval


def test_wilson_known_values() -> None:
    low, high = wilson_interval(0, 50)
    assert low == 0.0 and high == pytest.approx(0.0714, abs=1e-4)
    low, high = wilson_interval(50, 50)
    assert low == pytest.approx(0.9287, abs=1e-4) and high == 1.0
    low, high = wilson_interval(25, 50)
    assert low == pytest.approx(0.366, abs=1e-3) and high == pytest.approx(0.634, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize(
    ("successes", "n", "z", "message"),
    [(51, 50, 1.96, "exceed"), (-1, 50, 1.96, "successes"), (1, -2, 1.96, "n must"),
     (1.5, 50, 1.96, "integer"), (True, 50, 1.96, "bool"), (1, 50, 0.0, "z must")],
)
def test_wilson_rejects_bad_input(successes: object, n: object, z: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        wilson_interval(successes, n, z)  # type: ignore[arg-type]


# ------------------------------------------------------------------ summary_rows


def _episode(family: str, split: str, success: bool, iou: bool = True, error: float | None = 0.005,
             reason: str | None = None, paper: bool | None = None) -> dict:
    return {"family": family, "split": split, "success": success, "paper_success": success if paper is None else paper,
            "iou_success": iou, "final_error_m": error, "failure_reason": reason}


def test_summary_rows_counts_and_order() -> None:
    records = [
        _episode("trousers", "seen", True),
        _episode("corner", "unseen-tasks", False, iou=False, error=0.02),
        _episode("corner", "seen", True, error=0.004),
        _episode("corner", "seen", False, iou=False, error=None, reason="unstable simulation"),
        _episode("corner", "seen", True, error=0.006),
        _episode("half", "unseen-instructions", True),
    ]
    rows = summary_rows(records, known_failure_reasons=["unstable simulation", "grasp missed"])
    assert [(r["family"], r["split"]) for r in rows] == [
        ("corner", "seen"), ("corner", "unseen-tasks"), ("half", "unseen-instructions"), ("trousers", "seen"),
    ]
    corner_seen = rows[0]
    assert corner_seen["episodes"] == 3 and corner_seen["successes"] == 2
    assert corner_seen["success_rate"] == pytest.approx(2 / 3)
    assert corner_seen["ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert corner_seen["iou_successes"] == 2
    assert corner_seen["mean_error_m"] == pytest.approx(0.005)  # the None error is left out
    assert corner_seen["failed_episodes"] == 1
    assert corner_seen["failure_reasons"] == {"unstable simulation": 1, "grasp missed": 0}
    assert rows[1]["successes"] == 0 and rows[1]["failed_episodes"] == 0


def test_custom_split_follows_the_standard_splits(tmp_path: Path) -> None:
    records = [_episode("corner", "custom", True), _episode("corner", "unseen-tasks", False),
               _episode("corner", "seen", True)]
    assert [r["split"] for r in summary_rows(records)] == ["seen", "unseen-tasks", "custom"]
    run = make_summary(policy="oracle", mode="picker", config_hash="c0ffee", versions={}, command="bench run",
                       episodes=records[:1], throughput={"episodes_per_min": 1.0, "actions_per_min": 4.0, "wall_s": 60.0})
    build_reports([write_summary(tmp_path / "run", run).parent], tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    table2 = (tmp_path / "out" / "table2.md").read_text()
    custom = table2[table2.index("(custom instructions), %"):]
    assert "| oracle [R1] | — | picker | 100.0 |" in custom


def test_summary_rows_rejects_bad_records() -> None:
    with pytest.raises(ValueError, match="record 0: missing key 'paper_success'"):
        summary_rows([{"family": "corner", "split": "seen", "success": True,
                       "final_error_m": None, "failure_reason": None}])
    with pytest.raises(ValueError, match="unknown family"):
        summary_rows([_episode("towel", "seen", True)])
    with pytest.raises(ValueError, match="finite"):
        summary_rows([_episode("corner", "seen", True, error=float("nan"))])


# ------------------------------------------------------------------ synthetic runs


def _random_episodes(rng: random.Random, families: tuple[str, ...], splits: tuple[str, ...],
                     p_success: float, n: int = 50) -> list[dict]:
    episodes = []
    for family in families:
        for split in splits:
            for _ in range(n):
                success = rng.random() < p_success
                episodes.append(_episode(family, split, success, iou=success or rng.random() < 0.5,
                                         error=rng.uniform(0.001, 0.03)))
    return episodes


def _capacity() -> Capacity:
    return Capacity(params_total=53_550_000, params_trainable=40_000_000, params_frozen=13_550_000,
                    macs=17_000_000_000, flops=34_000_000_000,
                    flops_by_op={"aten.addmm": 30_000_000_000, "aten.bmm": 4_000_000_000},
                    latency_ms_median=41.5, latency_ms_p95=47.25, latency_calls=50, warmup_calls=5,
                    threads=2, compiled=False, device="cpu: test CPU")


def _write_runs(root: Path, with_capacity: bool = True) -> list[Path]:
    rng = random.Random(1234)  # local generator: no global random state
    common = {"mode": "picker", "versions": {"langfold": "0.1.0", "mujoco": "4.0.1", "python": "3.11.7"},
              "throughput": {"episodes_per_min": 10.0, "actions_per_min": 40.0, "wall_s": 300.0}}
    ours = make_summary(policy="ours", checkpoint="ckpt/ours-100.pt", demos=100, config_hash="abc123",
                        command="bench run --policy ours --demos 100", episodes=_random_episodes(rng, FAMILIES, SPLITS, 0.7),
                        capacity=_capacity() if with_capacity else None, text_encoder="all-MiniLM-L6-v2",
                        image_size=(128, 128), success_classifier={"accuracy": 0.95, "examples": 180},
                        edge_gnn={"precision": 0.994, "recall": 0.871, "graphs": 180, "edges": 124094}, **common)
    oracle = make_summary(policy="oracle", config_hash="def456", command="bench run --policy oracle",
                          episodes=_random_episodes(rng, ("corner", "triangle"), ("seen",), 1.0), **common)
    return [write_summary(root / "ours-100", ours).parent, write_summary(root / "oracle", oracle).parent]


def test_write_and_load_roundtrip(tmp_path: Path) -> None:
    run_dir = _write_runs(tmp_path)[0]
    loaded = load_summary(run_dir)
    assert loaded["schema"] == 2 and loaded["policy"] == "ours"
    assert loaded["capacity"]["flops"] == 34_000_000_000
    assert len(loaded["rows"]) == len(FAMILIES) * len(SPLITS)


def test_build_reports_writes_all_files(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")  # figures need the optional "report" extra
    run_dirs = _write_runs(tmp_path / "runs")
    out = tmp_path / "reports"
    counts = {family: {split: 10 + i for i, split in enumerate(SPLITS)} for family in FAMILIES}
    written = build_reports(run_dirs, out, REPORT_COMMAND, instruction_counts=counts)

    expected = {f"{name}.{ext}" for name in ("table1", "table2", "table3", "components") for ext in ("md", "tex")}
    expected |= {"README.md", "success_by_family.png", "latency_vs_flops.png", "index.html"}
    assert {p.name for p in written} == expected
    assert all(p.is_file() and p.stat().st_size > 0 for p in written)
    for png in ("success_by_family.png", "latency_vs_flops.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    ours = load_summary(run_dirs[0])
    corner_seen = next(r for r in ours["rows"] if (r["family"], r["split"]) == ("corner", "seen"))
    lo, hi = corner_seen["ci95"]
    table2 = (out / "table2.md").read_text()
    # The paper's layout: a block per split, percent only, n in the column head, the interval in Table II-i.
    seen = table2[table2.index("(seen instructions), %"):table2.index("(unseen instructions), %")]
    assert "| Method | Demos | Mode | corner (n=50) |" in seen
    ours_row = next(line for line in seen.splitlines() if line.startswith("| ours [R1] | 100 |"))
    assert f"| {100 * corner_seen['success_rate']:.1f} |" in ours_row and "CI" not in ours_row
    intervals = table2[table2.index("Table II-i"):]
    assert f"{corner_seen['successes']}/50: {100 * lo:.1f}–{100 * hi:.1f}" in intervals
    # ours, 100 demos, unseen tasks: the paper's row follows ours, with its 36.0 for the corner.
    unseen = table2[table2.index("(unseen tasks), %"):table2.index("Table II-i")]
    lines = unseen.splitlines()
    ours_index = next(i for i, line in enumerate(lines) if line.startswith("| ours [R1] |"))
    paper_row = lines[ours_index + 1]
    assert paper_row.startswith("| paper: Ours (full method) | 100 |")
    assert f"| {PAPER_TABLE_II['Ours (full method)']['unseen-tasks']['corner'][100]:.1f} |" in paper_row
    assert not any(line.startswith("| paper:") and "oracle" in line for line in lines)   # no paper oracle
    # No run trained ours on 1,000 demonstrations: the table says so, and quotes the paper's number.
    not_run = next(i for i, line in enumerate(lines) if line.startswith("| ours | 1000 |"))
    assert lines[not_run].count("| not run") == len(FAMILIES)
    assert lines[not_run + 1].startswith("| paper: Ours (full method) | 1000 | SoftGym |")
    assert f"| {PAPER_TABLE_II['Ours (full method)']['unseen-tasks']['corner'][1000]:.1f} |" in lines[not_run + 1]

    table1 = (out / "table1.md").read_text()
    assert "| corner | 10 | 11 | 12 | 192 | 48 | 64 |" in table1
    table3 = (out / "table3.md").read_text()
    assert "53.55" in table3 and "34.00" in table3 and "41.5 / 47.2" in table3
    assert "\\begin{tabular}" in (out / "table2.tex").read_text()

    readme = (out / "README.md").read_text()
    assert readme.count(f"Produced by: `{REPORT_COMMAND}`") >= 4  # top and under each table
    assert "abc123" in readme and "def456" in readme and str(run_dirs[0]) in readme
    assert table2.strip() in readme and table1.strip() in readme and table3.strip() in readme
    assert "## Differences from the paper" in readme
    assert "all-MiniLM-L6-v2" in readme and "128x128" in readme


def test_the_learned_components_table_shows_what_the_summaries_record(tmp_path: Path) -> None:
    run_dirs = _write_runs(tmp_path / "runs")
    build_reports(run_dirs, tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    components = (tmp_path / "out" / "components.md").read_text()
    # 171 of 180 correct: Wilson 95% interval 90.8-97.3 %; the oracle run has no such parts and no row.
    assert "| R1 | ours | 95.0 [90.8, 97.3] | 180 | 99.4 | 87.1 | 180 / 124094 |" in components
    assert "| R2 |" not in components
    assert components.strip() in (tmp_path / "out" / "README.md").read_text()


@pytest.mark.parametrize("part, value, message", [
    ("success_classifier", {"accuracy": 1.5, "examples": 10}, "success_classifier.accuracy"),
    ("success_classifier", {"accuracy": 0.5}, "missing key 'success_classifier.examples'"),
    ("edge_gnn", {"precision": 0.9, "recall": 0.8, "graphs": -1, "edges": 3}, "edge_gnn.graphs"),
    ("edge_gnn", [0.9, 0.8], "edge_gnn"),
])
def test_a_malformed_learned_component_names_its_key(tmp_path: Path, part: str, value, message: str) -> None:
    path = _write_runs(tmp_path)[0] / "summary.json"
    summary = json.loads(path.read_text())
    summary[part] = value
    path.write_text(json.dumps(summary))
    with pytest.raises(SummaryError, match=re.escape(message)):
        load_summary(path)


def test_build_reports_without_capacity(tmp_path: Path) -> None:
    run_dirs = _write_runs(tmp_path / "runs", with_capacity=False)
    written = build_reports(run_dirs, tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    assert "latency_vs_flops.png" not in {p.name for p in written}
    readme = (tmp_path / "out" / "README.md").read_text()
    assert "latency_vs_flops.png` skipped" in readme
    assert "| corner | — | — | — | 192 | 48 | 64 |" in readme


def test_missing_keys_name_file_and_key(tmp_path: Path) -> None:
    run_dir = _write_runs(tmp_path)[0]
    path = run_dir / "summary.json"
    original = json.loads(path.read_text())

    broken = dict(original)
    del broken["config_hash"]
    path.write_text(json.dumps(broken))
    with pytest.raises(SummaryError) as info:
        load_summary(run_dir)
    assert str(path) in str(info.value) and "'config_hash'" in str(info.value)
    with pytest.raises(SummaryError, match="config_hash"):
        build_reports([run_dir], tmp_path / "out", REPORT_COMMAND, instruction_counts={})

    broken = json.loads(json.dumps(original))
    del broken["rows"][2]["successes"]
    path.write_text(json.dumps(broken))
    with pytest.raises(SummaryError, match=r"rows\[2\]\.successes"):
        load_summary(run_dir)

    broken = json.loads(json.dumps(original))
    del broken["capacity"]["latency_ms_p95"]
    path.write_text(json.dumps(broken))
    with pytest.raises(SummaryError, match=r"capacity\.latency_ms_p95"):
        load_summary(run_dir)

    with pytest.raises(FileNotFoundError, match="summary.json"):
        load_summary(tmp_path / "nowhere")


def test_inconsistent_rate_is_rejected(tmp_path: Path) -> None:
    run_dir = _write_runs(tmp_path)[0]
    path = run_dir / "summary.json"
    summary = json.loads(path.read_text())
    summary["rows"][0]["success_rate"] = 0.123456
    with pytest.raises(SummaryError, match=r"rows\[0\]\.success_rate"):
        write_summary(run_dir, summary)


def test_capacity_schema_matches_dataclass() -> None:
    assert set(_CAPACITY_TYPES) == {f.name for f in fields(Capacity)}


def test_report_stats_capacity_import_without_torch() -> None:
    code = ("import sys, benchmark.report.build, benchmark.report.stats, benchmark.run.capacity; "
            "bad = [m for m in ('torch', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_privileged_policies_and_the_rules_are_marked_from_the_summary(tmp_path: Path) -> None:
    records = [_episode("corner", "seen", True, paper=False)]
    run = make_summary(policy="noisy-oracle", mode="arm", config_hash="c0ffee", versions={}, command="bench run",
                       episodes=records, throughput={"episodes_per_min": 1.0, "actions_per_min": 4.0, "wall_s": 60.0},
                       privileged=True, policy_options={"sigma_mm": "3"},
                       rules={"success": {"name": "rule-x", "text": "a made-up rule"},
                              "paper": {"name": "paper-final", "text": "the paper's"},
                              "iou": {"name": "iou-final", "text": "IoU"}})
    build_reports([write_summary(tmp_path / "run", run).parent], tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    table = (tmp_path / "out" / "table2.md").read_text()
    assert "`rule-x`: a made-up rule" in table
    headline = table[:table.index("Table II-b")]
    paper_rule = table[table.index("Table II-b"):table.index("Table II-c")]
    assert "| noisy-oracle sigma_mm=3† [R1] | — | arm | 100.0 |" in headline
    assert "| noisy-oracle sigma_mm=3† [R1] | — | arm | 0.0 |" in paper_rule   # headline and paper's rule differ


def test_grasped_keypoints_names_the_part_a_hand_took() -> None:
    """The browser's words for a grasp: the nearest named keypoint on the flat cloth, and how far it is."""
    from benchmark.episodes import grasped_keypoints
    from tasks.env import TaskSpec, draw_cloth

    cloth, _, _ = draw_cloth(TaskSpec("tshirt", 3, "unseen-tasks"))
    left, right = cloth.keypoints["left_sleeve_tip"], cloth.keypoints["right_sleeve_tip"]
    neighbour = int(np.argsort(np.linalg.norm(cloth.vertices - cloth.vertices[right], axis=1))[1])
    record = {"family": "tshirt", "instance": 3, "split": "unseen-tasks", "mode": "arm", "seed": 0,
              "stream": "eval", "actions": [{"grasped_vertices": [left]}, {"grasped_vertices": [neighbour]},
                                            {"grasped_vertices": []}]}
    first, second, third = grasped_keypoints(record)
    assert first == [{"vertex": left, "keypoint": "left_sleeve_tip", "distance_mm": 0.0}]
    assert second[0]["keypoint"] == "right_sleeve_tip" and 0.0 < second[0]["distance_mm"] < 40.0
    assert third == []


# ------------------------------------------------------------------ moves by sentence structure


def test_moves_are_counted_per_sentence_structure_and_tabled(tmp_path: Path) -> None:
    take, place = "Take {corner} and lay it on {centre}.", "Place {corner} over {centre} of the {cloth}."
    moves = ([{"family": "corner", "split": "unseen-instructions", "template": take, "success": s}
              for s in (True, True, True, False)]
             + [{"family": "corner", "split": "unseen-instructions", "template": place, "success": s}
                for s in (True, False)])
    rows = template_rows(moves)
    assert [(r["template"], r["passed"], r["moves"]) for r in rows] == [(take, 3, 4), (place, 1, 2)]
    assert rows[0]["ci95"] == pytest.approx(list(wilson_interval(3, 4)))
    summary = make_summary(policy="ours", mode="arm", config_hash="c0ffee", versions={}, command="bench run",
                           episodes=[_episode("corner", "unseen-instructions", True)], moves=moves,
                           throughput={"episodes_per_min": 1.0, "actions_per_min": 1.0, "wall_s": 1.0})
    run_dir = write_summary(tmp_path / "ours", summary).parent
    build_reports([run_dir], tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    table2 = (tmp_path / "out" / "table2.md").read_text()
    assert f"| unseen instructions | corner | {take} | 75.0 (3/4) |" in table2
    assert f"| unseen instructions | corner | {place} | 50.0 (1/2) |" in table2
    assert "\\{corner\\}" in (tmp_path / "out" / "table2.tex").read_text()


def test_a_summary_without_move_counts_has_no_structure_table(tmp_path: Path) -> None:
    build_reports(_write_runs(tmp_path / "runs"), tmp_path / "out", REPORT_COMMAND, instruction_counts={})
    assert "Table II-t" not in (tmp_path / "out" / "table2.md").read_text()


@pytest.mark.parametrize("change, message", [
    ({"passed": 5}, "templates[0].passed"),
    ({"pass_rate": 0.1}, "templates[0].pass_rate"),
    ({"split": "custom"}, "templates[0].split"),
])
def test_a_malformed_structure_row_names_its_key(tmp_path: Path, change: dict, message: str) -> None:
    moves = [{"family": "corner", "split": "seen", "template": "{verb} {corner} to {centre}.", "success": True}] * 4
    summary = make_summary(policy="ours", mode="arm", config_hash="c0ffee", versions={}, command="bench run",
                           episodes=[_episode("corner", "seen", True)], moves=moves,
                           throughput={"episodes_per_min": 1.0, "actions_per_min": 1.0, "wall_s": 1.0})
    summary["templates"][0].update(change)
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(summary))
    with pytest.raises(SummaryError, match=re.escape(message)):
        load_summary(path)
