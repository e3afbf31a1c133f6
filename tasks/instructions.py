"""Language instructions for the five folding task families, split as in the paper's Table I.

Conventions (shared by every family):
- Positions are those of the top-down camera image: "left"/"top" are the image's left and top edge,
  not the wearer's left for garments.
- A half fold is named by the direction the moving half travels: ``left`` folds the right half
  onto the left half, ``up`` folds the bottom half onto the top half, and so on.
- A triangle sub-task ``<first>__<second>`` is one instruction that names both diagonal folds in
  order: ``first`` goes to its diagonally opposite corner, then ``second`` to its opposite.

Every sentence is rendered from a template whose slots take synonyms ("upper left", "centre"...).
Seen and unseen-tasks phrasings use the seen templates (an unseen task is a new fold described in
familiar words); unseen-instructions phrasings use a separate set of sentence structures, so they
are new sentences rather than recombined synonyms. Generation is deterministic and needs no RNG.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import string
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from tasks.families import subtask_roles
from tasks.names import CUSTOM_SPLIT, FAMILY_IDS, OPPOSITE_CORNER, POLICY_ROLE, SPLITS

# Paper Table I: instructions per family in (seen, unseen-instructions, unseen-tasks).
TABLE_I_COUNTS: dict[str, tuple[int, int, int]] = {
    "corner": (192, 48, 64), "triangle": (192, 48, 64), "half": (192, 48, 64),
    "tshirt": (96, 24, 48), "trousers": (96, 24, 48),
}

# Oracle-only sub-tasks never reach a policy, but logs and videos still need a caption.
_ORACLE_TEXT = {
    ("tshirt", "hem_to_shoulders"): "Fold the T-shirt in half from the hem up to the shoulders.",
    ("trousers", "waist_to_hem"): "Fold the trousers in half from the waist down to the hems.",
}

_VERBS = ("fold", "bring", "move")
_SYNONYMS = {"top": ("top", "upper"), "bottom": ("bottom", "lower"),
             "left": ("left", "left-hand"), "right": ("right", "right-hand")}
_CENTRE = ("the centre", "the center", "the middle")
_SQUARE_CLOTH = ("cloth", "towel", "square cloth")
_RECT_CLOTH = ("cloth", "fabric", "rectangular cloth", "piece of cloth", "rectangle of fabric")
# half sub-task -> (side that moves, side it lands on)
_HALF_SIDES = {"left": ("right", "left"), "right": ("left", "right"),
               "up": ("bottom", "top"), "down": ("top", "bottom")}
_HALF_ADVERBS = {
    "left": ("to the left", "leftwards", "towards the left", "over to the left"),
    "right": ("to the right", "rightwards", "towards the right", "over to the right"),
    "up": ("upwards", "upward", "towards the top", "from the bottom up"),
    "down": ("downwards", "downward", "towards the bottom", "from the top down"),
}


def _corner_names(corner: str, short_only: bool = False) -> tuple[str, ...]:
    vertical, horizontal = corner.split("_")
    names: list[str] = []
    for v in _SYNONYMS[vertical]:
        names += [f"the {v} {horizontal} corner", f"the {v}-{horizontal} corner"]
        if not short_only:  # too long to use twice in one triangle sentence
            names.append(f"the corner at the {v} {horizontal}")
    return tuple(names)


def _corner_places(corner: str) -> tuple[str, ...]:
    """'the top left' and its synonyms, for "fold diagonally from the top left"."""
    vertical, horizontal = corner.split("_")
    return tuple(f"the {v} {horizontal}" for v in _SYNONYMS[vertical])


def _corner_slots(sub: str) -> dict[str, tuple[str, ...]]:
    return {"verb": _VERBS, "corner": _corner_names(sub), "centre": _CENTRE, "cloth": _SQUARE_CLOTH}


def _triangle_slots(sub: str) -> dict[str, tuple[str, ...]]:
    first, second = sub.split("__")
    return {"verb": _VERBS, "cloth": _SQUARE_CLOTH,
            "first": _corner_names(first, True), "first_target": _corner_names(OPPOSITE_CORNER[first], True),
            "second": _corner_names(second, True), "second_target": _corner_names(OPPOSITE_CORNER[second], True),
            "first_from": _corner_places(first), "second_from": _corner_places(second),
            "opposite": ("the opposite corner", "the diagonally opposite corner")}


def _half_slots(sub: str) -> dict[str, tuple[str, ...]]:
    src, dst = _HALF_SIDES[sub]
    return {"verb": _VERBS, "cloth": _RECT_CLOTH, "adverb": _HALF_ADVERBS[sub],
            "src_side": _SYNONYMS[src], "dst_side": _SYNONYMS[dst],
            "from_to": (f"from {src} to {dst}", f"from the {src} to the {dst}",
                        f"from the {src} edge to the {dst} edge", f"from the {src} side to the {dst} side")}


def _tshirt_slots(sub: str) -> dict[str, tuple[str, ...]]:
    side = sub.split("_")[0]
    return {"verb": _VERBS, "garment": ("T-shirt", "shirt", "tee"), "side": _SYNONYMS[side],
            "sleeve": (f"the {side} sleeve", f"the {side}-hand sleeve", f"the sleeve on the {side}"),
            "body": ("the centre", "the center", "the middle", "the body", "the chest")}


def _trousers_slots(sub: str) -> dict[str, tuple[str, ...]]:
    src = sub.split("_")[0]
    dst = "right" if src == "left" else "left"
    return {"verb": _VERBS, "garment": ("trousers", "pants"), "side": _SYNONYMS[src],
            "src_leg": (f"the {src} leg", f"the {src}-hand leg", f"the {src} trouser leg"),
            "dst_leg": (f"the {dst} leg", f"the {dst}-hand leg", f"the {dst} trouser leg", "the other leg")}


_SLOTS = {"corner": _corner_slots, "triangle": _triangle_slots, "half": _half_slots,
          "tshirt": _tshirt_slots, "trousers": _trousers_slots}

# family -> (seen templates, unseen-instruction templates). No skeleton may appear in both lists.
_TEMPLATES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "corner": (
        ("{verb} {corner} to {centre}.", "{verb} {corner} of the {cloth} to {centre}.",
         "{verb} {corner} towards {centre} of the {cloth}.", "{verb} {corner} into {centre}."),
        ("Take {corner} and lay it on {centre}.", "Pick up {corner} and put it down at {centre}.",
         "Place {corner} over {centre} of the {cloth}.", "Make {corner} meet {centre}.")),
    "triangle": (
        ("{verb} {first} to {first_target}, then {verb} {second} to {second_target}.",
         "{verb} {first} to {opposite}, then {verb} {second} to {opposite}.",
         "Fold the {cloth} diagonally from {first_from}, then fold it diagonally from {second_from}.",
         "{verb} {first} onto {first_target} and then {second} onto {second_target}."),
        ("Make a triangle by folding {first} over to {first_target}, then do the same with {second}.",
         "First take {first} across to {first_target}; after that, take {second} across to {second_target}.",
         "Lay {first} on top of {first_target} and follow with {second} on {second_target}.",
         # Says which corner is lifted: "a diagonal starting at the bottom left" (the sentence until
         # 2026-12-24) names the crease line through that corner, which lifts one of the other two.
         "Crease the {cloth} along a diagonal by lifting {first_from} corner onto the opposite one, "
         "then along the other diagonal by lifting {second_from} corner onto its opposite.")),
    "half": (
        ("Fold the {cloth} in half {from_to}.",
         "{verb} the {src_side} half of the {cloth} onto the {dst_side} half.",
         "{verb} the {src_side} edge of the {cloth} over to the {dst_side} edge.",
         "Fold the {cloth} in half {adverb}."),
        ("Take the {src_side} side of the {cloth} and lay it over the {dst_side} side.",
         "Halve the {cloth} by folding it {adverb}.",
         "Double the {cloth} over so that its {src_side} half covers its {dst_side} half.",
         "Pick up the {src_side} edge of the {cloth} and line it up with the {dst_side} edge.")),
    "tshirt": (
        ("{verb} {sleeve} to {body}.", "{verb} the {side} sleeve of the {garment} onto {body}.",
         "{verb} {sleeve} in towards {body}.", "Fold the {garment}'s {side} sleeve over {body}."),
        ("Take {sleeve} and lay it across {body}.", "Tuck {sleeve} in over {body} of the {garment}.",
         "Pick up the sleeve on the {side} side and put it on {body}.", "Cross {sleeve} over {body}.")),
    "trousers": (
        ("{verb} {src_leg} onto {dst_leg}.", "{verb} the {side} leg of the {garment} over {dst_leg}.",
         "Fold the {garment} in half by laying {src_leg} on {dst_leg}.",
         "Fold the {garment} in half so that {src_leg} lies on {dst_leg}."),
        ("Lay {src_leg} on top of {dst_leg}.", "Take {src_leg} and cover {dst_leg} with it.",
         "Flip {src_leg} over so that it lines up with {dst_leg}.",
         "Stack the {side} leg of the {garment} onto {dst_leg}.")),
}


@dataclass(frozen=True)
class Instruction:
    family: str
    subtask: str
    split: str
    text: str


@dataclass(frozen=True)
class _Phrasing:
    """A generated instruction plus how it was made, so tests can check template separation."""
    instruction: Instruction
    template: str
    slots: tuple[tuple[str, str], ...]


class InstructionFileError(ValueError):
    """A custom instruction file could not be used; ``line`` is 1-based (0: the file as a whole)."""

    def __init__(self, path: str | os.PathLike, line: int, reason: str) -> None:
        self.path, self.line, self.reason = os.fspath(path), line, reason
        super().__init__(f"{self.path}:{line}: {reason}")

    def __reduce__(self):  # keep the exception picklable across worker processes
        return type(self), (self.path, self.line, self.reason)


def _normalise(text: str) -> str:
    return " ".join(text.lower().split())


def _check(value: object, accepted: tuple[str, ...] | list[str], what: str) -> None:
    if value not in accepted:
        raise ValueError(f"unknown {what} {value!r}; accepted: {', '.join(accepted)}")


def _render(template: str, slots: dict[str, str]) -> str:
    text = template.format(**slots)
    return text[0].upper() + text[1:]


def _template_fields(template: str) -> list[str]:
    """Slot names in order of first appearance (a slot used twice takes one value)."""
    return list(dict.fromkeys(f for _, f, _, _ in string.Formatter().parse(template) if f))


def _candidates(template: str, values: dict[str, tuple[str, ...]]) -> list[tuple[str, dict[str, str]]]:
    """Every rendering of a template: the plainest one (first synonym everywhere) first, then the
    rest in a fixed pseudo-random order (SHA-256 of the text) so that a subsample mixes synonyms."""
    fields = _template_fields(template)
    combos = [dict(zip(fields, choice)) for choice in itertools.product(*(values[f] for f in fields))]
    rendered = [(_render(template, c), c) for c in combos]
    rest = sorted(rendered[1:], key=lambda rc: hashlib.sha256(rc[0].encode()).hexdigest())
    return rendered[:1] + rest


def _subtasks_in(family: str, split: str) -> list[str]:
    """The sub-tasks whose phrasings a split holds: those the policy executes there."""
    return [sub for sub, role in subtask_roles(family).items() if role == POLICY_ROLE[split]]


@lru_cache(maxsize=None)
def _phrasings(family: str, split: str) -> tuple[_Phrasing, ...]:
    structures = templates(family, split)
    subtasks = _subtasks_in(family, split)
    per_subtask, remainder = divmod(TABLE_I_COUNTS[family][SPLITS.index(split)], len(subtasks))
    assert remainder == 0, "Table I counts divide evenly among the sub-tasks"
    out: list[_Phrasing] = []
    used: set[str] = set()
    for sub in subtasks:
        values = _SLOTS[family](sub)
        for i, template in enumerate(structures):
            # Spread the sub-task's quota over the templates, earlier templates taking any remainder.
            quota = per_subtask // len(structures) + (i < per_subtask % len(structures))
            taken = 0
            for text, slots in _candidates(template, values):
                if taken == quota:
                    break
                if _normalise(text) not in used:  # two templates may render the same sentence
                    used.add(_normalise(text))
                    out.append(_Phrasing(Instruction(family, sub, split, text), template,
                                         tuple(sorted(slots.items()))))
                    taken += 1
            if taken < quota:
                raise RuntimeError(f"template {template!r} gives only {taken} of {quota} sentences for {sub}")
    return tuple(out)


def instruction_set(family: str, split: str) -> tuple[Instruction, ...]:
    _check(family, FAMILY_IDS, "family")
    _check(split, SPLITS, "split")
    return tuple(p.instruction for p in _phrasings(family, split))


def instructions_for(family: str, subtask: str, split: str) -> tuple[Instruction, ...]:
    """The phrasings of one sub-task in one split; empty when that sub-task has none there."""
    _check(family, FAMILY_IDS, "family")
    _check(subtask, list(subtask_roles(family)), f"{family} sub-task")
    return tuple(i for i in instruction_set(family, split) if i.subtask == subtask)


def template_of(family: str, split: str, text: str) -> str | None:
    """The sentence structure (template, slots unfilled) that rendered `text` in that family and split,
    or None when `text` is none of its phrasings (an instruction file's own, an oracle-only caption)."""
    if split not in SPLITS:
        return None
    _check(family, FAMILY_IDS, "family")
    return _templates_by_text(family, split).get(_normalise(text))


@lru_cache(maxsize=None)
def _templates_by_text(family: str, split: str) -> dict[str, str]:
    return {_normalise(p.instruction.text): p.template for p in _phrasings(family, split)}


def templates(family: str, split: str) -> tuple[str, ...]:
    """The sentence structures of a family's phrasings in a split, in the order they are listed."""
    _check(family, FAMILY_IDS, "family")
    _check(split, SPLITS, "split")
    seen_templates, unseen_templates = _TEMPLATES[family]
    return unseen_templates if split == "unseen-instructions" else seen_templates


def canonical_instruction(family: str, subtask: str) -> str:
    """One fixed display string per sub-task: its first phrasing (the plainest synonyms)."""
    _check(family, FAMILY_IDS, "family")
    _check(subtask, list(subtask_roles(family)), f"{family} sub-task")
    role = subtask_roles(family)[subtask]
    if role == "oracle":
        return _ORACLE_TEXT[(family, subtask)]
    return instructions_for(family, subtask, "seen" if role == "seen" else "unseen-tasks")[0].text


_FILE_KEYS = ("family", "subtask", "text")


def _parse_line(path: str | os.PathLike, lineno: int, line: str, split: str) -> Instruction:
    def fail(reason: str) -> InstructionFileError:
        return InstructionFileError(path, lineno, reason)

    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise fail(f"invalid JSON ({exc.msg})") from None
    if not isinstance(obj, dict):
        raise fail(f"expected a JSON object with keys {', '.join(_FILE_KEYS)}, got {type(obj).__name__}")
    if missing := [k for k in _FILE_KEYS if k not in obj]:
        raise fail(f"missing key(s): {', '.join(missing)}")
    if extra := sorted(set(obj) - set(_FILE_KEYS)):
        raise fail(f"unexpected key(s): {', '.join(extra)}; allowed: {', '.join(_FILE_KEYS)}")
    for key in _FILE_KEYS:
        if not isinstance(obj[key], str):
            raise fail(f"{key!r} must be a string, got {type(obj[key]).__name__}")
    family, subtask, text = obj["family"], obj["subtask"], obj["text"]
    if not text.strip():
        raise fail("'text' is empty")
    if family not in FAMILY_IDS:
        raise fail(f"unknown family {family!r}; accepted: {', '.join(FAMILY_IDS)}")
    roles = subtask_roles(family)
    policy_subtasks = [s for s, role in roles.items() if role != "oracle"]
    if roles.get(subtask) == "oracle":
        raise fail(f"sub-task {subtask!r} of {family!r} is executed by the oracle only; "
                   f"accepted: {', '.join(policy_subtasks)}")
    if subtask not in policy_subtasks:
        raise fail(f"unknown {family} sub-task {subtask!r}; accepted: {', '.join(policy_subtasks)}")
    return Instruction(family, subtask, split, text)


def load_instruction_file(path: str | os.PathLike, split: str = CUSTOM_SPLIT) -> tuple[Instruction, ...]:
    """Read custom instructions from JSON Lines: one {"family", "subtask", "text"} object a line."""
    if not isinstance(split, str) or not split.strip():
        raise ValueError(f"split label must be a non-empty string, got {split!r}")
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise InstructionFileError(path, 0, f"cannot read file ({exc.strerror or exc})") from None
    out: list[Instruction] = []
    # Decode line by line so that a bad byte is reported with its line number.
    for lineno, chunk in enumerate(raw.split(b"\n"), start=1):
        try:
            line = chunk.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise InstructionFileError(path, lineno, "not valid UTF-8") from None
        if line.strip():
            out.append(_parse_line(path, lineno, line, split))
    if not out:  # an empty custom set would silently evaluate nothing
        raise InstructionFileError(path, 0, "file holds no instructions")
    return tuple(out)
