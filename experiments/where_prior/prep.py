"""Targets of the instruction-only prior from data/demos, cached in /tmp/prep.pkl (docs/learned_policies.md)."""
import collections, pickle, numpy as np, torch
from training.demos import dataset_files, read_demonstrations
from training.samples import split_samples, is_validation
from training.ours import paraphrases
from training.where_prior import prior_targets
from policies.shared.where_prior import cloth_frame
demos = [d for p in dataset_files('data/demos') for d in read_demonstrations(p)]
train, val = split_samples(demos)
ins = paraphrases(train, 8, 0)
rows = prior_targets(train, ins, 8, 0)
vrows = prior_targets(val, [[s.instruction] for s in val], 1, 0)
flat = collections.defaultdict(list)
for d in demos:
    if is_validation(d.instance):
        c, r = cloth_frame(d.mask[0])
        flat[d.family].append({n: (d.camera.world_to_pixel(d.particles[0][i]) - c) / r for n, i in d.keypoints.items()})
pickle.dump((rows, vrows, dict(flat)), open('/tmp/prep.pkl', 'wb'))
