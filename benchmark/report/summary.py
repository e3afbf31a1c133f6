"""summary.json: the one file per evaluation run that reports are built from.

Every evaluation run writes one ``summary.json`` into its run folder (via :func:`write_summary`);
``bench report`` reads them back (via :func:`load_summary`, see benchmark.report.build). Rows are
aggregated from per-episode records by :func:`summary_rows`; :func:`make_summary` assembles and
validates a whole summary.

summary.json schema (version 2) — this docstring is the authoritative definition
--------------------------------------------------------------------------------

Top level (all keys required unless marked optional; extra keys are allowed and ignored)::

    schema        int        2
    policy        str        "oracle", "random", "ours", "ours-nograph", "cliport", "foldsformer", ...
    policy_options {str: any} options given with --policy-arg (empty when none)
    privileged    bool       the policy read the true simulator state (the oracle and the probe policies)
    rules         {"success": rule, "paper": rule, "iou": rule}: the rules the three counts of a row use;
                  each rule is {"name": str, "text": str, thresholds...} (tasks.metrics: MOVE_RULE,
                  PAPER_RULE, IOU_RULE); tables print the rule text from here
    checkpoint    str|null   checkpoint file the policy was loaded from (null for oracle/random)
    demos         int|null   demonstrations per family the checkpoint was trained on
    mode          str        action mode of the harness, e.g. "picker"
    config_hash   str        hash of the full evaluation configuration
    versions      {str: str} package versions, e.g. {"langfold": "0.1.0", "mujoco": "4.0.1", "python": ...}
    command       str        the command line that produced the run
    rows          [row]      one per evaluated (family, split); see below; built by summary_rows()
    capacity      obj|null   benchmark.run.capacity.Capacity.to_dict(), or null when not measured
    throughput    obj        {"episodes_per_min": float, "actions_per_min": float, "wall_s": float}
    text_encoder  str|null   (optional) name of the language encoder the policy used
    image_size    int|[int, int]|null  (optional) observation image size in pixels (H, W)
    success_classifier {"accuracy": float, "examples": int}|null  (optional) a learned policy's done
                  classifier, as its checkpoint measured it on held-out demonstration states
    edge_gnn      {"precision": float, "recall": float, "graphs": int, "edges": int}|null  (optional) the
                  frozen edge GNN of a graph policy, on held-out demonstrations' visible graphs
    templates     [template_row]  (optional) the policy's moves grouped by the sentence structure of the
                  instruction each was given; built by template_rows()

Row::

    family            str    one of FAMILY_IDS: corner, triangle, half, tshirt, trousers
    split             str    one of EPISODE_SPLITS: seen, unseen-instructions, unseen-tasks, custom
                             ("custom": a run with --instructions FILE, the user's own phrasings)
    episodes          int    >= 1, episodes counted in this cell (those whose plan gives the policy at least one move)
    successes         int    episodes that pass rules.success (the headline rule)
    success_rate      float  successes / episodes
    ci95              [lo, hi]  Wilson 95% interval of success_rate (fractions)
    paper_successes   int    episodes that pass rules.paper (the final state's mean particle error)
    paper_success_rate float paper_successes / episodes
    paper_ci95        [lo, hi]  Wilson 95% interval of paper_success_rate
    iou_successes     int    episodes that pass rules.iou (the final cloth-mask IoU vs the oracle rollout)
    iou_success_rate  float  iou_successes / episodes
    iou_ci95          [lo, hi]  Wilson 95% interval of iou_success_rate
    mean_error_m      float|null  mean final particle error over episodes that reported one
    failed_episodes   int    episodes that ended with a failure reason (counted as non-successes)
    failure_reasons   {str: int}  number of episodes per failure reason

Template row (one per family, split and sentence structure that a scored policy move was given)::

    family            str    one of FAMILY_IDS
    split             str    one of SPLITS (an instruction file's phrasings have no template)
    template          str    tasks.instructions' template, its slots unfilled: "Take {corner} and lay it on {centre}."
    moves             int    >= 1, policy moves scored by rules.success under an instruction of that structure
    passed            int    those that pass it
    pass_rate         float  passed / moves
    ci95              [lo, hi]  Wilson 95% interval of pass_rate

Rates are fractions in [0, 1]; tables print them as percentages.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from benchmark.report.stats import wilson_interval
from tasks.names import EPISODE_SPLITS, FAMILY_IDS, SPLITS

SCHEMA_VERSION = 2
SUMMARY_FILENAME = "summary.json"



class SummaryError(ValueError):
    """A summary.json (or a summary dict) does not follow the schema; the message names file and key."""


_EPISODE_KEYS = ("family", "split", "success", "paper_success", "iou_success", "final_error_m", "failure_reason")
_COUNTS = (("successes", "success_rate", "ci95", "success"),
           ("paper_successes", "paper_success_rate", "paper_ci95", "paper_success"),
           ("iou_successes", "iou_success_rate", "iou_ci95", "iou_success"))
RULE_KEYS = ("success", "paper", "iou")


def is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_bool(value: object) -> bool:
    # numpy booleans are not ``bool`` subclasses; accept them by type name to avoid a numpy import.
    return isinstance(value, bool) or type(value).__name__ == "bool_"


def summary_rows(episodes: Iterable[Mapping[str, Any]], known_failure_reasons: Iterable[str] = ()) -> list[dict]:
    """Aggregate per-episode records into summary ``rows`` (see the schema above).

    Each record needs ``family``, ``split``, ``success`` (bool), ``iou_success`` (bool),
    ``final_error_m`` (float or None) and ``failure_reason`` (str or None). An episode with a
    failure reason stays in the denominator as a non-success. ``known_failure_reasons`` are
    listed with a zero count when they did not occur, so that rows share the same keys.

    Rows are ordered by :data:`FAMILY_IDS`, then :data:`EPISODE_SPLITS`.
    """
    known = list(known_failure_reasons)
    cells: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for index, record in enumerate(episodes):
        for key in _EPISODE_KEYS:
            if key not in record:
                raise ValueError(f"episode record {index}: missing key '{key}'")
        family, split = record["family"], record["split"]
        if family not in FAMILY_IDS:
            raise ValueError(f"episode record {index}: unknown family {family!r}; expected one of {FAMILY_IDS}")
        if split not in EPISODE_SPLITS:
            raise ValueError(f"episode record {index}: unknown split {split!r}; expected one of {EPISODE_SPLITS}")
        for key in ("success", "paper_success", "iou_success"):
            if not _is_bool(record[key]):
                raise ValueError(f"episode record {index}: '{key}' must be a bool, got {record[key]!r}")
        error = record["final_error_m"]
        if error is not None and not _is_number(error):
            raise ValueError(f"episode record {index}: 'final_error_m' must be a finite number or None, got {error!r}")
        reason = record["failure_reason"]
        if reason is not None and not isinstance(reason, str):
            raise ValueError(f"episode record {index}: 'failure_reason' must be a str or None, got {reason!r}")
        cells.setdefault((family, split), []).append(record)

    rows = []
    for family in FAMILY_IDS:
        for split in EPISODE_SPLITS:
            records = cells.get((family, split))
            if not records:
                continue
            n = len(records)
            errors = [float(r["final_error_m"]) for r in records if r["final_error_m"] is not None]
            reasons = dict.fromkeys(known, 0)
            for r in records:
                if r["failure_reason"] is not None:
                    reasons[r["failure_reason"]] = reasons.get(r["failure_reason"], 0) + 1
            row: dict[str, Any] = {"family": family, "split": split, "episodes": n}
            for count_key, rate_key, ci_key, record_key in _COUNTS:
                count = sum(bool(r[record_key]) for r in records)
                row.update({count_key: count, rate_key: count / n, ci_key: list(wilson_interval(count, n))})
            rows.append(
                {
                    **row,
                    "mean_error_m": sum(errors) / len(errors) if errors else None,
                    "failed_episodes": sum(r["failure_reason"] is not None for r in records),
                    "failure_reasons": reasons,
                }
            )
    return rows


def template_rows(moves: Iterable[Mapping[str, Any]]) -> list[dict]:
    """Aggregate scored policy moves (``family``, ``split``, ``template``, ``success``) into template rows,
    ordered by family, split, then the first move seen under each template."""
    cells: dict[tuple[str, str, str], list[bool]] = {}
    for index, move in enumerate(moves):
        family, split, template = move["family"], move["split"], move["template"]
        if family not in FAMILY_IDS or split not in SPLITS or not isinstance(template, str):
            raise ValueError(f"move {index}: needs a family of {FAMILY_IDS}, a split of {SPLITS} and a template "
                             f"string; got {family!r}, {split!r}, {template!r}")
        if not _is_bool(move["success"]):
            raise ValueError(f"move {index}: 'success' must be a bool, got {move['success']!r}")
        cells.setdefault((family, split, template), []).append(bool(move["success"]))
    order = {cell: i for i, cell in enumerate(itertools.product(FAMILY_IDS, SPLITS))}
    rows = []
    for (family, split, template), passes in sorted(cells.items(), key=lambda kv: order[kv[0][:2]]):
        passed, n = sum(passes), len(passes)
        rows.append({"family": family, "split": split, "template": template, "moves": n, "passed": passed,
                     "pass_rate": passed / n, "ci95": list(wilson_interval(passed, n))})
    return rows


def make_summary(
    *,
    policy: str,
    mode: str,
    config_hash: str,
    versions: Mapping[str, str],
    command: str,
    episodes: Iterable[Mapping[str, Any]],
    throughput: Mapping[str, float],
    checkpoint: str | None = None,
    demos: int | None = None,
    capacity: Any = None,
    text_encoder: str | None = None,
    image_size: int | tuple[int, int] | None = None,
    success_classifier: Mapping[str, Any] | None = None,
    edge_gnn: Mapping[str, Any] | None = None,
    known_failure_reasons: Iterable[str] = (),
    rules: Mapping[str, Mapping[str, Any]] | None = None,
    policy_options: Mapping[str, Any] | None = None,
    privileged: bool = False,
    moves: Iterable[Mapping[str, Any]] | None = None,
) -> dict:
    """Assemble a schema-1 summary dict from per-episode records (rows via :func:`summary_rows`)."""
    summary: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "policy": policy,
        "policy_options": dict(policy_options or {}),
        "privileged": bool(privileged),
        "rules": {k: dict(v) for k, v in (rules or default_rules()).items()},
        "checkpoint": checkpoint,
        "demos": demos,
        "mode": mode,
        "config_hash": config_hash,
        "versions": dict(versions),
        "command": command,
        "rows": summary_rows(episodes, known_failure_reasons),
        # A benchmark.run.capacity.Capacity (anything with to_dict), its dict, or None: the report wing
        # reads capacity numbers, it never measures them.
        "capacity": None if capacity is None else dict(capacity.to_dict() if hasattr(capacity, "to_dict") else capacity),
        "throughput": dict(throughput),
    }
    if text_encoder is not None:
        summary["text_encoder"] = text_encoder
    if image_size is not None:
        summary["image_size"] = list(image_size) if isinstance(image_size, tuple) else image_size
    if success_classifier is not None:
        summary["success_classifier"] = dict(success_classifier)
    if edge_gnn is not None:
        summary["edge_gnn"] = dict(edge_gnn)
    if moves is not None:
        summary["templates"] = template_rows(moves)
    validate_summary(summary, "<make_summary>")
    return summary


def default_rules() -> dict[str, dict]:
    """The rules of tasks.metrics, in the form summaries record them (name, thresholds, text)."""
    from tasks.metrics import RULES
    return {key: rule.describe() for key, rule in RULES.items()}


class _Checker:
    """Key/type checks that report ``<source>: <what> at '<dotted key>'``."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> None:
        raise SummaryError(f"{self.source}: {problem} at key '{key}'")

    def get(self, mapping: Mapping[str, Any], key: str, prefix: str = "") -> Any:
        if key not in mapping:
            raise SummaryError(f"{self.source}: missing key '{prefix}{key}'")
        return mapping[key]

    def check(self, ok: bool, key: str, expected: str, value: Any) -> None:
        if not ok:
            self.fail(key, f"expected {expected}, got {value!r}")


def _check_interval(c: _Checker, value: Any, rate: float, key: str) -> None:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(_is_number(v) for v in value)
        and 0.0 <= value[0] <= value[1] <= 1.0
    )
    c.check(ok, key, "[lo, hi] with 0 <= lo <= hi <= 1", value)
    # A Wilson interval always contains the point estimate; anything else is a corrupted file.
    c.check(value[0] - 1e-9 <= rate <= value[1] + 1e-9, key, f"an interval containing the rate {rate}", value)


def _check_row(c: _Checker, row: Any, prefix: str) -> tuple[str, str]:
    c.check(isinstance(row, Mapping), prefix.rstrip("."), "an object", row)
    family = c.get(row, "family", prefix)
    c.check(family in FAMILY_IDS, prefix + "family", f"one of {FAMILY_IDS}", family)
    split = c.get(row, "split", prefix)
    c.check(split in EPISODE_SPLITS, prefix + "split", f"one of {EPISODE_SPLITS}", split)
    episodes = c.get(row, "episodes", prefix)
    c.check(is_int(episodes) and episodes >= 1, prefix + "episodes", "an integer >= 1", episodes)
    for count_key, rate_key, ci_key, _ in _COUNTS:
        count = c.get(row, count_key, prefix)
        c.check(is_int(count) and 0 <= count <= episodes, prefix + count_key, f"an integer in [0, {episodes}]", count)
        rate = c.get(row, rate_key, prefix)
        c.check(
            _is_number(rate) and abs(rate - count / episodes) < 1e-6,
            prefix + rate_key,
            f"{count}/{episodes} = {count / episodes}",
            rate,
        )
        _check_interval(c, c.get(row, ci_key, prefix), rate, prefix + ci_key)
    error = c.get(row, "mean_error_m", prefix)
    c.check(error is None or (_is_number(error) and error >= 0), prefix + "mean_error_m", "a number >= 0 or null", error)
    failed = c.get(row, "failed_episodes", prefix)
    c.check(is_int(failed) and 0 <= failed <= episodes, prefix + "failed_episodes", f"an integer in [0, {episodes}]", failed)
    reasons = c.get(row, "failure_reasons", prefix)
    c.check(
        isinstance(reasons, Mapping) and all(isinstance(k, str) and is_int(v) and v >= 0 for k, v in reasons.items()),
        prefix + "failure_reasons",
        "an object of non-negative integer counts",
        reasons,
    )
    return family, split


_COUNT = (lambda v: is_int(v) and v >= 0, "an integer >= 0")
_NUMBER = (lambda v: _is_number(v) and v >= 0, "a number >= 0")
_CAPACITY_TYPES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "params_total": _COUNT,
    "params_trainable": _COUNT,
    "params_frozen": _COUNT,
    "macs": _COUNT,
    "flops": _COUNT,
    "flops_by_op": (lambda v: isinstance(v, Mapping) and all(is_int(n) for n in v.values()), "an object of integers"),
    "latency_ms_median": _NUMBER,
    "latency_ms_p95": _NUMBER,
    "latency_calls": _COUNT,
    "warmup_calls": _COUNT,
    "threads": _COUNT,
    "compiled": (lambda v: isinstance(v, bool), "a bool"),
    "device": (lambda v: isinstance(v, str), "a string"),
}
# Must list exactly the fields of benchmark.run.capacity.Capacity (tests/test_report.py checks this).


def validate_summary(summary: Any, source: str | Path) -> None:
    """Raise :class:`SummaryError` naming ``source`` and the key when ``summary`` breaks the schema."""
    c = _Checker(str(source))
    if not isinstance(summary, Mapping):
        raise SummaryError(f"{source}: expected a JSON object at top level, got {type(summary).__name__}")
    schema = c.get(summary, "schema")
    c.check(schema == SCHEMA_VERSION and is_int(schema), "schema", f"schema version {SCHEMA_VERSION}", schema)
    policy = c.get(summary, "policy")
    c.check(isinstance(policy, str) and bool(policy), "policy", "a non-empty string", policy)
    options = c.get(summary, "policy_options")
    c.check(isinstance(options, Mapping), "policy_options", "an object", options)
    privileged = c.get(summary, "privileged")
    c.check(isinstance(privileged, bool), "privileged", "a bool", privileged)
    rules = c.get(summary, "rules")
    c.check(isinstance(rules, Mapping) and set(rules) == set(RULE_KEYS), "rules",
            f"an object with the keys {', '.join(RULE_KEYS)}", rules)
    for key in RULE_KEYS:
        rule = rules[key]
        c.check(isinstance(rule, Mapping) and isinstance(rule.get("name"), str) and isinstance(rule.get("text"), str),
                f"rules.{key}", "an object with string 'name' and 'text'", rule)
    checkpoint = c.get(summary, "checkpoint")
    c.check(checkpoint is None or isinstance(checkpoint, str), "checkpoint", "a string or null", checkpoint)
    demos = c.get(summary, "demos")
    c.check(demos is None or (is_int(demos) and demos >= 0), "demos", "an integer >= 0 or null", demos)
    for key in ("mode", "config_hash", "command"):
        value = c.get(summary, key)
        c.check(isinstance(value, str), key, "a string", value)
    versions = c.get(summary, "versions")
    c.check(
        isinstance(versions, Mapping) and all(isinstance(v, str) for v in versions.values()),
        "versions",
        "an object of version strings",
        versions,
    )

    rows = c.get(summary, "rows")
    c.check(isinstance(rows, list), "rows", "a list", rows)
    seen_cells: set[tuple[str, str]] = set()
    for index, row in enumerate(rows):
        cell = _check_row(c, row, f"rows[{index}].")
        c.check(cell not in seen_cells, f"rows[{index}]", "each (family, split) at most once", cell)
        seen_cells.add(cell)

    capacity = c.get(summary, "capacity")
    if capacity is not None:
        c.check(isinstance(capacity, Mapping), "capacity", "an object or null", capacity)
        for key, (ok, expected) in _CAPACITY_TYPES.items():
            value = c.get(capacity, key, "capacity.")
            c.check(ok(value), f"capacity.{key}", expected, value)

    throughput = c.get(summary, "throughput")
    c.check(isinstance(throughput, Mapping), "throughput", "an object", throughput)
    for key in ("episodes_per_min", "actions_per_min", "wall_s"):
        value = c.get(throughput, key, "throughput.")
        c.check(_is_number(value) and value >= 0, f"throughput.{key}", "a number >= 0", value)

    if summary.get("text_encoder") is not None:
        c.check(isinstance(summary["text_encoder"], str), "text_encoder", "a string or null", summary["text_encoder"])
    image_size = summary.get("image_size")
    if image_size is not None:
        ok = (is_int(image_size) and image_size > 0) or (
            isinstance(image_size, (list, tuple)) and len(image_size) == 2 and all(is_int(v) and v > 0 for v in image_size)
        )
        c.check(ok, "image_size", "a positive integer or [height, width]", image_size)
    for key, fractions, counts in (("success_classifier", ("accuracy",), ("examples",)),
                                   ("edge_gnn", ("precision", "recall"), ("graphs", "edges"))):
        part = summary.get(key)
        if part is None:
            continue
        c.check(isinstance(part, Mapping), key, "an object or null", part)
        for field in fractions:
            value = c.get(part, field, f"{key}.")
            c.check(_is_number(value) and 0 <= value <= 1, f"{key}.{field}", "a fraction in [0, 1]", value)
        for field in counts:
            value = c.get(part, field, f"{key}.")
            c.check(is_int(value) and value >= 0, f"{key}.{field}", "an integer >= 0", value)
    by_template = summary.get("templates")
    if by_template is not None:
        c.check(isinstance(by_template, list), "templates", "a list", by_template)
        for index, row in enumerate(by_template):
            _check_template_row(c, row, f"templates[{index}].")


def _check_template_row(c: _Checker, row: Any, prefix: str) -> None:
    c.check(isinstance(row, Mapping), prefix.rstrip("."), "an object", row)
    c.check(c.get(row, "family", prefix) in FAMILY_IDS, f"{prefix}family", f"one of {FAMILY_IDS}", row["family"])
    c.check(c.get(row, "split", prefix) in SPLITS, f"{prefix}split", f"one of {SPLITS}", row["split"])
    c.check(isinstance(c.get(row, "template", prefix), str), f"{prefix}template", "a string", row["template"])
    moves, passed = c.get(row, "moves", prefix), c.get(row, "passed", prefix)
    c.check(is_int(moves) and moves >= 1, f"{prefix}moves", "an integer >= 1", moves)
    c.check(is_int(passed) and 0 <= passed <= moves, f"{prefix}passed", f"an integer in [0, {moves}]", passed)
    rate = c.get(row, "pass_rate", prefix)
    c.check(_is_number(rate) and abs(rate - passed / moves) < 1e-9, f"{prefix}pass_rate", "passed / moves", rate)
    _check_interval(c, c.get(row, "ci95", prefix), rate, f"{prefix}ci95")


def _summary_path(run_dir: str | Path) -> Path:
    path = Path(run_dir)
    return path if path.suffix == ".json" else path / SUMMARY_FILENAME


def write_summary(run_dir: str | Path, summary: Mapping[str, Any]) -> Path:
    """Validate ``summary`` and write it as ``run_dir/summary.json``; returns the file path."""
    path = _summary_path(run_dir)
    validate_summary(summary, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # allow_nan=False: NaN/Infinity are not JSON and would break other readers. Written beside and renamed,
    # so that a reader (or a second process sharing the run folder) never sees half a file.
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    temporary.replace(path)
    return path


def load_summary(run_dir: str | Path) -> dict:
    """Read and validate ``run_dir/summary.json`` (or a path to the JSON file itself)."""
    path = _summary_path(run_dir)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {SUMMARY_FILENAME} here (is this a run folder?)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise SummaryError(f"{path}: not UTF-8 text (byte {error.start}: {error.reason})") from None
    except OSError as error:
        raise SummaryError(f"{path}: cannot read ({error.strerror or error})") from None
    try:
        summary = json.loads(text)
    except json.JSONDecodeError as error:
        raise SummaryError(f"{path}: not valid JSON ({error})") from None
    validate_summary(summary, path)
    return summary


