"""The instruction-only prior on MiniLM's non-contextual word embeddings: `additive` (a bag of words, each
word adding its contribution) or `attention` (as fit.py); arguments: mode, AdamW steps. Scores first steps only."""
import sys, collections, pickle, numpy as np, torch
import policies.shared.where_prior as wp
import training.where_prior as wf
from policies.shared.text import load_text_encoder
from tasks.families import get_family
from tasks.instructions import instruction_set
torch.set_num_threads(2)
rows, vrows, flat = pickle.load(open('/tmp/prep.pkl', 'rb'))
enc = load_text_encoder('minilm')
tok, model = enc._tokenizer, enc._model
mode = sys.argv[1]
def enc_(texts):
    b = tok(list(texts), padding="max_length", truncation=True, max_length=32, return_tensors="pt")
    ids = b["input_ids"]; mask = b["attention_mask"].bool() & (ids != tok.cls_token_id) & (ids != tok.sep_token_id)
    with torch.no_grad():
        e = model.embeddings.word_embeddings(ids)
    return e, mask

class Additive(torch.nn.Module):
    """mean and log sigma = sum over the words of a per-word contribution (a bag of words)."""
    def __init__(self, width):
        super().__init__()
        n = wp.SLOTS * wp.HANDS * wp.KINDS * 2
        self.mean = torch.nn.Linear(width, n); self.ls = torch.nn.Linear(width, n, bias=False); self.b = torch.nn.Parameter(torch.zeros(n))
    def forward(self, text, mask):
        m = mask[..., None].float()
        shape = (text.shape[0], wp.SLOTS, wp.HANDS, wp.KINDS, 2)
        mean = (self.mean(text) * m).sum(1).reshape(shape)
        ls = ((self.ls(text) * m).sum(1) / m.sum(1) + self.b).clamp(min=wp.MIN_LOG_SIGMA).reshape(shape)
        return mean, ls
if mode == 'additive':
    wf.WherePrior = Additive      # fit_prior builds the module it finds here
tt, tm = enc_(rows.texts); vt, vm = enc_(vrows.texts)
prior, log = wf.fit_prior(tt, tm, rows, (vt, vm, vrows), steps=int(sys.argv[2]), weight_decay=float(sys.argv[3]) if len(sys.argv) > 3 else 1e-3)
print(mode, log[-1])
for fam in ['corner','triangle','half','tshirt','trousers']:
    for split in ['seen', 'unseen-instructions', 'unseen-tasks']:
        ok = collections.Counter(); tot = collections.Counter(); wrong = collections.Counter()
        texts = instruction_set(fam, split)
        t, m = enc_([i.text for i in texts])
        with torch.no_grad():
            mean, ls = prior(t, m)
        for k, inst in enumerate(texts):
            steps = get_family(fam).subtasks[inst.subtask].steps
            for s, step in enumerate(steps[:1]):
                for h, move in enumerate(step):
                    for kind, name in ((wp.PICK, move.pick), (wp.PLACE, move.target)):
                        for kp in flat[fam]:
                            mu = mean[k, s, h, kind].numpy()
                            cands = {n: np.linalg.norm(p - mu) for n, p in kp.items()}
                            best = min(cands, key=cands.get)
                            key = ('pick' if kind == wp.PICK else 'place', s, h)
                            tot[key] += 1; ok[key] += best == name
                            if best != name: wrong[(inst.subtask, key, name, best)] += 1
        print(fam, split, {f'{k[0]}{k[1]}{k[2]}': f'{100*ok[k]//tot[k]}%' for k in sorted(tot)})
        if split == 'unseen-tasks':
            for w, n in wrong.most_common(2): print('     wrong', n, w)
