"""Per step of the triangle's demonstrations: does the shipped policy's pick take the oracle's corner, and how far is
its place, on training and held-out instances? `python offline.py ours|ours-nograph FAMILY [CHECKPOINT]`"""
import sys
import numpy as np
from policies.learned.ours.configuration import OursPolicy, OursNoGraphPolicy
from tasks.camera import visible_point_cloud
from tasks.specs import Observation
from training.demos import read_demonstrations
from training.samples import samples_of, is_validation

name, family = sys.argv[1], sys.argv[2]
cls = OursPolicy if name == "ours" else OursNoGraphPolicy
path = sys.argv[3] if len(sys.argv) > 3 else str(cls.default_checkpoint())
runtime = cls.from_checkpoint(path, threads=1)._runtime
stats = {}
for demo in read_demonstrations(f"data/demos/{family}.hdf5"):
    for s in samples_of(demo):
        obs = Observation(s.depth, s.mask, visible_point_cloud(s.camera, s.depth, s.mask), s.camera, s.instruction)
        p = runtime.predict(obs)
        m_per_px = float(s.camera.position[2]) / s.camera.focal_px
        hands = 2 if s.two_handed else 1
        pick = np.linalg.norm(p.pick_px[:hands] - s.pick_px[:hands], axis=-1).max() * m_per_px
        place = np.linalg.norm(p.place_px[:hands] - s.place_px[:hands], axis=-1).max() * m_per_px
        key = ("val" if is_validation(demo.instance) else "train", s.step)
        stats.setdefault(key, []).append((pick, place))
for key in sorted(stats):
    a = np.array(stats[key])
    print(name, family, key, len(a), f"pick<1cm {np.mean(a[:, 0] < 0.01):.2f}  place<1.25cm {np.mean(a[:, 1] < 0.0125):.2f}  both {np.mean((a[:, 0] < 0.01) & (a[:, 1] < 0.0125)):.2f}  median pick {1000*np.median(a[:, 0]):.1f} place {1000*np.median(a[:, 1]):.1f} mm", flush=True)
