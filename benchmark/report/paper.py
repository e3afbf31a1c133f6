"""Quotations of the paper (Deng et al.): its Tables I-III and the map from our policies to its methods.

These are the paper's numbers, not our results; every table prints them in columns marked "paper".
"""

from __future__ import annotations

#: Paper Table I: number of instructions per family and split.
PAPER_TABLE_I: dict[str, dict[str, int]] = {
    "corner": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "triangle": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "half": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "tshirt": {"seen": 96, "unseen-instructions": 24, "unseen-tasks": 48},
    "trousers": {"seen": 96, "unseen-instructions": 24, "unseen-tasks": 48},
}

#: Demonstration counts the paper trained with; paper Table II has one column for each.
PAPER_DEMOS: tuple[int, ...] = (100, 1000)


def _paper_rows(**by_family: tuple[float, float]) -> dict[str, dict[int, float]]:
    """``family=(rate with 100 demos, rate with 1000 demos)`` -> {family: {demos: rate %}}."""
    return {family: dict(zip(PAPER_DEMOS, rates)) for family, rates in by_family.items()}


#: Paper Table II: success rate in percent, [method][split][family][demos].
#: Foldsformer is conditioned on goal images, so the paper only reports its seen row.
#: The paper prints "100,0" for ours (w/o graph), corner, seen, 100 demos; read as 100.0.
PAPER_TABLE_II: dict[str, dict[str, dict[str, dict[int, float]]]] = {
    "Ours (full method)": {
        "seen": _paper_rows(corner=(100.0, 100.0), triangle=(72.0, 92.0), half=(52.0, 74.0),
                            tshirt=(86.0, 84.0), trousers=(74.0, 86.0)),
        "unseen-instructions": _paper_rows(corner=(96.0, 100.0), triangle=(80.0, 92.0), half=(40.0, 68.0),
                                           tshirt=(80.0, 80.0), trousers=(74.0, 92.0)),
        "unseen-tasks": _paper_rows(corner=(36.0, 78.0), triangle=(76.0, 88.0), half=(0.0, 0.0),
                                    tshirt=(42.0, 80.0), trousers=(0.0, 32.0)),
    },
    "Ours (w/o graph)": {
        "seen": _paper_rows(corner=(100.0, 100.0), triangle=(66.0, 84.0), half=(44.0, 56.0),
                            tshirt=(78.0, 78.0), trousers=(64.0, 88.0)),
        "unseen-instructions": _paper_rows(corner=(100.0, 100.0), triangle=(72.0, 78.0), half=(36.0, 60.0),
                                           tshirt=(86.0, 80.0), trousers=(54.0, 84.0)),
        "unseen-tasks": _paper_rows(corner=(74.0, 80.0), triangle=(50.0, 80.0), half=(0.0, 2.0),
                                    tshirt=(28.0, 76.0), trousers=(10.0, 14.0)),
    },
    "CLIPort": {
        "seen": _paper_rows(corner=(78.0, 86.0), triangle=(76.0, 78.0), half=(50.0, 56.0),
                            tshirt=(54.0, 74.0), trousers=(38.0, 46.0)),
        "unseen-instructions": _paper_rows(corner=(80.0, 90.0), triangle=(76.0, 74.0), half=(38.0, 50.0),
                                           tshirt=(56.0, 70.0), trousers=(32.0, 38.0)),
        "unseen-tasks": _paper_rows(corner=(70.0, 76.0), triangle=(70.0, 74.0), half=(0.0, 0.0),
                                    tshirt=(22.0, 46.0), trousers=(0.0, 8.0)),
    },
    "Foldsformer": {
        "seen": _paper_rows(corner=(80.0, 90.0), triangle=(52.0, 68.0), half=(16.0, 26.0),
                            tshirt=(18.0, 24.0), trousers=(8.0, 20.0)),
    },
}

#: Paper Table III as printed. Its "FLOPS(G)" column mixes conventions (docs/reference.md §5):
#: the CLIPort figure is close to a MAC count (thop), the Foldsformer figure is 2 x MACs.
#: The paper does not state the hardware of its timings (the Foldsformer time is from a GPU).
PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "Foldsformer": {"params_m": 11.6, "flops_g_as_printed": 24.58, "latency_ms": 19.0},
    "CLIPort": {"params_m": 423.19, "flops_g_as_printed": 384.37, "latency_ms": 131.0},
    "Ours (w/o graph)": {"params_m": 51.03, "flops_g_as_printed": 19.81, "latency_ms": 15.0},
    "Ours (full method)": {"params_m": 53.55, "flops_g_as_printed": 34.38, "latency_ms": 32.0},
}

#: Our policy names -> the paper's method rows. oracle and random have no paper row.
POLICY_TO_PAPER_METHOD: dict[str, str] = {
    "ours": "Ours (full method)",
    "ours-nograph": "Ours (w/o graph)",
    "cliport": "CLIPort",
    "foldsformer": "Foldsformer",
}


def paper_success(policy: str, demos: int | None, split: str, family: str) -> float | None:
    """The paper's Table II success rate (%) for our policy trained on ``demos``, or None."""
    method = POLICY_TO_PAPER_METHOD.get(policy)
    if method is None or demos is None:
        return None
    return PAPER_TABLE_II.get(method, {}).get(split, {}).get(family, {}).get(demos)
