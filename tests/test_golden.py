"""Golden outputs of the packaged checkpoints: committed observations in, committed logits and actions out.

A refactor that changes what a shipped policy does is caught here even where success rates happen not to
move. The observations (tests/golden/observations.npz) are arrays, not simulator calls, so a change in
tasks/ does not move these numbers; a retrained checkpoint does, and then its golden file must be
regenerated on purpose:

    LANGFOLD_UPDATE_GOLDEN=1 python -m pytest tests/test_golden.py
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from policies.registry import load_policy, packaged_checkpoint
from tasks.camera import CameraInfo
from tasks.specs import Observation

GOLDEN = Path(__file__).parent / "golden"
UPDATE = os.environ.get("LANGFOLD_UPDATE_GOLDEN") == "1"
# One observation per kind of step: a towel corner, a two-handed half fold, a T-shirt sleeve.
CASES = (("corner", "top_left"), ("half", "left"), ("tshirt", "right_sleeve"))   # (family, seen sub-task)


def _write_observations(path: Path) -> None:
    from tasks import suite

    arrays = {}
    for family, _ in CASES:
        env = suite.load(f"{family}/seen", instance=0, mode="picker")
        try:
            observation = env.reset().observation
        finally:
            env.close()
        arrays[f"{family}_depth"] = observation.depth
        arrays[f"{family}_mask"] = observation.mask
        arrays[f"{family}_camera"] = np.array([observation.camera.width, observation.camera.height_px,
                                               observation.camera.fovy_deg, *observation.camera.position])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def _observations() -> dict[str, Observation]:
    from tasks.camera import visible_point_cloud
    from tasks.instructions import instructions_for

    path = GOLDEN / "observations.npz"
    if UPDATE and not path.exists():
        _write_observations(path)
    arrays = np.load(path)
    observations = {}
    for family, subtask in CASES:
        instruction = instructions_for(family, subtask, "seen")[0].text
        width, height, fovy, *position = arrays[f"{family}_camera"]
        camera = CameraInfo(int(width), int(height), float(fovy), tuple(float(p) for p in position))
        depth, mask = arrays[f"{family}_depth"], arrays[f"{family}_mask"]
        observations[family] = Observation(depth, mask, visible_point_cloud(camera, depth, mask), camera, instruction)
    return observations


def _top_logits(runtime, observation: Observation, k: int = 5) -> dict[str, list]:
    """The network's five best pick and place candidates per hand: their indices and logits."""
    import torch

    with torch.inference_mode():
        out = runtime.model(**runtime.inputs(observation))
    top = {}
    for head in ("pick", "place"):
        logits = out[f"{head}_logits"][0].masked_fill(~out[f"{head}_valid"][0][None], float("-inf")).float()
        values, indices = logits.topk(k, dim=-1)
        top[f"{head}_top_candidates"] = indices.tolist()
        top[f"{head}_top_logits"] = values.numpy().round(3).tolist()
    return top


@pytest.mark.parametrize("name", ["ours", "ours-nograph"])
def test_a_packaged_checkpoint_gives_its_golden_outputs(name: str) -> None:
    from policies.learned.ours.modeling import file_sha256

    checkpoint = packaged_checkpoint(name)
    assert checkpoint is not None, f"{name} ships no checkpoint (policies/learned/ours/checkpoints/{name}.pt)"
    runtime = load_policy(name)._runtime
    results = {}
    for family, observation in _observations().items():
        p = runtime.predict(observation)
        results[family] = {"pick_px": p.pick_px.round(3).tolist(), "place_px": p.place_px.round(3).tolist(),
                           "two_handed": round(p.two_handed, 4), "completes": round(p.completes, 4),
                           "success": round(p.success, 4), **_top_logits(runtime, observation)}
    golden_file = GOLDEN / f"{name}.json"
    sha = file_sha256(checkpoint)
    if UPDATE:
        golden_file.write_text(json.dumps({"checkpoint_sha256": sha, "outputs": results}, indent=1) + "\n")
    golden = json.loads(golden_file.read_text())
    assert golden["checkpoint_sha256"] == sha, (
        f"{checkpoint} is not the checkpoint {golden_file} was made with: after retraining on purpose, "
        "regenerate it with LANGFOLD_UPDATE_GOLDEN=1 python -m pytest tests/test_golden.py")
    for family, expected in golden["outputs"].items():
        got = results[family]
        # Pixels within a hundredth of a pixel, probabilities within 1e-3: the same maths on another CPU
        # may round differently, a changed network does not stay this close.
        assert np.allclose(got["pick_px"], expected["pick_px"], atol=0.01), (family, got, expected)
        assert np.allclose(got["place_px"], expected["place_px"], atol=0.01), (family, got, expected)
        for key in ("two_handed", "completes", "success"):
            assert abs(got[key] - expected[key]) < 1e-3, (family, key, got[key], expected[key])
        for head in ("pick", "place"):
            assert got[f"{head}_top_candidates"] == expected[f"{head}_top_candidates"], (family, head)
            assert np.allclose(got[f"{head}_top_logits"], expected[f"{head}_top_logits"], atol=0.01), (family, head)
