"""The shipped `ours` with the bag-of-words prior (words.py) added to its pick and place log-softmax (a product of
experts, the place prior weighted by which step slot the pick fits): `python product.py WEIGHT <bench run arguments>`."""
import sys, pickle, numpy as np, torch
import policies.shared.where_prior as wp
import training.where_prior as wf
from policies.shared.text import load_text_encoder
from policies.learned.ours import modeling
from policies.shared.blocks import choose_points
from benchmark.cli import main
torch.set_num_threads(1); torch.manual_seed(0)
rows, vrows, flat = pickle.load(open('/tmp/prep.pkl', 'rb'))
enc = load_text_encoder('minilm'); tok, lm = enc._tokenizer, enc._model
def words(texts):
    b = tok(list(texts), padding="max_length", truncation=True, max_length=32, return_tensors="pt")
    ids = b["input_ids"]; mask = b["attention_mask"].bool() & (ids != tok.cls_token_id) & (ids != tok.sep_token_id)
    with torch.no_grad():
        return lm.embeddings.word_embeddings(ids), mask
class Additive(torch.nn.Module):
    def __init__(self, width):
        super().__init__()
        n = wp.SLOTS * wp.HANDS * wp.KINDS * 2
        self.mean = torch.nn.Linear(width, n); self.ls = torch.nn.Linear(width, n, bias=False); self.b = torch.nn.Parameter(torch.zeros(n))
    def forward(self, text, mask):
        m = mask[..., None].float(); shape = (text.shape[0], wp.SLOTS, wp.HANDS, wp.KINDS, 2)
        return (self.mean(text) * m).sum(1).reshape(shape), ((self.ls(text) * m).sum(1) / m.sum(1) + self.b).clamp(min=wp.MIN_LOG_SIGMA).reshape(shape)
wf.WherePrior = Additive
tt, tm = words(rows.texts)
prior, log = wf.fit_prior(tt, tm, rows, steps=300)
print('prior fitted', log[-1], flush=True)
WEIGHT = float(sys.argv[1])
def predict(self, observation, pick_offset=True):
    torch.set_num_threads(self.threads)
    with torch.inference_mode():
        batch = self.inputs(observation)
        out = self.model(**batch)
        to_camera = observation.camera.width / self.config.image_size
        centroid, radius = wp.cloth_frame(np.asarray(observation.mask, dtype=bool))
        frame = lambda px: (px * to_camera - torch.tensor(centroid, dtype=torch.float32)) / radius
        mean, log_sigma = prior(*words([observation.instruction]))
        pick_prior = wp.log_density(mean, log_sigma, wp.PICK, frame(out["pick_anchors"].float()))
        pick_logits = out["pick_logits"].float().masked_fill(~out["pick_valid"][:, None], -1e9).log_softmax(-1) + WEIGHT * pick_prior
        picks = choose_points(pick_logits, out["pick_offsets"], out["pick_anchors"], out["pick_valid"])
        weights = wp.slot_posterior(mean, log_sigma, frame(picks.float()))
        place_prior = wp.log_density(mean, log_sigma, wp.PLACE, frame(out["place_anchors"].float()), weights)
        place_logits = out["place_logits"].float().log_softmax(-1) + WEIGHT * place_prior
        places = choose_points(place_logits, out["place_offsets"], out["place_anchors"], out["place_valid"])
        pick_px, place_px = picks[0], places[0]
        classifiers = self.model.classifiers(out["pooled"])
    camera = observation.camera
    pick_px, place_px = pick_px.double().numpy() * to_camera, place_px.double().numpy() * to_camera
    depth, mask = np.asarray(observation.depth), np.asarray(observation.mask, dtype=bool)
    lift = lambda uv: modeling._in_workspace(modeling.lift_pixel(uv, depth, mask, camera))
    return modeling.Prediction(pick_px, place_px, np.stack([lift(uv) for uv in pick_px]), np.stack([lift(uv) for uv in place_px]),
                               float(torch.sigmoid(out["two_handed"][0])), float(torch.sigmoid(classifiers["completes"][0])),
                               float(torch.sigmoid(classifiers["success"][0])))
modeling.Runtime.predict = predict
sys.exit(main(["run", "--policy", "ours", "--workers", "1", *sys.argv[2:]]))
