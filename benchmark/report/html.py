"""`reports/index.html`: the report as one self-contained page (no CDN, no network).

The page holds the tables (rendered from the same :class:`Table` objects as the Markdown and LaTeX, the
interval of a success cell on hover), the figures beside it, and an episode browser: every episode of
every run, filterable by policy, family, split, outcome and failure reason, sortable by error; an
opened episode shows its instructions, the depth image before and after each move, the oracle's move
from the same state (what the move rule compares with), the move scores and the GIF where one was
recorded. The episodes travel as JSON inside the page; a little plain JavaScript draws them.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

from benchmark.report.render import Table

_STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1280px; padding: 0 16px 48px; color: #222; }
h1 { margin: 16px 0 4px; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 4px; margin-top: 32px; }
h3 { font-size: 15px; margin: 20px 0 6px; }
nav a { margin-right: 16px; } code { background: #f3f3f3; padding: 0 3px; border-radius: 3px; }
table.results { border-collapse: collapse; font-variant-numeric: tabular-nums; }
table.results th, table.results td { border-bottom: 1px solid #e2e2e2; padding: 3px 10px; text-align: right; }
table.results th:first-child, table.results td:first-child { text-align: left; }
table.results th { background: #f6f6f6; } table.results tr.paper td { color: #777; font-style: italic; }
table.results td[title] { cursor: help; text-decoration: underline dotted #bbb; }
ul.notes { color: #555; font-size: 12.5px; max-width: 1100px; }
.figures img { max-width: 100%; border: 1px solid #ddd; margin: 8px 0; }
.filters label { margin-right: 12px; } .filters select { margin-left: 4px; }
#episode-count { font-weight: 600; margin: 10px 0; }
details.episode { border: 1px solid #ddd; border-radius: 4px; margin: 4px 0; padding: 4px 8px; }
details.episode > summary { cursor: pointer; }
.ok { color: #17803d; font-weight: 600; } .bad { color: #b3261e; font-weight: 600; }
.move { display: flex; gap: 12px; align-items: flex-start; margin: 8px 0; flex-wrap: wrap; }
.move figure { margin: 0; text-align: center; font-size: 12px; } .move img { width: 180px; image-rendering: pixelated; }
.move .text { max-width: 340px; font-size: 13px; }
"""

_SCRIPT = """
const episodes = JSON.parse(document.getElementById('episode-data').textContent);
const filters = ['policy', 'family', 'split', 'outcome', 'failure'];
const value = (e, key) => key === 'outcome' ? (e.success ? 'success' : 'failure') : (e[key] || '(none)');
for (const key of filters) {
  const select = document.getElementById('filter-' + key);
  for (const v of [...new Set(episodes.map(e => value(e, key)))].sort()) {
    select.append(new Option(v, v));
  }
  select.addEventListener('change', draw);
}
document.getElementById('sort').addEventListener('change', draw);

function picture(src, caption) {
  const figure = document.createElement('figure');
  if (src) {
    const img = document.createElement('img');
    img.src = src; img.alt = caption; img.loading = 'lazy';
    figure.append(img);
  } else {
    figure.append('(no picture)');
  }
  const text = document.createElement('figcaption');
  text.textContent = caption;
  figure.append(text);
  return figure;
}

function body(e, details) {
  const p = document.createElement('p');
  p.textContent = 'Instructions: ' + e.instructions.join(' | ') +
    (e.failure_reason ? ' — failure: ' + e.failure_reason : '') +
    (e.replay_exact === false ? ' — the replay differs from the run by up to ' + e.replay_max_mm + ' mm' : '') +
    (e.pictures && e.replay_exact === null ? ' — the pictures end before the move whose simulation failed (the run stores no action for it)' : '') +
    (e.pictures ? '' : ' — no pictures of this episode here (bench report --images and --images-per-cell chose others)');
  details.append(p);
  e.steps.forEach((step, k) => {
    const row = document.createElement('div');
    row.className = 'move';
    const text = document.createElement('div');
    text.className = 'text';
    const score = e.moves.find(m => m.step === step.step);
    const took = (step.grasped || []).map(g => `${g.keypoint} (${g.distance_mm} mm off it)`).join(' and ');
    text.textContent = `move ${step.step + 1} (${step.actor}): ${step.instruction}` + (score ?
      ` — ${score.success ? 'passes' : 'fails'} the move rule, error ${score.error_mm} mm against the oracle's move` : '')
      + (took ? `; grasped nearest ${took}` : '; grasped nothing');
    row.append(text);
    const pics = (e.pictures || [])[k];
    if (pics) {
      row.append(picture(pics.before, 'before'), picture(pics.after, 'after (' + step.actor + ')'));
      if (step.actor === 'policy') row.append(picture(pics.oracle, "the oracle's move from the same state"));
    }
    details.append(row);
  });
  if (e.gif) details.append(picture(e.gif, 'recorded episode (GIF)'));
}

function draw() {
  const chosen = Object.fromEntries(filters.map(k => [k, document.getElementById('filter-' + k).value]));
  let shown = episodes.filter(e => filters.every(k => chosen[k] === '' || value(e, k) === chosen[k]));
  const order = document.getElementById('sort').value;
  if (order) {
    const sign = order === 'error-desc' ? -1 : 1;
    shown = [...shown].sort((a, b) => sign * ((a.final_error_mm ?? Infinity) - (b.final_error_mm ?? Infinity)));
  }
  document.getElementById('episode-count').textContent = `${shown.length} of ${episodes.length} episodes`;
  const list = document.getElementById('episode-list');
  list.replaceChildren(...shown.map(e => {
    const details = document.createElement('details');
    details.className = 'episode';
    details.dataset.id = e.id;
    const summary = document.createElement('summary');
    const mark = document.createElement('span');
    mark.className = e.success ? 'ok' : 'bad';
    mark.textContent = e.success ? 'success' : 'failure';
    const error = e.final_error_mm === null ? '—' : e.final_error_mm + ' mm';
    summary.append(mark, ` ${e.policy} · ${e.family} · ${e.split} · instance ${e.instance} · ${e.mode} · ` +
                   `final error ${error}` + (e.failure ? ` · ${e.failure}` : ''));
    details.append(summary);
    details.addEventListener('toggle', () => { if (details.open && details.children.length === 1) body(e, details); });
    return details;
  }));
}
draw();
"""


def _cell(tag: str, text: str, title: str = "") -> str:
    hover = f' title="{html.escape(title)}"' if title else ""
    return f"<{tag}{hover}>{html.escape(text)}</{tag}>"


def table_html(table: Table) -> str:
    head = "".join(_cell("th", h) for h in table.header)
    rows = []
    for index, row in enumerate(table.rows):
        tips = table.hover[index] if table.hover else [""] * len(row)
        kind = ' class="paper"' if row and row[0].startswith("paper:") else ""
        rows.append(f"<tr{kind}>" + "".join(_cell("td", c, t) for c, t in zip(row, tips)) + "</tr>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in table.notes)
    return (f"<h3>{html.escape(table.title)}</h3>\n<table class=\"results\"><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>\n" + (f"<ul class=\"notes\">{notes}</ul>\n" if notes else ""))


def write_index(out_dir: Path, command: str, sections: list[tuple[str, list[Table]]], figures: list[str],
                episodes: list[dict], pictures_bytes: int) -> Path:
    """Writes `out_dir/index.html`; `figures` are file names beside it."""
    tables = "".join(f"<h2 id=\"{html.escape(name.lower().replace(' ', '-'))}\">{html.escape(name)}</h2>\n"
                     + "".join(table_html(t) for t in group) for name, group in sections)
    pictures = "".join(f"<img src=\"{html.escape(f)}\" alt=\"{html.escape(f)}\">" for f in figures)
    selects = "".join(f"<label>{key} <select id=\"filter-{key}\"><option value=\"\">all</option></select></label>"
                      for key in ("policy", "family", "split", "outcome", "failure"))
    data = json.dumps(episodes, separators=(",", ":")).replace("</", "<\\/")
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>langfold benchmark report</title>
<style>{_STYLE}</style></head>
<body>
<h1>langfold benchmark report</h1>
<p>Produced by: <code>{html.escape(command)}</code>. Every number comes from the run folders' summaries; the
Markdown and LaTeX versions of the tables lie beside this page (README.md explains them).</p>
<nav><a href="#episodes">Episodes</a>{''.join(f'<a href="#{html.escape(n.lower().replace(" ", "-"))}">{html.escape(n)}</a>'
                                           for n, _ in sections)}<a href="#figures">Figures</a></nav>
{tables}
<h2 id="figures">Figures</h2>
<div class="figures">{pictures or '<p>No figures (matplotlib is not installed).</p>'}</div>
<h2 id="episodes">Episodes</h2>
<p>Every episode of every run. Open one to see its moves: the depth image before and after, and for the policy's
moves the oracle's own move from the same state, which the move rule compares with. Pictures:
{len({p for e in episodes for s in e.get('pictures', []) for p in s.values() if p})} files,
{pictures_bytes / 1e6:.1f} MB in episodes/.</p>
<div class="filters">{selects}<label>sort <select id="sort"><option value="">as run</option>
<option value="error-asc">final error, smallest first</option><option value="error-desc">final error, largest first</option>
</select></label></div>
<p id="episode-count"></p>
<div id="episode-list"></div>
<script id="episode-data" type="application/json">{data}</script>
<script>{_SCRIPT}</script>
</body></html>
"""
    path = Path(out_dir) / "index.html"
    path.write_text(page, encoding="utf-8")
    return path
