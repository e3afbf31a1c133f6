"""Rewording noise for training instructions: the same request, said a little differently.

The seen split has four sentence structures per family, so a network trained on them alone can learn
where a corner's name sits in the sentence instead of what the words say; an unfamiliar phrasing then
moves the words and loses the corner (docs/learned_policies.md, "Where the triangle's unseen instructions
fail"). `reword` keeps every content word of a seen phrasing and changes what a speaker adds or leaves
out around them: a polite or conversational opening, a closing adverb, dropped articles, another clause
joiner, other end punctuation. Each shifts the content words to other token positions.

With `particles`, a verb of the sentence may also take a particle ("fold up the corner", "bring over")
and the sentence may end on a clause that holds the cloth in place ("and press it down"): "up" and
"down" then occur where they are not directions, as in everyday phrasal verbs, whereas every seen
phrasing uses them only for the half fold's direction ("from the bottom up").

None of it is a sentence structure of the unseen-instructions split: the openings and closings below
name no action (no "take", "lay", "place", "make"...), and tests/test_rewording.py checks that no
reworded seen phrasing equals an unseen-instructions sentence.
"""
from __future__ import annotations

import re

import numpy as np

OPENINGS = ("Please", "Now", "Now, please,", "Okay,", "Robot,", "Go ahead and", "I want you to", "Could you")
CLOSINGS = ("please", "carefully", "for me", "now", "gently", "slowly")
JOINERS = (". Then ", "; then ", ", and then ", " and then ")

PARTICLES = {"fold": ("up", "over"), "bring": ("over",), "move": ("over",)}   # with `particles`
HOLDING_CLAUSES = ("and press it down", "and smooth it down", "and hold it down", "and press it flat")

# Each change's probability, drawn independently per reworded instruction.
P_OPENING, P_CLOSING, P_ARTICLES, P_JOINER, P_PUNCTUATION = 0.45, 0.3, 0.3, 0.4, 0.3
P_DROP_ARTICLE = 0.5   # per "the", once articles are being dropped
P_PARTICLE, P_HOLDING = 0.35, 0.3   # per verb followed by its object; per instruction without a closing

_THE = re.compile(r"\bthe\s+", flags=re.IGNORECASE)
_VERB = re.compile(r"\b(fold|bring|move)(?= the\b)", flags=re.IGNORECASE)


def reword(text: str, rng: np.random.Generator, particles: bool = False) -> str:
    """`text` with a random subset of the changes above; the words that say what to fold stay."""
    body = text.strip()
    end = body[-1] if body and body[-1] in ".!?" else ""
    body = body[:-1] if end else body
    if rng.random() < P_JOINER and ", then " in body:
        body = body.replace(", then ", JOINERS[int(rng.integers(len(JOINERS)))], 1)
    if rng.random() < P_ARTICLES:
        body = _THE.sub(lambda match: "" if rng.random() < P_DROP_ARTICLE else match.group(0), body)
    closed = rng.random() < P_CLOSING
    if closed:
        closing = CLOSINGS[int(rng.integers(len(CLOSINGS)))]
        body = f"{body}, {closing}" if closing == "please" else f"{body} {closing}"
    if rng.random() < P_OPENING:
        opening = OPENINGS[int(rng.integers(len(OPENINGS)))]
        body = f"{opening} {body[:1].lower()}{body[1:]}"
        end = "?" if opening == "Could you" else end
    if rng.random() < P_PUNCTUATION and end != "?":
        end = ("", "!")[int(rng.integers(2))]
    if particles:   # drawn after the rest, so that the changes above stay those of particles=False
        body = _with_particles(body, rng, closed)
    body = body[:1].upper() + body[1:]
    return body + end


def _with_particles(body: str, rng: np.random.Generator, closed: bool) -> str:
    def particle(match: re.Match) -> str:
        if rng.random() >= P_PARTICLE:
            return match.group(0)
        choices = PARTICLES[match.group(1).lower()]
        return f"{match.group(1)} {choices[int(rng.integers(len(choices)))]}"

    body = _VERB.sub(particle, body)
    if not closed and rng.random() < P_HOLDING:
        body = f"{body} {HOLDING_CLAUSES[int(rng.integers(len(HOLDING_CLAUSES)))]}"
    return body
