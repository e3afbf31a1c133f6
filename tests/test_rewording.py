"""Rewording noise (training.rewording): seeded, keeps what to fold, and adds nothing of the unseen split."""
from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest

from tasks.instructions import instruction_set, instructions_for
from tasks.names import FAMILY_IDS
from training.ours import paraphrases
from training.rewording import CLOSINGS, HOLDING_CLAUSES, JOINERS, OPENINGS, PARTICLES, reword


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9'-]+", text.lower())


def _vocabulary(split: str) -> set[str]:
    return {w for family in FAMILY_IDS for i in instruction_set(family, split) for w in _words(i.text)}


def _rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(seed))


def test_rewording_is_seeded_and_changes_sentences() -> None:
    texts = [i.text for i in instruction_set("triangle", "seen")]
    first = [reword(t, _rng(3)) for t in texts]
    assert first == [reword(t, _rng(3)) for t in texts]
    assert [reword(t, _rng(4)) for t in texts] != first
    assert sum(r != t for r, t in zip(first, texts)) > len(texts) // 2


TRIANGLE = "Fold the top left corner to the bottom right corner, then fold the top right corner to the bottom left corner."


def test_rewording_without_particles_is_what_the_shipped_checkpoints_were_trained_on() -> None:
    # Written down before `particles` existed: the option must not change the other draws.
    assert [reword(TRIANGLE, _rng(seed)) for seed in (0, 2, 5)] == [
        "Fold top left corner to bottom right corner, then fold the top right corner to the bottom left corner.",
        "Fold the top left corner to the bottom right corner. Then fold the top right corner to the bottom left "
        "corner carefully.",
        "Could you fold the top left corner to the bottom right corner, then fold the top right corner to the "
        "bottom left corner?"]


def test_particles_put_up_and_down_where_they_are_not_directions() -> None:
    texts = [i.text for family in ("corner", "triangle") for i in instruction_set(family, "seen")]
    rng = _rng(6)
    reworded = [reword(t, rng, particles=True) for t in texts]
    words = [set(_words(t)) for t in reworded]
    assert sum("up" in w for w in words) > len(texts) // 20 and sum("down" in w for w in words) > len(texts) // 20
    assert any(t.startswith("Fold up the ") for t in reworded) and any(", then fold over the " in t for t in reworded)


@pytest.mark.parametrize("family", FAMILY_IDS)
@pytest.mark.parametrize("particles", [False, True])
def test_a_reworded_instruction_keeps_every_content_word_in_order(family: str, particles: bool) -> None:
    rng = _rng(0)
    for instruction in instruction_set(family, "seen"):
        content = [w for w in _words(instruction.text) if w != "the"]
        reworded = iter(_words(reword(instruction.text, rng, particles)))
        assert all(word in reworded for word in content), instruction.text   # a subsequence


def test_rewording_adds_no_word_or_sentence_of_the_unseen_instructions() -> None:
    seen, unseen = _vocabulary("seen") | _vocabulary("unseen-tasks"), _vocabulary("unseen-instructions")
    added = {w for phrase in OPENINGS + CLOSINGS + JOINERS + HOLDING_CLAUSES for w in _words(phrase)}
    added |= {w for particles in PARTICLES.values() for w in particles}
    assert not added & (unseen - seen), "rewording must not borrow the unseen split's own words"
    unseen_sentences = {" ".join(_words(i.text)) for family in FAMILY_IDS
                        for i in instruction_set(family, "unseen-instructions")}
    rng = _rng(1)
    for family in FAMILY_IDS:
        for instruction in instruction_set(family, "seen"):
            for particles in (False, True, True, False):
                reworded = reword(instruction.text, rng, particles)
                assert " ".join(_words(reworded)) not in unseen_sentences
                assert set(_words(reworded)) <= seen | added


def test_paraphrases_reword_only_the_requested_share_of_augmented_views() -> None:
    samples = [SimpleNamespace(family="corner", instruction_family="corner", subtask="top_left", instruction=text,
                               single_move=False)
               for text in [i.text for i in instructions_for("corner", "top_left", "seen")][:20]]
    plain = paraphrases(samples, 8, seed=0)
    assert paraphrases(samples, 8, seed=0, reworded=0.0) == plain
    noisy = paraphrases(samples, 8, seed=0, reworded=0.5)
    assert noisy == paraphrases(samples, 8, seed=0, reworded=0.5)
    seen = {i.text for i in instructions_for("corner", "top_left", "seen")}
    assert all(views[0] == sample.instruction for views, sample in zip(noisy, samples))
    reworded = [t for views in noisy for t in views[1:] if t not in seen]
    assert 0.3 * 7 * len(samples) < len(reworded) < 0.6 * 7 * len(samples)


@pytest.mark.parametrize("options, message", [
    ({"reworded": 1.5}, "--reworded is a fraction of the paraphrased views, between 0 and 1; got 1.5"),
    ({"reworded": 0.5, "paraphrase": False}, "--reworded rewords the paraphrased views: leave out --no-paraphrase"),
    ({"particles": True}, "--particles is a kind of rewording: give --reworded FRACTION too")])
def test_a_bad_reworded_share_is_refused_before_any_work(options: dict, message: str, tmp_path) -> None:
    from training.ours import train_ours

    with pytest.raises(ValueError, match=re.escape(message)):
        train_ours(str(tmp_path / "no-demos"), str(tmp_path / "ours.pt"), **options)
