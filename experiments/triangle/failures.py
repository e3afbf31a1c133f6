"""The triangle's failed steps, offline: `python failures.py FAMILY CHECKPOINT STEP` prints each one that misses
(pick beyond 1 cm or place beyond 12.5 mm), with NULL the distance between its own pick and place."""
import sys
import numpy as np
from policies.learned.ours.configuration import OursPolicy
from tasks.camera import visible_point_cloud
from tasks.specs import Observation
from training.demos import read_demonstrations
from training.samples import samples_of, is_validation
family, path = sys.argv[1], sys.argv[2]
step_of_interest = int(sys.argv[3])
runtime = OursPolicy.from_checkpoint(path, threads=2)._runtime
for demo in read_demonstrations(f"data/demos/{family}.hdf5"):
    ss = list(samples_of(demo))
    for s in ss:
        if s.step != step_of_interest: continue
        obs = Observation(s.depth, s.mask, visible_point_cloud(s.camera, s.depth, s.mask), s.camera, s.instruction)
        p = runtime.predict(obs)
        m = float(s.camera.position[2]) / s.camera.focal_px
        h = 2 if s.two_handed else 1
        pk = np.linalg.norm(p.pick_px[:h] - s.pick_px[:h], axis=-1).max() * m
        pl = np.linalg.norm(p.place_px[:h] - s.place_px[:h], axis=-1).max() * m
        if pk > 0.01 or pl > 0.0125:
            prev = ss[s.step - 1] if s.step > 0 else None
            extra = f" NULL {1000*m*np.linalg.norm(p.pick_px[0]-p.place_px[0]):.0f}mm"
            if prev is not None:
                extra += f" prev_place {np.round(prev.place_px[0]).astype(int)} d(pred place, prev place) {1000*m*np.linalg.norm(p.place_px[0]-prev.place_px[0]):.0f}mm"
            print(f"inst {demo.instance:3d} {'val' if is_validation(demo.instance) else 'trn'} [{s.instruction}] pick {1000*pk:.0f}mm place {1000*pl:.0f}mm "
                  f"oracle pick {np.round(s.pick_px[0]).astype(int)} pred {np.round(p.pick_px[0]).astype(int)} oracle place {np.round(s.place_px[0]).astype(int)} pred {np.round(p.place_px[0]).astype(int)}{extra}")
