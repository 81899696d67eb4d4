"""The gallery's static pages: `index.html` (every episode's picture, filters, sorting and counts, a little inline
JS, no server) and, where step views were rendered, one page per episode with them.

The filter state lives in the URL fragment (`index.html#agent=B&filter=failed&sort=NE&order=desc`), so a view of
the gallery can be linked and a headless browser can open one."""

from __future__ import annotations

import html
import json
from collections.abc import Sequence

from pipeline.gallery.episodes import EpisodeView, describe
from pipeline.r2r.metrics import METRIC_KEYS, PERCENT_KEYS

FILTERS = ("all", "failed", "succeeded", "disagree")
CARD_KEYS = ("NE", "SPL", "nDTW")  # shown on every card beside success
CARD_SCALE = 0.8  # a card's picture at this fraction of its pixel width

_STYLE = """
body{font-family:system-ui,sans-serif;margin:0 1.2em;color:#222}
header{position:sticky;top:0;background:#fff;padding:.6em 0;border-bottom:1px solid #ccc;z-index:1}
h1{font-size:1.25em;margin:.2em 0}
.agents span{margin-right:1.4em;white-space:nowrap}
.sw{display:inline-block;width:1.6em;height:.35em;vertical-align:middle;margin-right:.3em}
label{margin-right:1em}
#counts{margin:.4em 0 0}
#grid{display:flex;flex-wrap:wrap;gap:14px;margin-top:12px}
.card{border:1px solid #ddd;border-radius:6px;padding:8px;box-sizing:border-box;max-width:100%}
.card img{width:100%;height:auto}
.card p{margin:.3em 0;font-size:.88em}
table{border-collapse:collapse;font-size:.85em}
td,th{padding:1px 8px;text-align:right;white-space:nowrap}
td:first-child,th:first-child,td:last-child{text-align:left}
.ok{color:#0072B2;font-weight:bold}.no{color:#D55E00;font-weight:bold}
.views{display:flex;flex-wrap:wrap}.views figure{margin:2px;font-size:.8em;text-align:center}
.views img{width:160px}
"""

_SCRIPT = """
const D = JSON.parse(document.getElementById('gallery-data').textContent);
const $ = id => document.getElementById(id);
const grid = $('grid'), cards = Array.from(grid.children);
const letters = D.agents.map((_, i) => String.fromCharCode(65 + i));
function value(e, a, key) { return D.episodes[e].metrics[a][D.metric_keys.indexOf(key)]; }
function keep(e, a, filter) {
  const sr = D.episodes[e].metrics.map((_, i) => value(e, i, 'SR'));
  if (filter === 'failed') return sr[a] === 0;
  if (filter === 'succeeded') return sr[a] === 1;
  if (filter === 'disagree') return new Set(sr).size > 1;
  return true;
}
function readHash() {
  const h = new URLSearchParams(location.hash.slice(1));
  const set = (id, v) => { if (v !== null && Array.from($(id).options).some(o => o.value === v)) $(id).value = v; };
  set('agent', h.get('agent')); set('filter', h.get('filter')); set('sort', h.get('sort')); set('order', h.get('order'));
}
function apply() {
  const a = letters.indexOf($('agent').value), f = $('filter').value, s = $('sort').value;
  const sign = $('order').value === 'desc' ? -1 : 1;
  const order = cards.map((c, i) => i);
  if (s !== 'split') order.sort((i, j) => sign * (value(i, a, s) - value(j, a, s)) || i - j);
  let shown = 0;
  for (const i of order) {
    const on = keep(i, a, f);
    cards[i].hidden = !on;
    shown += on;
    grid.appendChild(cards[i]);
  }
  $('shown').textContent = shown;
  for (const name of ['failed', 'succeeded', 'disagree'])
    $('n-' + name).textContent = cards.filter((c, i) => keep(i, a, name)).length;
  const state = new URLSearchParams({agent: letters[a], filter: f, sort: s, order: $('order').value});
  history.replaceState(null, '', '#' + state.toString());
}
readHash();
for (const id of ['agent', 'filter', 'sort', 'order']) $(id).addEventListener('change', apply);
window.addEventListener('hashchange', () => { readHash(); apply(); });
apply();
"""


def _fmt(key: str, v: float) -> str:
    return f"{100 * v:.0f}" if key in PERCENT_KEYS else f"{v:.2f}"


def _agent_rows(view: EpisodeView, letters: Sequence[str]) -> str:
    rows = []
    for letter, a in zip(letters, view.agents, strict=True):
        ok = "<span class='ok'>success</span>" if a.metrics["SR"] else "<span class='no'>fail</span>"
        cells = "".join(f"<td>{_fmt(k, a.metrics[k])}</td>" for k in CARD_KEYS)
        rows.append(
            f"<tr title='{html.escape(describe(a.divergence))}'><td><span class='sw' style='background:{a.colour}'>"
            f"</span>{letter}</td><td>{ok}</td>{cells}<td>{html.escape(describe(a.divergence))}</td></tr>"
        )
    head = "".join(f"<th>{k}{' (%)' if k in PERCENT_KEYS else ' (m)' if k == 'NE' else ''}</th>" for k in CARD_KEYS)
    return f"<table><tr><th></th><th></th>{head}<th></th></tr>{''.join(rows)}</table>"


def index_page(
    title: str,
    labels: Sequence[str],
    sources: Sequence[str],
    aggregates: Sequence[dict[str, float]],
    views: Sequence[EpisodeView],
    pictures: Sequence[str],
    widths: Sequence[int],
    pages: Sequence[str | None],
) -> str:
    """index.html: `labels[i]` names agent i (from `sources[i]`, its aggregates over these episodes in percent
    and metres); `pictures[e]`, `widths[e]` and `pages[e]` are episode e's PNG (relative link, width in pixels)
    and step page; a card shows its picture at `CARD_SCALE` of its width."""
    letters = [chr(65 + i) for i in range(len(labels))]
    colours = [a.colour for a in views[0].agents]
    agents = "".join(
        f"<span title='{html.escape(src)}'><span class='sw' style='background:{c}'></span><b>{lt}</b>: "
        f"{html.escape(lab)} (SR {agg['SR']:.1f}, SPL {agg['SPL']:.1f}, NE {agg['NE']:.2f} m)</span>"
        for lt, lab, src, c, agg in zip(letters, labels, sources, colours, aggregates, strict=True)
    )
    agent_opts = "".join(
        f"<option value='{lt}'>{lt}: {html.escape(lab)}</option>" for lt, lab in zip(letters, labels, strict=True)
    )
    filter_names = {
        "all": "all episodes",
        "failed": "failed (this agent)",
        "succeeded": "succeeded (this agent)",
        "disagree": "agents disagree on success",
    }
    filter_opts = "".join(f"<option value='{f}'>{filter_names[f]}</option>" for f in FILTERS)
    sort_opts = "<option value='split'>split order</option>" + "".join(
        f"<option value='{k}'>{k}</option>" for k in METRIC_KEYS
    )
    cards = []
    for view, pic, width, page in zip(views, pictures, widths, pages, strict=True):
        link = f" · <a href='{html.escape(page)}'>step views</a>" if page else ""
        cards.append(
            f"<div class='card' id='ep-{html.escape(view.instr_id)}' style='width:{round(CARD_SCALE * width)}px'>"
            f"<a href='{html.escape(pic)}'><img src='{html.escape(pic)}' loading='lazy' alt='map of episode "
            f"{html.escape(view.instr_id)}'></a>"
            f"<p><b>{html.escape(view.instr_id)}</b> · scan {html.escape(view.scan)}{link}</p>"
            f"<p>{html.escape(view.instruction)}</p>{_agent_rows(view, letters)}</div>"
        )
    data = {
        "agents": list(labels),
        "metric_keys": list(METRIC_KEYS),
        "episodes": [
            {"id": v.instr_id, "metrics": [[a.metrics[k] for k in METRIC_KEYS] for a in v.agents]} for v in views
        ],
    }
    blob = json.dumps(data).replace("</", "<\\/")
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{_STYLE}</style></head><body><header><h1>{html.escape(title)}</h1>"
        f"<div class='agents'>{agents}</div><p>"
        f"<label>agent <select id='agent'>{agent_opts}</select></label>"
        f"<label>show <select id='filter'>{filter_opts}</select></label>"
        f"<label>sort by <select id='sort'>{sort_opts}</select></label>"
        "<label><select id='order'><option value='asc'>ascending</option>"
        "<option value='desc'>descending</option></select></label></p>"
        f"<p id='counts'>showing <b id='shown'>{len(views)}</b> of <b id='total'>{len(views)}</b> episodes · "
        "this agent failed <b id='n-failed'>?</b>, succeeded <b id='n-succeeded'>?</b> · "
        "agents disagree on success <b id='n-disagree'>?</b></p></header>"
        f"<div id='grid'>{''.join(cards)}</div>"
        f"<script type='application/json' id='gallery-data'>{blob}</script>"
        f"<script>{_SCRIPT}</script></body></html>"
    )


def steps_page(view: EpisodeView, picture: str, strips: Sequence[tuple[str, Sequence[tuple[str, str]]]]) -> str:
    """One episode's page: its picture, then per route (`strips`: name, [(viewpoint, PNG data URI), ...]) the
    view from each viewpoint towards the next one."""
    rows = []
    for name, thumbs in strips:
        imgs = "".join(
            f"<figure><img src='{uri}' title='{html.escape(vp)}' alt='step {k}'><figcaption>"
            f"{'at the start' if k == 0 else f'after move {k}'}</figcaption></figure>"
            for k, (vp, uri) in enumerate(thumbs)
        )
        rows.append(f"<h3>{html.escape(name)}</h3><div class='views'>{imgs}</div>")
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(view.instr_id)}</title>"
        f"<style>{_STYLE}</style></head><body><p><a href='../index.html'>gallery</a></p>"
        f"<h1>episode {html.escape(view.instr_id)}</h1><p>{html.escape(view.instruction)}</p>"
        f"<img src='{html.escape(picture)}' style='max-width:100%'>{''.join(rows)}</body></html>"
    )
