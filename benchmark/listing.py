"""`bench list`: families, sub-tasks, splits with their instruction counts, execution modes."""
from __future__ import annotations

from tasks import instructions
from tasks.families import FAMILIES
from tasks.names import FAMILY_IDS, MODES, SPLITS


def describe() -> dict:
    families = []
    for family_id in FAMILY_IDS:
        family = FAMILIES[family_id]
        # The trousers' waist-to-hem fold has a variant per side under one sub-task id: list it once.
        subtasks: dict[str, object] = {}
        for subtask in family.subtasks.values():
            subtasks.setdefault(subtask.id, subtask)
        families.append({
            "family": family_id,
            "cloth": family.cloth_kind,
            "paper_lift_m": family.lift_m,
            "rotation_deg": list(family.rotation_deg),
            # One entry per environment step: a two-handed step lists both hands' moves.
            "subtasks": [{"id": s.id, "role": s.role,
                          "steps": [[[m.pick, m.target, m.gamma] for m in step] for step in s.steps]}
                         for s in subtasks.values()],
            "instructions": {split: len(instructions.instruction_set(family_id, split)) for split in SPLITS},
        })
    return {"families": families, "splits": list(SPLITS), "modes": list(MODES)}


def format_listing(listing: dict) -> str:
    lines = [f"{'family':<10}{'cloth':<11}" + "".join(f"{s:>21}" for s in listing["splits"]), "-" * 94]
    for family in listing["families"]:
        counts = "".join(f"{family['instructions'][s]:>21}" for s in listing["splits"])
        lines.append(f"{family['family']:<10}{family['cloth']:<11}{counts}")
        for subtask in family["subtasks"]:
            moves = ", ".join(" & ".join(f"{p}->{t} (gamma {g})" for p, t, g in step) for step in subtask["steps"])
            lines.append(f"    {subtask['id']:<26}{subtask['role']:<8}{moves}")
    lines.append("")
    lines.append("modes: " + ", ".join(listing["modes"]) + "   (arm: two Kinova arms with IK, the default; picker: two floating grippers); a & b: both hands at once")
    return "\n".join(lines)
