"""Tests for tasks.instructions: Table I counts, split hygiene, wording and the custom-file loader."""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import pickle
import re
import string
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from tasks import instructions as ins
from tasks.instructions import (Instruction, InstructionFileError, canonical_instruction, instruction_set,
                                instructions_for, load_instruction_file, subtask_roles)
from tasks.names import CORNERS, FAMILY_IDS as FAMILIES, SPLITS

REPO = Path(__file__).resolve().parents[1]

# Paper Table I, written out here rather than imported so that the module cannot grade itself.
TABLE_I = {"corner": (192, 48, 64), "triangle": (192, 48, 64), "half": (192, 48, 64),
           "tshirt": (96, 24, 48), "trousers": (96, 24, 48)}

TRIANGLE_UNSEEN = {"top_right__bottom_right", "bottom_right__top_right"}
TRIANGLE_SEEN = {"top_left__top_right", "top_left__bottom_left", "top_right__top_left",
                 "bottom_left__top_left", "bottom_left__bottom_right", "bottom_right__bottom_left"}
ROLES = {
    "corner": {"top_left": "seen", "top_right": "seen", "bottom_left": "seen", "bottom_right": "unseen"},
    "triangle": {**{s: "seen" for s in TRIANGLE_SEEN}, **{s: "unseen" for s in TRIANGLE_UNSEEN}},
    "half": {"left": "seen", "right": "seen", "up": "seen", "down": "unseen"},
    "tshirt": {"right_sleeve": "seen", "left_sleeve": "unseen", "hem_to_shoulders": "oracle"},
    "trousers": {"left_fold": "seen", "right_fold": "unseen", "waist_to_hem": "oracle"},
}
PER_SUBTASK = {  # family -> per-sub-task count in (seen, unseen-instructions, unseen-tasks)
    "corner": (64, 16, 64), "triangle": (32, 8, 32), "half": (64, 16, 64),
    "tshirt": (96, 24, 48), "trousers": (96, 24, 48)}
CELLS = list(itertools.product(FAMILIES, SPLITS))


def norm(text: str) -> str:
    return " ".join(text.lower().split())


def corner_pattern(corner: str) -> str:
    vertical, horizontal = corner.split("_")
    return rf"\b{'(top|upper)' if vertical == 'top' else '(bottom|lower)'}[ -]{horizontal}\b"


def test_roles_match_the_task_table() -> None:
    assert {f: subtask_roles(f) for f in FAMILIES} == ROLES


@pytest.mark.parametrize("family,split", CELLS)
def test_set_sizes_match_table_i(family: str, split: str) -> None:
    assert len(instruction_set(family, split)) == TABLE_I[family][SPLITS.index(split)]


@pytest.mark.parametrize("family,split", CELLS)
def test_per_subtask_counts(family: str, split: str) -> None:
    role = "unseen" if split == "unseen-tasks" else "seen"
    expected = {s: PER_SUBTASK[family][SPLITS.index(split)] for s, r in ROLES[family].items() if r == role}
    assert Counter(i.subtask for i in instruction_set(family, split)) == expected
    for sub in ROLES[family]:
        assert len(instructions_for(family, sub, split)) == expected.get(sub, 0)


@pytest.mark.parametrize("family,split", CELLS)
def test_sentences_are_well_formed_and_unique(family: str, split: str) -> None:
    items = instruction_set(family, split)
    assert all(isinstance(i, Instruction) and (i.family, i.split) == (family, split) for i in items)
    for text in (i.text for i in items):
        assert text[0].isupper() and text.endswith(".") and text == " ".join(text.split()), text
    assert len({norm(i.text) for i in items}) == len(items)


@pytest.mark.parametrize("family", FAMILIES)
def test_splits_of_a_family_are_disjoint(family: str) -> None:
    sets = {s: {norm(i.text) for i in instruction_set(family, s)} for s in SPLITS}
    for a, b in itertools.combinations(SPLITS, 2):
        assert not sets[a] & sets[b], (a, b, sorted(sets[a] & sets[b])[:3])


def test_no_sentence_in_two_sets_anywhere() -> None:
    owners: dict[str, tuple[str, str]] = {}
    for family, split in CELLS:
        for i in instruction_set(family, split):
            assert owners.setdefault(norm(i.text), (family, split)) == (family, split), i.text


def template_skeleton(template: str) -> str:
    """'{verb} {corner} to {centre}.' -> '{} {} to {}.': slot names do not make a new sentence."""
    return norm("".join(lit + ("{}" if field else "") for lit, field, _, _ in string.Formatter().parse(template)))


@pytest.mark.parametrize("family", FAMILIES)
def test_unseen_instruction_templates_never_seen(family: str) -> None:
    made = {s: ins._phrasings(family, s) for s in SPLITS}
    for phrasings in made.values():  # the recorded template really produced each sentence
        assert all(ins._render(p.template, dict(p.slots)) == p.instruction.text for p in phrasings)
    seen = {template_skeleton(p.template) for p in made["seen"] + made["unseen-tasks"]}
    unseen = {template_skeleton(p.template) for p in made["unseen-instructions"]}
    assert len(unseen) >= 2 and not seen & unseen, sorted(seen & unseen)


@pytest.mark.parametrize("family", FAMILIES)
def test_template_of_names_the_structure_that_rendered_each_sentence(family: str) -> None:
    for split in SPLITS:
        for phrasing in ins._phrasings(family, split):
            text = phrasing.instruction.text
            assert ins.template_of(family, split, f"  {text.upper()} ") == phrasing.template
        assert {p.template for p in ins._phrasings(family, split)} == set(ins.templates(family, split))
    assert ins.template_of(family, "seen", "Fold it somehow.") is None
    assert ins.template_of(family, "custom", instruction_set(family, "seen")[0].text) is None


@pytest.mark.parametrize("family", FAMILIES)
def test_unseen_instructions_are_new_sentences_after_removing_synonyms(family: str) -> None:
    """Independent of the template bookkeeping: blank out every synonym the family uses and compare
    the sentences that remain. A literal 'Move' in an unseen template would equal a seen '{verb}'."""
    vocab = {v.lower() for s, r in ROLES[family].items() if r != "oracle"
             for values in ins._SLOTS[family](s).values() for v in values}
    pattern = re.compile(r"(?<![\w-])(" + "|".join(map(re.escape, sorted(vocab, key=len, reverse=True)))
                         + r")(?![\w-])")
    skeletons = {s: {pattern.sub("<>", norm(i.text)) for i in instruction_set(family, s)} for s in SPLITS}
    assert not skeletons["unseen-instructions"] & (skeletons["seen"] | skeletons["unseen-tasks"])


def mentions_ok(family: str, sub: str, text: str) -> bool:
    t = text.lower()
    if family == "corner":
        others = [c for c in CORNERS if c != sub]
        return bool(re.search(corner_pattern(sub), t)) and not any(re.search(corner_pattern(c), t) for c in others)
    if family == "triangle":  # both corners named, the first-picked one first
        first, second = (re.search(corner_pattern(c), t) for c in sub.split("__"))
        return bool(first and second and first.start() < second.start())
    if family == "half":
        # Not bare "up": "pick up" and "line it up" say nothing about the fold axis.
        vertical, horizontal = r"\b(top|upper|bottom|lower|upwards?|downwards?)\b", r"\b(left|right)"
        axis, other = (horizontal, vertical) if sub in ("left", "right") else (vertical, horizontal)
        return bool(re.search(axis, t)) and not re.search(other, t)
    side = sub.split("_")[0]
    if family == "tshirt":
        other = "right" if side == "left" else "left"
        return "sleeve" in t and bool(re.search(rf"\b{side}\b", t)) and not re.search(rf"\b{other}\b", t)
    first_side = re.search(r"\b(left|right)\b", t)  # trousers: the moving leg is named first
    return "leg" in t and bool(first_side) and first_side.group(1) == side


@pytest.mark.parametrize("family,split", CELLS)
def test_sentences_name_their_subtask_positions(family: str, split: str) -> None:
    bad = [i.text for i in instruction_set(family, split) if not mentions_ok(family, i.subtask, i.text)]
    assert not bad, bad[:5]


def test_unseen_task_phrasings_mention_position_words() -> None:
    for text in (i.text.lower() for i in instruction_set("corner", "unseen-tasks")):
        assert re.search(r"\b(bottom|lower)\b", text) and re.search(r"\bright\b", text), text
    for text in (i.text.lower() for i in instruction_set("half", "unseen-tasks")):
        assert re.search(r"\b(down|downwards?|bottom|lower)\b", text), text
    assert all("left" in i.text for i in instruction_set("tshirt", "unseen-tasks"))
    assert all("right" in i.text for i in instruction_set("trousers", "unseen-tasks"))


def test_generation_is_deterministic() -> None:
    before = {c: instruction_set(*c) for c in CELLS}
    ins._phrasings.cache_clear()
    assert {c: instruction_set(*c) for c in CELLS} == before
    # A fresh interpreter with another hash seed must give the same sentences in the same order.
    digest = hashlib.sha256("\n".join(i.text for c in CELLS for i in before[c]).encode()).hexdigest()
    code = ("import hashlib, itertools; from tasks.instructions import instruction_set; "
            "from tasks.names import FAMILY_IDS as FAMILIES, SPLITS; print(hashlib.sha256('\\n'.join("
            "i.text for c in itertools.product(FAMILIES, SPLITS) for i in instruction_set(*c)).encode()).hexdigest())")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == digest


def test_canonical_instruction() -> None:
    assert canonical_instruction("corner", "top_left") == instructions_for("corner", "top_left", "seen")[0].text
    assert canonical_instruction("half", "left") == "Fold the cloth in half from right to left."
    assert canonical_instruction("half", "down") == instructions_for("half", "down", "unseen-tasks")[0].text
    assert canonical_instruction("tshirt", "hem_to_shoulders").startswith("Fold the T-shirt in half")
    assert canonical_instruction("trousers", "waist_to_hem").endswith(".")
    assert instructions_for("tshirt", "hem_to_shoulders", "seen") == ()
    assert instructions_for("corner", "bottom_right", "seen") == ()


@pytest.mark.parametrize("call,bad", [
    (lambda: instruction_set("towel", "seen"), "towel"),
    (lambda: instruction_set("corner", "test"), "test"),
    (lambda: instructions_for("corner", "middle", "seen"), "middle"),
    (lambda: canonical_instruction("half", "sideways"), "sideways"),
    (lambda: subtask_roles("shirt"), "shirt"),
])
def test_unknown_values_are_refused_with_accepted_list(call, bad: str) -> None:
    with pytest.raises(ValueError, match=re.escape(repr(bad))) as err:
        call()
    assert "accepted:" in str(err.value)


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_loader_round_trips_a_good_file(tmp_path: Path) -> None:
    wanted = [Instruction("corner", "top_left", "mine", "Fold it to the middle, please."),
              Instruction("tshirt", "left_sleeve", "mine", "Tuck the left sleeve in.")]
    rows = [json.dumps({"family": i.family, "subtask": i.subtask, "text": i.text}) for i in wanted]
    path = write_lines(tmp_path / "custom.jsonl", ["", rows[0], "   ", rows[1], ""])
    assert load_instruction_file(path, split="mine") == tuple(wanted)
    assert load_instruction_file(str(path))[0].split == "custom"


GOOD = json.dumps({"family": "half", "subtask": "up", "text": "Fold it up."})


@pytest.mark.parametrize("bad_line,reason", [
    ("{not json", "invalid JSON"),
    ('["half", "up", "Fold it up."]', "JSON object"),
    ('{"family": "half", "subtask": "up"}', "missing key(s): text"),
    ('{"family": "half", "subtask": "up", "text": "Fold.", "lang": "en"}', "unexpected key(s): lang"),
    ('{"family": "half", "subtask": "up", "text": 3}', "'text' must be a string"),
    ('{"family": "half", "subtask": "up", "text": "  "}', "'text' is empty"),
    ('{"family": "towel", "subtask": "up", "text": "Fold."}', "unknown family 'towel'"),
    ('{"family": "half", "subtask": "sideways", "text": "Fold."}', "accepted: left, right, up, down"),
    ('{"family": "tshirt", "subtask": "hem_to_shoulders", "text": "Fold."}', "oracle only"),
])
def test_loader_refuses_malformed_lines(tmp_path: Path, bad_line: str, reason: str) -> None:
    path = write_lines(tmp_path / "bad.jsonl", [GOOD, "", bad_line, GOOD])
    with pytest.raises(InstructionFileError, match=re.escape(reason)) as err:
        load_instruction_file(path)
    assert err.value.line == 3 and str(err.value).startswith(f"{path}:3: ")


def test_loader_refuses_bad_bytes_missing_and_empty_files(tmp_path: Path) -> None:
    path = tmp_path / "bytes.jsonl"
    path.write_bytes(GOOD.encode() + b"\n\xff\xfe\n")
    with pytest.raises(InstructionFileError, match="UTF-8") as err:
        load_instruction_file(path)
    assert err.value.line == 2
    for missing_or_empty in (tmp_path / "absent.jsonl", write_lines(tmp_path / "blank.jsonl", ["", " "])):
        with pytest.raises(InstructionFileError) as err:
            load_instruction_file(missing_or_empty)
        assert err.value.line == 0 and str(missing_or_empty) in str(err.value)


def test_file_error_is_a_picklable_value_error() -> None:
    err = pickle.loads(pickle.dumps(InstructionFileError("x.jsonl", 4, "invalid JSON")))
    assert isinstance(err, ValueError) and (err.path, err.line, str(err)) == ("x.jsonl", 4, "x.jsonl:4: invalid JSON")


def test_custom_instruction_lines_are_all_evaluated_even_for_sub_tasks_the_seen_split_never_has():
    from tasks.env import TaskSpec, plan_episode
    lines = tuple(Instruction(family, subtask, "custom", f"line {k}") for k, (family, subtask) in enumerate([
        ("corner", "bottom_right"), ("half", "down"), ("half", "left"), ("half", "left"),
        ("trousers", "right_fold"), ("triangle", "top_right__bottom_right"), ("triangle", "bottom_right__top_right"),
    ]))
    used = set()
    for family in ("corner", "half", "trousers", "triangle"):
        for instance in range(4):
            plan = plan_episode(TaskSpec(family, instance, "custom", "picker"), lines)
            assert any(p.actor == "policy" for p in plan)
            used |= {(family, p.subtask.id, p.instruction) for p in plan if p.actor == "policy"}
    assert used == {(i.family, i.subtask, i.text) for i in lines}
