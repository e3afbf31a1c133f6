"""Test-time views for the shipped `ours`: the observation turned and shifted a few ways, one forward pass over
all of them, each view's action mapped back, and the action of the view that most others agree with.
`python views.py N <bench run arguments>` (N views; 1 = the shipped policy)."""
import sys
import numpy as np
import torch
from policies.learned.ours import modeling
from policies.shared.edge_gnn import graph_batch
from tasks.camera import visible_point_cloud
from training.samples import PlaneTransform
from benchmark.cli import main

ANGLES = [0, -6, 6, -3, 3, 0, 0, 0, -9, 9, 0, 0]
SHIFTS = [(0, 0), (0, 0), (0, 0), (4, -4), (-4, 4), (6, 6), (-6, -6), (6, -6), (0, 0), (0, 0), (-6, 6), (0, 8)]
N = int(sys.argv[1])
RADIUS_M = 0.02


def invert(t: PlaneTransform, uv: np.ndarray) -> np.ndarray:
    c, s = np.cos(t.angle_rad), np.sin(t.angle_rad)
    rotation = np.array([[c, -s], [s, c]])
    return (np.asarray(uv) - t.centre_px - np.asarray(t.shift_px)) @ rotation + t.centre_px


def predict(self, observation, pick_offset=True):
    torch.set_num_threads(self.threads)
    camera = observation.camera
    size = observation.depth.shape[0]
    transforms = [PlaneTransform(float(np.radians(a)), (float(sx), float(sy)), (size - 1) / 2)
                  for a, (sx, sy) in list(zip(ANGLES, SHIFTS))[:N]]
    table = float(camera.position[2])
    views = []
    for t in transforms:
        if t.angle_rad == 0 and t.shift_px == (0.0, 0.0):
            views.append(observation)
            continue
        depth, mask = t.warp(np.asarray(observation.depth), table), t.warp(np.asarray(observation.mask, dtype=bool), False)
        views.append(observation._replace(depth=depth, mask=mask, points=visible_point_cloud(camera, depth, mask)))
    with torch.inference_mode():
        batches = [self.inputs(v) for v in views]
        batch = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
        out = self.model(**batch)
        picks, places = self.model.choose(out, pick_offset)
        classifiers = self.model.classifiers(out["pooled"])
        two = torch.sigmoid(out["two_handed"]).mean().item()
        completes = torch.sigmoid(classifiers["completes"]).mean().item()
        success = torch.sigmoid(classifiers["success"]).mean().item()
    to_camera = camera.width / self.config.image_size
    picks = np.stack([invert(t, p) for t, p in zip(transforms, picks.double().numpy() * to_camera)])     # (N, 2, 2)
    places = np.stack([invert(t, p) for t, p in zip(transforms, places.double().numpy() * to_camera)])
    radius_px = RADIUS_M * camera.focal_px / table
    hands = 2 if two > 0.5 else 1
    points = np.concatenate([picks[:, :hands], places[:, :hands]], axis=1)     # (N, P, 2)
    close = np.linalg.norm(points[:, None] - points[None], axis=-1) < radius_px  # (N, N, P)
    score = close.sum(axis=(1, 2))
    k = int(np.argmax(score))
    pick_px, place_px = picks[k], places[k]
    depth, mask = np.asarray(observation.depth), np.asarray(observation.mask, dtype=bool)
    lift = lambda uv: modeling._in_workspace(modeling.lift_pixel(uv, depth, mask, camera))
    return modeling.Prediction(pick_px, place_px, np.stack([lift(uv) for uv in pick_px]),
                               np.stack([lift(uv) for uv in place_px]), two, completes, success)


if N > 1:
    modeling.Runtime.predict = predict
sys.exit(main(["run", "--policy", "ours", "--workers", "1", *sys.argv[2:]]))
