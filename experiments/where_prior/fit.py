"""Offline check of the instruction-only prior: fit it (argument: AdamW steps) and score the keypoint nearest its mean (docs/learned_policies.md)."""
import sys, collections, pickle, numpy as np, torch
from training.where_prior import fit_prior
from policies.shared.where_prior import PICK, PLACE
from policies.shared.text import load_text_encoder
from tasks.families import get_family
from tasks.instructions import instruction_set
torch.set_num_threads(2)
rows, vrows, flat = pickle.load(open('/tmp/prep.pkl', 'rb'))
enc = load_text_encoder('minilm')
def enc_(texts):
    t, m = enc.encode_batch(texts); return torch.from_numpy(t), torch.from_numpy(m)
tt, tm = enc_(rows.texts); vt, vm = enc_(vrows.texts)
prior, log = fit_prior(tt, tm, rows, (vt, vm, vrows), steps=int(sys.argv[1]))
print(log[::4], log[-1])
for fam in ['corner','triangle','half','tshirt','trousers']:
    for split in ['seen', 'unseen-instructions', 'unseen-tasks']:
        ok = collections.Counter(); tot = collections.Counter(); wrong = collections.Counter()
        texts = instruction_set(fam, split)
        t, m = enc_([i.text for i in texts])
        with torch.no_grad():
            mean, ls = prior(t, m)
        for k, inst in enumerate(texts):
            steps = get_family(fam).subtasks[inst.subtask].steps
            for s, step in enumerate(steps[:2]):
                for h, move in enumerate(step):
                    for kind, name in ((PICK, move.pick), (PLACE, move.target)):
                        for kp in flat[fam]:
                            mu = mean[k, s, h, kind].numpy()
                            cands = {n: np.linalg.norm(p - mu) for n, p in kp.items()}
                            best = min(cands, key=cands.get)
                            key = ('pick' if kind == PICK else 'place', s, h)
                            tot[key] += 1; ok[key] += best == name
                            if best != name: wrong[(inst.subtask, key, name, best)] += 1
        print(fam, split, {f'{k[0]}{k[1]}{k[2]}': f'{100*ok[k]//tot[k]}%' for k in sorted(tot)})
        if split == 'unseen-tasks':
            for w, n in wrong.most_common(3): print('     wrong', n, w)
