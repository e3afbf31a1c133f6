"""Triangle second fold, offline: the whole instruction against its second clause alone."""
import re, sys
import numpy as np
from policies.learned.ours.configuration import OursPolicy, OursNoGraphPolicy
from tasks.camera import visible_point_cloud
from tasks.specs import Observation
from training.demos import read_demonstrations
from training.samples import samples_of, is_validation
cls = OursPolicy if sys.argv[1] == "ours" else OursNoGraphPolicy
runtime = cls.from_checkpoint(sys.argv[2] if len(sys.argv) > 2 else str(cls.default_checkpoint()), threads=2)._runtime
def second(text):
    part = re.split(r", then | and then |; after that, | and follow with ", text)[1]
    return part[0].upper() + part[1:]
res = {}
for demo in read_demonstrations("data/demos/triangle.hdf5"):
    for s in samples_of(demo):
        if s.step != 1: continue
        m = float(s.camera.position[2]) / s.camera.focal_px
        for kind, text in (("whole", s.instruction), ("second clause", second(s.instruction))):
            obs = Observation(s.depth, s.mask, visible_point_cloud(s.camera, s.depth, s.mask), s.camera, text)
            p = runtime.predict(obs)
            ok = np.linalg.norm(p.pick_px[0] - s.pick_px[0]) * m < 0.01 and np.linalg.norm(p.place_px[0] - s.place_px[0]) * m < 0.0125
            res.setdefault((kind, "val" if is_validation(demo.instance) else "train"), []).append(ok)
for k, v in sorted(res.items()):
    print(sys.argv[1], k, f"{np.mean(v):.2f} of {len(v)}")
