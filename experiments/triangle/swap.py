"""Triangle second fold, offline, where both second corners are seen: does the pick follow the words?
The same image under the canonical sentence naming either remaining corner as the second."""
import sys
import numpy as np
from policies.learned.ours.configuration import OursPolicy, OursNoGraphPolicy
from tasks.camera import visible_point_cloud
from tasks.specs import Observation
from training.demos import read_demonstrations
from training.samples import samples_of, is_validation
cls = OursPolicy if sys.argv[1] == "ours" else OursNoGraphPolicy
runtime = cls.from_checkpoint(sys.argv[2] if len(sys.argv) > 2 else str(cls.default_checkpoint()), threads=2)._runtime
OPP = {"top_left": "bottom_right", "bottom_right": "top_left", "top_right": "bottom_left", "bottom_left": "top_right"}
say = lambda c: c.replace("_", " ")
counts = {}
for demo in read_demonstrations("data/demos/triangle.hdf5"):
    for s in samples_of(demo):
        first, second = s.subtask.split("__")
        if s.step != 1 or first not in ("top_left", "bottom_left"): continue
        other = OPP[second]
        m = float(s.camera.position[2]) / s.camera.focal_px
        picks = {}
        for named in (second, other):
            text = f"Fold the {say(first)} corner to the {say(OPP[first])} corner, then fold the {say(named)} corner to the {say(OPP[named])} corner."
            obs = Observation(s.depth, s.mask, visible_point_cloud(s.camera, s.depth, s.mask), s.camera, text)
            picks[named] = runtime.predict(obs).pick_px[0]
        # the other named corner lies where the true second's place is
        right = np.linalg.norm(picks[second] - s.pick_px[0]) * m < 0.01
        right_other = np.linalg.norm(picks[other] - s.place_px[0]) * m < 0.02
        same = np.linalg.norm(picks[second] - picks[other]) * m < 0.02
        key = "val" if is_validation(demo.instance) else "train"
        counts.setdefault(key, []).append((right, right_other, same))
for k, v in counts.items():
    a = np.array(v)
    print(sys.argv[1], k, len(a), f"true second picked {a[:,0].mean():.2f}, counterpart picked {a[:,1].mean():.2f}, both {(a[:,0]&a[:,1]).mean():.2f}, same pick for both sentences {a[:,2].mean():.2f}")
