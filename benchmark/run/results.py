"""What a run amounts to: its summary.json (schema: benchmark.report.summary) and the table `bench run`
prints at the end."""
from __future__ import annotations

from collections import Counter
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

from benchmark.report.summary import make_summary, write_summary
from tasks.env import custom_subtasks
from tasks.instructions import Instruction


def throughput(invocations: list[dict]) -> dict[str, float]:
    """Over every invocation that computed episodes: a resumed run adds up its parts, and invocations that
    ran at the same time (several processes sharing the folder) count their overlap once."""
    spans = []
    for invocation in invocations:
        start = datetime.fromisoformat(invocation["started_utc"]).timestamp()
        spans.append((start, start + float(invocation["wall_s"])))
    wall, reach = 0.0, float("-inf")
    for start, end in sorted(spans):
        if end > reach:
            wall += end - max(start, reach)
            reach = end
    minutes = wall / 60.0
    return {"episodes_per_min": sum(i["episodes"] for i in invocations) / minutes if minutes else 0.0,
            "actions_per_min": sum(i["actions"] for i in invocations) / minutes if minutes else 0.0,
            "wall_s": wall}


def scored(records: list[dict]) -> list[dict]:
    """What the summary counts: episodes whose plan gives the policy at least one move (an episode the
    oracle executes alone says nothing about the policy). Failed ones stay in, as non-successes; they are
    counted by failure category (the full reason of each is in the store)."""
    return [{"family": r["family"], "split": r["split"], "success": r["success"],
             "paper_success": r["paper_success"], "iou_success": r["iou_success"],
             "final_error_m": r["final_error_m"], "failure_reason": r["failure_category"]}
            for r in records if r["policy_moves_planned"] > 0]


def scored_moves(records: list[dict]) -> list[dict]:
    """Every policy move the headline rule scored, with the sentence structure of the instruction it was
    given (tasks.instructions.template_of); an instruction file's own phrasings have none and are left out."""
    from tasks.instructions import template_of

    moves = []
    for record in records:
        given = {a["step"]: a["instruction"] for a in record["actions"] if a["actor"] == "policy"}
        for score in record["move_scores"]:
            template = template_of(record["family"], record["split"], given.get(score["step"], ""))
            if template is not None:
                moves.append({"family": record["family"], "split": record["split"], "template": template,
                              "success": score["success"]})
    return moves


def run_summary(prepared: Any, records: list[dict], invocations: list[dict], stderr: TextIO) -> tuple[dict, Path]:
    """Builds and writes the run's summary.json; what it says about the policy comes from its contract
    (policies.base.Policy.info)."""
    from tasks.scene import SceneConfig   # episodes run in the default scene: its depth image size

    options, policy = prepared.options, prepared.policy
    info = policy.info()
    summary = make_summary(
        policy=options.policy, policy_options=dict(options.policy_options), privileged=bool(policy.privileged),
        checkpoint=options.checkpoint, demos=info.demos, mode=options.mode,
        config_hash=prepared.config_hash, versions=prepared.versions, command=options.command,
        episodes=scored(records), moves=scored_moves(records), capacity=_capacity(prepared, stderr), throughput=throughput(invocations),
        text_encoder=info.text_encoder,
        image_size=SceneConfig().image_size if info.image_size is None else info.image_size,
        success_classifier=info.success_classifier, edge_gnn=info.edge_gnn)
    return summary, write_summary(prepared.run_dir, summary)


def _capacity(prepared: Any, stderr: TextIO) -> dict | None:
    """Capacity of a torch policy, measured on a real first observation of this run."""
    if prepared.policy.torch_module() is None:
        return None
    from benchmark.run.capacity import measure_policy_capacity

    try:
        return measure_policy_capacity(prepared.policy, prepared.jobs[0].spec, prepared.custom).to_dict()
    except ImportError as error:
        stderr.write(f"capacity not measured: {error}\n")
        return None


def custom_line_usage(custom: tuple[Instruction, ...], records: list[dict], instances: int) -> list[str]:
    """How many episodes each line of an instruction file produced; a line that produced none is named."""
    used: dict[tuple[str, str], int] = {}
    for record in records:
        for text in set(record["instructions"]):
            used[(record["family"], text)] = used.get((record["family"], text), 0) + 1
    lines = ["instruction file: episodes per line"]
    unused = 0
    for number, line in enumerate(custom, start=1):
        count = used.get((line.family, line.text), 0)
        unused += count == 0
        lines.append(f"  line {number} ({line.family}/{line.subtask}): {count} episode{'s' * (count != 1)}"
                     f"{'  <- not evaluated' if count == 0 else ''}")
    if unused:
        # plan_episode cycles through a family's covered sub-tasks, then through each one's lines.
        lines_per_subtask = Counter((i.family, i.subtask) for i in custom)
        needed = max(len(custom_subtasks(family, custom)) * count for (family, _), count in lines_per_subtask.items())
        lines.append(f"warning: {unused} line(s) produced no episode; --instances {needed} evaluates every line "
                     f"(now {instances})")
    return lines


def format_results(prepared: Any, records: list[dict], summary: dict, computed: int, summary_path: Path) -> str:
    rules = summary["rules"]
    lines = [f"run {prepared.run_dir}: {len(records)}/{len(prepared.jobs)} episodes, {computed} computed now",
             f"success: {rules['success']['name']} ({rules['success']['text']}); paper: {rules['paper']['text']}"]
    iou = f"IoU>{rules['iou']['iou']:g}"
    header = (f"{'family':<10}{'split':<21}{'episodes':>8}{'success':>9}  {'95% CI':<15}{'paper':>8}{iou:>8}"
              f"{'error m':>9}{'failed':>7}")
    lines += [header, "-" * len(header)]
    for row in summary["rows"]:
        low, high = row["ci95"]
        error = "—" if row["mean_error_m"] is None else f"{row['mean_error_m']:.4f}"
        lines.append(f"{row['family']:<10}{row['split']:<21}{row['episodes']:>8}{100 * row['success_rate']:>8.1f}%  "
                     f"[{100 * low:5.1f},{100 * high:5.1f}]  {100 * row['paper_success_rate']:>7.1f}%"
                     f"{100 * row['iou_success_rate']:>7.1f}%{error:>9}"
                     f"{row['failed_episodes']:>7}")
        for reason, count in sorted(row["failure_reasons"].items()):
            lines.append(f"{'':<31}failed: {count} x {reason}")
    if prepared.custom is not None:
        lines += custom_line_usage(prepared.custom, records, prepared.options.instances)
    rate = summary["throughput"]
    lines.append(f"throughput: {rate['episodes_per_min']:.2f} episodes/min, {rate['actions_per_min']:.2f} "
                 f"actions/min, wall {rate['wall_s']:.1f} s")
    lines.append(f"summary: {summary_path}")
    run_dir = summary_path.parent
    lines.append(f"results: {run_dir} (episodes in {run_dir / 'results.sqlite'}); look at them: "
                 f"bench report {run_dir} --out reports/ and open reports/index.html")
    return "\n".join(lines)
