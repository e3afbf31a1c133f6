"""`bench speed --compare`: pytest-benchmark results as ratios to the reference workload of each run."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmark.cli import main
from benchmark.speed import format_benchmark_comparison


def _results(path: Path, reference_s: float, step_s: float) -> Path:
    path.write_text(json.dumps({"machine_info": {"cpu": {"brand_raw": "Test CPU"}}, "benchmarks": [
        {"name": "test_reference_workload", "stats": {"median": reference_s}},
        {"name": "test_simulation_step", "stats": {"median": step_s}}]}))
    return path


def test_a_slower_machine_is_not_a_slower_code_but_a_slower_step_is(tmp_path: Path) -> None:
    baseline = _results(tmp_path / "old.json", 0.001, 0.002)
    slower_machine = _results(tmp_path / "machine.json", 0.002, 0.004)
    text = format_benchmark_comparison(baseline, slower_machine)
    assert "test_simulation_step" in text and "1.00x" in text.splitlines()[-1]
    slower_code = _results(tmp_path / "code.json", 0.001, 0.006)
    assert "3.00x" in format_benchmark_comparison(baseline, slower_code).splitlines()[-1]


def test_compare_reads_a_storage_folder_and_refuses_a_file_without_the_reference(tmp_path: Path, capsys) -> None:
    storage = tmp_path / "storage" / "Linux-CPython-3.11-64bit"
    storage.mkdir(parents=True)
    _results(storage / "0001_baseline.json", 0.001, 0.002)
    new = _results(tmp_path / "new.json", 0.001, 0.002)
    assert main(["speed", "--compare", str(tmp_path / "storage"), str(new)]) == 0
    (tmp_path / "bad.json").write_text(json.dumps({"benchmarks": [{"name": "x", "stats": {"median": 1.0}}]}))
    assert main(["speed", "--compare", str(new), str(tmp_path / "bad.json")]) == 2
    assert "test_reference_workload" in capsys.readouterr().err


@pytest.mark.parametrize("missing", ["nothing.json", "empty-folder"])
def test_compare_names_a_missing_input(tmp_path: Path, capsys, missing: str) -> None:
    (tmp_path / "empty-folder").mkdir()
    new = _results(tmp_path / "new.json", 0.001, 0.002)
    assert main(["speed", "--compare", str(tmp_path / missing), str(new)]) == 2
    assert missing in capsys.readouterr().err
